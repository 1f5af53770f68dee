"""k-d tree, octree, nested grids and BSP return exactly the brute-force answer (same primitive,
same t) on the cases the BVH and the uniform grid are held to (the real-mesh case is in
test_accel.py, parametrized over every structure); and their builds keep their promises."""

import jax
import numpy as np
import pytest

from jaxrt.accel import build_accel, pack_primitives, pack_shapes
from jaxrt.accel.spatial_build import build_bsp, build_kdtree, build_octree

from accel_oracle import any_hits, assert_same, closest, counted, geometric_line, moving_soup, random_rays, soup, static_at

SPATIAL = [("kdtree", {}), ("kdtree", dict(intersection_cost=20.0, empty_bonus=0.0, max_leaf_size=4)),
           ("octree", {}), ("octree", dict(keep_at_intermediate=True, keep_min_cells=2, max_leaf_size=2)),
           ("nested_grid", {}), ("nested_grid", dict(keep_at_intermediate=True, density=1.0)), ("bsp", {})]
SPATIAL_IDS = [f"{n}-{'-'.join(str(v) for v in p.values())}" for n, p in SPATIAL]
DEFAULTS = ["kdtree", "octree", "nested_grid", "bsp"]


_per_ray = jax.jit(lambda a, o, d: jax.vmap(lambda oo, dd: a.closest_hit(oo, dd, np.inf))(o, d))


@pytest.mark.parametrize("name,params", SPATIAL, ids=SPATIAL_IDS)
def test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters(rng, name, params):
    prims = soup(rng)
    brute = build_accel("brute", prims, chunk=128)
    accel = build_accel(name, prims, lanes=64, **params)
    o, d = random_rays(rng, 3000, -1.5, 1.5)
    ref = closest(brute, o, d, cross_check=False)
    assert 0.2 < (ref.prim >= 0).mean() < 0.99
    hit, c = counted(accel, o, d)
    assert_same(ref, hit)
    if not params:  # the per-ray loop (what renders vmap) against the work queue, for each structure's defaults
        single = jax.tree.map(np.asarray, _per_ray(accel, o, d))
        np.testing.assert_array_equal(single.prim, hit.prim)
        np.testing.assert_allclose(single.t, hit.t, rtol=1e-6)  # two programs may contract FMAs differently
    t_max = rng.uniform(0.05, 2.0, len(o)).astype(np.float32)
    np.testing.assert_array_equal(any_hits(accel, o, d, t_max, cross_check=False),
                                  any_hits(brute, o, d, t_max, cross_check=False))
    # the cost-model counters: a hit needs a test; a trip is a primitive test, a plane crossed or a
    # leaf finished; far fewer tests than brute force's
    assert (c.prim_tests[hit.prim >= 0] >= 1).all()
    assert (c.prim_tests + c.box_tests <= c.steps).all()
    if not params.get("keep_at_intermediate"):  # kept, this soup's large triangles stay near the root (by design)
        assert c.prim_tests.mean() < 0.2 * prims.count


def test_hard_cases_axis_parallel_rays_on_planes_empty_single_and_clumped_scenes(rng):
    """Rays exactly in the planes of vertices and edges (which the k-d and grid builds split on);
    an empty scene, a single sphere, a single triangle; a dense clump in a large sparse box, with
    ray origins inside it."""
    g = np.arange(4.0)
    tris = []
    for x in g[:-1]:
        for y in g[:-1]:
            tris.append([[x, y, 0], [x + 1, y, 0], [x, y + 1, 0]])
            tris.append([[x, 0, y], [x + 1, 0, y], [x, 1, y + 1]])
    planar = pack_primitives(np.asarray(tris), np.zeros((0, 4)))
    o, d = [], []
    for a in np.arange(0.0, 3.01, 0.5):
        for b in np.arange(0.0, 3.01, 0.5):
            o += [[a, b, 2.0], [a, -1.0, b], [-1.0, a, b]]
            d += [[0, 0, -1], [0, 1, 0], [1, 0, 0]]
    o, d = np.asarray(o, np.float32), np.asarray(d, np.float32)
    clump = rng.uniform(-0.05, 0.05, (600, 1, 3)) + 0.02 * rng.normal(size=(600, 3, 3))
    far = np.array([[[-10, -10, -10], [-9.9, -10, -10], [-10, -9.9, -10]], [[10, 10, 10], [9.9, 10, 10], [10, 9.9, 10]]])
    clumped = pack_primitives(np.concatenate([clump, far]), np.array([[3.0, 3.0, 3.0, 0.5]]))
    oc, dc = random_rays(rng, 1500, -0.1, 0.1)
    small_o, small_d = random_rays(rng, 200, -1, 1)
    cases = [(planar, o, d, 1.0, True), (clumped, oc, dc, 0.005, False)]  # any-hit on the planar case (a compile more)
    cases += [(pack_primitives(t, s), small_o, small_d, 0.005, False) for t, s in (
        (np.zeros((0, 3, 3)), np.zeros((0, 4))), (np.zeros((0, 3, 3)), np.array([[0.0, 0.0, 0.0, 0.5]])),
        (np.array([[[-1, -1, 0], [1, -1, 0], [0, 1, 0]]]), np.zeros((0, 4))))]
    for prims, o, d, ties, with_any_hit in cases:
        ref = closest(build_accel("brute", prims), o, d, cross_check=False)
        for name in DEFAULTS:
            accel = build_accel(name, prims)
            assert_same(ref, closest(accel, o, d, cross_check=False), prims, o, d, ties)
            if not with_any_hit:
                continue
            t_max = np.full(len(o), 2.5, np.float32)
            expect = ref.prim >= 0
            expect &= ref.t < 2.5
            np.testing.assert_array_equal(any_hits(accel, o, d, t_max, cross_check=False), expect)


@pytest.mark.parametrize("name", DEFAULTS)
def test_moving_primitives_match_brute_force_on_the_scene_at_that_time(rng, name):
    prims = pack_shapes(*moving_soup(rng))
    accel = build_accel(name, prims)
    o, d = random_rays(rng, 2048, -1.5, 1.5)
    for tau in (0.0, 0.37, 1.0):
        static = build_accel("brute", static_at(prims, tau), chunk=128)
        assert_same(closest(static, o, d, cross_check=False), closest(accel, o, d, np.inf, tau, cross_check=False))
        t_max = rng.uniform(0.05, 2.0, len(o)).astype(np.float32)
        np.testing.assert_array_equal(any_hits(accel, o, d, t_max, tau, cross_check=False),
                                      any_hits(static, o, d, t_max, cross_check=False))


def test_deep_trees_never_overflow_their_stack(rng):
    """Primitives on a line with geometric spacing make the deepest trees these builds produce."""
    prims = geometric_line()
    o = np.tile(np.array([[-1.0, 0.3, 0.3]], np.float32), (64, 1))
    o[:, 1:] += rng.uniform(-0.2, 0.2, (64, 2)).astype(np.float32)
    d = np.tile(np.array([[1.0, 0.0, 0.0]], np.float32), (64, 1))
    d[32:] *= -1  # and from the far end, through the whole line
    o[32:, 0] = prims.hi[:, 0].max() + 1
    ref = closest(build_accel("brute", prims), o, d, cross_check=False)
    for name, params in (("kdtree", dict(max_leaf_size=1)), ("octree", dict(max_leaf_size=1, max_depth=14)),
                         ("bsp", dict(max_leaf_size=1))):
        accel = build_accel(name, prims, **params)
        assert accel.stack_size > (10 if name != "bsp" else 5)  # the BSP's triangle planes split the line evenly
        assert_same(ref, closest(accel, o, d, cross_check=False))


def _leaves(tree):
    """(own-list start, count, is leaf) per node of a built tree."""
    bits = tree.nodes[:, 4:7].view(np.int32)
    return bits[:, 1], bits[:, 2], bits[:, 0] < 0


def _region_boxes(tree, lo, hi):
    """Axis-aligned region of every node of an axis-aligned tree (k-d, octree), from the root box down."""
    boxes = [None] * len(tree.nodes)
    boxes[0] = (np.asarray(lo, np.float64), np.asarray(hi, np.float64))
    for i, row in enumerate(tree.nodes):
        far = row[4:5].view(np.int32)[0]
        if far < 0:
            continue
        axis = int(np.argmax(np.abs(row[:3])))
        b_lo, b_hi = boxes[i]
        below_hi, above_lo = b_hi.copy(), b_lo.copy()
        below_hi[axis] = above_lo[axis] = row[3]
        boxes[i + 1], boxes[far] = (b_lo, below_hi), (above_lo, b_hi)
    return boxes


def test_overlaps_of_many_nodes_at_once_are_each_nodes_own(rng):
    """`overlaps_by_node` (the adaptive builds' one `cell_overlaps` call per level: per-entry grids
    and node labels) gives every node exactly the (cell, primitive) pairs of its own call: random
    node boxes and grids over a soup with moving primitives and disks. A pair of another node's
    grid, or the cell index of another node's resolution, fails it."""
    from jaxrt.accel.grid_build import cell_overlaps
    from jaxrt.accel.spatial_build import overlaps_by_node

    start, end = moving_soup(rng, 200, 20, 20)
    prims = pack_shapes(start, end)
    plo, phi = prims.lo.astype(np.float64), prims.hi.astype(np.float64)
    nodes = {}
    for k in range(12):
        lo = rng.uniform(-1.2, 0.2, 3)
        hi = lo + rng.uniform(0.3, 1.5, 3)
        ids = np.nonzero(np.all((plo <= hi) & (phi >= lo), axis=1))[0]
        nodes[3 * k + 1] = (ids, lo, (hi - lo) / (res := rng.integers(1, 5, 3)), res)
    found = overlaps_by_node(prims, nodes)
    assert sum(len(cell) for cell, _ in found.values()) > 500
    for label, (ids, lo, size, res) in nodes.items():
        own_cell, own_prim = cell_overlaps(prims.rows, prims.first_ids, ids, plo[ids], phi[ids], lo, size, res)
        np.testing.assert_array_equal(found[label][0], own_cell)
        np.testing.assert_array_equal(found[label][1], own_prim)


def test_kdtree_splits_are_each_nodes_cheapest_plane_and_partition_it(rng):
    """The k-d build decides a depth's nodes together (segmented counts over all of them); here each
    node is checked on its own, walking the tree from the root: its primitives (followed down by
    the partition rule: below if lo < s, above if hi > s, both if lying in the plane), a leaf's
    list exactly them in order, and a split's plane the first cheapest of the SAH cost recomputed
    per candidate plane with plain comparisons. Fails on a count off by one at equal bounds (the
    grid-aligned soup has many) or on another node's primitives counted in."""
    tri = np.floor(rng.uniform(-4, 4, (150, 1, 3))) + np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    for prims in (soup(rng, 120, 10, 10), pack_primitives(tri.astype(np.float32), np.zeros((0, 4)))):
        tree = build_kdtree(prims, max_leaf_size=2)
        plo, phi = prims.lo.astype(np.float64), prims.hi.astype(np.float64)
        first, count, leaf = _leaves(tree)
        splits = 0
        todo = [(0, np.arange(prims.count), plo.min(axis=0), phi.max(axis=0))]
        while todo:
            i, ids, lo, hi = todo.pop()
            if leaf[i]:
                np.testing.assert_array_equal(tree.refs[first[i]:first[i] + count[i]], ids)
                continue
            axis, s = int(np.argmax(tree.nodes[i, :3])), float(tree.nodes[i, 3])
            ext = hi - lo
            total = ext[0] * ext[1] + ext[1] * ext[2] + ext[2] * ext[0]
            a_lo, a_hi = np.clip(plo[ids], lo, hi), np.clip(phi[ids], lo, hi)
            cand = np.concatenate([a_lo, a_hi])  # (candidate, axis) rows, the order the build breaks ties in
            below = (a_lo[None] < cand[:, None]).sum(axis=1)  # per node, by plain comparison
            above = (a_hi[None] > cand[:, None]).sum(axis=1)
            a, b = (np.arange(3) + 1) % 3, (np.arange(3) + 2) % 3
            sa_b = ext[a] * ext[b] + (cand - lo) * (ext[a] + ext[b])
            sa_a = ext[a] * ext[b] + (hi - cand) * (ext[a] + ext[b])
            bonus = np.where((below == 0) | (above == 0), 0.5, 0.0)
            cost = np.where((cand > lo) & (cand < hi), 1.0 + 80.0 * (1 - bonus) * (sa_b * below + sa_a * above) / total, np.inf)
            k, best_axis = np.unravel_index(np.argmin(cost), cost.shape)  # the first of the least
            assert np.isfinite(cost[k, best_axis]) and (best_axis, cand[k, best_axis]) == (axis, s), (i, axis, s)
            splits += 1
            flat = (plo[ids, axis] == s) & (phi[ids, axis] == s)
            hi_b, lo_a = hi.copy(), lo.copy()
            hi_b[axis] = lo_a[axis] = s
            far = tree.nodes[i, 4:5].view(np.int32)[0]
            todo += [(i + 1, ids[(plo[ids, axis] < s) | flat], lo, hi_b), (far, ids[(phi[ids, axis] > s) | flat], lo_a, hi)]
        assert splits > 20


def test_builds_cover_every_primitive_where_it_lies_and_respect_their_limits(rng):
    """Every primitive is listed in every leaf region its bounds overlap (or at an ancestor that
    keeps it); leaves hold at most max_leaf_size unless a limit stopped the division; the BSP's
    references stay within its storage bound; keeping primitives at intermediate levels stores fewer."""
    prims = soup(rng, 600, 20, 20)  # (the builds are numpy: disks cost no compile here)
    lo, hi = prims.lo.min(axis=0), prims.hi.max(axis=0)
    w = np.stack(np.meshgrid(np.linspace(0, 1, 12), np.linspace(0, 1, 12)), -1).reshape(-1, 2)
    w = w[w.sum(axis=1) <= 1]
    samples = prims.of_kind("triangle")[:, :9].reshape(-1, 3, 3).astype(np.float64)
    samples = samples[:, :1] + w[None, :, :1] * (samples[:, 1:2] - samples[:, :1]) + w[None, :, 1:] * (samples[:, 2:] - samples[:, :1])
    starts = dict(zip(prims.counts, prims.first_ids))
    kind_of = lambda p: [k for k in prims.counts if starts[k] <= p < starts[k] + prims.counts[k]][0]
    disks = prims.of_kind("disk")[:, :9].reshape(-1, 3, 3).astype(np.float64)
    polar = np.array([(r * np.cos(a), r * np.sin(a)) for r in np.linspace(0, 1, 8) for a in np.linspace(0, 2 * np.pi, 24)])
    disk_samples = disks[:, :1] + polar[None, :, :1] * disks[:, 1:2] + polar[None, :, 1:] * disks[:, 2:]
    for tree, exact in ((build_kdtree(prims), False), (build_octree(prims, max_leaf_size=4), True),
                        (build_octree(prims, keep_at_intermediate=True), True)):
        first, count, leaf = _leaves(tree)
        boxes = _region_boxes(tree, lo, hi)
        listed = [set(tree.refs[f:f + c].tolist()) for f, c in zip(first, count)]
        inherited = [set() for _ in tree.nodes]
        for i, row in enumerate(tree.nodes):  # what the ancestors keep in their own lists
            far = row[4:5].view(np.int32)[0]
            if far >= 0:
                for child in (i + 1, far):
                    inherited[child] = inherited[i] | listed[i]
        for i in np.nonzero(leaf)[0]:
            b_lo, b_hi = boxes[i]
            inside = np.nonzero(np.all(prims.lo < b_hi, axis=1) & np.all(prims.hi > b_lo, axis=1))[0]
            missing = [p for p in inside if p not in listed[i] | inherited[i]]
            if not exact:  # the k-d tree files primitives by their bounds
                assert not missing, (i, missing)
                continue
            # the octree tests primitives exactly: one left out has no point inside the cell
            for p in missing:
                if kind_of(p) == "sphere":
                    c, r = prims.rows[p, :3].astype(np.float64), float(prims.rows[p, 3])
                    assert np.linalg.norm(c - np.clip(c, b_lo, b_hi)) > r, (i, p)
                else:  # triangles and disks: sampled points
                    pts = samples[p] if kind_of(p) == "triangle" else disk_samples[p - starts["disk"]]
                    assert not np.any(np.all((pts > b_lo + 1e-9) & (pts < b_hi - 1e-9), axis=1)), (i, p)
    kd = build_kdtree(prims, max_leaf_size=2, intersection_cost=1e6)  # splitting always pays: only limits stop it
    first, count, leaf = _leaves(kd)
    assert count[leaf].max() <= 2 or kd.depth >= int(round(8 + 1.3 * np.log2(prims.count)))
    pushed, kept = build_octree(prims), build_octree(prims, keep_at_intermediate=True)
    assert len(kept.refs) < len(pushed.refs)
    for storage in (1.5, 4.0):
        bsp = build_bsp(prims, max_storage=storage)
        assert len(bsp.refs) <= storage * prims.count
        normals = bsp.nodes[_leaves(bsp)[2] == 0, :3]
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, rtol=1e-5)


def test_cli_selects_a_structure_and_its_parameters_and_the_manifest_records_them(tmp_path, capsys):
    import json

    from conftest import run_cli

    out = tmp_path / "o.exr"
    r = run_cli(["render", "--width", "16", "--height", "12", "--spp", "1",
                 "--accel", "octree", "--accel-param", "keep_at_intermediate=true", "--accel-param", "max_leaf_size=3",
                 "-o", str(out), "--no-progress", "--no-png"], tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    assert "accel octree" in r.stdout
    manifest = json.loads((tmp_path / "o.json").read_text())
    assert manifest["render"]["accel"] == "octree"
    assert manifest["render"]["accel_params"] == {"keep_at_intermediate": True, "max_leaf_size": 3}
    # what was built (with accel "auto", the structure and parameters it chose)
    assert manifest["accel_built"] == {"name": "octree", "params": {"keep_at_intermediate": True, "max_leaf_size": 3}}
