"""Host-side BVH construction (numpy only; no jax here).

The build is level-synchronous: all nodes of one tree level are split at once with array
operations, so the Python overhead grows with the depth of the tree, not with its size (1M
triangles build in seconds). Split methods:

* ``sah``: binned surface area heuristic (16 bins over the centroid extent of each node's
  longest axis); cost ``n_left * area_left + n_right * area_right``.
* ``midpoint``: the spatial middle of the centroid extent along the longest axis.
* ``median``: the median centroid along the longest axis (balanced tree).

A node is split until it holds at most `max_leaf_size` primitives, so the leaf capacity is a
static bound the traversal unrolls. Where a method finds no split that separates anything
(coincident centroids), the node's primitives are halved in their current order.

Two flat layouts are made from the tree:

* `octant_layout`: for each of the 8 ray-direction octants, the nodes in depth-first order with
  the child on the ray's near side (by the sign of the direction along the node's split axis)
  first, and a skip link per node: the next node once its subtree is done or missed. Traversal
  then needs no stack (Hapala et al. 2011 style). One packed float32 row per node.
* `two_child_layout`: each inner node stores both children's boxes (Aila & Laine 2009), for
  the stack-based traversal kept as a reference and for the formulation study.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


SPLIT_METHODS = ("sah", "midpoint", "median")
# "hierarchy" (a tree that follows the scene's groups) is built by `build_bvh_from_hierarchy`.
SAH_BINS = 16
LEAF_COUNT_BITS = 3  # leaf info = first << 3 | count: up to 7 primitives per leaf
MAX_LEAF_SIZE = (1 << LEAF_COUNT_BITS) - 1


@dataclass(frozen=True)
class BVHTree:
    """A binary BVH as arrays over nodes; node 0 is the root."""

    lo: np.ndarray  # (n_nodes, 3) float32 box
    hi: np.ndarray
    left: np.ndarray  # (n_nodes,) child ids, -1 for leaves
    right: np.ndarray
    axis: np.ndarray  # split axis of inner nodes (left holds the lower coordinates)
    first: np.ndarray  # leaves: first primitive (into `order`); inner: 0
    count: np.ndarray  # leaves: number of primitives; inner: 0
    level: np.ndarray  # depth of each node, root 0
    order: np.ndarray  # (n_prims,) primitive id at each leaf position
    max_leaf_size: int

    @property
    def n_nodes(self) -> int:
        return len(self.left)

    @property
    def depth(self) -> int:
        return int(self.level.max()) + 1


def build_bvh(lo: np.ndarray, hi: np.ndarray, *, max_leaf_size: int = 2, method: str = "sah") -> BVHTree:
    """Build over primitive boxes `lo, hi` (N, 3). Boxes should already be rounded outward to float32."""
    if method not in SPLIT_METHODS:
        raise ValueError(f"BVH split method must be one of {SPLIT_METHODS}, got {method!r}")
    if not 1 <= max_leaf_size <= MAX_LEAF_SIZE:
        raise ValueError(f"BVH max_leaf_size must be in 1..{MAX_LEAF_SIZE}, got {max_leaf_size}")
    lo = np.asarray(lo, np.float32)
    hi = np.asarray(hi, np.float32)
    n = len(lo)
    cent = (0.5 * (lo.astype(np.float64) + hi.astype(np.float64))).astype(np.float32)  # float32 halves the traffic
    order = np.arange(n, dtype=np.int64)

    # per node (grown level by level)
    n_lo, n_hi, left, right, axis, first, count, level = [], [], [], [], [], [], [], []

    def add_nodes(starts, ends, lvl, known=None):
        """Create nodes for the ranges [starts, ends) of `order`; returns their ids. `known` =
        (mask, lo, hi): boxes the split already has (SAH bins), exact, so not reduced again."""
        base = sum(len(x) for x in left)
        k = len(starts)
        box_lo = np.full((k, 3), np.inf, np.float32)
        box_hi = np.full((k, 3), -np.inf, np.float32)
        nonempty = ends > starts
        if known is not None:
            box_lo[known[0]], box_hi[known[0]] = known[1][known[0]], known[2][known[0]]
            nonempty &= ~known[0]
        if nonempty.any():
            pos, offsets = _range_positions(starts[nonempty], ends[nonempty])
            prims = order[pos]
            box_lo[nonempty] = np.minimum.reduceat(lo[prims], offsets, axis=0)
            box_hi[nonempty] = np.maximum.reduceat(hi[prims], offsets, axis=0)
        n_lo.append(box_lo)
        n_hi.append(box_hi)
        left.append(np.full(k, -1, np.int64))
        right.append(np.full(k, -1, np.int64))
        axis.append(np.zeros(k, np.int64))
        first.append(starts.astype(np.int64))
        count.append((ends - starts).astype(np.int64))
        level.append(np.full(k, lvl, np.int64))
        return base + np.arange(k)

    ids = add_nodes(np.array([0]), np.array([n]), 0)
    starts, ends = np.array([0]), np.array([n])
    lvl = 0
    while True:
        split = (ends - starts) > max_leaf_size
        if not split.any():
            break
        ids, starts, ends = ids[split], starts[split], ends[split]
        mids, axes, boxes = _split_level(order, cent, lo, hi, starts, ends, method)
        lvl += 1
        known_left, known_right = boxes if boxes is not None else (None, None)
        left_ids = add_nodes(starts, mids, lvl, known_left)
        right_ids = add_nodes(mids, ends, lvl, known_right)
        # patch parents (they were created at an earlier level)
        for arr, vals in ((left, left_ids), (right, right_ids), (axis, axes)):
            _assign(arr, ids, vals)
        for arr in (first, count):
            _assign(arr, ids, np.zeros(len(ids), np.int64))
        ids = np.concatenate([left_ids, right_ids])
        starts = np.concatenate([starts, mids])
        ends = np.concatenate([mids, ends])

    cat = lambda xs: np.concatenate(xs)
    return BVHTree(cat(n_lo), cat(n_hi), cat(left), cat(right), cat(axis), cat(first), cat(count), cat(level),
                   order.astype(np.int32), max_leaf_size)


def _assign(chunks: list, ids: np.ndarray, values: np.ndarray) -> None:
    """chunks is a list of arrays forming one logical array; set logical[ids] = values."""
    offsets = np.cumsum([0] + [len(c) for c in chunks])
    for c, (a, b) in zip(chunks, zip(offsets[:-1], offsets[1:])):
        m = (ids >= a) & (ids < b)
        if m.any():
            c[ids[m] - a] = values[m]


def _range_positions(starts, ends):
    """All positions of the ranges [starts[i], ends[i]) concatenated, and each range's offset in that list."""
    sizes = ends - starts
    offsets = np.cumsum(np.r_[0, sizes[:-1]]).astype(np.int64)
    return np.repeat(starts - offsets, sizes) + np.arange(sizes.sum()), offsets


def _split_level(order, cent, lo, hi, starts, ends, method):
    """Split every range [starts, ends) of `order` in two; reorders `order` in place.

    Returns (mid positions, split axes, child boxes or None): for SAH, ((mask, lo, hi) of the left
    children, the same of the right) where the mask marks the nodes its bins split, whose children's
    boxes the bins already give."""
    k = len(starts)
    sizes = ends - starts
    # each active position, and the node (0..k-1) it belongs to
    pos, offsets = _range_positions(starts, ends)
    node_of = np.repeat(np.arange(k), sizes)
    prims = order[pos]
    c = cent[prims]
    c_lo = np.minimum.reduceat(c, offsets, axis=0)
    c_hi = np.maximum.reduceat(c, offsets, axis=0)
    extent = c_hi - c_lo
    axes = np.argmax(extent, axis=1)
    ca = c[np.arange(len(c)), axes[node_of]]
    lo_a = c_lo[np.arange(k), axes]
    ext_a = extent[np.arange(k), axes]
    degenerate = ext_a <= 0
    if method == "median":
        right_side = None
    elif method == "midpoint":
        right_side = ca >= (lo_a + 0.5 * ext_a)[node_of]
    else:
        right_side, sah_boxes = _sah_sides(prims, node_of, ca, lo_a, ext_a, lo, hi, k)
    if right_side is not None:
        n_right = np.bincount(node_of, weights=right_side, minlength=k).astype(np.int64)
        no_split = degenerate | (n_right == 0) | (n_right == sizes)
    else:
        no_split = np.ones(k, bool)
    if right_side is None:
        right_side = np.zeros(len(c), bool)
    if no_split.any():
        # nodes without a separating split: median along the axis (halving, for coincident
        # centroids); sort key = node, then the position along the axis scaled into [0, 1)
        along = np.where(ext_a[node_of] > 0, (ca - lo_a[node_of]) / np.where(ext_a > 0, ext_a, 1.0)[node_of], 0.0)
        by_rank = np.argsort(node_of * 2.0 + 0.999 * along, kind="stable")
        rank = np.empty(len(c), np.int64)
        rank[by_rank] = np.arange(len(c))
        local_rank = rank - np.repeat(offsets, sizes)
        half = sizes // 2
        median_right = local_rank >= half[node_of]
        right_side = np.where(no_split[node_of], median_right, right_side)
    # stable partition inside each node, left part first, in O(n) (an argsort per level cost more)
    r = right_side.astype(np.int64)
    n_left = sizes - np.bincount(node_of, weights=r, minlength=k).astype(np.int64)
    rights_before = np.cumsum(r) - r
    rights_in_node = rights_before - rights_before[offsets][node_of]
    local = np.arange(len(c)) - offsets[node_of]
    dest = offsets[node_of] + np.where(right_side, n_left[node_of] + rights_in_node, local - rights_in_node)
    moved = np.empty_like(prims)
    moved[dest] = prims
    order[pos] = moved
    boxes = None
    if method == "sah":
        left_lo, left_hi, right_lo, right_hi = sah_boxes
        boxes = ((~no_split, left_lo, left_hi), (~no_split, right_lo, right_hi))
    return starts + n_left, axes, boxes


def _sah_sides(prims, node_of, ca, lo_a, ext_a, lo, hi, k):
    bins = SAH_BINS
    safe = np.where(ext_a > 0, ext_a, 1.0)
    b = np.clip(((ca - lo_a[node_of]) / safe[node_of] * bins).astype(np.int64), 0, bins - 1)
    key = node_of * bins + b
    counts = np.bincount(key, minlength=k * bins).reshape(k, bins)
    # bin bounds as (lo, -hi) rows; one 1-D ufunc.at per coordinate (4x faster than one 2-D call)
    box = np.full((6, k * bins), np.inf, np.float32)
    for j in range(3):
        np.minimum.at(box[j], key, lo[prims, j])
        np.minimum.at(box[3 + j], key, -hi[prims, j])
    box = box.reshape(6, k, bins)
    pre = np.minimum.accumulate(box, axis=2)[..., :-1]
    suf = np.minimum.accumulate(box[..., ::-1], axis=2)[..., ::-1][..., 1:]

    def half_area(bx):  # float32 is enough to rank splits; an empty side is (inf, inf) -> 0
        d = np.maximum(-bx[3:] - bx[:3], 0)
        return d[0] * d[1] + d[1] * d[2] + d[2] * d[0]

    n_left = np.cumsum(counts, axis=1)[:, :-1]
    n_right = counts.sum(axis=1, keepdims=True) - n_left
    cost = n_left * half_area(pre) + n_right * half_area(suf)
    cost = np.where((n_left > 0) & (n_right > 0), cost, np.inf)
    best = np.argmin(cost, axis=1)
    nodes = np.arange(k)
    left_box, right_box = pre[:, nodes, best].T, suf[:, nodes, best].T
    return b > best[node_of], (left_box[:, :3], -left_box[:, 3:], right_box[:, :3], -right_box[:, 3:])


def _merge(trees: list) -> BVHTree:
    """A new root over `trees` (each over its own primitives), split pairwise at the median of the
    subtrees' box centers along the longest axis: a balanced binary tree of the scene's groups."""
    if len(trees) == 1:
        return trees[0]
    centers = np.array([0.5 * (t.lo[0].astype(np.float64) + t.hi[0]) for t in trees])
    axis = int(np.argmax(centers.max(axis=0) - centers.min(axis=0)))
    order = np.argsort(centers[:, axis], kind="stable")
    half = len(trees) // 2
    left = _merge([trees[k] for k in order[:half]])
    right = _merge([trees[k] for k in order[half:]])
    nl = left.n_nodes
    shift = lambda a, by: np.where(a >= 0, a + by, a)
    cat = lambda *xs: np.concatenate(xs)
    n_left_prims = len(left.order)
    return BVHTree(
        lo=cat(np.minimum(left.lo[:1], right.lo[:1]), left.lo, right.lo),
        hi=cat(np.maximum(left.hi[:1], right.hi[:1]), left.hi, right.hi),
        left=cat([1], shift(left.left, 1), shift(right.left, 1 + nl)),
        right=cat([1 + nl], shift(left.right, 1), shift(right.right, 1 + nl)),
        axis=cat([axis], left.axis, right.axis),
        first=cat([0], left.first, np.where(right.left < 0, right.first + n_left_prims, 0)),
        count=cat([0], left.count, right.count),
        level=cat([0], left.level + 1, right.level + 1),
        order=cat(left.order, right.order),
        max_leaf_size=max(left.max_leaf_size, right.max_leaf_size),
    )


def build_bvh_from_hierarchy(lo: np.ndarray, hi: np.ndarray, hierarchy, *, max_leaf_size: int = 2, method: str = "sah") -> BVHTree:
    """A BVH whose top follows the modeling hierarchy: each scene shape (a mesh instance, a quad, a
    sphere) gets its own subtree (built by `method`), and each group joins its children's subtrees.

    `hierarchy` is a nested structure: an array of primitive ids (a shape) or a list of children
    (a group). Primitives missing from it are added as one more child of the root.
    """
    lo = np.asarray(lo, np.float32)
    hi = np.asarray(hi, np.float32)
    seen = np.zeros(len(lo), bool)

    def build(node):
        if isinstance(node, np.ndarray):
            ids = node.astype(np.int64)
            if len(ids) == 0:
                return None
            seen[ids] = True
            t = build_bvh(lo[ids], hi[ids], max_leaf_size=max_leaf_size, method=method)
            return BVHTree(t.lo, t.hi, t.left, t.right, t.axis, t.first, t.count, t.level, ids[t.order].astype(np.int32),
                           t.max_leaf_size)
        trees = [t for t in (build(c) for c in node) if t is not None]
        return _merge(trees) if trees else None

    tree = build(list(hierarchy))
    rest = np.nonzero(~seen)[0]
    if len(rest):
        tree = build([rest]) if tree is None else _merge([tree, build(rest)])
    return tree if tree is not None else build_bvh(lo, hi, max_leaf_size=max_leaf_size, method=method)


def make_tree(lo, hi, *, method: str, max_leaf_size: int, hierarchy=None) -> BVHTree:
    """Dispatch on the split method; "hierarchy" follows the scene's groups (SAH inside shapes)."""
    if method == "hierarchy":
        return build_bvh_from_hierarchy(lo, hi, hierarchy if hierarchy is not None else [], max_leaf_size=max_leaf_size)
    return build_bvh(lo, hi, max_leaf_size=max_leaf_size, method=method)


# ------------------------------------------------------------------------------------------ layouts


def _subtree_sizes(tree: BVHTree) -> np.ndarray:
    size = np.ones(tree.n_nodes, np.int64)
    for lvl in range(tree.depth - 1, -1, -1):
        inner = np.nonzero((tree.level == lvl) & (tree.left >= 0))[0]
        size[inner] = 1 + size[tree.left[inner]] + size[tree.right[inner]]
    return size


def octant_layout(tree: BVHTree) -> np.ndarray:
    """Rows `(8 * n_nodes, 8)` float32: octant o's nodes at rows o*n .. o*n+n-1 in near-first
    depth-first order. Columns: box lo (3), box hi (3), skip link and leaf info as int32 bits.

    Octant bit a is set when the ray's direction component along axis a is negative; then the
    right (higher) child of a node split on axis a comes first.
    """
    n = tree.n_nodes
    size = _subtree_sizes(tree)
    rows = np.zeros((8, n, 8), np.float32)
    inner = tree.left >= 0
    node_rows = np.zeros((n, 8), np.float32)
    node_rows[:, 0:3] = tree.lo
    node_rows[:, 3:6] = tree.hi
    # inner nodes: -1; leaves: first << 3 | count (count 0 only for the root of an empty scene)
    node_rows[:, 7] = np.where(inner, -1, (tree.first << LEAF_COUNT_BITS) | tree.count).astype(np.int32).view(np.float32)
    inner_level = np.where(inner, tree.level, tree.depth)  # leaves sort last
    by_level = np.argsort(inner_level, kind="stable")
    level_ends = np.searchsorted(inner_level[by_level], np.arange(tree.depth - 1), side="right")
    inner_levels = [by_level[a:b] for a, b in zip(np.r_[0, level_ends[:-1]], level_ends)]  # inner nodes per level
    for o in range(8):
        pos = np.zeros(n, np.int64)
        for nodes in inner_levels:
            neg = (o >> tree.axis[nodes]) & 1
            near = np.where(neg == 1, tree.right[nodes], tree.left[nodes])
            far = np.where(neg == 1, tree.left[nodes], tree.right[nodes])
            pos[near] = pos[nodes] + 1
            pos[far] = pos[nodes] + 1 + size[near]
        node_rows[:, 6] = (pos + size).astype(np.int32).view(np.float32)  # skip; == n at the end: the sentinel
        rows[o][pos] = node_rows
    return rows.reshape(8 * n, 8)


def two_child_layout(tree: BVHTree):
    """(boxes (n_inner, 12), child codes (n_inner, 2), leaves (n_leaves, 2)) with codes c >= 0 an
    inner node and c < 0 leaf ~c. A root that is a leaf gets an inner parent with an empty sibling."""
    empty = np.array([np.inf] * 3 + [-np.inf] * 3, np.float32)
    inner_ids = np.nonzero(tree.left >= 0)[0]
    leaf_ids = np.nonzero(tree.left < 0)[0]
    code = np.zeros(tree.n_nodes, np.int64)
    code[inner_ids] = np.arange(len(inner_ids))
    code[leaf_ids] = ~np.arange(len(leaf_ids))
    leaves = np.stack([tree.first[leaf_ids], tree.count[leaf_ids]], axis=1).astype(np.int32)
    box = lambda ids: np.concatenate([tree.lo[ids], tree.hi[ids]], axis=1)
    if len(inner_ids) == 0:  # the root is a leaf
        boxes = np.concatenate([box([0]), empty[None]], axis=1)
        leaves = np.concatenate([leaves, np.array([[0, 0]], np.int32)])
        return boxes.astype(np.float32), np.array([[~0, ~1]], np.int32), leaves
    boxes = np.concatenate([box(tree.left[inner_ids]), box(tree.right[inner_ids])], axis=1)
    children = np.stack([code[tree.left[inner_ids]], code[tree.right[inner_ids]]], axis=1)
    return boxes.astype(np.float32), children.astype(np.int32), leaves
