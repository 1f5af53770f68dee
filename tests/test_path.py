"""The path integrator (`jaxrt.path`): closed forms (a furnace), its three ways of sampling the
lights against each other, its key discipline, and its derivatives. Against Mitsuba's `path`:
scenes/mitsuba/cornell_box_path.xml in tests/test_mitsuba_xml.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt

ALBEDO = np.array([0.5, 0.7, 0.9])


def _inside_a_box(emission=(1.0, 1.0, 1.0), albedo=tuple(ALBEDO), side=16, lights=()):
    """The camera inside a closed cube whose faces point inwards (so their emission is seen):
    diffuse walls of `albedo`, each emitting `emission`."""
    corners = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    faces = []
    for a, b, c, d in ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)):
        faces += [(a, c, b), (a, d, c)]
    return jaxrt.Scene(camera=jaxrt.Camera(position=(0.1, -0.2, 0.3), look_at=(0.5, 0.3, -1.0), fov=100, width=side,
                                           height=side),
                       materials={"wall": jaxrt.Material(diffuse=albedo, emission=emission)},
                       meshes={"box": jaxrt.MeshAsset(vertices=tuple(corners), faces=tuple(faces))},
                       shapes=(jaxrt.MeshInstance(mesh="box", material="wall"),), lights=lights)


def _render(scene, key=None, **options):
    key = jax.random.key(3) if key is None else key
    c = jaxrt.compile_scene(scene)
    o = jaxrt.RenderOptions(**{"integrator": "path", "sampler": "independent", "batch": 64, **options})
    return jaxrt.render_tiles(c.arrays, c.camera, key, o)


@pytest.mark.parametrize("max_depth", [1, 3])
def test_a_furnace_without_roulette_is_exact_at_every_depth(max_depth):
    """Inside a closed diffuse box that emits E everywhere, every path sees E at each of its
    max_depth + 1 hits and a cosine-weighted BSDF sample carries exactly the albedo a, so each
    sample is E (1 + a + ... + a^max_depth): no noise at all. A sample missing the last ray
    (Mitsuba's convention) gives the sum to a^(max_depth - 1), a wrong lobe weight (a cosine
    or pi lost) is off by 2x or more, and any noise shows in the variance."""
    r = _render(_inside_a_box(), spp=4, max_depth=max_depth, rr_depth=max_depth + 1)
    expected = (1 - ALBEDO ** (max_depth + 1)) / (1 - ALBEDO)
    np.testing.assert_allclose(np.asarray(r.image).reshape(-1, 3), np.broadcast_to(expected, (256, 3)), rtol=2e-5)
    # zero up to float32's cancellation in the variance sums (measured 1.5e-7 at values near 2);
    # uniform hemisphere sampling would give about 0.1 here
    assert float(np.max(r.variance)) < 1e-6


def test_a_furnace_with_roulette_converges_to_the_series():
    """With Russian roulette from the second interaction, the same box is E / (1 - a) up to what
    64 interactions leave out (0.9^65 = 0.1% in blue), now with noise. Measured over 3 keys: the
    image means within 1.9 standard errors (one standard error: 0.2% in red, 0.5% in green, 1.4%
    in blue), so a chance failure of the 5-standard-error window is below 1e-6; it rejects any
    bias larger than 1% / 2.5% / 7% (a roulette that does not divide by the survival probability
    loses far more), and a roulette that never ends a path shows no noise (checked last)."""
    r = _render(_inside_a_box(), spp=16, max_depth=64, rr_depth=2)
    image = np.asarray(r.image).reshape(-1, 3)
    expected = (1 - ALBEDO ** 65) / (1 - ALBEDO)
    stderr = np.sqrt(np.asarray(r.variance).reshape(-1, 3).mean(0) / image.shape[0])
    assert np.all(np.abs(image.mean(0) - expected) < 5 * stderr), (image.mean(0), expected, stderr)
    assert np.all(stderr > 1e-3 * expected)  # paths do end early: roulette is on


def test_a_glass_sphere_in_a_white_furnace_disappears():
    """A lossless dielectric under a uniform sky of radiance 1 sends back exactly what it receives,
    so every pixel is 1 (minus what max_depth and roulette leave out, far below the noise here),
    in both integrators: the cook integrator's ray tree is deterministic (no sampled decision),
    so it is 1 to float32 rounding. Before the sphere's normal was normalized, rays reflected
    inside the glass hit the surface they had left: the cook image came out 1.007-1.010 (the
    check below fails it), the path image 1.0106 (8 standard errors at 256 spp x 32 x 32; the
    statistical check here is weaker). A radiance scaling that forgets 1/eta^2 on one crossing
    is off by 2x."""
    scene = jaxrt.Scene(camera=jaxrt.Camera(position=(0, 0, 3), look_at=(0, 0, 0), fov=25, width=16, height=16),
                        materials={"glass": jaxrt.Material(diffuse=0.0, transmission=1.0, ior=1.5)},
                        lights=(jaxrt.EnvironmentLight(radiance=(1.0, 1.0, 1.0)),),
                        shapes=(jaxrt.Sphere(radius=1.0, material="glass"),))
    path = _render(scene, spp=64, max_depth=32)
    image = np.asarray(path.image)[..., 0]
    stderr = np.sqrt(np.asarray(path.variance)[..., 0].sum()) / image.size
    # measured 0.9997-1.0004 of 1 at 256 spp (1.2 standard errors at most)
    assert abs(image.mean() - 1.0) < 5 * stderr and stderr < 0.003, (image.mean(), stderr)
    cook = _render(scene, integrator="cook", spp=1, max_depth=12, min_throughput=0.0)
    np.testing.assert_allclose(np.asarray(cook.image), 1.0, atol=2e-3)


LIGHT = {"corner": (-0.25, 1.5, -0.2), "edge_u": (0.5, 0.0, 0.0), "edge_v": (0.0, 0.0, 0.4)}


def _floor_under_a_light(material, light):
    return jaxrt.Scene(camera=jaxrt.Camera(position=(0.0, 1.0, 3.0), look_at=(0.0, 0.0, 0.0), fov=35, width=16, height=16),
                       materials={"floor": material},
                       shapes=(jaxrt.Quad(corner=(-2.0, 0.0, 2.0), edge_u=(4.0, 0.0, 0.0), edge_v=(0.0, 0.0, -4.0),
                                          material="floor"),),
                       lights=(light,))


# a small light over a diffuse floor, where light samples win; a big dim one over a sharp
# highlight, where BSDF samples do (the Phong lobe's few degrees are what it reflects)
CASES = {"small light, diffuse": (jaxrt.Material(diffuse=0.7), jaxrt.QuadLight(radiance=(20.0, 20.0, 20.0), **LIGHT)),
         "big light, sharp highlight": (jaxrt.Material(diffuse=0.0, specular=0.8, exponent=400.0),
                                        jaxrt.QuadLight(corner=(-3.0, 1.5, -3.0), edge_u=(6.0, 0.0, 0.0),
                                                        edge_v=(0.0, 0.0, 6.0), radiance=(1.0, 1.0, 1.0)))}


@pytest.mark.parametrize("case", list(CASES))
def test_light_bsdf_and_mis_sampling_agree_and_each_wins_where_it_should(case):
    """Direct light (max_depth 1) three ways. The image means agree within 4 combined standard
    errors (measured over 3 keys: |z| <= 1.72; light samples of the sharp highlight are heavy-tailed,
    so that case sets the window; a mis counting the light twice, both weights 1, is +100%). The
    variance (mean over pixels): light samples beat BSDF samples under the small light (measured
    2,600-2,800x), BSDF samples win on the sharp highlight (900-1,100x), and mis is within 2x of
    the better one in both (measured 1.000-1.13x): a mis that dropped one strategy's weight, or
    used the other's density, loses its case by 10x or more."""
    material, light = CASES[case]
    scene = _floor_under_a_light(material, light)
    results = {s: _render(scene, spp=64, max_depth=1, direct_sampling=s) for s in ("light", "bsdf", "mis")}
    means = {s: np.asarray(r.image).mean() for s, r in results.items()}
    variances = {s: float(np.asarray(r.variance).mean()) for s, r in results.items()}
    stderr = {s: np.sqrt(np.asarray(r.variance).mean() / np.asarray(r.image).size) for s, r in results.items()}
    for a in ("light", "bsdf"):
        assert abs(means[a] - means["mis"]) < 4 * np.hypot(stderr[a], stderr["mis"]), (case, means, stderr)
    winner, loser = ("light", "bsdf") if "diffuse" in case else ("bsdf", "light")
    assert variances[loser] > 5 * variances[winner], (case, variances)
    assert variances["mis"] < 2 * variances[winner], (case, variances)


def test_the_image_does_not_depend_on_tiles_batches_or_calls():
    """Paths wait in one queue per call, in whatever order the call's samples come; a path's
    arithmetic depends on its own inputs only, so the bits are the same for any tile size, batch
    and call grouping, and `render` (the whole image as one call) gives them too."""
    scene = _floor_under_a_light(jaxrt.Material(diffuse=0.5, specular=0.3, exponent=20.0),
                                 jaxrt.QuadLight(radiance=(20.0, 20.0, 20.0), **LIGHT))
    c = jaxrt.compile_scene(scene)
    base = jaxrt.RenderOptions(integrator="path", spp=4, max_depth=3, rr_depth=2, batch=64, tile_size=4)
    key = jax.random.key(11)
    first = np.asarray(jaxrt.render_tiles(c.arrays, c.camera, key, base).image)
    again = np.asarray(jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(base, tile_size=16, batch=128),
                                          batches_per_call=1).image)
    whole = np.asarray(jax.jit(jaxrt.render)(c.arrays, c.camera, key, base))
    assert np.array_equal(first, again) and np.array_equal(first, whole)
    other = np.asarray(jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(12), base).image)
    assert not np.array_equal(first, other)


def test_reverse_and_forward_mode_match_each_other_and_central_differences():
    """jax.grad through the path queue's fixed-trip loop equals the forward-mode derivative, and
    both equal central differences at the same key for parameters that move no sampling decision
    (an area light's radiance: linear; the walls' albedo: a one-lobe material always picks its
    lobe, and without roulette no decision reads the throughput). Measured: reverse against
    forward within 2e-7 relative, forward against central differences within 7e-5 (float32
    rounding of the differences); a derivative 0.2% off fails."""
    scene = _inside_a_box(emission=(0.0, 0.0, 0.0), side=8,
                          lights=(jaxrt.QuadLight(corner=(-0.3, 0.99, -0.3), edge_u=(0.6, 0.0, 0.0), edge_v=(0.0, 0.0, 0.6),
                                                  radiance=(5.0, 4.0, 3.0)),))
    c = jaxrt.compile_scene(scene)
    params = [jaxrt.parameter(c, "lights[0].radiance"), jaxrt.parameter(c, "materials.wall.diffuse")]
    x0 = tuple(jnp.asarray(p.get(c.arrays, c.camera), jnp.float32) for p in params)
    options = jaxrt.RenderOptions(integrator="path", spp=2, max_depth=3, rr_depth=4, batch=64, reverse_mode=True)
    key = jax.random.key(4)

    def loss(xs, opts):
        arrays, cam = c.arrays, c.camera
        for p, x in zip(params, xs):
            arrays, cam = p.set(arrays, cam, x)
        return jnp.sum(jaxrt.render(arrays, cam, key, opts) * jnp.asarray([[[1.0, 0.5, 0.25]]]))

    plain = dataclasses.replace(options, reverse_mode=False)
    grad = jax.jit(jax.grad(lambda xs: loss(xs, options)))(x0)
    both = jax.jit(lambda xs, ts: jax.jvp(lambda x: loss(x, plain), (xs,), (ts,)))  # one program: value and tangent
    tangent = lambda xs, ts: both(xs, ts)[1]
    value = lambda xs: both(xs, jax.tree.map(jnp.zeros_like, xs))[0]
    h = 1e-2
    moved = lambda t, s: tuple(x + s * u for x, u in zip(x0, t))
    for i, g in enumerate(grad):
        for k in range(3):
            t = tuple(jnp.zeros_like(x).at[k].set(1.0) if j == i else jnp.zeros_like(x) for j, x in enumerate(x0))
            forward = float(tangent(x0, t))
            fd = (float(value(moved(t, h))) - float(value(moved(t, -h)))) / (2 * h)
            assert abs(forward) > 0 and abs(float(g[k]) - forward) <= 1e-5 * abs(forward), (i, k, g, forward)
            assert abs(forward - fd) <= 2e-3 * abs(fd), (i, k, forward, fd)


def test_path_options_are_checked_by_name():
    with pytest.raises(ValueError, match="RenderOptions.integrator"):
        jaxrt.RenderOptions(integrator="whitted")
    with pytest.raises(ValueError, match="RenderOptions.direct_sampling"):
        jaxrt.RenderOptions(integrator="path", direct_sampling="both")
    with pytest.raises(ValueError, match="per_sample"):
        jaxrt.RenderOptions(integrator="path", schedule="per_sample")
    with pytest.raises(ValueError, match="RenderOptions.rr_depth"):
        jaxrt.RenderOptions(integrator="path", rr_depth=0)
