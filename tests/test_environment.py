"""The environment light: the constant one against a closed form (a furnace), in both schedules,
and its rules; the equirectangular map's lookup against Mitsuba's convention and its sampling
against an independent estimate. Against Mitsuba's renders: scenes/mitsuba/sky.xml and
envmap.xml in tests/test_mitsuba_xml.py."""

import dataclasses
import os

import jax
import numpy as np
import pytest

import jaxrt
from jaxrt.errors import SceneError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _sphere_under_sky(material, radiance=(1.0, 2.0, 0.5), **settings):
    return jaxrt.Scene(camera=jaxrt.Camera(position=(0, 0, 4), look_at=(0, 0, 0), fov=30, width=16, height=16),
                       materials={"m": material}, lights=(jaxrt.EnvironmentLight(radiance=radiance),),
                       shapes=(jaxrt.Sphere(radius=1.0, material="m"),),
                       render=jaxrt.RenderSettings(spp=4, max_depth=1, sampler="independent", **settings))


@pytest.mark.parametrize("schedule", ["per_sample", "wavefront", "path"])
def test_a_diffuse_sphere_under_a_uniform_sky_reflects_albedo_times_radiance(key, schedule):
    """A convex object sees the whole sky over each point's hemisphere, so direct light is exactly
    albedo * radiance, and a cosine-weighted sample carries exactly that: zero variance. A sky
    sampled uniformly over the hemisphere (pdf 1 / 2 pi) would be right on average but noisy; one
    missing its cosine or pi is off by 2x or more. Missed rays see the radiance itself. The path
    integrator (any depth: the sphere's reflected rays all escape) adds a light sample and a BSDF
    sample of the same density, so the power heuristic weighs each exactly 1/2: zero variance too,
    where weights that do not sum to 1 would be off by their excess."""
    scene = _sphere_under_sky(jaxrt.Material(diffuse=(0.5, 0.3, 0.8)))
    c = jaxrt.compile_scene(scene)
    options, _ = jaxrt.options_from_settings(scene.render, "test")
    change = dict(integrator="path", max_depth=3) if schedule == "path" else dict(schedule=schedule)
    r = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(options, **change))
    image = np.asarray(r.image)
    centre = image[5:11, 5:11]  # inside the sphere's silhouette (radius about 7.5 pixels)
    np.testing.assert_allclose(centre, np.broadcast_to([0.5, 0.6, 0.4], centre.shape), rtol=1e-5)
    np.testing.assert_allclose(image[0, 0], [1.0, 2.0, 0.5])
    # zero up to float32's cancellation in the variance sums (measured 1e-8); uniform hemisphere
    # sampling would give 0.02 here (per sample (albedo * radiance)^2 / 3, over 4 samples)
    assert float(np.max(np.asarray(r.variance)[5:11, 5:11])) < 1e-6


def test_a_glossy_highlight_under_the_sky_converges_to_its_albedo(key):
    """Seen head-on, the normalized Phong lobe ((e + 2) / 2 pi cos^e about the normal) lies wholly
    above the surface and reflects exactly `specular` of a uniform sky, so the sphere's centre is
    diffuse + specular = 0.7. The 2% window rejects a sky that skips the highlight (0.4) or counts
    it with the wrong normalization ((e + 1) / 2 pi gives 0.67); the samples are noisy there (the
    lobe is not what is sampled), which the variance shows."""
    scene = _sphere_under_sky(jaxrt.Material(diffuse=(0.4, 0.4, 0.4), specular=(0.3, 0.3, 0.3), exponent=8.0),
                              radiance=(1.0, 1.0, 1.0), light_samples=256)
    c = jaxrt.compile_scene(scene)
    options, _ = jaxrt.options_from_settings(scene.render, "test")
    r = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(options, spp=64))
    centre = float(np.asarray(r.image)[7:9, 7:9].mean())
    # measured 0.696-0.697 over 3 keys, standard error 0.0015 (the centre pixels see the lobe tilted a
    # few degrees, so a little of it is below the surface): the window is 6 standard errors away
    assert abs(centre - 0.7) < 0.02 * 0.7, centre
    assert float(np.max(np.asarray(r.variance)[7:9, 7:9])) > 0


def test_the_sky_rules_are_checked_by_name():
    sky = jaxrt.EnvironmentLight()
    with pytest.raises(SceneError, match=r"lights\[1\].*at most one environment light"):
        dataclasses.replace(_sphere_under_sky(jaxrt.Material()), lights=(sky, sky))
    with pytest.raises(SceneError, match="background.*must be black with an environment light"):
        dataclasses.replace(_sphere_under_sky(jaxrt.Material()), background=(0.1, 0.1, 0.1))
    with pytest.raises(SceneError, match=r"environments?\b.*radiance|expected"):
        jaxrt.EnvironmentLight(radiance=(-1.0, 0.0, 0.0))
    from jaxrt.params import parameter, parameter_paths

    c = jaxrt.compile_scene(_sphere_under_sky(jaxrt.Material()))
    assert "background" not in parameter_paths(c) and not any(p.startswith("lights") for p in parameter_paths(c))
    with pytest.raises(jaxrt.JaxrtError, match="environment light's radiance is not a sweep or fit parameter"):
        parameter(c, "lights[0].radiance")
    with pytest.raises(jaxrt.JaxrtError, match="missed rays see its radiance"):
        parameter(c, "background")


# ---------------------------------------------------------------- equirectangular maps
MAP = os.path.join(REPO, "scenes", "mitsuba", "sky_map.exr")


def _random_map(tmp_path, h=16, w=32):
    """A map of independent random texels: any misplaced texel or half-texel shift shows."""
    image = np.random.default_rng(1).uniform(0.1, 1.0, (h, w, 3)).astype(np.float32)
    path = str(tmp_path / "map.exr")
    jaxrt.write_exr(path, image)
    return path, image


def _mitsuba_convention(image, d, u_offset=0.5):
    """Mitsuba 3's envmap lookup, written out from its documented mapping (checked pixel by pixel
    against Mitsuba's renders: mean |difference| 2e-4 at 4096 spp, where texel corners in u
    instead of centres gave 0.11 and centres in v 0.02): u = atan2(x, -z) / 2 pi, v = acos(y) / pi,
    bilinear between texels centred at u = (j + 0.5) / W (wrapping) and at v = i / (H - 1)."""
    h, w = image.shape[:2]
    u = (np.arctan2(d[..., 0], -d[..., 2]) / (2 * np.pi)) % 1.0
    x, y = u * w - u_offset, np.arccos(np.clip(d[..., 1], -1, 1)) / np.pi * (h - 1)
    x0, y0 = np.floor(x).astype(int), np.clip(np.floor(y).astype(int), 0, h - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    at = lambda r, c: image[r, c % w]
    return ((1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1)) + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1)))


def test_missed_rays_see_the_map_as_mitsuba_looks_it_up(tmp_path, key):
    """A pinhole camera inside nothing but a turned map: each pixel is the mean of the map over its
    footprint, computed here on a 16 x 16 grid of directions per pixel with Mitsuba's convention.
    jaxrt's pixels are within their own noise of it (measured over 4 keys at 64 spp: mean |z|
    0.77-0.83, as a normal's 0.80, max 3.2-3.6 over the 1,152 pixel channels); the same map read
    half a texel off in u (texel corners) is 26 standard errors off on average. A max |z| above
    5.5 happens by chance about once in 10^4 renders (t tails of 63 degrees of freedom)."""
    path, image = _random_map(tmp_path)
    turn = 40.0
    cam = jaxrt.Camera(position=(0, 0, 0), look_at=(1.0, 0.3, -1.0), fov=100, fov_axis="x", width=24, height=16)
    scene = jaxrt.Scene(camera=cam, materials={"m": jaxrt.Material()},
                        shapes=(jaxrt.Sphere(center=(-30.0, 0.0, 30.0), radius=0.01, material="m"),),  # behind the camera
                        lights=(jaxrt.EnvironmentLight(file=path, transform=({"rotate": {"axis": (0, 1, 0), "degrees": turn}},)),))
    c = jaxrt.compile_scene(scene)
    r = jaxrt.render_tiles(c.arrays, c.camera, key, jaxrt.RenderOptions(spp=64, sampler="independent", batch=64))
    # the camera's rays through a 16 x 16 grid in each pixel (Mitsuba's perspective camera, fov along x)
    forward = np.array([1.0, 0.3, -1.0]) / np.linalg.norm([1.0, 0.3, -1.0])
    left = np.cross([0.0, 1.0, 0.0], forward)
    left /= np.linalg.norm(left)
    up = np.cross(forward, left)
    t, sub = np.tan(np.radians(100) / 2), 16
    xs, ys = (np.arange(24 * sub) + 0.5) / (24 * sub), (np.arange(16 * sub) + 0.5) / (16 * sub)
    X, Y = np.meshgrid(xs, ys)
    d = forward + (1 - 2 * X)[..., None] * t * left + (1 - 2 * Y)[..., None] * t * (16 / 24) * up
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    rot = np.array([[np.cos(np.radians(turn)), 0, np.sin(np.radians(turn))], [0, 1, 0],
                    [-np.sin(np.radians(turn)), 0, np.cos(np.radians(turn))]])
    local = d @ rot  # world -> the map's frame (rot.T applied to each row)
    expected = _mitsuba_convention(image, local).reshape(16, sub, 24, sub, 3).mean((1, 3))
    se = np.sqrt(np.asarray(r.variance))
    z = (np.asarray(r.image) - expected) / se
    assert np.mean(np.abs(z)) < 1.2 and np.max(np.abs(z)) < 5.5, (np.mean(np.abs(z)), np.max(np.abs(z)))
    shifted = _mitsuba_convention(image, local, u_offset=0.0).reshape(16, sub, 24, sub, 3).mean((1, 3))
    assert np.mean(np.abs((np.asarray(r.image) - shifted) / se)) > 10


def test_the_maps_samples_have_the_density_they_report_and_integrate_its_light():
    """`shading.environment.sample` against an independent estimate: the irradiance about several
    normals from 2^21 luminance-weighted samples against 2^23 uniform directions over the sphere
    (on scenes/mitsuba/sky_map.exr, sun included: measured |z| <= 1.3, and <= 1.4 on a random
    map; a density off by a cell's sin(theta) or a transposed cell is percent off, 10+ standard
    errors; |z| > 4 by chance: 6e-5 per normal); the density of every sample equals `pdf` at its direction, none is
    zero, and the density integrates to 1 over the sphere."""
    import jax.numpy as jnp

    from jaxrt.geometry.transform import rotate
    from jaxrt.shading import environment as env_map

    image, _ = jaxrt.read_exr(MAP)
    env = env_map.build(image, (1.5, 1.5, 1.5), rotate((0, 1, 0), 30)[:3, :3])
    n = 1 << 21
    wi, density = jax.jit(jax.vmap(lambda q: env_map.sample(env, q)))(jax.random.uniform(jax.random.key(1), (n, 2)))
    assert float(jnp.min(density)) > 0
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(lambda w: env_map.pdf(env, w)))(wi)), np.asarray(density), rtol=1e-4)
    light = jax.jit(jax.vmap(lambda w: env_map.radiance(env, w)))
    g = jax.random.normal(jax.random.key(2), (4 * n, 3))
    uniform = g / jnp.linalg.norm(g, axis=1, keepdims=True)
    lu, li = light(uniform), light(wi)
    assert abs(float(jnp.mean(jax.vmap(lambda w: env_map.pdf(env, w))(uniform))) * 4 * np.pi - 1) < 0.01
    for normal in ([0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0], [0.3, -0.5, 0.8]):
        normal = jnp.asarray(normal) / jnp.linalg.norm(jnp.asarray(normal))
        x = li[:, 1] * jnp.maximum(wi @ normal, 0) / density
        y = lu[:, 1] * jnp.maximum(uniform @ normal, 0) * 4 * np.pi
        z = (x.mean() - y.mean()) / np.hypot(x.std() / np.sqrt(n), y.std() / np.sqrt(4 * n))
        assert abs(float(z)) < 4, (normal, float(x.mean()), float(y.mean()), float(z))
