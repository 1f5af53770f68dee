"""Bounding volumes: fits contain what they bound, ray tests agree with an independent float64
computation, and a BVH with any of them as node volume returns exactly the brute-force answer."""

import jax
import numpy as np
import pytest

from jaxrt.accel import build_accel, pack_primitives
from jaxrt.geometry.volumes import KDOP_DIRECTIONS, VOLUME_KINDS, fit_volume, ray_hits_volume

from accel_oracle import any_hits, assert_same, closest, counted, random_rays, soup, static_at

_hits = jax.jit(ray_hits_volume, static_argnums=0)


def _cloud(rng, n=200):
    """An elongated, rotated point cloud with a few fat points (sphere centres)."""
    p = rng.normal(size=(n, 3)) * np.array([3.0, 1.0, 0.3])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    p = p @ q.T + np.array([5.0, -2.0, 1.0])
    r = np.where(rng.random(n) < 0.1, rng.uniform(0.1, 0.5, n), 0.0)
    return p, r


def _inside_margin(kind, row, p, r):
    """Float64 signed margin of each point (grown by its radius) inside the volume (>= 0: contained)."""
    row = row.astype(np.float64)
    if kind == "aabb":
        return np.minimum((p - r[:, None] - row[:3]).min(axis=1), (row[3:] - p - r[:, None]).min(axis=1))
    if kind == "sphere":
        return row[3] - np.linalg.norm(p - row[:3], axis=1) - r
    if kind == "obb":
        axes = row[3:12].reshape(3, 3)
        local = (p - row[:3]) @ axes.T
        return (row[12:] - np.abs(local) - r[:, None]).min(axis=1)
    proj = p @ KDOP_DIRECTIONS.T
    grow = r[:, None] * np.linalg.norm(KDOP_DIRECTIONS, axis=1)
    return np.minimum((proj - grow - row[:7]).min(axis=1), (row[7:] - proj - grow).min(axis=1))


def _exact_hit(kind, row, o, d):
    """Whether each ray (float64) meets the volume at t >= 0, and how far from grazing it is (a
    distance-like margin; small margins are where float32 tests may legitimately differ)."""
    row = row.astype(np.float64)
    o, d = o.astype(np.float64), d.astype(np.float64)
    if kind == "sphere":
        oc = o - row[:3]
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - row[3] ** 2
        disc = b * b - c
        far = -b + np.sqrt(np.maximum(disc, 0))
        hit = (disc >= 0) & (far >= 0)
        return hit, np.minimum(np.abs(disc) / (row[3] + 1e-30), np.where(disc >= 0, np.abs(far), np.inf))
    if kind == "obb":
        axes = row[3:12].reshape(3, 3)
        o, d = (o - row[:3]) @ axes.T, d @ axes.T
        normals, lo, hi = np.eye(3), -row[12:], row[12:]
    elif kind == "aabb":
        normals, lo, hi = np.eye(3), row[:3], row[3:]
    else:
        normals, lo, hi = KDOP_DIRECTIONS, row[:7], row[7:]
    po, pd = o @ normals.T, d @ normals.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - po) / pd, (hi - po) / pd
    parallel = np.abs(pd) < 1e-12
    inside_slab = (po >= lo) & (po <= hi)
    near = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t0, t1)).max(axis=1)
    far = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t0, t1)).min(axis=1)
    near = np.maximum(near, 0)
    return near <= far, np.abs(far - near)


@pytest.mark.parametrize("kind", VOLUME_KINDS)
def test_fit_contains_every_point_and_ray_tests_match_float64(rng, kind):
    p, r = _cloud(rng)
    row = fit_volume(kind, p, r)
    assert (_inside_margin(kind, row, p, r) >= -1e-9).all()
    # rays aimed at the bounded points never miss the volume (no false negatives)
    o = (p + rng.normal(size=p.shape) * 20).astype(np.float32)
    d = p - o
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    assert np.asarray(_hits(kind, row, o, d)).all()
    # random rays: the same answer as an independent float64 test, except within rounding of grazing
    o = rng.uniform(-10, 20, (4000, 3)).astype(np.float32)
    d = p.mean(axis=0) + rng.normal(size=(4000, 3)) * 4 - o  # toward the cloud, give or take
    d[:200] = 0.0
    d[np.arange(200), rng.integers(0, 3, 200)] = 1.0  # axis-parallel rays too
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    got = np.asarray(_hits(kind, row, o, d))
    exact, margin = _exact_hit(kind, row, o, d)
    assert 0.05 < exact.mean() < 0.95
    differ = got != exact
    assert (margin[differ] < 1e-3).all(), (np.nonzero(differ)[0][:5], margin[differ][:5])
    assert differ.mean() < 0.002


def test_tighter_volumes_are_tighter():
    """Volumes of the same points, by containment: k-DOP inside the box; the OBB of a thin
    rotated slab far smaller than its box; the sphere of a cube larger than the cube."""
    rng = np.random.default_rng(1)
    slab = rng.uniform(-1, 1, (500, 3)) * np.array([2.0, 2.0, 0.01])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    slab = slab @ q.T
    box = fit_volume("aabb", slab)
    kdop = fit_volume("kdop", slab)
    obb = fit_volume("obb", slab)
    np.testing.assert_allclose(kdop[:3], box[:3], rtol=1e-6, atol=1e-6)  # its first three slabs are the box
    assert (kdop[:3] >= box[:3] - 1e-6).all() and (kdop[7:10] <= box[3:] + 1e-6).all()
    assert np.prod(2 * obb[12:]) < 0.05 * np.prod(box[3:] - box[:3])
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    assert fit_volume("sphere", corners)[3] == pytest.approx(np.sqrt(3) / 2, rel=1e-5)


@pytest.mark.parametrize("kind", VOLUME_KINDS)
def test_bvh_with_each_node_volume_matches_brute_force_and_counts_false_positives(rng, kind):
    prims = soup(rng)
    brute = build_accel("brute", prims, chunk=128)
    bvh = build_accel("bvh_stack", prims, volume=kind)
    o, d = random_rays(rng, 3000, -1.5, 1.5)
    ref = closest(brute, o, d, cross_check=False)
    assert_same(ref, closest(bvh, o, d, cross_check=False))
    t_max = rng.uniform(0.05, 2.0, len(o)).astype(np.float32)
    np.testing.assert_array_equal(any_hits(bvh, o, d, t_max, cross_check=False),
                                  any_hits(brute, o, d, t_max, cross_check=False))
    # moving primitives: node volumes hold both poses
    tri = rng.uniform(-1, 1, (200, 1, 3)) + 0.15 * rng.normal(size=(200, 3, 3))
    sph = np.c_[rng.uniform(-1, 1, (10, 3)), rng.uniform(0.05, 0.15, 10)]
    moving = pack_primitives(tri, sph, tri + rng.normal(scale=0.3, size=(200, 1, 3)),
                             sph + np.c_[rng.normal(scale=0.3, size=(10, 3)), np.zeros(10)])
    bvh = build_accel("bvh_stack", moving, volume=kind)
    for tau in (0.5, 1.0):  # times whose product is exact: the interpolated vertices agree bit for bit, FMA or not
        static = build_accel("brute", static_at(moving, tau), chunk=128)
        assert_same(closest(static, o, d, cross_check=False), closest(bvh, o, d, np.inf, tau, cross_check=False))


def test_bvh_volumes_on_a_real_mesh_axis_parallel_rays_in_vertex_planes_and_a_single_sphere_and_their_false_positives(rng):
    from jaxrt.io.mesh import load_mesh

    from accel_oracle import vertex_aimed_rays
    from conftest import BUILTIN_SPOT

    v, f = load_mesh(BUILTIN_SPOT, "spot")
    mesh = pack_primitives(v[f], np.zeros((0, 4)))
    o_mesh, d_mesh = random_rays(rng, 1500, v.min(axis=0) - 0.2, v.max(axis=0) + 0.2)
    o_v, d_v, _ = vertex_aimed_rays(rng, v, 500)
    g = np.arange(4.0)
    planar = pack_primitives(np.asarray([[[x, y, 0], [x + 1, y, 0], [x, y + 1, 0]] for x in g[:-1] for y in g[:-1]]),
                             np.zeros((0, 4)))
    ab = [(a, b) for a in np.arange(0.0, 3.01, 0.5) for b in np.arange(0.0, 3.01, 0.5)]
    o_p = np.asarray([[a, b, 2.0] for a, b in ab] + [[-1.0, a, 0.0] for a, _ in ab[::7]], np.float32)
    d_p = np.asarray([[0, 0, -1]] * len(ab) + [[1, 0, 0]] * len(ab[::7]), np.float32)
    sphere = pack_primitives(np.zeros((0, 3, 3)), np.array([[0.0, 0.0, 0.0, 0.5]]))
    o_s, d_s = random_rays(rng, 300, -1, 1)
    cases = [(mesh, np.concatenate([o_mesh, o_v]), np.concatenate([d_mesh, d_v]), 0.01, VOLUME_KINDS),
             (planar, o_p, d_p, 1.0, VOLUME_KINDS), (sphere, o_s, d_s, 0.0, ("sphere", "kdop"))]
    false_positives = {}
    for prims, o, d, ties, kinds in cases:
        ref = closest(build_accel("brute", prims), o, d, cross_check=False)
        assert (ref.prim >= 0).any()
        for kind in kinds:
            got, c = counted(build_accel("bvh_stack", prims, volume=kind), o, d)
            np.testing.assert_array_equal(got.prim >= 0, ref.prim >= 0, err_msg=kind)
            hit = ref.prim >= 0
            np.testing.assert_allclose(got.t[hit], ref.t[hit], rtol=1e-5, err_msg=kind)
            assert np.mean(got.prim != ref.prim) <= ties, kind  # only where several primitives share the point
            assert (c.false_positives >= 0).all() and (c.false_positives <= c.box_tests).all()
            if prims is mesh:
                false_positives[kind] = c.false_positives.mean()
    # on the same tree the 14-DOP (inside the box) wastes no more leaf visits than the box; the sphere wastes most
    assert false_positives["kdop"] <= false_positives["aabb"] < false_positives["sphere"]
