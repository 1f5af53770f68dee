"""Area light sampling against independent truth: a rectangle's solid-angle sampling (Urena et al.
2013, the device kind of a quad light with sampling = "solid_angle") against numerical
integration over the rectangle, its fallback to area sampling, finite derivatives where its
formulas are singular, and the scene file's checks of the option."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxrt.shading import lights


class Quad:  # duck-typed like the scene's QuadLight
    def __init__(self, corner, edge_u, edge_v):
        self.corner, self.edge_u, self.edge_v = corner, edge_u, edge_v


RECTANGLE = Quad((0.2, 1.0, -0.3), (0.5, 0.0, 0.0), (0.0, 0.0, 0.4))  # faces down (-y)
TILTED = Quad((0.0, 1.0, 0.0), (0.3, 0.1, 0.0), (-0.05, 0.15, 0.35))  # a rectangle in no axis plane
POINTS = [(0.3, 0.2, 0.1), (0.45, 0.95, -0.1), (-0.6, 0.5, 0.4), (0.44, 0.99, -0.29)]


def _row(quad):
    return jnp.asarray(lights._pack_quad(quad), jnp.float32)


def _cells(quad, x, n_cells, fine=64):
    """Solid angle of each of n_cells x n_cells cells of the quad seen from x (midpoint rule on a
    fine grid, float64): the integral of cos at the light / distance^2 over the cell."""
    c, u, v = (np.asarray(a, np.float64) for a in (quad.corner, quad.edge_u, quad.edge_v))
    m = n_cells * fine
    a = (np.arange(m) + 0.5) / m
    p = c + a[:, None, None] * u + a[None, :, None] * v
    w = p - np.asarray(x, np.float64)
    d2 = np.sum(w * w, -1)
    normal = np.cross(u, v)
    area = np.linalg.norm(normal)
    cos_l = np.abs(w @ (normal / area)) / np.sqrt(d2)
    omega = cos_l / d2 * area / m**2
    return omega.reshape(n_cells, fine, n_cells, fine).sum((1, 3))


def _sample(quad, x, n, seed=0):
    u = jax.random.uniform(jax.random.key(seed), (n, 2))
    return jax.jit(jax.vmap(lambda q: lights._sample_rectangle(_row(quad), jnp.asarray(x, jnp.float32), q)))(u)


@pytest.mark.parametrize("quad", [RECTANGLE, TILTED], ids=["axis-aligned", "tilted"])
@pytest.mark.parametrize("x", POINTS[:3])
def test_a_rectangles_samples_are_uniform_in_its_solid_angle(quad, x):
    """The factor is the solid angle (against numerical integration: 1e-4 relative; the g1, g3
    sign slip of a first draft was 40% off), every sample lies on the rectangle, and the counts
    in 8 x 8 cells follow the cells' solid angles (chi-square on 63 dof from 2^18 samples: a
    density 5% off across half the rectangle gives chi-square ~ 200, p < 1e-15; the test's
    threshold p < 1e-6 fails by chance once in a million). `pdf` is 1 / solid angle."""
    n = 1 << 18
    omega = _cells(quad, x, 8)
    wi, dist, factor, ok = _sample(quad, x, n)
    r = lights._spherical_rectangle(_row(quad), jnp.asarray(x, jnp.float32))
    assert bool(r.used) and bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(factor), omega.sum(), rtol=1e-4)
    p = np.asarray(x, np.float64) + np.asarray(wi, np.float64) * np.asarray(dist, np.float64)[:, None]
    c, u, v = (np.asarray(a, np.float64) for a in (quad.corner, quad.edge_u, quad.edge_v))
    ab = np.linalg.lstsq(np.stack([u, v], 1), (p - c).T, rcond=None)[0].T
    off_plane = np.abs((p - c) @ (np.cross(u, v) / np.linalg.norm(np.cross(u, v))))
    assert off_plane.max() < 1e-5 and ab.min() > -1e-5 and ab.max() < 1 + 1e-5
    counts = np.histogram2d(ab[:, 0], ab[:, 1], bins=8, range=[[0, 1], [0, 1]])[0]
    expected = omega / omega.sum() * n
    assert stats.chisquare(counts.ravel(), expected.ravel()).pvalue > 1e-6
    pdf = jax.vmap(lambda y: lights._pdf_rectangle(_row(quad), jnp.asarray(x, jnp.float32), y))(jnp.asarray(p[:64], jnp.float32))
    np.testing.assert_allclose(np.asarray(pdf) * omega.sum(), 1.0, rtol=1e-4)


def test_small_far_rectangles_and_points_behind_fall_back_to_area_sampling():
    """Below MIN_SPHERICAL_SOLID_ANGLE and behind the light, the sample is area sampling's own
    (same direction, distance, factor and validity: what a quad light samples by default), and
    `pdf` is area sampling's density."""
    far = (0.3, -40.0, 0.1)
    behind = (0.3, 1.5, 0.1)
    assert lights.AREA_LIGHTS["quad"].sample is lights._sample_parallelogram
    for quad, x in ((RECTANGLE, far), (RECTANGLE, behind)):
        row, xs = _row(quad), jnp.asarray(x, jnp.float32)
        assert not bool(lights._spherical_rectangle(row, xs).used)
        u = jax.random.uniform(jax.random.key(3), (256, 2))
        got = jax.vmap(lambda q: lights._sample_rectangle(row, xs, q))(u)
        want = jax.vmap(lambda q: lights._sample_parallelogram(row, xs, q))(u)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        y = xs[None] + got[0] * got[1][:, None]
        np.testing.assert_array_equal(np.asarray(jax.vmap(lambda q: lights._pdf_rectangle(row, xs, q))(y)),
                                      np.asarray(jax.vmap(lambda q: lights._pdf_by_area(row, xs, q))(y)))
    # the switch follows the solid angle (about the rectangle's area 0.2 over distance^2): 3 units
    # below the light (0.022 sr) it is still sampled by solid angle, and that is still exact
    near = (0.3, -2.0, 0.1)
    r = lights._spherical_rectangle(_row(RECTANGLE), jnp.asarray(near, jnp.float32))
    assert bool(r.used) and float(r.solid_angle) == pytest.approx(_cells(RECTANGLE, near, 1).sum(), rel=1e-4)


def test_derivatives_are_finite_in_the_lights_plane_behind_it_and_at_its_corner_lines():
    """Forward and reverse derivatives of the sample and pdf with respect to the shading point are
    finite where the solid-angle formulas are singular: x in the light's plane (arccos at +-1),
    behind it, on the line through a corner along the normal (edge functions zero), and in front
    (where they are used)."""
    row = _row(RECTANGLE)
    u = jax.random.uniform(jax.random.key(4), (64, 2))

    def total(x):
        wi, dist, factor, ok = jax.vmap(lambda q: lights._sample_rectangle(row, x, q))(u)
        pdf = lights._pdf_rectangle(row, x, x + wi[0] * dist[0])
        return jnp.sum(wi) + jnp.sum(jnp.where(ok, dist * factor, 0.0)) + pdf

    reverse, forward = jax.jit(jax.grad(total)), jax.jit(jax.jacfwd(total))
    for x in [(0.3, 1.0, 0.1), (0.9, 1.0, 0.0), (0.3, 1.5, 0.1), (0.2, 0.4, -0.3), (0.7, 0.6, 0.1), POINTS[0], POINTS[3]]:
        xs = jnp.asarray(x, jnp.float32)
        assert bool(jnp.all(jnp.isfinite(reverse(xs)))), (x, reverse(xs))
        assert bool(jnp.all(jnp.isfinite(forward(xs)))), x


def test_the_scene_file_takes_solid_angle_sampling_for_rectangles_only(tmp_path):
    """`sampling = "solid_angle"` makes the light the device kind `rectangle` (compiled only then);
    on a parallelogram, or with an unknown value, the error names the key."""
    import jaxrt
    from jaxrt.errors import SceneError

    def scene(extra):
        path = tmp_path / "s.toml"
        path.write_text(f"""
[camera]
position = [0.0, 1.0, 3.0]
look_at = [0.0, 0.0, 0.0]
[[lights]]
type = "quad"
corner = [-0.5, 2.0, -0.5]
edge_u = [1.0, 0.0, 0.0]
{extra}
[materials.white]
diffuse = 0.5
[[shapes]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 1.0
material = "white"
""")
        return jaxrt.load_scene(str(path))

    c = jaxrt.compile_scene(scene('edge_v = [0.0, 0.0, 1.0]\nsampling = "solid_angle"'), width=4, height=4)
    assert c.arrays.features.area_light_kinds == ("rectangle",)
    assert jaxrt.compile_scene(scene("edge_v = [0.0, 0.0, 1.0]"), width=4, height=4).arrays.features.area_light_kinds == ("quad",)
    with pytest.raises(SceneError, match=r"lights\[0\]\.sampling.*right angles"):
        scene('edge_v = [0.3, 0.0, 1.0]\nsampling = "solid_angle"')
    with pytest.raises(SceneError, match=r"lights\[0\]\.sampling.*'area', 'solid_angle'"):
        scene('edge_v = [0.0, 0.0, 1.0]\nsampling = "spherical"')


def test_forward_and_reverse_derivatives_through_solid_angle_sampling_match_central_differences(key):
    """A floor lit by a close rectangle light sampled by solid angle: the field of view moves every
    shading point, so its derivative runs through the sampling map (and the light's radiance
    through the weights). Forward mode per pixel and reverse mode on a weighted sum both match
    central differences at the same key, and are finite. Measured: median relative error 9e-5
    per pixel (field of view) and 5e-7 (radiance); a derivative 2% off fails, and one that
    leaves out the sampled point's dependence on the shading point is 75% off."""

    import jaxrt
    from jaxrt.params import apply

    cam = jaxrt.Camera(position=(0.0, 1.0, 1.6), look_at=(0.0, 0.0, 0.0), fov=40.0, width=10, height=10)
    scene = jaxrt.Scene(
        camera=cam, materials={"floor": jaxrt.Material(diffuse=0.6)},
        lights=(jaxrt.QuadLight(corner=(-0.6, 0.3, -0.5), edge_u=(1.2, 0.0, 0.0), edge_v=(0.0, 0.0, 1.0), radiance=2.0,
                                sampling="solid_angle"),),
        shapes=(jaxrt.Quad(corner=(-3.0, 0.0, 3.0), edge_u=(6.0, 0.0, 0.0), edge_v=(0.0, 0.0, -6.0), material="floor"),))
    c = jaxrt.compile_scene(scene)
    assert c.arrays.features.area_light_kinds == ("rectangle",)
    params = [jaxrt.parameter(c, p) for p in ("camera.fov", "lights[0].radiance")]
    x0 = tuple(jnp.asarray(p.get(c.arrays, c.camera), jnp.float32) for p in params)
    options = jaxrt.RenderOptions(spp=4, tile_size=10, batch=64, max_depth=1, light_samples=2, sampler="stratified")

    render_at = lambda xs: jaxrt.render(*apply(params, c.arrays, c.camera, xs), key, options)

    jvp = jax.jit(lambda xs, ts: jax.jvp(render_at, (xs,), (ts,)))
    zeros = tuple(jnp.zeros_like(x) for x in x0)
    weights = jax.random.uniform(jax.random.key(9), (10, 10, 3))
    grad = jax.jit(jax.grad(lambda xs: jnp.sum(weights * render_at(xs))))(x0)
    for i, h in ((0, 0.05), (1, 0.1)):
        tangent = tuple(jnp.ones_like(x) if j == i else z for j, (x, z) in enumerate(zip(x0, zeros)))
        image, t = jvp(x0, tangent)
        step = lambda s: tuple(x + s * dx for x, dx in zip(x0, tangent))
        fd = (np.asarray(jvp(step(h), zeros)[0], np.float64) - np.asarray(jvp(step(-h), zeros)[0], np.float64)) / (2 * h)
        lit = np.abs(fd) > 1e-3 * np.abs(fd).max()
        assert lit.sum() > 100 and np.all(np.isfinite(np.asarray(t)))
        rel = np.abs(np.asarray(t)[lit] - fd[lit]) / np.abs(fd[lit])
        assert np.median(rel) < 0.005, (i, np.median(rel))
        g = float(np.sum(np.asarray(grad[i])))
        assert np.isfinite(g) and g == pytest.approx(float(np.sum(np.asarray(weights) * np.asarray(t))), rel=1e-3), i
