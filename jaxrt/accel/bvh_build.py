"""Host-side BVH construction (numpy only; no jax here).

Output layout (after Aila & Laine): each inner node stores the boxes of *both* children, so one
gathered row decides which children a ray enters. Child codes: ``c >= 0`` is an inner node,
``c < 0`` is leaf ``~c``. Leaves are ``(first, count)`` ranges of the reordered primitive rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrt.geometry.bounds import group_bounds

SPLIT_METHODS = ("sah", "midpoint", "median")
EMPTY_BOX = np.array([np.inf, np.inf, np.inf, -np.inf, -np.inf, -np.inf])


@dataclass(frozen=True)
class BVHArrays:
    node_boxes: np.ndarray  # (n_inner, 12) float32: left lo, left hi, right lo, right hi
    node_children: np.ndarray  # (n_inner, 2) int32 child codes
    leaves: np.ndarray  # (n_leaves, 2) int32 (first, count)
    order: np.ndarray  # (n_prims,) int32 global primitive id at each reordered position
    depth: int  # levels of inner nodes on the longest root-to-leaf path
    max_leaf_size: int


def _sah_split(lo, hi, cent, bins: int):
    """Best binned-SAH split over the three axes: (axis, boundary position, cost) or None."""
    c_lo, c_hi = cent.min(axis=0), cent.max(axis=0)
    extent = c_hi - c_lo
    best = None
    for axis in range(3):
        if extent[axis] <= 0:
            continue
        b = np.minimum(((cent[:, axis] - c_lo[axis]) / extent[axis] * bins).astype(np.int64), bins - 1)
        counts = np.bincount(b, minlength=bins)
        blo = np.full((bins, 3), np.inf)
        bhi = np.full((bins, 3), -np.inf)
        np.minimum.at(blo, b, lo)
        np.maximum.at(bhi, b, hi)
        # prefix (left) and suffix (right) sweeps of counts and box areas
        l_lo = np.minimum.accumulate(blo, axis=0)[:-1]
        l_hi = np.maximum.accumulate(bhi, axis=0)[:-1]
        r_lo = np.minimum.accumulate(blo[::-1], axis=0)[::-1][1:]
        r_hi = np.maximum.accumulate(bhi[::-1], axis=0)[::-1][1:]
        l_n = np.cumsum(counts)[:-1]
        r_n = len(cent) - l_n

        def area(a, b_):
            d = np.maximum(b_ - a, 0)
            return d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0]

        with np.errstate(invalid="ignore"):
            cost = np.where(l_n > 0, l_n * area(l_lo, l_hi), 0) + np.where(r_n > 0, r_n * area(r_lo, r_hi), 0)
        cost = np.where((l_n > 0) & (r_n > 0), cost, np.inf)
        k = int(np.argmin(cost))
        if np.isfinite(cost[k]) and (best is None or cost[k] < best[2]):
            best = (axis, c_lo[axis] + extent[axis] * (k + 1) / bins, cost[k])
    return best


def _partition(idx, lo, hi, cent, method: str, bins: int):
    """Split index array `idx` into two non-empty parts."""
    c = cent[idx]
    extent = c.max(axis=0) - c.min(axis=0)
    axis = int(np.argmax(extent))
    mask = None
    if method == "sah":
        split = _sah_split(lo[idx], hi[idx], c, bins)
        if split is not None:
            mask = c[:, split[0]] < split[1]
    elif method == "midpoint":
        mid = 0.5 * (c[:, axis].min() + c[:, axis].max())
        mask = c[:, axis] < mid
    if mask is None or mask.all() or not mask.any():
        # median (also the fallback when centroids coincide or a plane separates nothing)
        order = np.argsort(c[:, axis], kind="stable")
        half = len(idx) // 2
        return idx[order[:half]], idx[order[half:]]
    return idx[mask], idx[~mask]


def build_bvh(lo: np.ndarray, hi: np.ndarray, *, max_leaf_size: int = 4, method: str = "sah", bins: int = 16) -> BVHArrays:
    """Build a binary BVH over primitive boxes `lo, hi` (N, 3), depth first, iteratively.

    Nodes are split until a leaf holds at most `max_leaf_size` primitives, so the leaf capacity is
    a static bound the traversal can unroll.
    """
    if method not in SPLIT_METHODS:
        raise ValueError(f"BVH split method must be one of {SPLIT_METHODS}, got {method!r}")
    if max_leaf_size < 1:
        raise ValueError(f"BVH max_leaf_size must be >= 1, got {max_leaf_size}")
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    n = len(lo)
    cent = 0.5 * (lo + hi)
    boxes: list[np.ndarray] = []
    children: list[list[int]] = []
    leaves: list[tuple[int, int]] = []
    order: list[np.ndarray] = []
    n_ordered = 0

    def box_of(idx):
        return np.concatenate(group_bounds(lo[idx], hi[idx]))

    # The root is always an inner node (a small or empty scene gets empty leaves beside it) so
    # the traversal has a single entry point.
    boxes.append(np.concatenate([EMPTY_BOX, EMPTY_BOX]))
    children.append([0, 0])
    max_depth = 1
    all_idx = np.arange(n)
    if n <= max_leaf_size:
        root_parts = (all_idx, all_idx[:0])
    else:
        root_parts = _partition(all_idx, lo, hi, cent, method, bins)
    stack = [(0, 1, root_parts[1], 2), (0, 0, root_parts[0], 2)]
    while stack:
        parent, slot, idx, depth = stack.pop()
        boxes[parent][slot * 6 : slot * 6 + 6] = box_of(idx)
        if len(idx) <= max_leaf_size:
            leaves.append((n_ordered, len(idx)))
            order.append(idx)
            n_ordered += len(idx)
            children[parent][slot] = ~(len(leaves) - 1)
            continue
        node = len(boxes)
        boxes.append(np.concatenate([EMPTY_BOX, EMPTY_BOX]))
        children.append([0, 0])
        children[parent][slot] = node
        max_depth = max(max_depth, depth)
        left, right = _partition(idx, lo, hi, cent, method, bins)
        stack.append((node, 1, right, depth + 1))
        stack.append((node, 0, left, depth + 1))
    return BVHArrays(
        node_boxes=np.asarray(boxes, np.float32),
        node_children=np.asarray(children, np.int32),
        leaves=np.asarray(leaves, np.int32).reshape(-1, 2),
        order=(np.concatenate(order) if order else np.zeros(0, np.int64)).astype(np.int32),
        depth=max_depth,
        max_leaf_size=max_leaf_size,
    )
