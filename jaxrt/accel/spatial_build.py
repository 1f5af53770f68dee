"""Host-side builds (numpy) of the spatial subdivisions traversed by `spatial.SpatialTree`.

* `build_kdtree`: SAH k-d tree (MacDonald & Booth 1990; pbrt-v3's build): splits at primitive
  bound planes, cost ``traversal + intersection * (1 - empty_bonus if a side is empty) *
  (SA_below N_below + SA_above N_above) / SA``, a leaf when no split beats ``intersection * N``
  three times in a row, at `max_leaf_size` primitives or at `max_depth`.
* `build_octree` and `build_nested_grid`: adaptive grids. A node holding more than
  `max_leaf_size` primitives is divided into cells (2x2x2 for the octree; for nested grids a grid
  whose resolution follows the uniform grid's density heuristic for the node's own primitives),
  up to `max_depth` levels. Primitives go into every cell they overlap (exact triangle-box test),
  or, with ``keep_at_intermediate=True``, a primitive that overlaps at least `keep_min_cells`
  cells stays at the node (it is tested once there rather than in each cell; with 2 this is the
  classic "smallest node that contains it whole", which measured about 15x slower on spot.obj: every
  ray entering a node tests its whole list, and small triangles straddle the planes of deep nodes). Division stops where the references
  would exceed `max_storage` times the primitive count (spent depth first): thin slabs of large
  primitives otherwise make an octree copy them into millions of cells.
* `build_bsp`: auto-partition BSP (Fuchs, Kedem & Naylor 1980; Naylor's auto-partition): each
  node's plane is the best of up to `candidates` triangle planes of its primitives (fewest
  straddling primitives, then best balance); primitives in the plane stay at the node, straddling
  ones go to both sides, and splitting stops where the references would exceed
  `max_storage` times the primitive count.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from jaxrt.accel.grid_build import cell_overlaps, grid_resolution
from jaxrt.accel.primitives import PrimitiveRows

AXES = np.eye(3)
NODE_WIDTH = 8  # nx, ny, nz, offset, far child, own-list first, own-list count, unused (int32 bits in 4..6)


class TreeArrays(NamedTuple):
    """Host-side result of a build: node rows and the primitive-id lists they point into."""

    nodes: np.ndarray  # (n_nodes, NODE_WIDTH) float32; columns 4..6 hold int32 bits
    refs: np.ndarray  # (n_refs,) int32 global primitive ids
    depth: int  # longest root-to-leaf path in binary nodes (sizes the stack)


class NodeWriter:
    """Collects nodes in depth-first order (the below child directly follows its parent)."""

    def __init__(self):
        self.rows: list = []
        self.refs: list = []
        self.n_refs = 0

    def _add(self, normal, offset, ids) -> int:
        ids = np.asarray(ids, np.int32)
        row = np.zeros(NODE_WIDTH, np.float32)
        row[:3] = normal
        row[3] = offset
        row[4:7] = np.array([-1, self.n_refs, len(ids)], np.int32).view(np.float32)
        self.refs.append(ids)
        self.n_refs += len(ids)
        self.rows.append(row)
        return len(self.rows) - 1

    def leaf(self, ids) -> None:
        self._add((0.0, 0.0, 0.0), 0.0, ids)

    def split(self, normal, offset, own=()) -> int:
        """Add an inner node; write its below subtree next, then call `above(node)` before the above subtree."""
        return self._add(normal, offset, own)

    def above(self, node: int) -> None:
        self.rows[node][4] = np.array([len(self.rows)], np.int32).view(np.float32)[0]

    def finish(self, depth: int) -> TreeArrays:
        if not self.rows:
            self.leaf([])
        refs = np.concatenate(self.refs) if self.n_refs else np.full(1, -1, np.int32)
        return TreeArrays(np.stack(self.rows), refs.astype(np.int32), depth)


def _scene_box(prims: PrimitiveRows):
    return prims.lo.min(axis=0).astype(np.float64), prims.hi.max(axis=0).astype(np.float64)


# ------------------------------------------------------------------------------------------- k-d tree


def _ordered_keys(values: np.ndarray) -> np.ndarray:
    """int64 keys in the order of `values` (float64 holding float32 values: the builds' bounds and
    planes are), equal where the values are equal (-0 and +0 alike): float32 bits made monotone."""
    bits = (values.astype(np.float32) + np.float32(0)).view(np.uint32).astype(np.int64)  # + 0: -0 -> +0
    return np.where(bits >= 1 << 31, (1 << 32) - 1 - bits, bits + (1 << 31))


def _segment_counts(keys, node, n_nodes, probes, probe_node, side):
    """For each probe (a key and its node): how many of its node's `keys` lie below it (side
    "left": strictly; "right": at or below), by one search in (node, key) pairs sorted together."""
    pairs = np.sort((node << 32) | keys)
    first = np.searchsorted(pairs, np.arange(n_nodes, dtype=np.int64) << 32, side="left")  # the node's first pair
    return np.searchsorted(pairs, (probe_node << 32) | probes, side=side) - first[probe_node]


def build_kdtree(prims: PrimitiveRows, *, traversal_cost: float = 1.0, intersection_cost: float = 80.0,
                 empty_bonus: float = 0.5, max_leaf_size: int = 1, max_depth: int | None = None) -> TreeArrays:
    """The nodes of a depth are decided together (one `best_splits` over all of them: each node's
    own search was a numpy call on small arrays, 32,770 of them for spot.obj), then written depth
    first, the below child after its parent, as one node's recursion wrote them."""
    n = prims.count
    if n == 0:
        return NodeWriter().finish(0)
    if max_depth is None:
        max_depth = int(round(8 + 1.3 * math.log2(n)))
    plo, phi = prims.lo.astype(np.float64), prims.hi.astype(np.float64)
    other = np.array([[1, 2], [0, 2], [0, 1]])

    def best_splits(ids, node, counts, lo, hi, total):
        """Per node (its `ids` a run of the concatenated `ids`; `node` the run of each id; `total`
        its box's half surface area, positive): (cost, axis, position) of the cheapest plane among
        its primitives' clipped bounds, all axes at once; (inf, -1, 0) where no plane lies inside."""
        m = len(counts)
        ext = hi - lo
        a_lo, a_hi = np.clip(plo[ids], lo[node], hi[node]), np.clip(phi[ids], lo[node], hi[node])
        # each node's candidates: its primitives' clipped lower bounds, then their upper bounds
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        at = np.arange(len(ids)) - first[node]
        order = np.empty(2 * len(ids), np.int64)
        order[2 * first[node] + at] = np.arange(len(ids))
        order[2 * first[node] + counts[node] + at] = len(ids) + np.arange(len(ids))
        cand = np.concatenate([a_lo, a_hi])[order]  # (2 ids, 3)
        c_node = np.concatenate([node, node])[order]
        if not np.array_equal(cand.astype(np.float32), cand):  # the keys below compare float32 values
            raise AssertionError("build_kdtree: a bound or plane is not a float32 value")
        k_lo, k_hi = _ordered_keys(a_lo), _ordered_keys(a_hi)
        k_cand = np.concatenate([k_lo, k_hi])[order]
        node64, c_node64 = node.astype(np.int64), c_node.astype(np.int64)
        n_below = np.stack([_segment_counts(k_lo[:, k], node64, m, k_cand[:, k], c_node64, "left") for k in range(3)], axis=1)
        n_above = counts[c_node][:, None] - np.stack(
            [_segment_counts(k_hi[:, k], node64, m, k_cand[:, k], c_node64, "right") for k in range(3)], axis=1)
        cross, perimeter = ext[:, other[:, 0]] * ext[:, other[:, 1]], ext[:, other[:, 0]] + ext[:, other[:, 1]]
        lo_c, hi_c = lo[c_node], hi[c_node]
        sa_below = cross[c_node] + (cand - lo_c) * perimeter[c_node]
        sa_above = cross[c_node] + (hi_c - cand) * perimeter[c_node]
        bonus = np.where((n_below == 0) | (n_above == 0), empty_bonus, 0.0)
        cost = traversal_cost + intersection_cost * (1 - bonus) * (sa_below * n_below + sa_above * n_above) / total[c_node][:, None]
        cost = np.where((cand > lo_c) & (cand < hi_c), cost, np.inf).reshape(-1)  # node, candidate, axis
        # each node's first least cost in (candidate, axis) order, as np.argmin over its own (2n, 3)
        least = np.minimum.reduceat(cost, 6 * first)
        flat_node = np.repeat(np.arange(m), 6 * counts)
        hits = np.flatnonzero(cost == least[flat_node])
        _, where = np.unique(flat_node[hits], return_index=True)
        best = hits[where]  # every node has one: its least value occurs in it
        ok = np.isfinite(least)
        axis = np.where(ok, best % 3, -1)
        return np.where(ok, least, np.inf), axis, cand.reshape(-1)[best]

    # A node: ("leaf", ids) or ("split", axis, plane, below, above); decided a depth at a time.
    tree: list = [None]
    box_lo, box_hi = _scene_box(prims)
    level = dict(ids=np.arange(n), counts=np.array([n]), lo=box_lo[None], hi=box_hi[None],
                 bad=np.zeros(1, np.int64), index=np.zeros(1, np.int64))
    depth = 0  # ends as the deepest leaf's depth: the tree's depth in binary nodes
    while True:
        ids, counts, lo, hi, bad, index = (level[k] for k in ("ids", "counts", "lo", "hi", "bad", "index"))
        node = np.repeat(np.arange(len(counts)), counts)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        ext = hi - lo
        total = ext[:, 0] * ext[:, 1] + ext[:, 1] * ext[:, 2] + ext[:, 2] * ext[:, 0]
        # empty nodes are leaves whatever the limit, and so are boxes without area (no plane to cost)
        can = (counts > max_leaf_size) & (depth < max_depth) & (counts > 0) & (total > 0)
        cost, axis, plane = np.full(len(counts), np.inf), np.full(len(counts), -1), np.zeros(len(counts))
        if can.any():
            mine = can[node]
            sub = np.flatnonzero(can)
            renum = np.cumsum(can) - 1
            c, a, s = best_splits(ids[mine], renum[node[mine]], counts[sub], lo[sub], hi[sub], total[sub])
            cost[sub], axis[sub], plane[sub] = c, a, s
        leaf_cost = intersection_cost * counts
        bad = bad + (can & (cost > leaf_cost))
        split = can & ~((axis < 0) | ((cost > 4 * leaf_cost) & (counts < 16)) | (bad == 3))
        for j in np.flatnonzero(~split):
            tree[index[j]] = ("leaf", ids[first[j]:first[j] + counts[j]])
        if not split.any():
            break
        # a primitive lying in the plane goes to both sides (with strict comparisons it went to none)
        on = split[node]
        e_ids, e_node = ids[on], node[on]
        e_axis, e_plane = axis[e_node], plane[e_node]
        p_lo, p_hi = plo[e_ids, e_axis], phi[e_ids, e_axis]
        flat = (p_lo == e_plane) & (p_hi == e_plane)
        below, above = (p_lo < e_plane) | flat, (p_hi > e_plane) | flat
        js = np.flatnonzero(split)
        children = len(tree) + np.arange(2 * len(js))
        tree.extend([None] * (2 * len(js)))
        for q, j in enumerate(js):
            tree[index[j]] = ("split", int(axis[j]), float(plane[j]), children[q], children[len(js) + q])
        renum = np.cumsum(split) - 1
        hi_b, lo_a = hi[js].copy(), lo[js].copy()
        hi_b[np.arange(len(js)), axis[js]] = plane[js]
        lo_a[np.arange(len(js)), axis[js]] = plane[js]
        level = dict(ids=np.concatenate([e_ids[below], e_ids[above]]),
                     counts=np.concatenate([np.bincount(renum[e_node[below]], minlength=len(js)),
                                            np.bincount(renum[e_node[above]], minlength=len(js))]),
                     lo=np.concatenate([lo[js], lo_a]), hi=np.concatenate([hi_b, hi[js]]),
                     bad=np.concatenate([bad[js], bad[js]]), index=children)
        depth += 1

    # depth first, the below subtree right after its parent: as one node's recursion wrote them
    order, stack = [], [0]
    while stack:
        i = stack.pop()
        order.append(i)
        if tree[i][0] == "split":
            stack += [tree[i][4], tree[i][3]]  # below is popped first
    row_of = np.empty(len(tree), np.int64)
    row_of[order] = np.arange(len(order))
    rows = np.zeros((len(order), NODE_WIDTH), np.float32)
    ints = np.full((len(order), 3), -1, np.int32)  # far child, own-list first, own-list count
    lists = []
    for r, i in enumerate(order):
        if tree[i][0] == "split":
            _, a, s, _, above = tree[i]
            rows[r, a] = 1.0
            rows[r, 3] = s  # the plane as traced; bounds are float32, so it is exactly a bound value
            ints[r, 0], ints[r, 2] = row_of[above], 0
        else:
            lists.append(tree[i][1])
            ints[r, 2] = len(tree[i][1])
    ints[:, 1] = np.concatenate([[0], np.cumsum(ints[:, 2])[:-1]])
    rows[:, 4:7] = ints.view(np.float32)
    refs = np.concatenate(lists).astype(np.int32) if ints[:, 2].sum() else np.full(1, -1, np.int32)
    return TreeArrays(rows, refs, depth)


# ------------------------------------------------------------------------------- octree, nested grids


def overlaps_by_node(prims: PrimitiveRows, grids: dict) -> dict:
    """{label: (cell, primitive id)} for nodes {label: (ids, lo, size, res)}, each node's pairs as
    its own `cell_overlaps` call gives them, all in one call (one call per node was most of an
    octree's build: numpy's cost per call on small arrays)."""
    if not grids:
        return {}
    labels = np.array(list(grids))
    n = [len(g[0]) for g in grids.values()]
    ids = np.concatenate([g[0] for g in grids.values()])
    per_entry = lambda k: np.repeat(np.stack([g[k] for g in grids.values()]), n, axis=0)
    group, cell, prim = cell_overlaps(prims.rows, prims.first_ids, ids, prims.lo[ids].astype(np.float64),
                                      prims.hi[ids].astype(np.float64), per_entry(1), per_entry(2), per_entry(3),
                                      group=np.repeat(labels, n))
    starts, ends = np.searchsorted(group, labels, side="left"), np.searchsorted(group, labels, side="right")
    return {int(label): (cell[a:b], prim[a:b]) for label, a, b in zip(labels, starts, ends)}


def _adaptive(prims: PrimitiveRows, resolution, max_leaf_size: int, max_depth: int, keep_at_intermediate: bool,
              keep_min_cells: int, max_storage: float) -> TreeArrays:
    """A tree of grids: `resolution(lo, hi, n, depth)` gives a node's cells per axis. Decided
    breadth first, so the storage bound stops the deepest levels everywhere rather than whatever
    part of the scene happens to be built last; then written depth first."""
    writer = NodeWriter()
    if prims.count == 0:
        return writer.finish(0)
    budget = max_storage * prims.count - prims.count  # references that dividing may still add
    plans = []  # per node, in breadth-first order: ("leaf", ids) or ("grid", lo, size, res, own, table, children)
    queue = deque([(np.arange(prims.count), *_scene_box(prims), 0)])
    pushed = 1
    divisions, level = {}, -1  # the grid and overlaps of each node of `level` that may divide, by its index
    divides = lambda ids, depth: len(ids) > max_leaf_size and depth < max_depth

    def divide_level(nodes):
        """(res, size, cell, primitive) of each node that may divide, the whole level at once."""
        grids = {}
        for index, (ids, lo, hi, depth) in nodes:
            if divides(ids, depth):
                res = np.asarray(resolution(lo, hi, len(ids), depth), np.int64)
                size = (hi - lo) / res
                grids[index] = (ids, lo, np.where(size > 0, size, 1.0), res)
        found = overlaps_by_node(prims, grids)
        return {index: (res, size, *found[index]) for index, (_, _, size, res) in grids.items()}

    while queue:
        index = len(plans)
        ids, lo, hi, depth = queue.popleft()
        if depth != level:  # the queue now holds exactly this level's nodes (breadth first)
            level = depth
            divisions = divide_level([(index, (ids, lo, hi, depth))] + [(index + 1 + k, node) for k, node in enumerate(queue)])
        if not divides(ids, depth):
            plans.append(("leaf", ids))
            continue
        res, size, cell, prim = divisions.pop(index)
        own = np.zeros(0, np.int64)
        if keep_at_intermediate:
            spread = np.bincount(prim, minlength=prims.count)[prim] >= keep_min_cells
            own = np.unique(prim[spread])
            cell, prim = cell[~spread], prim[~spread]
        counts = np.bincount(cell, minlength=int(np.prod(res)))
        filled = counts[counts > 0]
        added = len(prim) + len(own) - len(ids)
        if (len(own) == 0 and len(filled) > 1 and filled.min() == len(ids)) or added > budget:
            plans.append(("leaf", ids))  # dividing would only copy the list, or would exceed the storage bound
            continue
        budget -= added
        starts = np.searchsorted(cell, np.arange(len(counts) + 1))
        children = {}
        for c in np.nonzero(counts)[0]:
            ijk = np.array([c % res[0], (c // res[0]) % res[1], c // (res[0] * res[1])])
            c_lo = lo + ijk * size
            queue.append((prim[starts[c]:starts[c + 1]], c_lo, c_lo + size, depth + 1))
            children[int(c)] = pushed
            pushed += 1
        # summed-volume table of the counts, to write each empty region as one empty leaf
        table = np.zeros(tuple(res[::-1] + 1), np.int64)
        table[1:, 1:, 1:] = counts.reshape(res[::-1]).cumsum(0).cumsum(1).cumsum(2)
        plans.append(("grid", lo, size, res, own, table, children))

    def emit(index) -> int:
        if plans[index][0] == "leaf":
            writer.leaf(plans[index][1])
            return 0
        _, lo, size, res, own, t, children = plans[index]
        t = t.tolist()  # Python ints: this recursion visits every cell, and numpy's cost per element
        nx, ny = int(res[0]), int(res[1])  # access was most of what remained of an octree's build

        def region(r0, r1, own_ids) -> int:
            """The cells r0 <= ijk < r1 as a balanced tree of their boundary planes (`own_ids` only at the top)."""
            (x0, y0, z0), (x1, y1, z1) = r0, r1
            count = (t[z1][y1][x1] - t[z0][y1][x1] - t[z1][y0][x1] - t[z1][y1][x0] + t[z0][y0][x1] + t[z0][y1][x0]
                     + t[z1][y0][x0] - t[z0][y0][x0])
            if len(own_ids) == 0 and count == 0:
                writer.leaf([])
                return 0
            extent = (x1 - x0, y1 - y0, z1 - z0)
            if extent == (1, 1, 1):
                return emit(children[x0 + nx * (y0 + ny * z0)])
            axis = extent.index(max(extent))  # the first longest axis, as np.argmax
            mid = (r0[axis] + r1[axis]) // 2
            me = writer.split(AXES[axis], np.float32(lo[axis] + mid * size[axis]), own_ids)
            r1_b, r0_a = list(r1), list(r0)
            r1_b[axis] = r0_a[axis] = mid
            d0 = region(r0, r1_b, ())
            writer.above(me)
            d1 = region(r0_a, r1, ())
            return 1 + max(d0, d1)

        return region([0, 0, 0], [int(r) for r in res], own)

    return writer.finish(emit(0))


def build_octree(prims: PrimitiveRows, *, max_leaf_size: int = 8, max_depth: int = 10,
                 keep_at_intermediate: bool = False, keep_min_cells: int = 4, max_storage: float = 8.0) -> TreeArrays:
    return _adaptive(prims, lambda lo, hi, n, depth: (2, 2, 2), max_leaf_size, max_depth, keep_at_intermediate,
                     keep_min_cells, max_storage)


def build_nested_grid(prims: PrimitiveRows, *, density: float = 2.0, max_leaf_size: int = 16, max_depth: int = 3,
                      max_resolution: int = 64, keep_at_intermediate: bool = False, keep_min_cells: int = 4,
                      max_storage: float = 8.0) -> TreeArrays:
    def resolution(lo, hi, n, depth):
        res = grid_resolution(lo, hi, n, density, max_resolution)
        if res.max() < 2:  # a crowded cell is always divided
            res[np.argmax(hi - lo)] = 2
        return res

    return _adaptive(prims, resolution, max_leaf_size, max_depth, keep_at_intermediate, keep_min_cells, max_storage)


# ------------------------------------------------------------------------------------------------ BSP


def build_bsp(prims: PrimitiveRows, *, max_leaf_size: int = 4, max_depth: int = 48, candidates: int = 16,
              straddle_weight: float = 2.0, max_storage: float = 4.0) -> TreeArrays:
    writer = NodeWriter()
    n = prims.count
    if n == 0:
        return writer.finish(0)
    # each primitive as its kind's balls over the shutter (a triangle: its vertices, radius 0), so
    # the build knows no kind; those without radius (triangles) offer their plane as a split
    verts, radius = prims.volume_points()
    flat = ~np.any(radius > 0, axis=1)
    lo, hi = _scene_box(prims)
    eps = 1e-6 * max(float(np.abs(np.r_[lo, hi]).max()), 1e-30)
    budget = [max_storage * n - n]  # references that splitting may still add

    def side_ranges(ids, normal, offset):
        """Signed distance range of each primitive to the plane(s): (..., len(ids)) min and max."""
        dist = np.einsum("...j,nvj->...nv", normal, verts[ids]) - np.asarray(offset)[..., None, None]
        return (dist - radius[ids]).min(axis=-1), (dist + radius[ids]).max(axis=-1)

    def candidate_planes(ids):
        tris = ids[flat[ids]]
        if len(tris):
            pick = tris[np.linspace(0, len(tris) - 1, min(candidates, len(tris))).astype(np.int64)]
            v = verts[pick, :3]
            normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
            length = np.linalg.norm(normal, axis=1)
            ok = length > 0
            normal = normal[ok] / length[ok, None]
            offset = np.einsum("nj,nj->n", normal, v[ok, 0])
        else:
            normal, offset = np.zeros((0, 3)), np.zeros(0)
        # the median centroid plane across the longest extent: for balls and degenerate triangles
        cent = verts[ids].mean(axis=1)
        axis = int(np.argmax(cent.max(axis=0) - cent.min(axis=0)))
        return np.r_[normal, AXES[axis][None]], np.r_[offset, np.median(cent[:, axis])]

    # decided breadth first (the storage bound then stops the deepest levels, not the last-built part), written depth first
    plans = []  # ("leaf", ids) or ("split", normal, offset, own, below plan, above plan)
    queue = deque([(np.arange(n), 0)])
    pushed = 1
    while queue:
        ids, depth = queue.popleft()
        if len(ids) <= max_leaf_size or depth >= max_depth or budget[0] <= 0:
            plans.append(("leaf", ids))
            continue
        normal, offset = candidate_planes(ids)
        normal32, offset32 = normal.astype(np.float32), offset.astype(np.float32)  # the planes as traced
        d_lo, d_hi = side_ranges(ids, normal32.astype(np.float64), offset32.astype(np.float64))
        coplanar = (d_lo >= -eps) & (d_hi <= eps)  # (a ball is only if its radius is within eps)
        below = (d_lo < eps) & ~coplanar
        above = (d_hi > -eps) & ~coplanar
        n_below, n_above = below.sum(axis=1), above.sum(axis=1)
        straddle = (below & above).sum(axis=1)
        score = np.maximum(n_below, n_above) + straddle_weight * straddle
        score = np.where(np.maximum(n_below, n_above) < len(ids), score, np.inf)  # must make progress
        k = int(np.argmin(score))
        if not np.isfinite(score[k]) or straddle[k] > budget[0]:
            plans.append(("leaf", ids))
            continue
        budget[0] -= straddle[k]
        queue.append((ids[below[k]], depth + 1))
        queue.append((ids[above[k]], depth + 1))
        plans.append(("split", normal32[k], offset32[k], ids[coplanar[k]], pushed, pushed + 1))
        pushed += 2

    def emit(index) -> int:
        plan = plans[index]
        if plan[0] == "leaf":
            writer.leaf(plan[1])
            return 0
        _, normal, offset, own, below, above = plan
        me = writer.split(normal, offset, own)
        d0 = emit(below)
        writer.above(me)
        d1 = emit(above)
        return 1 + max(d0, d1)

    return writer.finish(emit(0))
