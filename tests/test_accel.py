"""Every acceleration structure returns exactly the brute-force answer: same primitive, same t."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrt.accel import build_accel, pack_primitives
from jaxrt.accel.primitives import intersect_row, ray_constants
from jaxrt.accel.bvh_build import SPLIT_METHODS, build_bvh
from jaxrt.io.mesh import load_mesh

from conftest import shared_mesh


def _closest(accel, o, d, t_max=np.inf):
    f = jax.jit(jax.vmap(lambda o, d: accel.closest_hit(o, d, t_max)))
    return jax.tree.map(np.asarray, f(o, d))


def _any(accel, o, d, t_max):
    return np.asarray(jax.jit(jax.vmap(lambda o, d, t: accel.any_hit(o, d, t)))(o, d, t_max))


def _random_rays(rng, n, lo, hi, axis_parallel_fraction=0.1):
    o = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    k = int(n * axis_parallel_fraction)
    d[:k] = 0.0
    d[np.arange(k), rng.integers(0, 3, k)] = rng.choice([-1.0, 1.0], k)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def _assert_same(ref, got, prims=None, o=None, d=None):
    """Same primitive and t. Where a ray passes exactly through a shared vertex or edge, several
    primitives are hit at the same t (to an ULP); then a different one is accepted only if it is
    independently confirmed to be hit at that t."""
    hit = ref.prim >= 0
    np.testing.assert_array_equal(got.prim >= 0, hit)
    np.testing.assert_allclose(got.t[hit], ref.t[hit], rtol=1e-5)
    assert np.all(np.isinf(got.t[~hit]))
    differ = np.nonzero(got.prim != ref.prim)[0]
    if len(differ) == 0:
        return
    assert prims is not None, f"different primitives for rays {differ[:10]}"
    assert len(differ) <= 0.005 * len(ref.prim), f"{len(differ)} rays disagree on the primitive"
    rows = jnp.asarray(prims.rows[got.prim[differ]])
    is_sphere = jnp.asarray(got.prim[differ] >= prims.n_triangles)
    check = jax.vmap(lambda o, d, r, s: intersect_row(ray_constants(o, d), r, s, jnp.inf, True, True))
    confirmed, t, _, _ = check(jnp.asarray(o[differ]), jnp.asarray(d[differ]), rows, is_sphere)
    assert np.all(np.asarray(confirmed))
    np.testing.assert_allclose(np.asarray(t), ref.t[differ], rtol=1e-5)


def _soup(rng, n_tri=400, n_sph=30):
    c = rng.uniform(-1, 1, (n_tri, 1, 3))
    tri = c + 0.15 * rng.normal(size=(n_tri, 3, 3))
    sph = np.c_[rng.uniform(-1, 1, (n_sph, 3)), rng.uniform(0.02, 0.15, n_sph)]
    return pack_primitives(tri, sph)


@pytest.mark.parametrize("method", SPLIT_METHODS)
@pytest.mark.parametrize("leaf", [1, 4])
def test_bvh_matches_brute_on_random_soup(rng, method, leaf):
    prims = _soup(rng)
    brute = build_accel("brute", prims, chunk=128)
    bvh = build_accel("bvh", prims, method=method, max_leaf_size=leaf)
    o, d = _random_rays(rng, 3000, -1.5, 1.5)
    ref = _closest(brute, o, d)
    assert 0.2 < (ref.prim >= 0).mean() < 0.99
    _assert_same(ref, _closest(bvh, o, d))
    t_max = rng.uniform(0.05, 2.0, len(o)).astype(np.float32)
    np.testing.assert_array_equal(_any(bvh, o, d, t_max), _any(brute, o, d, t_max))


def test_bvh_matches_brute_on_real_mesh(rng):
    v, f = load_mesh(shared_mesh("spot.obj"), "spot")
    prims = pack_primitives(v[f], np.zeros((0, 4)))
    brute = build_accel("brute", prims)
    bvh = build_accel("bvh", prims)
    lo, hi = v.min(axis=0), v.max(axis=0)
    o, d = _random_rays(rng, 2000, lo - 0.2, hi + 0.2)
    # plus rays from far away aimed at vertices (node and triangle boundaries)
    tgt = v[rng.integers(0, len(v), 1000)]
    o2 = (tgt + rng.normal(size=(1000, 3)) * 3).astype(np.float32)
    d2 = tgt - o2
    d2 = (d2 / np.linalg.norm(d2, axis=1, keepdims=True)).astype(np.float32)
    o, d = np.concatenate([o, o2]), np.concatenate([d, d2])
    ref = _closest(brute, o, d)
    _assert_same(ref, _closest(bvh, o, d), prims, o, d)


def test_empty_and_single_primitive_scenes(rng):
    o, d = _random_rays(rng, 200, -1, 1)
    for prims in (pack_primitives(np.zeros((0, 3, 3)), np.zeros((0, 4))),
                  pack_primitives(np.zeros((0, 3, 3)), np.array([[0.0, 0.0, 0.0, 0.5]])),
                  pack_primitives(np.array([[[-1, -1, 0], [1, -1, 0], [0, 1, 0]]]), np.zeros((0, 4)))):
        brute = build_accel("brute", prims)
        bvh = build_accel("bvh", prims)
        ref = _closest(brute, o, d)
        _assert_same(ref, _closest(bvh, o, d))
        np.testing.assert_array_equal(_any(bvh, o, d, np.full(len(o), 10.0, np.float32)), ref.prim >= 0)


def test_t_max_limits_closest_hit(rng):
    prims = _soup(rng)
    bvh = build_accel("bvh", prims)
    o, d = _random_rays(rng, 1000, -1.5, 1.5)
    full = _closest(bvh, o, d)
    limit = 0.5
    capped = _closest(bvh, o, d, limit)
    expect = np.where(full.t < limit, full.prim, -1)
    np.testing.assert_array_equal(capped.prim, expect)


def test_build_puts_every_primitive_in_exactly_one_leaf(rng):
    prims = _soup(rng, 1000, 0)
    for method in SPLIT_METHODS:
        a = build_bvh(prims.lo, prims.hi, max_leaf_size=3, method=method)
        assert sorted(a.order.tolist()) == list(range(1000))
        assert a.leaves[:, 1].max() <= 3
        covered = np.zeros(1000, int)
        for first, count in a.leaves:
            covered[first:first + count] += 1
        assert (covered == 1).all()
        # each child box contains the boxes of its primitives
        for node in range(len(a.node_children)):
            for slot in range(2):
                c = a.node_children[node, slot]
                box = a.node_boxes[node, slot * 6:slot * 6 + 6]
                if c < 0:
                    first, count = a.leaves[~c]
                    ids = a.order[first:first + count]
                    assert (prims.lo[ids] >= box[:3]).all() and (prims.hi[ids] <= box[3:]).all()


def test_bvh_stack_never_overflows_on_deep_tree(rng):
    """A degenerate distribution (all primitives on a line, geometric spacing) makes a deep tree."""
    n = 300
    x = np.cumsum(0.5 ** np.arange(n) + 1e-3)
    tri = np.stack([np.c_[x, np.zeros(n), np.zeros(n)], np.c_[x + 1e-4, np.ones(n), np.zeros(n)],
                    np.c_[x, np.zeros(n), np.ones(n)]], axis=1)
    prims = pack_primitives(tri, np.zeros((0, 4)))
    bvh = build_accel("bvh", prims, method="midpoint", max_leaf_size=1)
    brute = build_accel("brute", prims)
    o = np.tile(np.array([[-1.0, 0.3, 0.3]], np.float32), (50, 1))
    o[:, 1:] += rng.uniform(-0.2, 0.2, (50, 2)).astype(np.float32)
    d = np.tile(np.array([[1.0, 0.0, 0.0]], np.float32), (50, 1))
    _assert_same(_closest(brute, o, d), _closest(bvh, o, d))


def test_axis_parallel_rays_through_grid_aligned_vertices_and_edges():
    """Rays exactly along the planes of axis-aligned triangles' vertices and edges (box faces)."""
    g = np.arange(4.0)
    tris = []
    for x in g[:-1]:
        for y in g[:-1]:
            tris.append([[x, y, 0], [x + 1, y, 0], [x, y + 1, 0]])  # in z = 0
            tris.append([[x, 0, y], [x + 1, 0, y], [x, 1, y + 1]])  # slanted, in y = 0 .. 1
    prims = pack_primitives(np.asarray(tris), np.zeros((0, 4)))
    brute = build_accel("brute", prims)
    o, d = [], []
    for a in np.arange(0.0, 3.01, 0.5):
        for b in np.arange(0.0, 3.01, 0.5):
            o += [[a, b, 2.0], [a, -1.0, b], [-1.0, a, b]]
            d += [[0, 0, -1], [0, 1, 0], [1, 0, 0]]
    o, d = np.asarray(o, np.float32), np.asarray(d, np.float32)
    ref = _closest(brute, o, d)
    assert (ref.prim >= 0).mean() > 0.3
    for method in SPLIT_METHODS:
        _assert_same(ref, _closest(build_accel("bvh", prims, method=method, max_leaf_size=1), o, d), prims, o, d)
