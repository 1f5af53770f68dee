"""The primitive table that every acceleration structure indexes, and the per-primitive test.

Global primitive ids run kind after kind, in the order of `jaxrt.shapes.SHAPES`; the structures
test a row through `PrimitiveKinds` without knowing the kinds. Quads are stored as two triangles, which share their diagonal exactly, so the watertight test keeps them closed.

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

from jaxrt.geometry.bounds import round_outward
from jaxrt.shapes import SHAPE_NAMES, SHAPES, PrimitiveKinds, each_kind, first_ids
from jaxrt.shapes.motion import MOTION_ROW_WIDTH, ROW_WIDTH, row_at_time  # noqa: F401 (re-exported)
from jaxrt.shapes.triangle import WatertightRay, watertight_ray


class Hit(NamedTuple):
    """Closest hit of one ray: distance and global primitive id (-1 on a miss). Where on the
    primitive (barycentrics, normal) is the surface evaluation's answer, not the search's: XLA:CPU
    has no multi-output fusion, so each value a search step updates was one more copy of the
    primitive test in its loop (measured: the BVH tested every leaf slot four times, once each
    for t, id and two barycentrics)."""

    t: jnp.ndarray
    prim: jnp.ndarray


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
    kind_counts: tuple  # primitives of each kind, in `SHAPES` order (global ids run kind after kind)
    lo: np.ndarray  # (N, 3) float32, rounded outward
    hi: np.ndarray
    hierarchy: object = None  # the scene's grouping (nested lists of primitive-id arrays), for BVH builds

    @property
    def count(self) -> int:
        return len(self.rows)

    @property
    def counts(self) -> dict:
        """{kind name: its number of primitives}."""
        return dict(zip(SHAPES, self.kind_counts))

    @property
    def first_ids(self) -> np.ndarray:
        return first_ids(self.counts)

    def of_kind(self, kind: str) -> np.ndarray:
        """The rows of the primitives of `kind`."""
        start = int(self.first_ids[SHAPE_NAMES.index(kind)])
        return self.rows[start:start + self.counts[kind]]

    def volume_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3 P, 3) and radii (N, 3 P), float64, whose balls hold each primitive over the
        shutter (P poses: 1, or 2 for moving rows): each kind's `volume_points`, pose by pose. A
        build that bounds primitives by these needs to know no kind."""
        rows = self.rows.astype(np.float64)
        poses = rows.shape[1] // ROW_WIDTH
        pts, rad = np.zeros((self.count, 3 * poses, 3)), np.zeros((self.count, 3 * poses))
        for shape, mine in each_kind(self.first_ids, np.arange(self.count)):
            for k in range(poses):
                pts[mine, 3 * k:3 * k + 3], rad[mine, 3 * k:3 * k + 3] = shape.volume_points(
                    rows[mine, k * ROW_WIDTH:(k + 1) * ROW_WIDTH])
        return pts, rad


def _static_rows(geometry: dict):
    """Rows (float32, kind after kind in `SHAPES` order) and their bounds, of {kind: geometry}."""
    rows = np.concatenate([SHAPES[name].pack(geometry[name]).astype(np.float32) for name in SHAPES])
    # Bounds of the float32 rows as traced.
    boxes, start = [], 0
    for name in SHAPES:
        n = len(geometry[name])
        boxes.append(SHAPES[name].bounds(rows[start:start + n].astype(np.float64)))
        start += n
    return rows, np.concatenate([b[0] for b in boxes]), np.concatenate([b[1] for b in boxes])


def pack_shapes(geometry: dict, geometry_end: dict | None = None) -> PrimitiveRows:
    """Pack {kind name: geometry} (what each kind's `pack` takes; a kind left out has none) into
    rows with global ids and bounds.

    With `geometry_end` (the poses at time 1) that differs from the start, the rows are moving
    (18 wide) and the bounds cover the whole motion."""
    unknown = set(geometry) - set(SHAPES)
    if unknown:
        raise ValueError(f"unknown primitive kinds {sorted(unknown)}; expected some of {list(SHAPES)}")
    start = {name: np.asarray(geometry.get(name, np.zeros((0, *kind.GEOMETRY_SHAPE))), np.float64)
             .reshape(-1, *kind.GEOMETRY_SHAPE) for name, kind in SHAPES.items()}
    end = start if geometry_end is None else {
        name: np.asarray(geometry_end.get(name, start[name]), np.float64).reshape(-1, *kind.GEOMETRY_SHAPE)
        for name, kind in SHAPES.items()}
    if any(end[name].shape != start[name].shape for name in SHAPES):
        raise ValueError("the end poses must have the same shapes as the start poses")
    rows, lo, hi = _static_rows(start)
    if any(np.any(end[name] != start[name]) for name in SHAPES):
        rows_end, lo_end, hi_end = _static_rows(end)
        rows = np.concatenate([rows, rows_end], axis=1)
        lo, hi = np.minimum(lo, lo_end), np.maximum(hi, hi_end)
    lo, hi = round_outward(lo, hi)  # so that a float32 box always contains the float32 rows
    return PrimitiveRows(rows, tuple(len(start[name]) for name in SHAPES), lo, hi)


def pack_primitives(triangles: np.ndarray, spheres: np.ndarray, triangles_end: np.ndarray | None = None,
                    spheres_end: np.ndarray | None = None) -> PrimitiveRows:
    """`pack_shapes` of triangles `(T, 3, 3)` and spheres `(S, 4)`, the built-in kinds, with their
    optional poses at time 1."""
    end = None
    if triangles_end is not None or spheres_end is not None:
        end = {"triangle": triangles if triangles_end is None else triangles_end,
               "sphere": spheres if spheres_end is None else spheres_end}
    return pack_shapes({"triangle": triangles, "sphere": spheres}, end)


class RayConstants(NamedTuple):
    o: jnp.ndarray
    d: jnp.ndarray
    wt: WatertightRay
    time: jnp.ndarray  # in [0, 1], for moving primitives


def ray_constants(o, d, time=0.0) -> RayConstants:
    return RayConstants(o, d, watertight_ray(o, d), jnp.asarray(time, jnp.float32))


def intersect_row(rc: RayConstants, row, gid, t_max, kinds: PrimitiveKinds):
    """Test one packed row (of global id `gid`) at the ray's time: (hit, t)."""
    return kinds.intersect(rc, row_at_time(row, rc.time), gid, t_max)


def keep_closer(rc: RayConstants, row, gid, valid, t_limit, best, kinds: PrimitiveKinds):
    """Test primitive `gid` (packed `row`) against the ray and keep it if it is closer than `best`
    = (t, prim). Exact ties (rays through shared vertices) go to the lowest id, as in brute force,
    so every structure picks the same primitive. `t_limit` bounds the test (usually best t).

    The choice is one variadic reduce over (best, candidate), not a select per output: XLA:CPU
    fuses the test into the reduce once, where two selects each got a copy of it (measured on
    the 400-triangle soup: BVH search programs 32% smaller, the search 1.5-2.3x faster; the same
    ids, sphere distances within an ULP)."""
    t, prim = best
    hit, tk = intersect_row(rc, row, gid, t_limit, kinds)
    take = valid & hit
    # not differentiated (JAX has no derivative of a reduce by a general computation; the
    # integrator differentiates its re-evaluation of the found hit, not the search)
    pair_t = jax.lax.stop_gradient(jnp.stack([t, jnp.where(take, tk, jnp.inf)]))
    pair_p = jnp.stack([prim, jnp.where(take, gid, -1)])
    return jax.lax.reduce((pair_t, pair_p), (jnp.float32(jnp.inf), jnp.int32(-1)), _closer, (0,))


def _closer(a, b):
    """The lexicographic minimum of two (t, id) pairs: commutative and associative as a reduce
    needs. A candidate that missed is (inf, -1), which never beats a best so far; -1 rather than
    a large id, because against a NaN best t (a NaN limit) the reduce returns that pair, which
    must read as no hit."""
    (ta, pa), (tb, pb) = a, b
    b_wins = (tb < ta) | ((tb == ta) & (pb < pa))
    return jnp.where(b_wins, tb, ta), jnp.where(b_wins, pb, pa)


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
    """The fields every structure holds about its primitive table: the kinds behind its ids
    (`PrimitiveKinds`: where each starts, traced, and which exist, static) and the count (traced:
    a scene of another size reuses the program)."""
    return dict(kinds=PrimitiveKinds.of_counts(prims.counts), n_primitives=jnp.asarray(prims.count, jnp.int32))


def rows_by_id(prims: PrimitiveRows) -> np.ndarray:
    """Primitive rows indexed by global id (padded, `padded_length`), with the id's bits as a last column."""
    rows = np.zeros((padded_length(prims.count), prims.rows.shape[1] + 1), np.float32)
    rows[: prims.count, :-1] = prims.rows
    rows[:, -1] = np.arange(len(rows), dtype=np.int32).view(np.float32)
    return rows


def mailboxed_test(rc: RayConstants, refs, rows, k, in_list, mailbox, best, kinds: PrimitiveKinds):
    """Test list entry `refs[k]` (a global id into `rows`) if `in_list`, unless the mailbox (the ids
    tested last) holds it: a primitive listed in several cells is tested once per ray. Returns the
    updated best (t, prim), the mailbox, and whether a test was made."""
    pid = refs[jnp.clip(k, 0, refs.shape[0] - 1)]
    row = rows[jnp.clip(pid, 0, rows.shape[0] - 1)]
    fresh = in_list & ~jnp.any(mailbox == pid)
    best = keep_closer(rc, row, pid, fresh, best[0], best, kinds)
    mailbox = jnp.where(fresh, jnp.roll(mailbox, 1).at[0].set(pid), mailbox)
    return best, mailbox, fresh


class AbstractAccel(eqx.Module):
    """Interface of every acceleration structure: per-ray searches (vmap them for batches).

    Searches are `lax.while_loop`s and are not differentiated; the integrator re-evaluates the
    found primitive loop-free ("search, then evaluate").
    """

    kinds: eqx.AbstractVar[PrimitiveKinds]  # the primitive kinds behind the global ids
    n_primitives: eqx.AbstractVar[jax.Array]  # int32 scalar (traced)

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
