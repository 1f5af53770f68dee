"""Every acceleration structure returns exactly the brute-force answer: same primitive, same t."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrt.accel import build_accel, pack_primitives, pack_shapes
from jaxrt.accel.bvh_build import SPLIT_METHODS, build_bvh
from jaxrt.io.mesh import load_mesh

from conftest import BUILTIN_SPOT


from accel_oracle import any_hits as _any, assert_same as _assert_same, closest as _closest, random_rays as _random_rays, soup as _soup, vertex_aimed_rays
from accel_oracle import any_counted, counted, geometric_line, moving_soup, static_at


# Jitted once for the module (structure and sizes are arguments): tests of the same structure and
# padded sizes reuse the compiled program.
_packets = jax.jit(lambda a, o, d, t, time, size: a.closest_hit_packets(o, d, t, time, packet=size, lanes=4), static_argnums=5)
_packets_any = jax.jit(lambda a, o, d, t: a.any_hit_packets(o, d, t, lanes=4))

STRUCTURES = [("bvh", dict(method="sah", max_leaf_size=2, lanes=64)), ("bvh", dict(method="midpoint", max_leaf_size=1)),
              ("bvh", dict(method="median", max_leaf_size=4)), ("bvh_stack", dict(method="sah", max_leaf_size=4)),
              ("bvh_stack", dict(method="median", max_leaf_size=1)), ("grid", dict(density=2.0, lanes=64)),
              ("grid", dict(density=0.2)), ("grid", dict(density=8.0))]
STRUCTURE_IDS = [f"{n}-{'-'.join(str(v) for v in p.values())}" for n, p in STRUCTURES]


@pytest.mark.parametrize("name,params", STRUCTURES, ids=STRUCTURE_IDS)
def test_structure_matches_brute_on_random_soup(rng, name, params):
    prims = _soup(rng)
    brute = build_accel("brute", prims, chunk=128)
    bvh = build_accel(name, prims, **params)
    o, d = _random_rays(rng, 3000, -1.5, 1.5)
    ref = _closest(brute, o, d, cross_check=False)
    assert 0.2 < (ref.prim >= 0).mean() < 0.99
    _assert_same(ref, _closest(bvh, o, d))
    t_max = rng.uniform(0.05, 2.0, len(o)).astype(np.float32)
    np.testing.assert_array_equal(_any(bvh, o, d, t_max), _any(brute, o, d, t_max, cross_check=False))


def test_packets_match_single_rays_on_coherent_and_incoherent_rays(rng):
    """Packet traversal gives each ray exactly its own closest hit, also when its packet's rays diverge."""
    prims = _soup(rng)
    bvh = build_accel("bvh", prims)
    brute = build_accel("brute", prims)
    # coherent: 16 packets of 8x8 rays from one eye; incoherent: 16 packets of random rays
    ys, xs = np.mgrid[0:8, 0:8]
    eye = np.array([0.1, 0.2, 3.0], np.float32)
    dirs = []
    for k in range(16):
        cx, cy = rng.uniform(-0.4, 0.4, 2)
        d = np.stack([cx + 0.02 * xs.ravel(), cy + 0.02 * ys.ravel(), -np.ones(64)], 1)
        dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    o1 = np.broadcast_to(eye, (1024, 3)).astype(np.float32)
    d1 = np.concatenate(dirs).astype(np.float32)
    o2, d2 = _random_rays(rng, 1024, -1.5, 1.5)
    for o, d, size in ((o1, d1, 64), (o2, d2, 16)):  # 8x8 packets, and the default size
        ref = _closest(brute, o, d, cross_check=False)
        got = jax.tree.map(np.asarray, _packets(bvh, o, d, np.full(len(o), np.inf, np.float32), np.zeros(len(o), np.float32), size))
        _assert_same(ref, got, prims, o, d)
        t_max = rng.uniform(0.05, 3.0, len(o)).astype(np.float32)
        occluded = np.asarray(_packets_any(bvh, o, d, t_max))
        np.testing.assert_array_equal(occluded, _any(brute, o, d, t_max, cross_check=False))


@pytest.mark.parametrize("name", ["bvh", "grid", "kdtree", "octree", "nested_grid", "bsp"])
def test_structure_matches_brute_on_real_mesh(rng, name):
    v, f = load_mesh(BUILTIN_SPOT, "spot")
    prims = pack_primitives(v[f], np.zeros((0, 4)))
    brute = build_accel("brute", prims)
    bvh = build_accel(name, prims)
    lo, hi = v.min(axis=0), v.max(axis=0)
    o, d = _random_rays(rng, 2000, lo - 0.2, hi + 0.2)
    _assert_same(_closest(brute, o, d, cross_check=False), _closest(bvh, o, d))
    # rays from far away aimed exactly at vertices: every triangle around the vertex is hit at the
    # same t, so either answer must be a triangle incident to that vertex, at the same t
    o2, d2, target = vertex_aimed_rays(rng, v, 1000)
    ref, got = _closest(brute, o2, d2, cross_check=False), _closest(bvh, o2, d2)
    np.testing.assert_array_equal(got.prim >= 0, ref.prim >= 0)
    hit = ref.prim >= 0
    np.testing.assert_allclose(got.t[hit], ref.t[hit], rtol=1e-5)
    differ = np.nonzero(got.prim != ref.prim)[0]
    for i in differ:
        assert target[i] in f[got.prim[i]] and target[i] in f[ref.prim[i]], i


@pytest.mark.parametrize("name", ["bvh", "bvh_stack", "grid"])
def test_empty_and_single_primitive_scenes(rng, name):
    o, d = _random_rays(rng, 200, -1, 1)
    for prims in (pack_primitives(np.zeros((0, 3, 3)), np.zeros((0, 4))),
                  pack_primitives(np.zeros((0, 3, 3)), np.array([[0.0, 0.0, 0.0, 0.5]])),
                  pack_primitives(np.array([[[-1, -1, 0], [1, -1, 0], [0, 1, 0]]]), np.zeros((0, 4)))):
        brute = build_accel("brute", prims)
        bvh = build_accel(name, prims)
        ref = _closest(brute, o, d, cross_check=False)
        _assert_same(ref, _closest(bvh, o, d))
        np.testing.assert_array_equal(_any(bvh, o, d, np.full(len(o), 10.0, np.float32)), ref.prim >= 0)


def test_t_max_limits_closest_hit(rng):
    prims = _soup(rng)
    bvh = build_accel("bvh", prims)
    o, d = _random_rays(rng, 1000, -1.5, 1.5)
    full = _closest(bvh, o, d)
    limit = 0.5
    capped = _closest(bvh, o, d, limit)
    expect = np.where(full.t < limit, full.prim, -1)
    np.testing.assert_array_equal(capped.prim, expect)
    # a NaN limit (a NaN light distance) finds nothing, and never an id that is no primitive (a
    # closest-of-two reduce whose "no hit" was (inf, INT_MAX) once returned INT_MAX there)
    nan_limit = np.where(np.arange(len(o)) % 7 == 0, np.nan, limit).astype(np.float32)
    np.testing.assert_array_equal(_closest(bvh, o, d, nan_limit).prim, np.where(np.isnan(nan_limit), -1, expect))


def test_a_hit_whose_distance_overflows_float32_is_no_hit_in_brute_force():
    """The search finds hits with 0 < t < t_max, and an infinite t is not below an infinite t_max.
    A tiny triangle 1e36 away along a ray of direction length 1e-3 is inside the watertight test
    with a finite scaled distance and a small determinant, so its t overflows to inf: brute force
    must report no hit (t inf, id -1), not that triangle's id at t = inf. Checked that it fails where
    a chunk takes the id of its smallest t among hits (inf) and the scan over chunks keeps ties
    (`<=`); either guard alone passes. A finite triangle beside it, on another ray, is found."""
    far = np.array([[-1e-3, -1e-3, 1e36], [2e-3, -1e-3, 1e36], [-1e-3, 2e-3, 1e36]], np.float32)
    near = np.array([[9.0, -1.0, 5.0], [11.0, -1.0, 5.0], [9.0, 1.0, 5.0]], np.float32)
    brute = build_accel("brute", pack_primitives(np.stack([far, near]), np.zeros((0, 4))))
    o = np.array([[0.0, 0.0, 0.0], [9.5, -0.5, 0.0]], np.float32)
    d = np.array([[0.0, 0.0, 1e-3], [0.0, 0.0, 1.0]], np.float32)
    # the premise: the test itself accepts the far triangle, at t = inf
    from jaxrt.accel.primitives import intersect_row, ray_constants
    hit, t = intersect_row(ray_constants(jnp.asarray(o[0]), jnp.asarray(d[0])), jnp.asarray(far.reshape(-1)),
                           jnp.int32(0), jnp.float32(jnp.inf), brute.kinds)
    assert bool(hit) and np.isposinf(float(t))
    found = _closest(brute, o, d)
    np.testing.assert_array_equal(found.prim, [-1, 1])
    assert np.isposinf(found.t[0]) and found.t[1] == pytest.approx(5.0)


def test_build_puts_every_primitive_in_exactly_one_leaf_inside_nested_boxes(rng):
    prims = _soup(rng, 1000, 0)
    for method in SPLIT_METHODS:
        tree = build_bvh(prims.lo, prims.hi, max_leaf_size=3, method=method)
        assert sorted(tree.order.tolist()) == list(range(1000))
        leaf = tree.left < 0
        assert tree.count[leaf].max() <= 3
        covered = np.zeros(1000, int)
        for first, count in zip(tree.first[leaf], tree.count[leaf]):
            covered[first:first + count] += 1
            ids = tree.order[first:first + count]
        assert (covered == 1).all()
        for node in np.nonzero(leaf)[0]:
            ids = tree.order[tree.first[node]:tree.first[node] + tree.count[node]]
            assert (prims.lo[ids] >= tree.lo[node]).all() and (prims.hi[ids] <= tree.hi[node]).all()
        for node in np.nonzero(~leaf)[0]:
            for child in (tree.left[node], tree.right[node]):
                assert (tree.lo[child] >= tree.lo[node]).all() and (tree.hi[child] <= tree.hi[node]).all()
                assert tree.level[child] == tree.level[node] + 1


def test_octant_layouts_are_near_first_preorders_with_valid_skip_links(rng):
    from jaxrt.accel.bvh_build import octant_layout

    prims = _soup(rng, 300, 0)
    tree = build_bvh(prims.lo, prims.hi, max_leaf_size=2)
    rows = octant_layout(tree).reshape(8, tree.n_nodes, 8)
    n = tree.n_nodes
    for o in range(8):
        skip = rows[o, :, 6].view(np.int32)
        info = rows[o, :, 7].view(np.int32)
        # every node's skip link points past its subtree and never backwards; the root's is the end
        assert skip[0] == n and (skip > np.arange(n)).all() and (skip <= n).all()
        # an inner node's subtree holds exactly the nodes up to its skip link; leaves skip to i + 1
        assert (skip[info >= 0] == np.arange(n)[info >= 0] + 1).all()
        # each inner node's two children are i + 1 and skip[i + 1], and their boxes lie inside its box
        for i in np.nonzero(info < 0)[0]:
            for child in (i + 1, skip[i + 1]):
                assert (rows[o, child, :3] >= rows[o, i, :3]).all() and (rows[o, child, 3:6] <= rows[o, i, 3:6]).all()
            assert skip[skip[i + 1] - 1] <= skip[i]
        assert sorted(np.concatenate([rows[o, info >= 0, 7].view(np.int32) >> 3])) == sorted(tree.first[tree.left < 0])


def test_queue_handles_fewer_rays_than_lanes_and_no_rays(rng):
    prims = _soup(rng, 50, 5)
    bvh = build_accel("bvh", prims, lanes=1024)
    brute = build_accel("brute", prims)
    o, d = _random_rays(rng, 37, -1.5, 1.5)
    _assert_same(_closest(brute, o, d, cross_check=False), _closest(bvh, o, d))
    empty = jax.jit(lambda a: a.closest_hit_batch(jnp.zeros((0, 3)), jnp.zeros((0, 3)), np.inf))(bvh)
    assert empty.prim.shape == (0,)


def test_bvh_stack_never_overflows_on_deep_tree(rng):
    """A degenerate distribution (all primitives on a line, geometric spacing) makes a deep tree."""
    prims = geometric_line()
    bvh = build_accel("bvh", prims, method="midpoint", max_leaf_size=1)
    brute = build_accel("brute", prims)
    o = np.tile(np.array([[-1.0, 0.3, 0.3]], np.float32), (50, 1))
    o[:, 1:] += rng.uniform(-0.2, 0.2, (50, 2)).astype(np.float32)
    d = np.tile(np.array([[1.0, 0.0, 0.0]], np.float32), (50, 1))
    _assert_same(_closest(brute, o, d, cross_check=False), _closest(bvh, o, d))


def test_axis_parallel_rays_through_grid_aligned_vertices_and_edges():
    """Rays exactly along the planes of axis-aligned triangles' vertices and edges (box faces)."""
    g = np.arange(4.0)
    tris = []
    for x in g[:-1]:
        for y in g[:-1]:
            tris.append([[x, y, 0], [x + 1, y, 0], [x, y + 1, 0]])  # in z = 0
            tris.append([[x, 0, y], [x + 1, 0, y], [x, 1, y + 1]])  # slanted, in y = 0 .. 1
    prims = pack_primitives(np.asarray(tris), np.zeros((0, 4)))
    brute = build_accel("brute", prims)
    o, d = [], []
    for a in np.arange(0.0, 3.01, 0.5):
        for b in np.arange(0.0, 3.01, 0.5):
            o += [[a, b, 2.0], [a, -1.0, b], [-1.0, a, b]]
            d += [[0, 0, -1], [0, 1, 0], [1, 0, 0]]
    o, d = np.asarray(o, np.float32), np.asarray(d, np.float32)
    ref = _closest(brute, o, d, cross_check=False)
    assert (ref.prim >= 0).mean() > 0.3
    for method in SPLIT_METHODS:
        _assert_same(ref, _closest(build_accel("bvh", prims, method=method, max_leaf_size=1), o, d), prims, o, d, 1.0)
    # grid resolutions whose cell boundaries fall exactly on the vertices, and ones that do not
    for density in (0.5, 1.0, 3.0):
        _assert_same(ref, _closest(build_accel("grid", prims, density=density), o, d), prims, o, d, 1.0)


def test_grid_with_many_primitives_in_one_cell_and_origins_inside(rng):
    """A dense clump (hundreds of triangles per cell) inside a large sparse box; rays start inside."""
    clump = rng.uniform(-0.05, 0.05, (600, 1, 3)) + 0.02 * rng.normal(size=(600, 3, 3))
    far = np.array([[[-10, -10, -10], [-9.9, -10, -10], [-10, -9.9, -10]], [[10, 10, 10], [9.9, 10, 10], [10, 9.9, 10]]])
    prims = pack_primitives(np.concatenate([clump, far]), np.array([[3.0, 3.0, 3.0, 0.5]]))
    grid = build_accel("grid", prims)
    assert np.diff(np.asarray(grid.cell_start)).max() > 100
    brute = build_accel("brute", prims)
    o, d = _random_rays(rng, 1500, -0.1, 0.1)
    ref = _closest(brute, o, d, cross_check=False)
    assert (ref.prim >= 0).mean() > 0.3  # the rays do exercise the clump
    _assert_same(ref, _closest(grid, o, d))


def test_grid_overlap_is_exact_for_triangles(rng):
    """A long thin diagonal triangle is in the cells it crosses, not in every cell of its bounding box."""
    from jaxrt.accel.grid_build import build_grid

    tri = np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.01]]])
    filler = rng.uniform(0, 1, (200, 1, 3)) + 0.001 * rng.normal(size=(200, 3, 3))
    prims = pack_primitives(np.concatenate([tri, filler]), np.zeros((0, 4)))
    g = build_grid(prims.rows, prims.first_ids, prims.lo, prims.hi)
    cells_of_diagonal = np.sum(g.cell_prims == 0)
    assert g.n_cells >= 27 and cells_of_diagonal < 0.5 * g.n_cells
    assert cells_of_diagonal >= g.resolution.max()  # it does cross a line of cells


@pytest.mark.parametrize("name", ["bvh", "grid", "bvh_stack"])
def test_cost_counters_are_consistent(rng, name):
    """Counters for the cost model b*B + i*I: a hit needs at least one primitive test, the structure
    tests a small fraction of what brute force does, and trips cover the work counted."""
    prims = _soup(rng, 2000, 0)
    accel = build_accel(name, prims)
    o, d = _random_rays(rng, 800, -1.5, 1.5)
    hit, c = counted(accel, o, d)
    assert (c.prim_tests[hit.prim >= 0] >= 1).all()
    assert c.prim_tests.mean() < 0.05 * prims.count
    assert (c.steps[hit.prim >= 0] >= 1).all() and (c.box_tests <= 2 * c.steps).all()
    _, brute_c = counted(build_accel("brute", prims), o, d)
    assert (brute_c.prim_tests == prims.count).all()
    if hasattr(accel, "any_hit_batch_counted"):  # the work-queue structures
        # an any-hit search stops at the first blocker: never more work than the closest hit's
        # search up to the same t_max, and the same answer as any_hit_batch
        t_max = np.where(hit.prim >= 0, hit.t * 1.5, 10.0).astype(np.float32)
        _, c_closest = counted(accel, o, d, t_max)
        blocked, c_any = any_counted(accel, o, d, t_max)
        np.testing.assert_array_equal(blocked, hit.prim >= 0)
        assert (c_any.prim_tests <= c_closest.prim_tests).all() and (c_any.box_tests <= c_closest.box_tests).all()
        assert c_any.prim_tests.sum() < c_closest.prim_tests.sum()


def test_bvh_from_the_modeling_hierarchy(rng):
    """The hierarchy build follows the scene's groups at the top and is exact against brute force."""
    import jaxrt
    from jaxrt.accel.bvh_build import build_bvh_from_hierarchy
    from jaxrt.scene.flatten import flatten

    cube = jaxrt.MeshAsset(vertices=((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),
                           faces=((0, 2, 1), (0, 3, 2), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4), (3, 7, 6), (3, 6, 2),
                                  (0, 4, 7), (0, 7, 3), (1, 2, 6), (1, 6, 5)))
    inst = lambda x, y: jaxrt.MeshInstance(mesh="cube", transform=({"translate": (x, y, 0.0)},))
    left = jaxrt.Group(children=tuple(inst(-5 + k * 1.5, 0.0) for k in range(3)) + (jaxrt.Sphere(center=(-4, 3, 0), radius=0.5),))
    right = jaxrt.Group(children=(inst(4.0, 0.0), inst(4.0, 2.0)))
    scene = jaxrt.Scene(materials={"m": jaxrt.Material()}, meshes={"cube": cube},
                        shapes=(jaxrt.Group(material="m", children=(left, right)),))
    flat = flatten(scene)
    prims = pack_primitives(flat.geometry("triangle"), flat.geometry("sphere"))._replace(hierarchy=flat.hierarchy)
    tree = build_bvh_from_hierarchy(prims.lo, prims.hi, flat.hierarchy)
    # the root's two children are exactly the two groups' boxes
    group_box = lambda ids: (prims.lo[ids].min(axis=0), prims.hi[ids].max(axis=0))
    left_ids = np.concatenate([np.ravel(x) for x in flat.hierarchy[0][0]])
    right_ids = np.concatenate([np.ravel(x) for x in flat.hierarchy[0][1]])
    boxes = {(tuple(tree.lo[c]), tuple(tree.hi[c])) for c in (tree.left[0], tree.right[0])}
    assert boxes == {tuple(map(tuple, group_box(left_ids))), tuple(map(tuple, group_box(right_ids)))}
    assert sorted(tree.order.tolist()) == list(range(prims.count))
    o, d = _random_rays(rng, 4000, np.array([-6.0, -1.0, -2.0]), np.array([6.0, 4.0, 3.0]))
    ref = _closest(build_accel("brute", prims), o, d, cross_check=False)
    assert (ref.prim >= 0).mean() > 0.05  # a sparse scene; still hundreds of hits
    for name in ("bvh", "bvh_stack"):
        _assert_same(ref, _closest(build_accel(name, prims, method="hierarchy"), o, d))


@pytest.mark.parametrize("name,params", [("bvh", dict(lanes=64)), ("bvh_stack", {}), ("grid", dict(density=2.0)),
                                         ("brute", dict(chunk=128))])
def test_moving_primitives_match_brute_force_on_the_scene_at_that_time(rng, name, params):
    """Rows carry both poses; at time tau every structure finds what brute force finds in a static
    scene built (independently, in numpy) from the poses interpolated to tau."""
    poses = moving_soup(rng)
    prims = pack_shapes(*poses)
    assert prims.rows.shape[1] == 18
    # the bounds cover both poses (and so every pose in between, the motion being linear)
    start, end = pack_shapes(poses[0]), pack_shapes(poses[1])
    assert np.all(prims.lo <= np.minimum(start.lo, end.lo)) and np.all(prims.hi >= np.maximum(start.hi, end.hi))
    accel = build_accel(name, prims, **params)
    o, d = _random_rays(rng, 2048, -1.5, 1.5)  # a multiple of the packet size
    for tau in (0.0, 0.37, 1.0):
        static = static_at(prims, tau)
        ref = _closest(build_accel("brute", static, chunk=128), o, d, cross_check=False)
        got = _closest(accel, o, d, np.inf, tau)
        _assert_same(ref, got)
        t_max = rng.uniform(0.05, 2.0, len(o)).astype(np.float32)
        np.testing.assert_array_equal(_any(accel, o, d, t_max, tau), _any(build_accel("brute", static, chunk=128), o, d, t_max, cross_check=False))
        time = np.full(len(o), tau, np.float32)
        if name == "bvh":  # packets of coherent rays carry per-ray times too
            pk = jax.tree.map(np.asarray, _packets(accel, o, d, np.full(len(o), np.inf, np.float32), time, 16))
            _assert_same(ref, pk)


@pytest.mark.parametrize("name", ["bvh", "grid", "kdtree", "brute"])  # (bvh_stack pads as the BVH does)
def test_scenes_of_similar_size_share_one_compiled_search(rng, name):
    """Counts are traced and tables padded, so a second soup of another size (same padded
    lengths) runs in the program compiled for the first, with its own exact answers. Rejects a
    count made static again (a recompile: the cache grows to 2)."""
    search = jax.jit(lambda a, o, d: a.closest_hit_batch(o, d, np.inf))
    o, d = _random_rays(rng, 256, -1.5, 1.5)
    soups = [_soup(rng, n, 4) for n in (280, 300)]
    accels = [build_accel(name, prims) for prims in soups]
    shape = lambda a: [x.shape for x in jax.tree.leaves(a)]
    assert shape(accels[0]) == shape(accels[1]), "the two soups should pad to the same lengths"
    for prims, accel in zip(soups, accels):
        _assert_same(_closest(build_accel("brute", prims), o, d, cross_check=False), jax.tree.map(np.asarray, search(accel, o, d)))
    assert search._cache_size() == 1
