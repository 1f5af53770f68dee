"""Primitive kinds, one module each, behind one table (`SHAPES`) that the structures and the
integrator call without knowing the kinds.

Each kind's module has, on the host, `GEOMETRY_SHAPE` and `ATTRIBUTE_SHAPES` (what one
primitive's geometry and extra attributes are), `flatten(description, matrix, matrix_end,
material, where) -> ShapeSet` (a scene description whose `KIND` names it, placed in world space),
`device_arrays(shape_set, moving)` (its device arrays, `SceneArrays.shapes[name]`: a module of
its own, or `base.RowArrays` where the surface reads only the rows), `pack` (its
geometry as packed rows of `motion.ROW_WIDTH` floats), `bounds`, `box_overlap` and
`volume_points` (for the builds); on the device, `intersect(rc, row, t_max) -> (hit, t)` (the
search's test) and `surface(scene, o, d, k, t_search, time, mine)` (the differentiable
re-evaluation of a found hit). A new kind is its module and its line in `SHAPES`, with its
description type and `SHAPE_TYPES` line in `jaxrt.scene.description`. Global primitive ids run
kind after kind in the order of `SHAPES` (triangles first, then spheres, then disks);
`PrimitiveKinds` holds where each kind's ids start (traced, so scenes of other sizes reuse a
program) and which kinds are present (static, so an absent kind is not compiled).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.shapes import disk, sphere, triangle

SHAPES = {"triangle": triangle, "sphere": sphere, "disk": disk}
SHAPE_NAMES = tuple(SHAPES)


class PrimitiveKinds(eqx.Module):
    """The kinds behind a structure's global primitive ids."""

    first_ids: jax.Array  # (len(SHAPES),) int32: the first global id of each kind
    present: tuple = eqx.field(static=True)  # the names of the kinds with primitives, in SHAPES order

    @staticmethod
    def of_counts(counts: dict) -> "PrimitiveKinds":
        """From {kind name: number of primitives} (host)."""
        return PrimitiveKinds(jnp.asarray(first_ids(counts), jnp.int32),
                              tuple(name for name in SHAPE_NAMES if counts.get(name, 0) > 0))

    def first_id(self, name: str):
        return self.first_ids[SHAPE_NAMES.index(name)]

    def select(self, gid, per_kind):
        """Compose per-kind results (one tuple per present kind, in order) lane by lane: the first
        present kind fills every lane, each later kind takes the lanes from its first id on."""
        out = per_kind[0]
        for name, values in zip(self.present[1:], per_kind[1:]):
            mine = gid >= self.first_id(name)
            out = tuple(jnp.where(mine, b, a) for a, b in zip(out, values))
        return out

    def intersect(self, rc, row, gid, t_max):
        """The search's test of packed `row`, global id `gid`: (hit, t)."""
        if not self.present:  # empty scene: nothing to hit
            f = jnp.zeros_like(row[0])
            return jnp.zeros(f.shape, bool), f + jnp.inf
        return self.select(gid, [SHAPES[name].intersect(rc, row, t_max) for name in self.present])

    def surfaces(self, scene, o, d, prim, t_search, time):
        """Each present kind's `surface` of the primitive `prim` (global id), composed by `select`."""
        parts = []
        for i, name in enumerate(self.present):
            start = self.first_id(name)
            mine = prim >= start
            if i + 1 < len(self.present):
                mine = mine & (prim < self.first_id(self.present[i + 1]))
            parts.append(SHAPES[name].surface(scene, o, d, prim - start, t_search, time, mine))
        return self.select(prim, parts)


def first_ids(counts: dict) -> np.ndarray:
    """Host: the first global id of each kind in `SHAPES` order, from {kind name: count}."""
    n = [int(counts.get(name, 0)) for name in SHAPE_NAMES]
    return np.cumsum([0] + n[:-1])


def each_kind(first_ids, ids):
    """Host: (kind module, mask over `ids`) for every kind in `SHAPES`, from the kinds' first ids."""
    kind = np.searchsorted(np.asarray(first_ids), np.asarray(ids), side="right") - 1
    return [(shape, kind == i) for i, shape in enumerate(SHAPES.values())]
