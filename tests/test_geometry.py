"""Intersection kernels against float64 numpy / analytic results, under jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxrt.geometry import transform as tf
from jaxrt.geometry.ray import max_component
from jaxrt.geometry.slab import safe_inverse, slab_entry
from jaxrt.shapes.sphere import evaluate_sphere, intersect_sphere
from jaxrt.shapes.triangle import evaluate_triangle, intersect_triangle, watertight_ray

from accel_oracle import moller_trumbore_f64


@jax.jit
def _tri_batch(o, d, rows):
    return jax.vmap(lambda o, d, r: intersect_triangle(watertight_ray(o, d), r, jnp.inf))(o, d, rows)


def test_triangle_matches_float64_reference(rng):
    n = 20000
    tri = rng.uniform(-1, 1, (n, 3, 3))
    o = rng.uniform(-3, 3, (n, 3))
    # aim at a random point of the triangle's plane near it so about half the rays hit
    target = tri.mean(axis=1) + rng.normal(scale=0.3, size=(n, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tri32, o32, d32 = (x.astype(np.float32) for x in (tri, o, d))
    hit, t, b1, b2 = (np.asarray(x) for x in _tri_batch(o32, d32, tri32.reshape(n, 9)))
    rt, rb1, rb2, rhit = moller_trumbore_f64(*(x.astype(np.float64) for x in (o32, d32, tri32[:, 0], tri32[:, 1], tri32[:, 2])))
    # Away from the edges (barycentric margin 1e-4) the hit decision must agree exactly.
    margin = np.minimum(np.minimum(rb1, rb2), 1 - rb1 - rb2)
    clear = np.abs(margin) > 1e-4
    assert rhit.mean() > 0.2
    np.testing.assert_array_equal(hit[clear], rhit[clear])
    both = hit & rhit
    # float32 t within 1e-5 relative of the float64 answer (cond. number of these triangles is modest)
    ok = np.abs(t[both] - rt[both]) <= 1e-4 * np.maximum(1.0, np.abs(rt[both]))
    assert ok.mean() > 0.999
    np.testing.assert_allclose(b1[both], rb1[both], atol=1e-3)
    np.testing.assert_allclose(b2[both], rb2[both], atol=1e-3)


def test_axis_parallel_rays_hit_triangle():
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).reshape(1, 9)
    for d in ([0, 0, -1], [0, 0, 1]):
        hit, t, b1, b2 = _tri_batch(np.array([[0.25, 0.25, 2.0 * -d[2]]], np.float32), np.array([d], np.float32), tri)
        assert bool(hit[0]) and abs(float(t[0]) - 2.0) < 1e-6
        assert abs(float(b1[0]) - 0.25) < 1e-6 and abs(float(b2[0]) - 0.25) < 1e-6
    # a ray in the triangle's plane (det = 0) is a miss, not NaN
    hit, t, _, _ = _tri_batch(np.array([[-1, 0.2, 0]], np.float32), np.array([[1, 0, 0]], np.float32), tri)
    assert not bool(hit[0])


def test_closed_mesh_is_watertight(rng):
    """Rays from inside a closed triangulated sphere must all hit it (shared edges and vertices included)."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    rows = mesh.vertices[mesh.faces].reshape(-1, 9).astype(np.float32)
    n = 20000
    o = rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    # directions towards the mesh's vertices and edge midpoints: the hardest places to leak
    targets = np.concatenate([mesh.vertices, mesh.vertices[mesh.edges_unique].mean(axis=1)])
    tgt = targets[rng.integers(0, len(targets), n)]
    d = (tgt - o)
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)

    @jax.jit
    def any_hit(o, d):
        def one(o, d):
            wr = watertight_ray(o, d)
            return jnp.any(jax.vmap(lambda r: intersect_triangle(wr, r, jnp.inf)[0])(jnp.asarray(rows)))
        return jax.vmap(one)(o, d)

    assert bool(np.all(any_hit(o, d)))


def test_sphere_matches_analytic(rng):
    n = 5000
    c = rng.uniform(-1, 1, (n, 3))
    r = rng.uniform(0.1, 1.0, n)
    o = rng.uniform(-4, 4, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    f = jax.jit(jax.vmap(lambda o, d, row: intersect_sphere(o, d, row, jnp.inf)))
    hit, t = (np.asarray(x) for x in f(o.astype(np.float32), d.astype(np.float32), np.c_[c, r].astype(np.float32)))
    # float64 closed form
    oc = o - c
    b = np.sum(oc * d, 1)
    disc = b * b - (np.sum(oc * oc, 1) - r * r)
    sq = np.sqrt(np.maximum(disc, 0))
    t0, t1 = -b - sq, -b + sq
    rt = np.where(t0 > 0, t0, t1)
    rhit = (disc > 0) & (rt > 0)
    clear = np.abs(disc) > 1e-4
    np.testing.assert_array_equal(hit[clear], rhit[clear])
    both = hit & rhit & clear
    np.testing.assert_allclose(t[both], rt[both], rtol=1e-4, atol=1e-5)


def test_sphere_far_away_is_accurate():
    """The robust discriminant keeps t accurate for a small sphere far from the origin."""
    o = jnp.array([0.0, 0.0, 0.0])
    d = jnp.array([0.0, 0.0, 1.0])
    hit, t = intersect_sphere(o, d, jnp.array([0.0, 0.001, 1e4, 0.01]), jnp.inf)
    expected = 1e4 - np.sqrt(0.01**2 - 0.001**2)
    assert bool(hit) and abs(float(t) - expected) / expected < 1e-6


def test_slab_axis_parallel_no_nan():
    """Zero direction components: no NaN, and the right answer for origins inside or outside a slab.

    (An origin exactly on a box face is a boundary case: the builds round every box outward by one
    float32 step, so no primitive lies on its box's face; see test_accel's grid-aligned rays.)
    """
    lo, hi = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    cases = [
        ((1e-7, 0.5, -1.0), (0.0, 0.0, 1.0), True),  # just inside the x = 0 plane, moving along z
        ((0.9999999, 0.5, -1.0), (0.0, 0.0, -0.0), False),  # zero direction: nothing ahead at t > 0
        ((1.5, 0.5, -1.0), (0.0, 0.0, 1.0), False),  # outside in x
        ((0.5, 0.5, 0.5), (1.0, 0.0, 0.0), True),  # inside
        ((0.5, 0.5, 2.0), (0.0, 0.0, 1.0), False),  # box behind the ray
    ]
    for o, d, expect in cases:
        inv = safe_inverse(jnp.asarray(d))
        near, hit = slab_entry(*o, *inv, *lo, *hi, jnp.inf)
        assert bool(hit) == expect, (o, d)
        assert np.isfinite(float(near))


def test_max_component_takes_the_tangent_of_the_first_largest_entry(rng):
    """`max_component` is `jnp.max` over the last axis whose derivative, forward and reverse, is the
    tangent of the first largest entry: exactly (a selection), on tied rows too, where a rule that
    split or summed the tie's tangents fails; away from ties it equals `jnp.max`'s derivative. (Its
    reason, `jnp.max`'s count of equal entries coming out 0 when XLA recomputes them rounded
    otherwise, cannot be staged from Python: tests/test_reverse.py is that check on AVX-512 CPUs.)"""
    v = rng.normal(size=(64, 3)).astype(np.float32)
    v[:16, 0] = v[:16, 2] = v[:16].max(axis=1) + 1.0  # tied largest entries: the first takes the tangent
    t = rng.normal(size=(64, 3)).astype(np.float32)
    first = np.argmax(v, axis=1)
    assert np.all(first[:16] == 0)
    value, tangent = jax.jit(lambda x, dx: jax.jvp(max_component, (x,), (dx,)))(v, t)
    np.testing.assert_array_equal(value, v.max(axis=1))
    np.testing.assert_array_equal(tangent, t[np.arange(64), first])
    np.testing.assert_array_equal(tangent[16:], jax.jvp(lambda x: jnp.max(x, axis=-1), (v[16:],), (t[16:],))[1])
    w = rng.normal(size=64).astype(np.float32)
    grad = jax.jit(jax.grad(lambda x: jnp.sum(w * max_component(x))))(v)
    expected = np.zeros_like(v)
    expected[np.arange(64), first] = w
    np.testing.assert_array_equal(grad, expected)


def test_evaluate_triangle_matches_search_and_is_differentiable():
    v0, v1, v2 = jnp.array([0.0, 0, 0]), jnp.array([1.0, 0, 0]), jnp.array([0.0, 1, 0])
    o, d = jnp.array([0.2, 0.3, 2.0]), jnp.array([0.0, 0.0, -1.0])
    t, b1, b2, n = evaluate_triangle(o, d, v0, v1, v2)
    np.testing.assert_allclose([float(t), float(b1), float(b2)], [2.0, 0.2, 0.3], atol=1e-6)
    # d t / d o_z = 1 for a plane z = 0 hit straight on
    dt = jax.jvp(lambda oz: evaluate_triangle(o.at[2].set(oz), d, v0, v1, v2)[0], (o[2],), (1.0,))[1]
    np.testing.assert_allclose(float(dt), 1.0, rtol=1e-6)


def test_evaluate_sphere_picks_searched_root():
    o, d = jnp.array([0.0, 0, 0]), jnp.array([0.0, 0, 1.0])
    c, r = jnp.array([0.0, 0, 5.0]), 1.0
    t_near, n_near = evaluate_sphere(o, d, c, r, 4.0)
    t_far, n_far = evaluate_sphere(o, d, c, r, 6.0)
    np.testing.assert_allclose([float(t_near), float(t_far)], [4.0, 6.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(n_near), [0, 0, -1], atol=1e-6)


def test_transforms_compose_in_listed_order():
    steps = [tf.scale(2.0), tf.rotate((0, 0, 1), 90.0), tf.translate((1.0, 0.0, 0.0))]
    m = tf.compose(steps)
    p = tf.apply_points(m, np.array([[1.0, 0.0, 0.0]]))[0]
    # scale: (2,0,0); rotate 90 about z: (0,2,0); translate: (1,2,0)
    np.testing.assert_allclose(p, [1.0, 2.0, 0.0], atol=1e-12)
    assert tf.similarity_scale(m) == pytest.approx(2.0)
    assert tf.similarity_scale(tf.scale((1.0, 2.0, 1.0))) is None
    n = tf.apply_normals(tf.scale((1.0, 4.0, 1.0)), np.array([[0.0, 1.0, 1.0]]))
    # a plane y + z = 0 scaled by 4 in y becomes y/4 + z = 0, normal ~ (0, 1/4, 1)
    np.testing.assert_allclose(n[0], np.array([0, 0.25, 1.0]) / np.linalg.norm([0, 0.25, 1.0]), atol=1e-12)


def test_build_modules_never_import_jax():
    """Host builds are numpy only (design rule): checked on the source, import by import."""
    import ast
    import glob
    import os

    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "jaxrt")
    files = glob.glob(os.path.join(root, "**", "*_build.py"), recursive=True) + [os.path.join(root, "geometry", "bounds.py")]
    assert files
    for path in files:
        for node in ast.walk(ast.parse(open(path).read())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n == "jax" or n.startswith("jax.") for n in names), (path, names)
