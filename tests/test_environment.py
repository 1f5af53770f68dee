"""The constant environment light: a closed form (a furnace), both schedules, and its rules.
Against Mitsuba: scenes/mitsuba/sky.xml in tests/test_mitsuba_xml.py."""

import dataclasses

import jax
import numpy as np
import pytest

import jaxrt
from jaxrt.errors import SceneError


def _sphere_under_sky(material, radiance=(1.0, 2.0, 0.5), **settings):
    return jaxrt.Scene(camera=jaxrt.Camera(position=(0, 0, 4), look_at=(0, 0, 0), fov=30, width=16, height=16),
                       materials={"m": material}, lights=(jaxrt.EnvironmentLight(radiance=radiance),),
                       shapes=(jaxrt.Sphere(radius=1.0, material="m"),),
                       render=jaxrt.RenderSettings(spp=4, max_depth=1, sampler="independent", **settings))


@pytest.mark.parametrize("schedule", ["per_sample", "wavefront"])
def test_a_diffuse_sphere_under_a_uniform_sky_reflects_albedo_times_radiance(key, schedule):
    """A convex object sees the whole sky over each point's hemisphere, so direct light is exactly
    albedo * radiance, and a cosine-weighted sample carries exactly that: zero variance. A sky
    sampled uniformly over the hemisphere (pdf 1 / 2 pi) would be right on average but noisy; one
    missing its cosine or pi is off by 2x or more. Missed rays see the radiance itself."""
    scene = _sphere_under_sky(jaxrt.Material(diffuse=(0.5, 0.3, 0.8)))
    c = jaxrt.compile_scene(scene)
    options, _ = jaxrt.options_from_settings(scene.render, "test")
    r = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(options, schedule=schedule))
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
