"""Distributed ray tracing against closed forms: irradiance from area lights, the thin-lens blur of
an edge, a moving sphere's time coverage, a slanted edge's area coverage; glossy's mirror limit;
adaptive sampling; determinism with every feature on; forward-mode derivatives of the lens."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt.render import pixel_moments

SUB = (np.arange(8) + 0.5) / 8  # sub-pixel quadrature for pixel integrals of closed forms
GX, GY = np.meshgrid(SUB, SUB)


def np_camera_rays(cam: jaxrt.Camera, x, y):
    """float64 pinhole rays of the documented camera (row 0 at the top)."""
    pos, at = np.asarray(cam.position, float), np.asarray(cam.look_at, float)
    f = (at - pos) / np.linalg.norm(at - pos)
    r = np.cross(f, cam.up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = np.tan(np.deg2rad(cam.fov) / 2)
    tx, ty = (t * cam.width / cam.height, t) if cam.fov_axis == "y" else (t, t * cam.height / cam.width)
    d = f + ((2 * x / cam.width - 1) * tx)[..., None] * r + ((1 - 2 * y / cam.height) * ty)[..., None] * u
    return pos, d / np.linalg.norm(d, axis=-1, keepdims=True)


def pixel_integral(cam, value_at):
    """Mean of value_at(x, y) over each pixel (8 x 8 points), an (H, W) array."""
    xs = np.arange(cam.width)[None, :, None, None] + GX
    ys = np.arange(cam.height)[:, None, None, None] + GY
    return value_at(np.broadcast_to(xs, (cam.height, cam.width, 8, 8)),
                    np.broadcast_to(ys, (cam.height, cam.width, 8, 8))).mean(axis=(2, 3))


def render(scene, key, **options):
    c = jaxrt.compile_scene(scene)
    return np.asarray(jax.jit(jaxrt.render, static_argnums=3)(c.arrays, c.camera, key, jaxrt.RenderOptions(**options)))


# ---------------------------------------------------------------- soft shadows: irradiance in closed form

ALBEDO, LE, H = 0.5, 3.0, 1.5


def polygon_irradiance(x, vertices):
    """Lambert's formula: E = L/2 * sum_i angle_i * (n . unit(w_i x w_i+1)), n = +y (exact for a polygon above the horizon)."""
    total = 0.0
    w = [(v - x) / np.linalg.norm(v - x, axis=-1, keepdims=True) for v in vertices]
    for a, b in zip(w, w[1:] + w[:1]):
        c = np.cross(a, b)
        angle = np.arccos(np.clip(np.sum(a * b, -1), -1, 1))
        total = total + angle * c[..., 1] / np.linalg.norm(c, axis=-1)
    return LE / 2 * np.abs(total)


def disk_irradiance(x, radius):
    """A disk of radius r facing down at height H above the plane, parallel to it; rho = offset from its axis."""
    rho2 = x[..., 0] ** 2 + x[..., 2] ** 2
    a = H**2 + rho2 - radius**2
    return np.pi * LE / 2 * (1 - a / np.sqrt((H**2 + rho2 + radius**2) ** 2 - 4 * radius**2 * rho2))


def sphere_irradiance(x, radius):
    """A sphere entirely above the horizon: E = pi L (R / d)^2 cos(theta)."""
    dc = np.array([0.0, H, 0.0]) - x
    d = np.linalg.norm(dc, axis=-1)
    return np.pi * LE * (radius / d) ** 2 * dc[..., 1] / d


LIGHTS = {
    "quad": (jaxrt.QuadLight(corner=(-0.4, H, -0.3), edge_u=(0.8, 0.0, 0.0), edge_v=(0.0, 0.0, 0.6), radiance=LE),
             lambda x: polygon_irradiance(x, [np.array(v) for v in [(-0.4, H, -0.3), (0.4, H, -0.3), (0.4, H, 0.3), (-0.4, H, 0.3)]])),
    # the same quad sampled by solid angle (about 0.2 sr from the floor below it: above the threshold)
    "rectangle": (jaxrt.QuadLight(corner=(-0.4, H, -0.3), edge_u=(0.8, 0.0, 0.0), edge_v=(0.0, 0.0, 0.6), radiance=LE,
                                  sampling="solid_angle"),
                  lambda x: polygon_irradiance(x, [np.array(v) for v in [(-0.4, H, -0.3), (0.4, H, -0.3), (0.4, H, 0.3), (-0.4, H, 0.3)]])),
    "disk": (jaxrt.DiskLight(center=(0.0, H, 0.0), normal=(0.0, -1.0, 0.0), radius=0.4, radiance=LE),
             lambda x: disk_irradiance(x, 0.4)),
    "sphere": (jaxrt.SphereLight(center=(0.0, H, 0.0), radius=0.3, radiance=LE), lambda x: sphere_irradiance(x, 0.3)),
}


@pytest.mark.parametrize("kind", list(LIGHTS))
def test_area_light_irradiance_matches_closed_form(key, kind):
    light, irradiance = LIGHTS[kind]
    # the light is above the view frustum, so the camera sees only the lit plane
    cam = jaxrt.Camera(position=(0.0, 1.0, 3.0), look_at=(0.0, 0.0, 0.0), fov=30.0, width=20, height=20)
    scene = jaxrt.Scene(camera=cam, materials={"floor": jaxrt.Material(diffuse=ALBEDO)}, lights=(light,),
                        shapes=(jaxrt.Quad(corner=(-20, 0, 20), edge_u=(40, 0, 0), edge_v=(0, 0, -40), material="floor"),))
    img = render(scene, key, spp=64, light_samples=4, max_depth=1, tile_size=20)

    def radiance(x, y):
        o, d = np_camera_rays(cam, x, y)
        p = o + (-o[1] / d[..., 1])[..., None] * d
        return ALBEDO / np.pi * irradiance(p)

    exact = pixel_integral(cam, radiance)
    lit = exact > 0.05 * exact.max()
    assert lit.sum() > 200
    rel = img[..., 0][lit] / exact[lit] - 1
    assert abs(img[..., 0][lit].mean() / exact[lit].mean() - 1) < 0.005, kind
    assert np.abs(rel).max() < 0.01, (kind, np.abs(rel).max())


def test_shrinking_area_light_approaches_the_point_light(key):
    cam = jaxrt.Camera(position=(0.0, 1.0, 3.0), look_at=(0.0, 0.0, 0.0), fov=30.0, width=12, height=12)
    floor = (jaxrt.Quad(corner=(-20, 0, 20), edge_u=(40, 0, 0), edge_v=(0, 0, -40), material="floor"),)
    mats = {"floor": jaxrt.Material(diffuse=ALBEDO)}
    r = 1e-3  # intensity of a small sphere light: pi R^2 L
    small = jaxrt.Scene(camera=cam, materials=mats, shapes=floor,
                        lights=(jaxrt.SphereLight(center=(0.3, H, 0.0), radius=r, radiance=1.0 / (np.pi * r * r)),))
    point = jaxrt.Scene(camera=cam, materials=mats, shapes=floor, lights=(jaxrt.PointLight(position=(0.3, H, 0.0), intensity=1.0),))
    a, b = render(small, key, spp=4, max_depth=1), render(point, key, spp=4, max_depth=1)
    np.testing.assert_allclose(a, b, rtol=2e-3)


# ---------------------------------------------------------------- depth of field: the blur of an edge


def disk_fraction(s):
    """Fraction of a unit disk on the far side of a line at signed distance -s from its center."""
    s = np.clip(s, -1, 1)
    return (np.pi / 2 + s * np.sqrt(1 - s * s) + np.arcsin(s)) / np.pi


@pytest.mark.parametrize("depth", [4.0, 1.4])  # behind and in front of the plane in focus
def test_defocused_edge_matches_the_thin_lens_circle_of_confusion(key, depth):
    aperture, focus = 0.08, 2.0
    cam = jaxrt.Camera(position=(0, 0, 0), look_at=(0, 0, -1), fov=20.0, fov_axis="x", width=48, height=4,
                       aperture=aperture, focus_distance=focus)
    # an emitting half-plane x >= 0 at the given depth, facing the camera
    scene = jaxrt.Scene(camera=cam, materials={"lamp": jaxrt.Material(diffuse=0.0, emission=1.0)},
                        shapes=(jaxrt.Quad(corner=(0, -20, -depth), edge_u=(20, 0, 0), edge_v=(0, 40, 0), material="lamp"),))
    img = render(scene, key, spp=256, max_depth=1, tile_size=16)
    profile = img[..., 0].mean(axis=0)
    # rays through one film point meet the edge's plane in a disk of radius A |1 - z / z_f| about the
    # pinhole ray's hit point; in pixels (width W across 2 z tan(fov/2)):
    radius_px = aperture * abs(1 - depth / focus) * cam.width / (2 * depth * np.tan(np.deg2rad(cam.fov) / 2))
    c = jaxrt.compile_scene(scene).camera
    assert float(c.blur_radius_pixels(depth)) == pytest.approx(radius_px, rel=1e-5)
    assert radius_px > 1.5
    x = np.arange(cam.width)[:, None] + SUB[None, :]
    edge_profile = lambda radius: disk_fraction((x - cam.width / 2) / radius).mean(axis=1)
    np.testing.assert_allclose(profile, edge_profile(radius_px), atol=0.02)
    # the blur radius the image shows (least squares over the profile) is the thin lens's: over 6
    # keys at each depth it was within -0.9%..+1.3% (sd 0.6%), so 3% fails by chance less than
    # once in 10^5 runs; a radius 6.5% off (which the per-pixel atol above lets through) fails
    radii = radius_px * np.linspace(0.8, 1.2, 2001)
    fitted = radii[np.argmin([np.sum((profile - edge_profile(r)) ** 2) for r in radii])]
    assert abs(fitted / radius_px - 1) < 0.03, fitted / radius_px
    # and the pinhole renders the sharp edge: only the pixel the edge crosses is partial
    sharp = render(scene.replace(camera=dataclasses.replace(cam, aperture=0.0)), key, spp=16, max_depth=1, tile_size=16)
    assert np.sum((sharp[..., 0] > 0.01) & (sharp[..., 0] < 0.99)) == 0


# ---------------------------------------------------------------- motion blur: time coverage in closed form


def test_moving_sphere_time_coverage_matches_closed_form(key):
    cam = jaxrt.Camera(position=(0, 0, 0), look_at=(0, 0, -1), fov=30.0, width=24, height=12)
    c0, c1, r = np.array([-0.6, 0.05, -4.0]), np.array([0.6, -0.05, -4.0]), 0.3
    scene = jaxrt.Scene(camera=cam, materials={"lamp": jaxrt.Material(diffuse=0.0, emission=1.0)},
                        shapes=(jaxrt.Sphere(center=tuple(c0), radius=r, material="lamp",
                                             transform_end=({"translate": tuple(c1 - c0)},)),))
    spp = 512
    img = render(scene, key, spp=spp, max_depth=1, tile_size=12)

    def coverage_until(close):
        """Pixel coverage for a shutter open over [0, close] (of the motion's [0, 1])."""
        def coverage(x, y):
            # the ray meets the sphere at time tau iff |(c0 + tau v) x d|^2 < r^2: a quadratic in tau
            _, d = np_camera_rays(cam, x, y)
            a, b = np.cross(c0, d), np.cross(c1 - c0, d)
            qa, qb, qc = np.sum(b * b, -1), 2 * np.sum(a * b, -1), np.sum(a * a, -1) - r * r
            disc = np.maximum(qb * qb - 4 * qa * qc, 0)
            lo, hi = (-qb - np.sqrt(disc)) / (2 * qa), (-qb + np.sqrt(disc)) / (2 * qa)
            return np.clip(np.minimum(hi, close) - np.maximum(lo, 0), 0, close) / close
        return pixel_integral(cam, coverage)

    exact = coverage_until(1.0)
    # the shutter interval the image shows (least squares over closing times): within 0.3-0.6%
    # of 1 over 4 keys, and 0.898-0.906 for a shutter that loses the last 10% of the exposure, so
    # 2% rejects that and fails by chance less than once in 10^5 runs
    closes = np.linspace(0.85, 1.05, 41)
    fitted = closes[np.argmin([np.sum((img[..., 0] - coverage_until(t)) ** 2) for t in closes])]
    assert abs(fitted - 1.0) < 0.02, fitted
    assert 0.05 < exact.max() < 0.9  # truly blurred: no pixel is covered all the time
    # per pixel within 4 sigma of a binomial estimate (time and film are separate sampler dimensions)
    sigma = np.sqrt(exact * (1 - exact) / spp)
    assert np.all(np.abs(img[..., 0] - exact) <= 4 * sigma + 0.01)
    assert abs(img[..., 0].sum() - exact.sum()) < 4 * np.sqrt(np.sum(sigma**2))  # the total, within 4 sigma (~5%)


def test_moving_sphere_shutter_interval_selects_the_pose(key):
    cam = jaxrt.Camera(position=(0, 0, 0), look_at=(0, 0, -1), fov=30.0, width=16, height=8, shutter=(0.0, 0.0))
    moving = jaxrt.Sphere(center=(-0.6, 0, -4), radius=0.3, material="lamp", transform_end=({"translate": (1.2, 0, 0)},))
    scene = jaxrt.Scene(camera=cam, materials={"lamp": jaxrt.Material(diffuse=0.0, emission=1.0)}, shapes=(moving,))
    at_open = render(scene, key, spp=16, max_depth=1)
    static = render(scene.replace(shapes=(dataclasses.replace(moving, transform_end=None),)), key, spp=16, max_depth=1)
    assert abs(at_open.sum() - static.sum()) < 1e-3 * static.sum()


# ---------------------------------------------------------------- anti-aliasing: exact area coverage


def test_slanted_edge_converges_to_exact_area_coverage(key):
    cam = jaxrt.Camera(position=(0, 0, 0), look_at=(0, 0, -1), fov=30.0, width=16, height=16)
    a = np.deg2rad(17.0)
    t, nrm, c0 = np.array([np.cos(a), np.sin(a), 0]), np.array([-np.sin(a), np.cos(a), 0]), np.array([0.013, 0.021, -4.0])
    scene = jaxrt.Scene(camera=cam, materials={"lamp": jaxrt.Material(diffuse=0.0, emission=1.0)},
                        shapes=(jaxrt.Quad(corner=tuple(c0 - 10 * t), edge_u=tuple(20 * t), edge_v=tuple(20 * nrm), material="lamp"),))
    c = jaxrt.compile_scene(scene)
    project = lambda p: np.array([float(v) for v in c.camera.project(jnp.asarray(p, jnp.float32))])
    p0, p1, inside = project(c0), project(c0 + 0.5 * t), project(c0 + 0.5 * nrm)
    line_n = np.array([p1[1] - p0[1], p0[0] - p1[0]])
    if (inside - p0) @ line_n < 0:
        line_n = -line_n

    def covered_area(i, j):  # clip the pixel square to the lit half-plane (Sutherland-Hodgman), shoelace area
        poly = [np.array(v, float) for v in [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]]
        side = [(v - p0) @ line_n for v in poly]
        out = []
        for k in range(4):
            v, w, sv, sw = poly[k], poly[(k + 1) % 4], side[k], side[(k + 1) % 4]
            if sv >= 0:
                out.append(v)
            if (sv >= 0) != (sw >= 0):
                out.append(v + (w - v) * sv / (sv - sw))
        if len(out) < 3:
            return 0.0
        xs, ys = np.array(out).T
        return 0.5 * abs(np.dot(xs, np.roll(ys, 1)) - np.dot(ys, np.roll(xs, 1)))

    exact = np.array([[covered_area(i, j) for i in range(16)] for j in range(16)])
    edge = (exact > 0) & (exact < 1)
    assert edge.sum() >= 16
    fn = jax.jit(pixel_moments, static_argnums=(5, 6))
    ids = jnp.arange(256, dtype=jnp.int32)
    opts = jaxrt.RenderOptions(max_depth=1, spp=256, replicates=1)  # one progressive point set of 256
    total, errors = np.zeros((256, 3)), {}
    for k in range(16):  # 16 samples per call, accumulated: spp 16, 32, ..., 256 from one compile
        s, _ = fn(c.arrays, c.camera, key, ids, jnp.uint32(16 * k), 16, opts)
        total += np.asarray(s)
        n = 16 * (k + 1)
        errors[n] = np.abs(total[:, 0].reshape(16, 16) / n - exact)[edge].mean()
    assert errors[256] < errors[64] < errors[16], errors
    assert errors[256] < 0.01, errors
    assert np.abs(total[:, 0].reshape(16, 16) / 256 - exact)[~edge].max() == 0  # fully in or out: exact


# ---------------------------------------------------------------- glossy: the mirror is its limit


def test_glossy_reflection_approaches_the_mirror_as_the_exponent_grows(key):
    cam = jaxrt.Camera(position=(0, 1.0, 3.0), look_at=(0, 0, 0), fov=35.0, width=24, height=24)
    lamp = jaxrt.Sphere(center=(0.2, 0.6, -1.0), radius=0.4, material="lamp")

    def scene(mat):
        return jaxrt.Scene(camera=cam, materials={"floor": mat, "lamp": jaxrt.Material(diffuse=0.0, emission=1.0)},
                           shapes=(jaxrt.Quad(corner=(-5, 0, 5), edge_u=(10, 0, 0), edge_v=(0, 0, -10), material="floor"), lamp))

    mirror = render(scene(jaxrt.Material(diffuse=0.0, mirror=0.8)), key, spp=16, max_depth=2)
    sharp = render(scene(jaxrt.Material(diffuse=0.0, glossy=0.8, exponent=1e6)), key, spp=16, max_depth=2)
    blurry = render(scene(jaxrt.Material(diffuse=0.0, glossy=0.8, exponent=20.0)), key, spp=16, max_depth=2)
    reflection = mirror[..., 0] < 0.99  # the floor (where the lamp itself is not seen)
    assert np.abs(sharp - mirror)[reflection].mean() < 0.01 * mirror[reflection].mean() + 1e-3
    assert np.abs(blurry - mirror)[reflection].mean() > 10 * np.abs(sharp - mirror)[reflection].mean()
    # energy: the blur spreads the reflection but does not add light
    assert blurry[reflection].sum() <= mirror[reflection].sum() * 1.02


def phong_lobe_fraction_above(exponent, cos_theta):
    """Closed form (1-D quadrature, float64): the fraction of the normalized Phong lobe
    (n + 1) / (2 pi) cos^n(alpha) about a mirror direction at angle theta from the normal that
    lies above the surface. On the circle at angle alpha from the axis, a direction is above iff
    cos(phi) < cot(alpha) cot(theta), a fraction 1 - arccos(.) / pi of the circle."""
    alpha = (np.arange(20000) + 0.5) * (np.pi / 2) / 20000
    sin_t = np.sqrt(1 - cos_theta**2)[..., None]
    c = np.cos(alpha) * cos_theta[..., None] / np.maximum(np.sin(alpha) * sin_t, 1e-300)
    frac = 1 - np.arccos(np.clip(c, -1, 1)) / np.pi
    density = (exponent + 1) * np.cos(alpha) ** exponent * np.sin(alpha)
    return np.sum(density * frac, axis=-1) * (np.pi / 2) / 20000


@pytest.mark.parametrize("exponent", [1.0, 8.0, 60.0])
def test_glossy_furnace_reflects_the_lobe_fraction_above_the_surface(key, exponent):
    """A glossy floor under uniform light from every direction (the background): each pixel
    reflects glossy x the part of its lobe above the surface, with no other light."""
    rho = 0.7
    cam = jaxrt.Camera(position=(0, 1.0, 0), look_at=(0, 0, -1.0), fov=60.0, width=12, height=12)
    scene = jaxrt.Scene(camera=cam, background=(1.0, 1.0, 1.0),
                        materials={"floor": jaxrt.Material(diffuse=0.0, glossy=rho, exponent=exponent)},
                        shapes=(jaxrt.Quad(corner=(-100, 0, 100), edge_u=(200, 0, 0), edge_v=(0, 0, -200), material="floor"),))
    spp, glossy_samples = 64, 4
    img = render(scene, key, spp=spp, max_depth=2, glossy_samples=glossy_samples)[..., 0]

    def expected_at(x, y):
        _, d = np_camera_rays(cam, x, y)
        return rho * phong_lobe_fraction_above(exponent, -d[..., 1])  # cos(theta) of the mirror direction

    exact = pixel_integral(cam, expected_at)
    assert exact.min() < 0.99 * rho  # part of the lobe is below the surface somewhere (grazing pixels)
    # each glossy ray is a Bernoulli(fraction) x rho: binomial sigma per pixel
    n = spp * glossy_samples
    sigma = rho * np.sqrt(np.clip(exact / rho * (1 - exact / rho), 1e-4, None) / n)
    # per pixel within 4.5 sigma plus two samples' worth (where the fraction is near 1 the
    # binomial's tail is Poisson, not Gaussian: a pixel expecting 0.1 misses sees 2 in 0.5% of
    # runs, 5.6 sigma; measured max 6.2 sigma without the term), and the whole image within 4
    # sigma of its own noise (~0.3% here): a lobe sampled from cos^(n+1) instead of cos^n is off
    # by up to 7% at exponent 1 and 1.5% at 8, a weight missing its below-surface zero by more
    assert np.all(np.abs(img - exact) <= 4.5 * sigma + 2 * rho / n), np.max(np.abs(img - exact) / sigma)
    assert abs(img.sum() - exact.sum()) < 4 * np.sqrt(np.sum(sigma**2)), (img.sum(), exact.sum())


# ---------------------------------------------------------------- adaptive sampling and determinism


def penumbra_scene():
    cam = jaxrt.Camera(position=(0, 2.0, 2.5), look_at=(0, 0, 0), fov=40.0, width=24, height=24)
    return jaxrt.Scene(
        camera=cam, materials={"floor": jaxrt.Material(diffuse=0.6), "block": jaxrt.Material(diffuse=0.3)},
        lights=(jaxrt.QuadLight(corner=(-0.3, 2.5, -0.3), edge_u=(0.6, 0, 0), edge_v=(0, 0, 0.6), radiance=8.0),),
        shapes=(jaxrt.Quad(corner=(-3, 0, 3), edge_u=(6, 0, 0), edge_v=(0, 0, -6), material="floor"),
                jaxrt.Sphere(center=(0, 0.8, 0), radius=0.35, material="block")))


def test_adaptive_sampling_spends_samples_where_the_variance_is():
    """With the default sampler, sobol, on 4 replicates (the variance estimate of test_variance.py),
    pixels that stop early meet the error asked for against a converged reference, and at an
    equal sample budget adaptive is closer to the reference than uniform sampling."""
    c = jaxrt.compile_scene(penumbra_scene())
    opts = jaxrt.RenderOptions(spp=8, max_depth=1, sampler="sobol", replicates=4)
    adaptive = jaxrt.AdaptiveOptions(error=0.03, max_spp=64)
    # an unreachable target refines every pixel to max_spp: a uniform render from the same program
    everywhere = lambda k, spp: jaxrt.render_tiles(c.arrays, c.camera, k, opts, adaptive=jaxrt.AdaptiveOptions(1e-9, spp))
    reference = everywhere(jax.random.key(7), 1024)
    varying = reference.variance.max(axis=-1) > 0  # (zero-variance pixels have met any target)
    assert (reference.sample_count[varying] == 1024).all() and varying.mean() > 0.9
    reference = reference.image
    rmse = lambda img: np.sqrt(np.mean((img - reference) ** 2))
    ratios = []
    for k in (101, 102, 103):
        result = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(k), opts, adaptive=adaptive)
        n = result.sample_count
        assert result.rounds > 1 and n.min() == 8 and n.max() == 64
        assert result.variance.shape == (24, 24, 3) and np.isfinite(result.variance).all()
        # Pixels that stopped early have a relative standard error of at most `error`: their RMS
        # relative error against the reference was 0.015-0.016 over 6 keys (0.020-0.023 with the
        # independent sampler), so an adaptive pass that met only twice the target (0.06) fails.
        stopped = n < 64
        assert stopped.mean() > 0.3
        rel = (result.image - reference) / (reference + adaptive.floor)
        assert np.sqrt(np.mean(rel[stopped] ** 2)) < adaptive.error
        budget = opts.spp * int(np.ceil(n.mean() / opts.spp))
        uniform = everywhere(jax.random.key(k), budget)
        ratios.append(rmse(result.image) / rmse(uniform.image))
    # RMSE ratio adaptive / uniform over 6 keys: 0.86-0.96 (sd 0.035); the mean of 3 keys is below
    # 1 except about once in 10^4 runs (single keys with the independent sampler lost 1 in 12)
    assert np.mean(ratios) < 1.0, ratios


def all_features_scene():
    s = penumbra_scene()
    cam = dataclasses.replace(s.camera, aperture=0.05, focus_distance=3.0, width=20, height=12)
    mats = {**s.materials, "gloss": jaxrt.Material(diffuse=0.2, glossy=0.5, exponent=50.0)}
    shapes = s.shapes + (jaxrt.Sphere(center=(0.8, 0.3, 0.3), radius=0.3, material="gloss",
                                      transform_end=({"translate": (0.0, 0.2, 0.0)},)),)
    lights = s.lights + (jaxrt.DiskLight(center=(1, 2, 1), normal=(-0.3, -1, -0.3), radius=0.2, radiance=4.0),
                         jaxrt.PointLight(position=(-1, 2, 1), intensity=2.0))
    return s.replace(camera=cam, materials=mats, shapes=shapes, lights=lights)


@pytest.mark.parametrize("sampler", ["stratified", "sobol"])
def test_every_feature_is_bitwise_deterministic_across_tiles(key, sampler):
    c = jaxrt.compile_scene(all_features_scene())
    f = c.arrays.features
    assert f.has_motion and f.has_glossy and f.area_light_kinds == ("quad", "disk") and c.camera.thin_lens
    # replicates: adaptive sampling below needs a variance; each schedule with one of the samplers
    opts = jaxrt.RenderOptions(spp=4, max_depth=3, sampler=sampler, filter="gaussian", light_samples=2, glossy_samples=2,
                               replicates=2, schedule="wavefront" if sampler == "stratified" else "per_sample")
    a = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(opts, tile_size=8)).image
    # another tile size, and (sobol) another batch size, i.e. another compiled program
    other = dict(tile_size=5, batch=128)
    b = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(opts, **other)).image
    assert np.array_equal(a, b)
    # (the pure function equals the host loop: test_render.test_same_key_same_bits_and_tiling_does_not_matter)
    assert np.isfinite(a).all() and a.max() > 0
    adaptive = jaxrt.AdaptiveOptions(error=0.05, max_spp=16)
    x = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(opts, tile_size=8), adaptive=adaptive)
    y = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(opts, tile_size=6), adaptive=adaptive)
    assert np.array_equal(x.image, y.image) and np.array_equal(x.sample_count, y.sample_count)


# ---------------------------------------------------------------- the lens is differentiable (forward mode)


def test_forward_mode_derivatives_of_focus_and_aperture_match_finite_differences(key):
    cam = jaxrt.Camera(position=(0, 1.5, 2.0), look_at=(0, 0, 0), fov=40.0, width=10, height=10, aperture=0.2,
                       focus_distance=1.5)
    scene = jaxrt.Scene(camera=cam, materials={"floor": jaxrt.Material(diffuse=0.7)},
                        lights=(jaxrt.PointLight(position=(0.5, 0.6, 0.2), intensity=2.0),),
                        shapes=(jaxrt.Quad(corner=(-5, 0, 5), edge_u=(10, 0, 0), edge_v=(0, 0, -10), material="floor"),))
    c = jaxrt.compile_scene(scene)
    opts = jaxrt.RenderOptions(spp=2, max_depth=1, tile_size=10)

    def image(focus, aperture):
        camera = eqx.tree_at(lambda k: (k.focus_distance, k.aperture), c.camera, (focus, aperture))
        return jaxrt.render(c.arrays, camera, key, opts)

    f = jax.jit(image)
    f0, a0 = jnp.float32(1.5), jnp.float32(0.2)
    for tangent, h in (((1.0, 0.0), 1e-2), ((0.0, 1.0), 1e-2)):
        _, jvp = jax.jvp(f, (f0, a0), (jnp.float32(tangent[0]), jnp.float32(tangent[1])))
        fd = (f(f0 + h * tangent[0], a0 + h * tangent[1]) - f(f0 - h * tangent[0], a0 - h * tangent[1])) / (2 * h)
        jvp, fd = np.asarray(jvp), np.asarray(fd)
        assert np.abs(jvp).max() > 1e-3
        assert np.abs(jvp - fd).mean() / np.abs(fd).mean() < 0.05


def test_absent_features_are_not_compiled(key):
    """The program of a scene without a feature is strictly smaller than with it (Features are static)."""
    base = penumbra_scene().replace(lights=(jaxrt.PointLight(position=(1, 3, 1), intensity=5.0),))
    ids = jnp.arange(16, dtype=jnp.int32)
    opts = jaxrt.RenderOptions(spp=1, max_depth=2)

    def size(scene):
        c = jaxrt.compile_scene(scene)
        text = jax.jit(jaxrt.render_pixels, static_argnums=4).lower(c.arrays, c.camera, key, ids, opts).as_text()
        return len(text.splitlines())

    n = size(base)
    variants = {
        "area light": base.replace(lights=penumbra_scene().lights),
        "glossy": base.replace(materials={**base.materials, "floor": jaxrt.Material(diffuse=0.3, glossy=0.5)}),
        "thin lens": base.replace(camera=dataclasses.replace(base.camera, aperture=0.1)),
        "motion": base.replace(shapes=(base.shapes[0], dataclasses.replace(base.shapes[1], transform_end=({"translate": (0.1, 0, 0)},)))),
    }
    for name, scene in variants.items():
        assert size(scene) > n, name
