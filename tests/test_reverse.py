"""Reverse mode (`jax.grad`) through the whole renderer, against the forward-mode Jacobian (itself
tested against central differences in test_fit.py and test_render.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt

# One scene with every code path whose masked lanes once sent NaN back under reverse mode: a
# textured sphere (longitude / latitude at the poles), glass (total internal reflection, grazing
# Fresnel), a mirror and a glossy floor (the ray tree), sphere, disk and quad area lights (clamped
# square roots), a moving sphere and a thin lens.
SCENE = """
[camera]
position = [0.0, 1.2, 4.5]
look_at = [0.0, 0.5, 0.0]
fov = 35.0
aperture = 0.06
focus_distance = 4.5
shutter = [0.0, 1.0]

[textures.checks]
type = "checker"
frequency = 4.0
smoothness = 0.3
color_a = [0.9, 0.85, 0.8]
color_b = [0.2, 0.3, 0.5]

[materials.floor]
diffuse = 0.45
glossy = 0.3
exponent = 200.0
texture = "checks"

[materials.ball]
diffuse = 0.75
specular = 0.2
exponent = 40.0
texture = "checks"

[materials.glass]
diffuse = 0.0
transmission = 1.0
ior = 1.5

[materials.chrome]
diffuse = 0.0
mirror = 0.9

[[lights]]
position = [1.0, 3.0, 2.0]
intensity = 10.0

[[lights]]
type = "quad"
corner = [-1.5, 2.5, 0.0]
edge_u = [1.0, 0.0, 0.0]
edge_v = [0.0, 0.0, 1.0]
radiance = [14.0, 13.0, 12.0]

[[lights]]
type = "disk"
center = [2.5, 2.5, 1.0]
normal = [-1.0, -1.0, -0.3]
radius = 0.5
radiance = [8.0, 9.0, 12.0]

[[lights]]
type = "sphere"
center = [0.3, 2.0, -2.5]
radius = 0.35
radiance = [9.0, 7.0, 4.5]

[[shapes]]
type = "quad"
corner = [-6.0, 0.0, 6.0]
edge_u = [12.0, 0.0, 0.0]
edge_v = [0.0, 0.0, -12.0]
material = "floor"

[[shapes]]
type = "sphere"
center = [0.0, 0.5, 0.0]
radius = 0.5
material = "ball"

[[shapes]]
type = "sphere"
center = [-1.0, 0.4, 1.2]
radius = 0.4
material = "glass"
transform_end = [{ translate = [0.3, 0.0, 0.0] }]

[[shapes]]
type = "sphere"
center = [1.1, 0.35, 1.0]
radius = 0.35
material = "chrome"
"""
PARAMS = ("camera.focus_distance", "camera.aperture", "camera.fov", "lights[0].position", "lights[1].radiance",
          "materials.glass.ior", "materials.floor.glossy", "materials.ball.diffuse", "materials.chrome.mirror")


def test_reverse_mode_gradients_equal_forward_mode(tmp_path):
    """jax.grad of a weighted image sum equals the forward-mode Jacobian component by component and
    is finite, and the image is the same with and without `reverse_mode`."""
    path = tmp_path / "reverse.toml"
    path.write_text(SCENE)
    c = jaxrt.compile_scene(jaxrt.load_scene(str(path)), width=8, height=8)
    params = [jaxrt.parameter(c, p) for p in PARAMS]
    x0 = [jnp.asarray(p.get(c.arrays, c.camera), jnp.float32) for p in params]
    weights = jax.random.uniform(jax.random.key(5), (8, 8, 3))
    key = jax.random.key(2)
    options = jaxrt.RenderOptions(spp=2, tile_size=8, batch=64, max_depth=3, reverse_mode=True)
    plain = dataclasses.replace(options, reverse_mode=False)

    def objective(xs, options):
        arrays, cam = c.arrays, c.camera
        for p, x in zip(params, xs):
            arrays, cam = p.set(arrays, cam, x)
        image = jaxrt.render(arrays, cam, key, options)
        return jnp.sum(weights * image), image

    # each program also returns its image, so the two loop forms' images are compared without
    # compiling the render twice more
    reverse, image_reverse = jax.jit(jax.grad(lambda xs: objective(xs, options), has_aux=True))(x0)
    forward, image_forward = jax.jit(jax.jacfwd(lambda xs: objective(xs, plain), has_aux=True))(x0)
    for path, g, f in zip(PARAMS, reverse, forward):
        g, f = np.asarray(g), np.asarray(f)
        assert np.all(np.isfinite(g)), path
        assert np.abs(f).max() > 0, f"{path}: the image does not depend on it here; pick another parameter"
        np.testing.assert_allclose(g, f, rtol=1e-3, atol=1e-5 * np.abs(f).max(), err_msg=path)
    assert np.abs(np.asarray(image_forward)).max() > 0
    np.testing.assert_allclose(image_reverse, image_forward, rtol=1e-6, atol=1e-7)


def test_without_the_option_the_ray_trees_while_loop_refuses_reverse_mode():
    """A mirror is enough for the ray tree's while_loop (traced only: JAX refuses while
    transposing, before anything runs)."""
    cam = jaxrt.Camera(position=(0.0, 0.0, 3.0), look_at=(0.0, 0.0, 0.0), fov=40.0, width=4, height=4)
    scene = jaxrt.Scene(camera=cam, materials={"chrome": jaxrt.Material(diffuse=0.1, mirror=0.8)},
                        lights=(jaxrt.PointLight(position=(1.0, 2.0, 3.0), intensity=5.0),),
                        shapes=(jaxrt.Sphere(center=(0.0, 0.0, 0.0), radius=1.0, material="chrome"),))
    c = jaxrt.compile_scene(scene)
    fov = jaxrt.parameter(c, "camera.fov")
    options = jaxrt.RenderOptions(spp=1, tile_size=4, batch=64, max_depth=2)
    loss = lambda x, o: jnp.sum(jaxrt.render(*fov.set(c.arrays, c.camera, x), jax.random.key(0), o))
    with pytest.raises(ValueError, match="Reverse-mode differentiation does not work for lax.while_loop"):
        jax.jit(jax.grad(lambda x: loss(x, options))).trace(jnp.float32(40.0))
    jax.jit(jax.grad(lambda x: loss(x, dataclasses.replace(options, reverse_mode=True)))).trace(jnp.float32(40.0))
