"""The primitive table that every acceleration structure indexes, and the per-primitive test.

Global primitive ids: triangles first (``0 .. n_triangles-1``), then spheres. Quads are stored as
two triangles, which share their diagonal exactly, so the watertight test keeps them closed.

Moving primitives (motion blur) have rows of 18 floats: the 9 of their pose at time 0, then the 9
at time 1; a ray at time tau meets the linear interpolation (`row_at_time`), and the bounds given
to the builds are the union of both poses' boxes, which contains every pose in between.
Whether rows move is a static property of their width, so static scenes pay nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.geometry.bounds import round_outward, sphere_bounds, triangle_bounds
from jaxrt.geometry.sphere import intersect_sphere
from jaxrt.geometry.triangle import WatertightRay, intersect_triangle, watertight_ray

ROW_WIDTH = 9  # a triangle's three vertices; a sphere uses the first four floats
MOTION_ROW_WIDTH = 2 * ROW_WIDTH  # pose at time 0, then at time 1


class Hit(NamedTuple):
    """Closest hit of one ray: distance, global primitive id (-1 on a miss) and barycentrics of v1, v2."""

    t: jnp.ndarray
    prim: jnp.ndarray
    b1: jnp.ndarray
    b2: jnp.ndarray


class Counters(NamedTuple):
    """Work done for one ray, for the cost model b*B + i*I: loop trips, box tests, primitive tests."""

    steps: jnp.ndarray
    box_tests: jnp.ndarray
    prim_tests: jnp.ndarray
    # bounding-volume BVHs only: leaves entered (before the best hit) none of whose primitives gave a
    # closer hit, i.e. volume tests that passed and did not pay; None where not counted
    false_positives: jnp.ndarray | None = None


class PrimitiveRows(NamedTuple):
    """Host-side primitives as packed float32 rows, with their bounds (for the builds)."""

    rows: np.ndarray  # (N, 9), or (N, 18) for moving primitives
    n_triangles: int
    lo: np.ndarray  # (N, 3) float32, rounded outward
    hi: np.ndarray
    hierarchy: object = None  # the scene's grouping (nested lists of primitive-id arrays), for BVH builds

    @property
    def count(self) -> int:
        return len(self.rows)


def _static_rows(triangles, spheres):
    rows = np.zeros((len(triangles) + len(spheres), ROW_WIDTH), np.float32)
    rows[: len(triangles)] = triangles.reshape(-1, 9)
    rows[len(triangles) :, :4] = spheres
    # Bounds of the float32 rows as traced.
    t_lo, t_hi = triangle_bounds(rows[: len(triangles)].reshape(-1, 3, 3).astype(np.float64))
    s32 = rows[len(triangles) :, :4].astype(np.float64)
    s_lo, s_hi = sphere_bounds(s32[:, :3], s32[:, 3])
    return rows, np.concatenate([t_lo, s_lo]), np.concatenate([t_hi, s_hi])


def pack_primitives(triangles: np.ndarray, spheres: np.ndarray, triangles_end: np.ndarray | None = None,
                    spheres_end: np.ndarray | None = None) -> PrimitiveRows:
    """Pack triangles `(T, 3, 3)` and spheres `(S, 4)` into rows with global ids and bounds.

    With `triangles_end` / `spheres_end` (the poses at time 1) that differ from the start, the rows
    are moving (18 wide) and the bounds cover the whole motion."""
    triangles = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    spheres = np.asarray(spheres, np.float64).reshape(-1, 4)
    rows, lo, hi = _static_rows(triangles, spheres)
    t_end = triangles if triangles_end is None else np.asarray(triangles_end, np.float64).reshape(-1, 3, 3)
    s_end = spheres if spheres_end is None else np.asarray(spheres_end, np.float64).reshape(-1, 4)
    if t_end.shape != triangles.shape or s_end.shape != spheres.shape:
        raise ValueError("the end poses must have the same shapes as the start poses")
    if np.any(t_end != triangles) or np.any(s_end != spheres):
        rows_end, lo_end, hi_end = _static_rows(t_end, s_end)
        rows = np.concatenate([rows, rows_end], axis=1)
        lo, hi = np.minimum(lo, lo_end), np.maximum(hi, hi_end)
    lo, hi = round_outward(lo, hi)  # so that a float32 box always contains the float32 rows
    return PrimitiveRows(rows, len(triangles), lo, hi)


class RayConstants(NamedTuple):
    o: jnp.ndarray
    d: jnp.ndarray
    wt: WatertightRay
    time: jnp.ndarray  # in [0, 1], for moving primitives


def ray_constants(o, d, time=0.0) -> RayConstants:
    return RayConstants(o, d, watertight_ray(o, d), jnp.asarray(time, jnp.float32))


def row_at_time(row, time):
    """A row's geometry at `time`: moving rows (start then end pose) are interpolated; static rows
    (and the id column the structures append) are returned as they are."""
    if row.shape[-1] < MOTION_ROW_WIDTH:
        return row
    return [row[k] + time * (row[ROW_WIDTH + k] - row[k]) for k in range(ROW_WIDTH)]


def intersect_row(rc: RayConstants, row, is_sphere, t_max, has_triangles: bool, has_spheres: bool):
    """Test one packed row. Types absent from the scene are skipped at trace time (static flags)."""
    row = row_at_time(row, rc.time)
    if not (has_triangles or has_spheres):  # empty scene: nothing to hit
        f = jnp.zeros_like(row[0])
        return jnp.zeros(f.shape, bool), f + jnp.inf, f, f
    if has_triangles:
        hit, t, b1, b2 = intersect_triangle(rc.wt, row, t_max)
    if has_spheres:
        s_hit, s_t = intersect_sphere(rc.o, rc.d, row, t_max)
        if not has_triangles:
            return s_hit, s_t, jnp.zeros_like(s_t), jnp.zeros_like(s_t)
        hit = jnp.where(is_sphere, s_hit, hit)
        t = jnp.where(is_sphere, s_t, t)
        b1 = jnp.where(is_sphere, 0.0, b1)
        b2 = jnp.where(is_sphere, 0.0, b2)
    return hit, t, b1, b2


def keep_closer(rc: RayConstants, row, gid, valid, t_limit, best, n_triangles, has_triangles: bool,
                has_spheres: bool):
    """Test primitive `gid` (packed `row`) against the ray and keep it if it is closer than `best`
    = (t, prim, b1, b2). Exact ties (rays through shared vertices) go to the lowest id, as in brute
    force, so every structure picks the same primitive. `t_limit` bounds the test (usually best t)."""
    t, prim, b1, b2 = best
    hit, tk, u, v = intersect_row(rc, row, gid >= n_triangles, t_limit, has_triangles, has_spheres)
    better = valid & hit & ((tk < t) | ((tk == t) & (gid < prim)))
    return jnp.where(better, tk, t), jnp.where(better, gid, prim), jnp.where(better, u, b1), jnp.where(better, v, b2)


def padded_length(n: int) -> int:
    """The length a device table of `n` rows is padded to: the next power of two (at least 1). Tables
    of scenes and builds of similar size then have the same shapes, and with their counts traced
    (not static) they reuse one compiled program. The padding is never visited."""
    return 1 << max(n - 1, 0).bit_length()


def padded(a: np.ndarray, fill) -> np.ndarray:
    """`a` with rows of `fill` appended up to `padded_length(len(a))`."""
    n = padded_length(len(a))
    return np.concatenate([a, np.full((n - len(a), *a.shape[1:]), fill, a.dtype)]) if n > len(a) else a


def stack_capacity(depth: int) -> int:
    """Stack entries for a tree of `depth` levels, rounded up to a multiple of 8 (shared programs)."""
    return -(-(depth + 1) // 8) * 8


def primitive_counts(prims: PrimitiveRows) -> dict:
    """The fields every structure holds about its primitive table: the counts as traced int32
    scalars (a scene of another size reuses the program) and which kinds exist as static flags
    (an absent kind is not compiled)."""
    return dict(n_triangles=jnp.asarray(prims.n_triangles, jnp.int32), n_primitives=jnp.asarray(prims.count, jnp.int32),
                has_triangles=prims.n_triangles > 0, has_spheres=prims.count > prims.n_triangles)


def rows_by_id(prims: PrimitiveRows) -> np.ndarray:
    """Primitive rows indexed by global id (padded, `padded_length`), with the id's bits as a last column."""
    rows = np.zeros((padded_length(prims.count), prims.rows.shape[1] + 1), np.float32)
    rows[: prims.count, :-1] = prims.rows
    rows[:, -1] = np.arange(len(rows), dtype=np.int32).view(np.float32)
    return rows


def mailboxed_test(rc: RayConstants, refs, rows, k, in_list, mailbox, best, n_triangles, has_triangles: bool,
                has_spheres: bool):
    """Test list entry `refs[k]` (a global id into `rows`) if `in_list`, unless the mailbox (the ids
    tested last) holds it: a primitive listed in several cells is tested once per ray. Returns the
    updated best (t, prim, b1, b2), the mailbox, and whether a test was made."""
    pid = refs[jnp.clip(k, 0, refs.shape[0] - 1)]
    row = rows[jnp.clip(pid, 0, rows.shape[0] - 1)]
    fresh = in_list & ~jnp.any(mailbox == pid)
    best = keep_closer(rc, row, pid, fresh, best[0], best, n_triangles, has_triangles, has_spheres)
    mailbox = jnp.where(fresh, jnp.roll(mailbox, 1).at[0].set(pid), mailbox)
    return best, mailbox, fresh


class AbstractAccel(eqx.Module):
    """Interface of every acceleration structure: per-ray searches (vmap them for batches).

    Searches are `lax.while_loop`s and are not differentiated; the integrator re-evaluates the
    found primitive loop-free ("search, then evaluate").
    """

    n_triangles: eqx.AbstractVar[jax.Array]  # int32 scalar (traced): ids below it are triangles
    n_primitives: eqx.AbstractVar[jax.Array]  # int32 scalar (traced)
    has_triangles: eqx.AbstractVar[bool]  # static: a kind the scene lacks is not compiled
    has_spheres: eqx.AbstractVar[bool]

    def closest_hit(self, o, d, t_max, time=0.0) -> Hit:
        """Nearest hit with 0 < t < t_max of the ray `o + t d` (`o`, `d` of shape (3,), `d` unit) at
        `time` in [0, 1] (moving primitives are where they are at that time)."""
        return self.closest_hit_counted(o, d, t_max, time)[0]

    def closest_hit_counted(self, o, d, t_max, time=0.0) -> tuple[Hit, Counters]:
        raise NotImplementedError

    def any_hit(self, o, d, t_max, time=0.0) -> jnp.ndarray:
        """Whether anything is hit with 0 < t < t_max; stops at the first blocker."""
        raise NotImplementedError

    # Batches: `o`, `d` of shape (N, 3), `t_max` and `time` (N,) or scalar. Structures with a
    # faster batched formulation (the work queue) override these; the default vmaps the per-ray search.

    def closest_hit_batch(self, o, d, t_max, time=0.0) -> Hit:
        return jax.vmap(self.closest_hit)(*_batch_args(o, d, t_max, time))

    def closest_hit_batch_counted(self, o, d, t_max, time=0.0) -> tuple[Hit, Counters]:
        return jax.vmap(self.closest_hit_counted)(*_batch_args(o, d, t_max, time))

    def any_hit_batch(self, o, d, t_max, time=0.0) -> jnp.ndarray:
        return jax.vmap(self.any_hit)(*_batch_args(o, d, t_max, time))


def _batch_args(o, d, t_max, time):
    """Batched search inputs as float32 (N, 3), (N, 3), (N,), (N,); searches are not differentiated."""
    o, d, t_max, time = (jax.lax.stop_gradient(jnp.asarray(x, jnp.float32)) for x in (o, d, t_max, time))
    n = o.shape[:1]
    return o, d, jnp.broadcast_to(t_max, n), jnp.broadcast_to(time, n)
