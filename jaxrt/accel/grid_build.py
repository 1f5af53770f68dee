"""Host-side uniform grid construction (numpy only; no jax here).

Resolution: about `density` cells per primitive, cells shaped after the scene box (they need
not be cubes; pbrt-v3's / Cleary & Wyvill's heuristic), at most `max_resolution` per axis.
Every primitive is inserted into every cell it overlaps: triangles by the exact separating-axis
triangle-box test (Akenine-Moller 2001), spheres by their distance to the box. Cells are grown
by a relative epsilon in the test, so a primitive touching a cell boundary is in both cells.
The cell lists are stored as CSR arrays (cell_start, cell_prims).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrt.shapes import each_kind
from jaxrt.geometry.bounds import group_bounds, round_outward


@dataclass(frozen=True)
class GridArrays:
    lo: np.ndarray  # (3,) float32 grid box
    hi: np.ndarray
    resolution: np.ndarray  # (3,) cells per axis
    cell_start: np.ndarray  # (n_cells + 1,) int32
    cell_prims: np.ndarray  # (n_refs,) int32 global primitive ids, by cell (x fastest)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.resolution))


def grid_resolution(lo, hi, n_prims: int, density: float = 2.0, max_resolution: int = 256) -> np.ndarray:
    extent = np.maximum(np.asarray(hi, np.float64) - lo, 0.0)
    longest = extent.max()
    if n_prims == 0 or longest <= 0:
        return np.ones(3, np.int64)
    extent = np.maximum(extent, 1e-3 * longest)  # flat scenes: one layer of cells, not zero
    cell = (np.prod(extent) / (density * n_prims)) ** (1.0 / 3.0)
    return np.clip(np.ceil(extent / cell), 1, max_resolution).astype(np.int64)


def cell_overlaps(rows: np.ndarray, first_ids, ids: np.ndarray, lo: np.ndarray, hi: np.ndarray, g_lo, size, res,
                  chunk: int = 1 << 20, group=None):
    """(cell index (x fastest), primitive id) for every cell of the grid `g_lo + ijk * size` (`res`
    cells per axis) that primitive `ids[j]` (bounds `lo[j]`, `hi[j]`) overlaps; sorted by cell, then id.

    Candidates come from the bounding-box cell ranges; static primitives are then tested exactly
    (their kind's `box_overlap`; `first_ids`: where each kind's global ids start), moving ones are
    kept in every cell of their whole-motion box.

    With `group` (one label per entry of `ids`), `g_lo`, `size` and `res` may be given per entry
    ((len(ids), 3)): the grids of many nodes at once, each entry in its node's grid, as the same
    arithmetic one node at a time gives. Then (group, cell, id), sorted by group, cell and id."""
    ids = np.asarray(ids, np.int64)
    res = np.asarray(res, np.int64)
    g_lo, size = np.asarray(g_lo, np.float64), np.asarray(size, np.float64)
    per_entry = g_lo.ndim == 2  # (n, 3): indexed by the candidate's entry below
    group = None if group is None else np.asarray(group, np.int64)
    # candidate cells by the bounds padded as much as the cells are below: a box ending exactly on
    # a cell boundary must reach the cell beyond it (measured: rays aimed at icosphere vertices on
    # cell corners went through the grid untouched, 24 in 10^5, before the padding)
    pad = 0.5e-5 * size + 1e-7 * np.maximum(np.abs(lo), np.abs(hi)).max(axis=1, keepdims=True)
    # clipped before the cast: a flat scene's denormal cell height sends the quotient past int64
    i0 = np.clip(np.floor((lo - pad - g_lo) / size), 0, res - 1).astype(np.int64)
    i1 = np.clip(np.floor((hi + pad - g_lo) / size), 0, res - 1).astype(np.int64)
    span = i1 - i0 + 1
    count = np.prod(span, axis=1) if len(ids) else np.zeros(0, np.int64)
    starts = np.cumsum(np.r_[0, count])
    moving = np.any(rows[:, :9] != rows[:, 9:18], axis=1) if rows.shape[1] >= 18 else None
    cells, prims, groups = [], [], []
    for c0 in range(0, int(starts[-1]), chunk):
        c1 = min(c0 + chunk, int(starts[-1]))
        k = np.arange(c0, c1)
        j = np.searchsorted(starts, k, side="right") - 1
        local = k - starts[j]
        sx, sy = span[j, 0], span[j, 1]
        ijk = np.stack([i0[j, 0] + local % sx, i0[j, 1] + (local // sx) % sy, i0[j, 2] + local // (sx * sy)], axis=1)
        c_lo, c_size, c_res = (g_lo[j], size[j], res[j]) if per_entry else (g_lo, size, res)
        center = c_lo + (ijk + 0.5) * c_size
        half = 0.5 * c_size * (1 + 1e-5) + 1e-7 * np.abs(center).max(axis=1, keepdims=True)
        p = ids[j]
        keep = np.ones(len(p), bool)
        still = np.ones(len(p), bool) if moving is None else ~moving[p]
        for shape, mine in each_kind(first_ids, p):
            mine &= still
            if mine.any():
                keep[mine] = shape.box_overlap(rows[p[mine], :9].astype(np.float64), center[mine], half[mine])
        c_res = c_res[keep] if per_entry else c_res[None]
        cells.append(ijk[keep, 0] + c_res[:, 0] * (ijk[keep, 1] + c_res[:, 1] * ijk[keep, 2]))
        prims.append(p[keep])
        if group is not None:
            groups.append(group[j[keep]])
    cell = np.concatenate(cells) if cells else np.zeros(0, np.int64)
    prim = np.concatenate(prims) if prims else np.zeros(0, np.int64)
    if group is None:
        order = np.lexsort((prim, cell))
        return cell[order], prim[order]
    labels = np.concatenate(groups) if groups else np.zeros(0, np.int64)
    order = np.lexsort((prim, cell, labels))
    return labels[order], cell[order], prim[order]


def build_grid(rows: np.ndarray, first_ids, lo: np.ndarray, hi: np.ndarray, *, density: float = 2.0,
               max_resolution: int = 256) -> GridArrays:
    """Build over packed primitive rows (kind after kind, `first_ids` where each starts) with their float32 bounds."""
    n = len(rows)
    g_lo, g_hi = group_bounds(lo, hi) if n else (np.zeros(3), np.zeros(3))
    g_lo, g_hi = round_outward(g_lo, g_hi)
    res = grid_resolution(g_lo, g_hi, n, density, max_resolution)
    size = (g_hi.astype(np.float64) - g_lo) / res
    size = np.where(size > 0, size, 1.0)
    cell, prim = cell_overlaps(rows, first_ids, np.arange(n), lo, hi, g_lo, size, res)
    n_cells = int(np.prod(res))
    cell_start = np.searchsorted(cell, np.arange(n_cells + 1)).astype(np.int32)
    return GridArrays(g_lo.astype(np.float32), g_hi.astype(np.float32), res, cell_start, prim.astype(np.int32))
