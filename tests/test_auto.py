"""accel = "auto": the cost model's geometric terms against Monte Carlo lines, and the choice as
compile_scene, the scene file and the CLI make it."""

import os

import numpy as np
import pytest

import jaxrt
from jaxrt.accel import pack_primitives
from jaxrt.accel.auto import CANDIDATES, bvh_line_terms, bvh_start_terms, choose_accel, grid_line_terms, grid_start_terms, label
from jaxrt.accel.bvh_build import make_tree
from jaxrt.accel.grid_build import build_grid

from accel_oracle import soup

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def isotropic_lines(rng, lo, hi, n):
    """Uniformly distributed lines (isotropic directions, uniform offsets in the plane across
    them) that meet the box [lo, hi]: the measure under which hitting probability is SA / SA."""
    center, radius = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    out_o, out_d = [], []
    while sum(len(o) for o in out_o) < n:
        d = rng.normal(size=(4 * n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        u = np.cross(d, rng.normal(size=(4 * n, 3)))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(d, u)
        r, a = radius * np.sqrt(rng.uniform(size=4 * n)), rng.uniform(0, 2 * np.pi, 4 * n)
        o = center + (r * np.cos(a))[:, None] * u + (r * np.sin(a))[:, None] * v - 2 * radius * d
        hit = slab_hits(o, d, lo[None], hi[None])[:, 0]
        out_o.append(o[hit]), out_d.append(d[hit])
    return np.concatenate(out_o)[:n], np.concatenate(out_d)[:n]


def slab_hits(o, d, lo, hi):
    """(lines, boxes) bool: whether each infinite line meets each box (float64 slabs)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (lo[None] - o[:, None]) * inv[:, None]
        t1 = (hi[None] - o[:, None]) * inv[:, None]
    near = np.nan_to_num(np.minimum(t0, t1), nan=-np.inf).max(axis=2)
    far = np.nan_to_num(np.maximum(t0, t1), nan=np.inf).min(axis=2)
    return near <= far


def test_the_geometric_terms_are_the_expected_tests_of_random_lines(rng):
    """The line terms (B and I) of a BVH and of a grid equal the tests a random line makes when it
    is traced along its whole length (counted with float64 slab tests over 20000 isotropic lines);
    the start terms are the work where a ray leaving a random primitive starts."""
    prims = soup(rng)
    o, d = isotropic_lines(rng, prims.lo.min(0).astype(np.float64), prims.hi.max(0).astype(np.float64), 20000)
    tree = make_tree(prims.lo, prims.hi, method="sah", max_leaf_size=2)
    hits = slab_hits(o, d, tree.lo.astype(np.float64), tree.hi.astype(np.float64))
    inner = tree.left >= 0
    parent_hit = np.ones_like(hits)  # the root's box is tested by every line
    parent_hit[:, tree.left[inner]] = hits[:, inner]
    parent_hit[:, tree.right[inner]] = hits[:, inner]
    boxes, slots = bvh_line_terms(tree)
    np.testing.assert_allclose(parent_hit.sum(1).mean(), boxes, rtol=0.03)
    np.testing.assert_allclose((hits[:, ~inner] * tree.max_leaf_size).sum(1).mean(), slots, rtol=0.03)
    # a ray leaving primitive p starts in p's leaf: both children's boxes on each level above it
    leaf_of = np.zeros(prims.count, np.int64)
    for leaf in np.nonzero(~inner)[0]:
        leaf_of[tree.order[tree.first[leaf]:tree.first[leaf] + tree.count[leaf]]] = leaf
    np.testing.assert_allclose(bvh_start_terms(tree), (1.0 + 2.0 * tree.level[leaf_of].mean(), 2.0), rtol=1e-12)

    g = build_grid(prims.rows, prims.first_ids, prims.lo, prims.hi, density=1.0)
    size = (g.hi.astype(np.float64) - g.lo) / g.resolution
    idx = np.stack(np.meshgrid(*[np.arange(r) for r in g.resolution], indexing="ij"), -1).reshape(-1, 3)
    cells = idx[np.lexsort((idx[:, 0], idx[:, 1], idx[:, 2]))]  # x fastest, as the CSR lists
    o2, d2 = isotropic_lines(rng, g.lo.astype(np.float64), g.hi.astype(np.float64), 4000)
    cell_hits = slab_hits(o2, d2, g.lo + cells * size, g.lo + (cells + 1) * size)
    cells_visited, refs = grid_line_terms(g)
    np.testing.assert_allclose(cell_hits.sum(1).mean(), cells_visited, rtol=0.03)
    np.testing.assert_allclose((cell_hits * np.diff(g.cell_start)).sum(1).mean(), refs, rtol=0.03)
    # the references of the cell of a random reference
    cell_of_ref = np.repeat(np.arange(g.n_cells), np.diff(g.cell_start))
    np.testing.assert_allclose(grid_start_terms(g)[1], np.diff(g.cell_start)[cell_of_ref].mean(), rtol=1e-12)


def test_auto_picks_the_least_predicted_candidate_and_avoids_the_grid_for_a_teapot_in_a_stadium(rng):
    # a dense clump (one unit across) in a scene 400 units wide: the grid's cells are sized for
    # the average density, so the clump falls in a few cells holding everything
    clump = rng.uniform(-0.5, 0.5, (4000, 1, 3)) + rng.uniform(-0.02, 0.02, (4000, 3, 3))
    far = rng.uniform(-200, 200, (200, 1, 3)) + rng.uniform(-20, 20, (200, 3, 3))
    stadium = pack_primitives(np.concatenate([clump, far]).astype(np.float32), np.zeros((0, 4)))
    choice = choose_accel(stadium)
    assert choice.name == "bvh"
    assert set(choice.predicted_ns) == {label(n, p) for n, p in CANDIDATES}
    assert choice.predicted_ns[label(choice.name, choice.params)] == min(choice.predicted_ns.values())
    grids = [v for k, v in choice.terms.items() if k.startswith("grid")]
    bvhs = [v for k, v in choice.terms.items() if k.startswith("bvh")]
    assert min(i for _, i in grids) > 10 * max(i for _, i in bvhs)  # the grid's collapse, in its own terms
    # evenly spread primitives: the grid's references per ray stay small
    even = pack_primitives((rng.uniform(-10, 10, (4200, 1, 3)) + rng.uniform(-0.3, 0.3, (4200, 3, 3))).astype(np.float32),
                           np.zeros((0, 4)))
    assert min(i for k, (_, i) in choose_accel(even).terms.items() if k.startswith("grid")) < 20


def test_auto_takes_brute_force_for_the_cornell_box_and_a_tree_for_thousands_of_triangles(rng):
    """Measured in experiments/choice.py (choice.json, one run): brute force took 256 ns per
    incoherent ray on the Cornell box's 36 triangles, 3.9x less than the best tree or grid, and
    13-40x more than the best at 5.8k-69k triangles. Its terms are the rows it really tests."""
    from jaxrt.accel.brute import build_brute

    cornell = jaxrt.compile_scene(jaxrt.load_scene(os.path.join(REPO, "scenes", "cornell_box.toml")), accel="auto")
    assert cornell.accel_name == "brute" and type(cornell.arrays.accel).__name__ == "BruteForce"
    soup_prims = pack_primitives((rng.uniform(-10, 10, (5000, 1, 3)) + rng.uniform(-0.3, 0.3, (5000, 3, 3))).astype(np.float32),
                                 np.zeros((0, 4)))
    choice = choose_accel(soup_prims)
    assert choice.name != "brute" and choice.predicted_ns["brute"] > 5 * choice.predicted_ns[label(choice.name, choice.params)]
    rows = build_brute(soup_prims).rows
    assert choice.terms["brute"] == (0.0, 2.0 * rows.shape[0] * rows.shape[1])  # a line and a ray from a surface


def test_compile_scene_records_what_auto_built_and_refuses_parameters(tmp_path):
    path = tmp_path / "auto.toml"
    path.write_text('[camera]\nposition = [0, 0, 3]\nlook_at = [0, 0, 0]\n[render]\naccel = "auto"\n'
                    '[materials.m]\ndiffuse = 0.5\n[[shapes]]\ntype = "sphere"\ncenter = [0, 0, 0]\nradius = 1.0\nmaterial = "m"\n')
    c = jaxrt.compile_scene(jaxrt.load_scene(str(path)))
    assert (c.accel_name, c.accel_params) in [(n, p) for n, p in CANDIDATES]
    assert type(c.arrays.accel).__name__ == {"bvh": "BVH", "grid": "UniformGrid", "brute": "BruteForce"}[c.accel_name]
    with pytest.raises(jaxrt.JaxrtError, match="chooses its own parameters"):
        jaxrt.compile_scene(jaxrt.load_scene(str(path)), accel="auto", density=2.0)
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text() + '[render.accel_params]\ndensity = 2.0\n')
    with pytest.raises(jaxrt.SceneError, match=r"render.accel_params.density.*not a parameter of accel 'auto'"):
        jaxrt.load_scene(str(bad))


def test_bench_lists_every_study_script_and_refuses_an_unknown_one(capsys):
    import os

    from jaxrt.cli import BENCH_STUDIES, main

    assert main(["bench", "--list"]) == 0
    listed = capsys.readouterr().out
    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments")
    for name in BENCH_STUDIES:
        assert name in listed and os.path.exists(os.path.join(folder, f"{name}.py")), name
    assert main(["bench", "nonsense"]) == 2
    err = capsys.readouterr().err
    assert "unknown study nonsense" in err and "Traceback" not in err


def test_auto_schedule_takes_the_wavefront_for_queued_structures_only():
    """`schedule = "auto"`: the wavefront for the structures searched by the work queue, the
    per-sample schedule for brute force and the stack BVH (vmapped per-ray searches) and where one
    wave's full ray trees would overflow the queue; a named schedule is taken as named."""
    import dataclasses

    from jaxrt import wavefront

    # the default scene without its mesh (the k-d tree's build of it took 18 s, 1.3 s since 2026-12-22): mirror and glass
    # remain, a ray tree of 31 rays at depth 5
    full = jaxrt.default_scene()
    scene = full.replace(shapes=tuple(s for s in full.shapes if not isinstance(s, jaxrt.Group)))
    auto = jaxrt.RenderOptions()
    for accel, expected in (("bvh", True), ("grid", True), ("kdtree", True), ("brute", False), ("bvh_stack", False)):
        c = jaxrt.compile_scene(scene, width=8, height=8, accel=accel)
        assert wavefront.uses_wavefront(c.arrays, auto) is expected, accel
        assert wavefront.uses_wavefront(c.arrays, dataclasses.replace(auto, schedule="wavefront"))
        assert not wavefront.uses_wavefront(c.arrays, dataclasses.replace(auto, schedule="per_sample"))
    c = jaxrt.compile_scene(scene, width=8, height=8, accel="bvh")
    rays = wavefront._tree_rays(c.arrays, auto)
    assert rays == 31 and wavefront.WAVE_RAYS * rays <= wavefront.QUEUE_RAYS
    deep = dataclasses.replace(auto, max_depth=9)  # 511 rays per tree: one wave's trees are 4M rays
    assert wavefront.WAVE_RAYS * wavefront._tree_rays(c.arrays, deep) > wavefront.QUEUE_RAYS
    assert not wavefront.uses_wavefront(c.arrays, deep)
