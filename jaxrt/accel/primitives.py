"""The primitive table that every acceleration structure indexes, and the per-primitive test.

Global primitive ids: triangles first (``0 .. n_triangles-1``), then spheres. Quads are stored as
two triangles, which share their diagonal exactly, so the watertight test keeps them closed.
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


class PrimitiveRows(NamedTuple):
    """Host-side primitives as packed float32 rows, with their bounds (for the builds)."""

    rows: np.ndarray  # (N, 9)
    n_triangles: int
    lo: np.ndarray  # (N, 3) float32, rounded outward
    hi: np.ndarray
    hierarchy: object = None  # the scene's grouping (nested lists of primitive-id arrays), for BVH builds

    @property
    def count(self) -> int:
        return len(self.rows)


def pack_primitives(triangles: np.ndarray, spheres: np.ndarray) -> PrimitiveRows:
    """Pack triangles `(T, 3, 3)` and spheres `(S, 4)` into rows with global ids and bounds."""
    triangles = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    spheres = np.asarray(spheres, np.float64).reshape(-1, 4)
    rows = np.zeros((len(triangles) + len(spheres), ROW_WIDTH), np.float32)
    rows[: len(triangles)] = triangles.reshape(-1, 9)
    rows[len(triangles) :, :4] = spheres
    # Bounds of the float32 rows as traced, rounded outward so a float32 box always contains them.
    t_lo, t_hi = triangle_bounds(rows[: len(triangles)].reshape(-1, 3, 3).astype(np.float64))
    s32 = rows[len(triangles) :, :4].astype(np.float64)
    s_lo, s_hi = sphere_bounds(s32[:, :3], s32[:, 3])
    lo, hi = round_outward(np.concatenate([t_lo, s_lo]), np.concatenate([t_hi, s_hi]))
    return PrimitiveRows(rows, len(triangles), lo, hi)


class RayConstants(NamedTuple):
    o: jnp.ndarray
    d: jnp.ndarray
    wt: WatertightRay


def ray_constants(o, d) -> RayConstants:
    return RayConstants(o, d, watertight_ray(o, d))


def intersect_row(rc: RayConstants, row, is_sphere, t_max, has_triangles: bool, has_spheres: bool):
    """Test one packed row. Types absent from the scene are skipped at trace time (static flags)."""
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


def keep_closer(rc: RayConstants, row, gid, valid, t_limit, best, n_triangles: int, has_triangles: bool,
                has_spheres: bool):
    """Test primitive `gid` (packed `row`) against the ray and keep it if it is closer than `best`
    = (t, prim, b1, b2). Exact ties (rays through shared vertices) go to the lowest id, as in brute
    force, so every structure picks the same primitive. `t_limit` bounds the test (usually best t)."""
    t, prim, b1, b2 = best
    hit, tk, u, v = intersect_row(rc, row, gid >= n_triangles, t_limit, has_triangles, has_spheres)
    better = valid & hit & ((tk < t) | ((tk == t) & (gid < prim)))
    return jnp.where(better, tk, t), jnp.where(better, gid, prim), jnp.where(better, u, b1), jnp.where(better, v, b2)


class AbstractAccel(eqx.Module):
    """Interface of every acceleration structure: per-ray searches (vmap them for batches).

    Searches are `lax.while_loop`s and are not differentiated; the integrator re-evaluates the
    found primitive loop-free ("search, then evaluate").
    """

    n_triangles: eqx.AbstractVar[int]
    n_primitives: eqx.AbstractVar[int]

    def closest_hit(self, o, d, t_max) -> Hit:
        """Nearest hit with 0 < t < t_max of the ray `o + t d` (`o`, `d` of shape (3,), `d` unit)."""
        return self.closest_hit_counted(o, d, t_max)[0]

    def closest_hit_counted(self, o, d, t_max) -> tuple[Hit, Counters]:
        raise NotImplementedError

    def any_hit(self, o, d, t_max) -> jnp.ndarray:
        """Whether anything is hit with 0 < t < t_max; stops at the first blocker."""
        raise NotImplementedError

    # Batches: `o`, `d` of shape (N, 3), `t_max` (N,) or scalar. Structures with a faster batched
    # formulation (the BVH's work queue) override these; the default vmaps the per-ray search.

    def closest_hit_batch(self, o, d, t_max) -> Hit:
        o, d, t_max = (jax.lax.stop_gradient(jnp.asarray(x, jnp.float32)) for x in (o, d, t_max))
        return jax.vmap(self.closest_hit)(o, d, jnp.broadcast_to(t_max, o.shape[:1]))

    def closest_hit_batch_counted(self, o, d, t_max) -> tuple[Hit, Counters]:
        t_max = jnp.broadcast_to(jnp.asarray(t_max, jnp.float32), o.shape[:1])
        return jax.vmap(self.closest_hit_counted)(o, d, t_max)

    def any_hit_batch(self, o, d, t_max) -> jnp.ndarray:
        o, d, t_max = (jax.lax.stop_gradient(jnp.asarray(x, jnp.float32)) for x in (o, d, t_max))
        return jax.vmap(self.any_hit)(o, d, jnp.broadcast_to(t_max, o.shape[:1]))

    @property
    def has_triangles(self) -> bool:
        return self.n_triangles > 0

    @property
    def has_spheres(self) -> bool:
        return self.n_primitives > self.n_triangles
