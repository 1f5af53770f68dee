"""Helpers shared by the acceleration-structure tests: batched searches cross-checked against the
per-ray search, random rays, and the brute-force comparison that accepts only confirmed ties."""

import jax
import numpy as np
import trimesh

from jaxrt.accel import pack_shapes
from jaxrt.accel.primitives import padded_length


# Jitted once per module with the structure as an argument (not a closure constant), so a
# structure of the same type and sizes reuses the compiled program.
_closest_batch = jax.jit(lambda a, o, d, t_max, time: a.closest_hit_batch(o, d, t_max, time))
_closest_single = jax.jit(lambda a, o, d, t_max, time: jax.vmap(a.closest_hit)(o, d, t_max, time))
_any_batch = jax.jit(lambda a, o, d, t_max, time: a.any_hit_batch(o, d, t_max, time))
_any_single = jax.jit(lambda a, o, d, t_max, time: jax.vmap(a.any_hit)(o, d, t_max, time))
_closest_counted = jax.jit(lambda a, o, d, t_max, time: a.closest_hit_batch_counted(o, d, t_max, time))
_any_counted = jax.jit(lambda a, o, d, t_max, time: a.any_hit_batch_counted(o, d, t_max, time))


def rays_args(o, d, t_max, time):
    """Rays padded to `padded_length` rays (copies of the first; the results are cut back), so that
    tests with other ray counts reuse the compiled searches, as the structures' padded tables do."""
    n = len(o)
    t_max, time = np.broadcast_to(np.float32(t_max), (n,)), np.broadcast_to(np.float32(time), (n,))
    extra = padded_length(n) - n if n else 0
    pad = lambda a: np.concatenate([a, np.repeat(a[:1], extra, axis=0)]) if extra else a
    return n, pad(o), pad(d), pad(t_max), pad(time)


def _cut(result, n):
    return jax.tree.map(lambda x: np.asarray(x)[:n], result)


def closest(accel, o, d, t_max=np.inf, time=0.0, cross_check=True):
    """Batched closest hit (the work queue for the BVH), cross-checked against the per-ray search
    (not for brute-force references: a compile saved; brute force's per-ray path is checked by the renders)."""
    n, *args = rays_args(o, d, t_max, time)
    batch = _cut(_closest_batch(accel, *args), n)
    if not cross_check:
        return batch
    single = _cut(_closest_single(accel, *args), n)
    np.testing.assert_array_equal(batch.prim, single.prim)
    # two separately compiled programs may contract FMAs differently: t agrees to an ULP or so
    np.testing.assert_allclose(batch.t, single.t, rtol=1e-6)
    return batch


def counted(accel, o, d, t_max=np.inf, time=0.0):
    """Batched closest hit and the cost counters (Hit, Counters) of each ray."""
    n, *args = rays_args(o, d, t_max, time)
    return _cut(_closest_counted(accel, *args), n)


def any_counted(accel, o, d, t_max, time=0.0):
    """Batched any-hit and the cost counters (the work-queue structures)."""
    n, *args = rays_args(o, d, t_max, time)
    return _cut(_any_counted(accel, *args), n)


def any_hits(accel, o, d, t_max, time=0.0, cross_check=True):
    n, *args = rays_args(o, d, t_max, time)
    batch = _cut(_any_batch(accel, *args), n)
    if not cross_check:
        return batch
    single = _cut(_any_single(accel, *args), n)
    np.testing.assert_array_equal(batch, single)
    return batch


def random_rays(rng, n, lo, hi, axis_parallel_fraction=0.1):
    o = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    k = int(n * axis_parallel_fraction)
    d[:k] = 0.0
    d[np.arange(k), rng.integers(0, 3, k)] = rng.choice([-1.0, 1.0], k)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def assert_same(ref, got, prims=None, o=None, d=None, max_tie_fraction=0.005):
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
    assert len(differ) <= max_tie_fraction * len(ref.prim), f"{len(differ)} rays disagree on the primitive"
    for i in differ:
        assert got.prim[i] < prims.counts["triangle"], "ties are expected only at shared triangle edges"
        v0, v1, v2 = prims.rows[got.prim[i]].astype(np.float64).reshape(3, 3)
        oo, dd = o[i].astype(np.float64), d[i].astype(np.float64)
        n = np.cross(v1 - v0, v2 - v0)
        t = np.dot(v0 - oo, n) / np.dot(dd, n)
        p = oo + t * dd
        area = np.dot(n, n)
        b1 = np.dot(np.cross(p - v0, v2 - v0), n) / area
        b2 = np.dot(np.cross(v1 - v0, p - v0), n) / area
        # float64: on the triangle's boundary or inside (these scenes have exact coordinates)
        assert min(b1, b2, 1 - b1 - b2) > -1e-6, (i, b1, b2)
        assert abs(t - ref.t[i]) <= 1e-5 * abs(ref.t[i])


def random_disks(rng, n):
    """Disks (n, 3, 3) center, u, v: u and v random, so most are ellipses (any affine image of a disk)."""
    return np.concatenate([rng.uniform(-1, 1, (n, 1, 3)), 0.12 * rng.normal(size=(n, 2, 3))], axis=1)


def soup(rng, n_tri=400, n_sph=30, n_disk=0):
    """Random triangles, spheres and (with `n_disk`) disks. The structure tests use triangles and
    spheres: a third kind in every search grew their programs (measured: 12 soup tests 90 -> 132 s);
    tests/test_disk.py runs the structures over disks, alone and with the other kinds."""
    c = rng.uniform(-1, 1, (n_tri, 1, 3))
    tri = c + 0.15 * rng.normal(size=(n_tri, 3, 3))
    sph = np.c_[rng.uniform(-1, 1, (n_sph, 3)), rng.uniform(0.02, 0.15, n_sph)]
    return pack_shapes({"triangle": tri, "sphere": sph, "disk": random_disks(rng, n_disk)})


def geometric_line(n=300):
    """Triangles on a line with geometric spacing (a degenerate distribution): the deepest trees
    the builds make."""
    x = np.cumsum(0.5 ** np.arange(n) + 1e-3)
    tri = np.stack([np.c_[x, np.zeros(n), np.zeros(n)], np.c_[x + 1e-4, np.ones(n), np.zeros(n)],
                    np.c_[x, np.zeros(n), np.ones(n)]], axis=1)
    return pack_shapes({"triangle": tri})


def vertex_aimed_rays(rng, v, n):
    """Rays from far away aimed exactly at mesh vertices `v`: every triangle around the vertex is
    hit at the same t. Returns the origins, directions and the target vertex of each ray."""
    target = rng.integers(0, len(v), n)
    o = (v[target] + rng.normal(size=(n, 3)) * 3).astype(np.float32)
    d = v[target] - o
    return o, (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32), target


def moving_soup(rng, n_tri=300, n_sph=20, n_disk=0):
    """Triangles (70% of them moving), moving spheres and (with `n_disk`) moving, turning disks:
    {kind: geometry} at time 0 and at time 1, for `pack_shapes` (18-wide rows)."""
    tri = rng.uniform(-1, 1, (n_tri, 1, 3)) + 0.15 * rng.normal(size=(n_tri, 3, 3))
    sph = np.c_[rng.uniform(-1, 1, (n_sph, 3)), rng.uniform(0.05, 0.15, n_sph)]
    disk = random_disks(rng, n_disk)
    moving = rng.random(n_tri) < 0.7
    tri_end = tri + moving[:, None, None] * rng.normal(scale=0.4, size=(n_tri, 1, 3))
    sph_end = sph + np.c_[rng.normal(scale=0.4, size=(n_sph, 3)), np.zeros(n_sph)]
    disk_end = disk + np.concatenate([rng.normal(scale=0.4, size=(n_disk, 1, 3)), 0.05 * rng.normal(size=(n_disk, 2, 3))], axis=1)
    return {"triangle": tri, "sphere": sph, "disk": disk}, {"triangle": tri_end, "sphere": sph_end, "disk": disk_end}


# A packed row back to each kind's geometry (the inverse of its `pack`), for `static_at`.
_GEOMETRY_OF_ROWS = {"triangle": lambda r: r.reshape(-1, 3, 3), "sphere": lambda r: r[:, :4], "disk": lambda r: r.reshape(-1, 3, 3)}


def static_at(prims, tau):
    """The static scene (independently, in numpy) of moving `prims` at time `tau`."""
    r32 = prims.rows.astype(np.float32)
    at = r32[:, :9] + np.float32(tau) * (r32[:, 9:] - r32[:, :9])
    starts = dict(zip(prims.counts, prims.first_ids))
    return pack_shapes({kind: _GEOMETRY_OF_ROWS[kind](at[starts[kind]:starts[kind] + n]) for kind, n in prims.counts.items()})


def disk_f64(o, d, rows):
    """Reference in float64 for disks (rows (..., 9) center, u, v), formulated apart from
    `jaxrt.shapes.disk`: the plane point by solving [u v -d] (a, b, t) = o - c. t and a hit flag;
    broadcasts over leading axes (rays against disks: `o[:, None]` with `rows[None]`)."""
    c, u, v = rows[..., :3], rows[..., 3:6], rows[..., 6:9]
    m = np.stack(np.broadcast_arrays(u, v, -d), axis=-1)  # (..., 3, 3): columns u, v, -d
    rhs = np.broadcast_to(o - c, m.shape[:-1])
    ok = np.abs(np.linalg.det(m)) > 1e-12
    safe = np.where(ok[..., None, None], m, np.eye(3))
    a, b, t = np.moveaxis(np.linalg.solve(safe, rhs[..., None])[..., 0], -1, 0)
    return np.where(ok, t, np.nan), ok & (t > 0) & (a * a + b * b <= 1)


def moller_trumbore_f64(o, d, v0, v1, v2):
    """Reference in float64 (independent formulation): t, b1, b2 and a hit flag. Broadcasts over
    leading axes (rays against triangles: `o[:, None]` with `v0[None]`)."""
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(d, e2)
    det = np.sum(e1 * p, -1)
    s = o - v0
    b1 = np.sum(s * p, -1) / det
    q = np.cross(s, e1)
    b2 = np.sum(d * q, -1) / det
    t = np.sum(e2 * q, -1) / det
    return t, b1, b2, (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)


def closed_mesh_rays(rng, n):
    """A closed icosphere and n rays aimed exactly at its vertices and edge midpoints, half from
    inside, half from outside entering at least 11 degrees from the tangent plane (so they cross the
    surface there rather than touch a vertex). Returns the mesh, the origins and unit directions
    (float64), and each ray's target point and its outward normal."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    targets = np.concatenate([mesh.vertices, mesh.vertices[mesh.edges_unique].mean(axis=1)])
    target = targets[rng.integers(0, len(targets), n)]
    inside = np.arange(n) < n // 2
    o = rng.uniform(-0.5, 0.5, (n, 3))
    normal = target / np.linalg.norm(target, axis=1, keepdims=True)
    away = rng.normal(size=(n, 3))
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    away = np.where((away * normal).sum(axis=1, keepdims=True) < 0, -away, away)
    away = np.where((away * normal).sum(axis=1, keepdims=True) < 0.2, normal, away)
    o[~inside] = (target + 2.0 * away)[~inside]
    d = target - o
    return mesh, o, d / np.linalg.norm(d, axis=1, keepdims=True), target, normal
