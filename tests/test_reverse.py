"""Reverse mode (`jax.grad`) through the whole renderer, against the forward-mode Jacobian and
both against central differences at the same key."""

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
shutter = [0.1, 0.9]  # room for central differences of the close time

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
PARAMS = ("camera.focus_distance", "camera.aperture", "camera.fov", "camera.shutter", "lights[0].position",
          "lights[1].radiance", "materials.glass.ior", "materials.floor.glossy", "materials.ball.diffuse",
          "materials.chrome.mirror")
# (path, component, step) checked against central differences: refraction, glossy, mirror, an area
# light's radiance, and motion (the shutter's close time: how far the glass sphere moves)
CENTRAL_DIFFERENCES = (("materials.glass.ior", 0, 0.01), ("materials.floor.glossy", 0, 0.01),
                       ("materials.chrome.mirror", 0, 0.01), ("lights[1].radiance", 0, 0.2), ("camera.shutter", 1, 0.02))
SIDE = 12


def test_reverse_and_forward_mode_match_each_other_and_central_differences(tmp_path):
    """jax.grad of a weighted image sum equals the forward-mode Jacobian component by component
    and is finite; the image is the same with and without `reverse_mode`; and both modes agree
    with central differences at the same key where the image is smooth in the parameter."""
    path = tmp_path / "reverse.toml"
    path.write_text(SCENE)
    c = jaxrt.compile_scene(jaxrt.load_scene(str(path)), width=SIDE, height=SIDE)
    params = [jaxrt.parameter(c, p) for p in PARAMS]
    x0 = tuple(jnp.asarray(p.get(c.arrays, c.camera), jnp.float32) for p in params)
    weights = jax.random.uniform(jax.random.key(5), (SIDE, SIDE, 3))
    key = jax.random.key(2)
    # the wavefront schedule (what scenes searched by the work queue run); the per-sample one is
    # compared with it at the end
    options = jaxrt.RenderOptions(spp=2, tile_size=8, batch=64, max_depth=3, reverse_mode=True, schedule="wavefront")
    plain = dataclasses.replace(options, reverse_mode=False)

    def render_at(xs, options):
        arrays, cam = c.arrays, c.camera
        for p, x in zip(params, xs):
            arrays, cam = p.set(arrays, cam, x)
        return jaxrt.render(arrays, cam, key, options)

    # two programs serve every check: the gradient (weights are an argument) and one jvp, whose
    # primal is the image the central differences take (the same program on both sides of a step)
    grad = jax.jit(jax.grad(lambda xs, w: (jnp.sum(w * (im := render_at(xs, options))), im), has_aux=True))
    jvp = jax.jit(lambda xs, ts: jax.jvp(lambda x: render_at(x, plain), (xs,), (ts,)))
    image = lambda xs: jvp(xs, jax.tree.map(jnp.zeros_like, xs))[0]

    def unit(i, k):  # the tangent of component k of parameter i
        return tuple((jnp.zeros_like(x).at[k].set(1.0) if x.ndim else jnp.float32(1.0)) if j == i else jnp.zeros_like(x)
                     for j, x in enumerate(x0))

    reverse, image_reverse = grad(x0, weights)
    image_forward, _ = jvp(x0, unit(0, 0))
    np.testing.assert_allclose(image_reverse, image_forward, rtol=1e-6, atol=1e-7)
    assert np.abs(np.asarray(image_forward)).max() > 0
    tangents = {}
    for i, (name, g) in enumerate(zip(PARAMS, reverse)):
        g = np.atleast_1d(np.asarray(g))
        assert np.all(np.isfinite(g)), name
        for k in range(g.size):
            tangents[name, k] = np.asarray(jvp(x0, unit(i, k))[1])
        f = np.array([np.sum(np.asarray(weights) * tangents[name, k]) for k in range(g.size)])
        assert np.abs(f).max() > 0, f"{name}: the image does not depend on it here; pick another parameter"
        np.testing.assert_allclose(g, f, rtol=1e-3, atol=1e-5 * np.abs(f).max(), err_msg=name)

    for name, k, h in CENTRAL_DIFFERENCES:
        i = PARAMS.index(name)
        step = lambda s: tuple(x + s * t for x, t in zip(x0, unit(i, k)))
        fd = lambda s: (np.asarray(image(step(s)), np.float64) - np.asarray(image(step(-s)), np.float64)) / (2 * s)
        fd1, fd2 = fd(h), fd(h / 2)
        # smooth: the differences at h and h/2 agree (a visibility change inside the step, a ray
        # crossing a silhouette or a throughput threshold, is a jump no derivative sees)
        signal = np.abs(fd1) > 1e-3 * np.abs(fd1).max()
        smooth = signal & (np.abs(fd1 - fd2) <= 0.1 * np.abs(fd1))
        assert smooth.sum() >= 8 and smooth.sum() >= 0.5 * signal.sum(), (name, smooth.sum(), signal.sum())
        tangent = tangents[name, k]
        rel = np.abs(tangent[smooth] - fd1[smooth]) / np.abs(fd1[smooth])
        # Forward mode pixel by pixel, reverse mode on the weighted sum over the smooth pixels.
        # Measured (9-67 smooth pixels per parameter): median relative error 2e-6 (linear
        # parameters) to 5e-4 (shutter), mean up to 0.003 (shutter: curved in the step); the
        # reverse sums within 0.3%. A derivative 2% off fails both.
        assert np.median(rel) < 0.005 and rel.mean() < 0.02, (name, np.median(rel), rel.mean())
        g_masked = np.atleast_1d(np.asarray(grad(x0, weights * smooth)[0][i]))[k]
        fd_masked = np.sum(np.asarray(weights) * smooth * fd1)
        assert abs(g_masked - fd_masked) <= 0.01 * abs(fd_masked), (name, g_masked, fd_masked)

    # The per-sample schedule's reverse mode (its fixed-trip ray-tree loop) gives the same gradient:
    # the same rays summed in another order (measured: within 1e-5 relative; a path that dropped
    # a kind of ray, or the derivative of one parameter, would be off by percent).
    per_sample = dataclasses.replace(options, schedule="per_sample")
    other = jax.jit(jax.grad(lambda xs, w: jnp.sum(w * render_at(xs, per_sample))))(x0, weights)
    for name, g, h in zip(PARAMS, reverse, other):
        np.testing.assert_allclose(np.asarray(h), np.asarray(g), rtol=1e-3, atol=1e-5 * np.abs(np.asarray(g)).max(),
                                   err_msg=name)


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
    wavefront = dataclasses.replace(options, schedule="wavefront")  # its queue is a while_loop too
    with pytest.raises(ValueError, match="Reverse-mode differentiation does not work for lax.while_loop"):
        jax.jit(jax.grad(lambda x: loss(x, wavefront))).trace(jnp.float32(40.0))
    jax.jit(jax.grad(lambda x: loss(x, dataclasses.replace(wavefront, reverse_mode=True)))).trace(jnp.float32(40.0))
