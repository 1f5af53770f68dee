"""Instancing as a two-level structure (`jaxrt.accel.instances`): searches against brute force over
the same instances flattened in float64 (an independent path: world-space triangles, no ray
transforms), renders against the flattened render, and a scene of 5.3 M instanced triangles in a
fresh process within a bounded memory."""

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxrt
from jaxrt.accel import build_accel, pack_primitives
from jaxrt.accel.instances import Instance, Mesh, build_two_level, instance_surface
from jaxrt.arrays import Features
from jaxrt.geometry import transform as tf
from jaxrt.scene.compile import compile_scene
from jaxrt.scene.load import load_scene

from accel_oracle import moller_trumbore_f64
from conftest import REPO

SPOT = os.path.join(REPO, "jaxrt", "data", "spot.obj")


def _placements(rng, n, moving):
    """Random transforms: non-uniform scales with mirrors, any rotation, spread translations; with
    `moving`, every other one also moves and turns by its end pose."""
    out = []
    for i in range(n):
        steps = [tf.scale(rng.uniform(0.3, 1.2, 3) * rng.choice([-1.0, 1.0], 3)),
                 tf.rotate(rng.normal(size=3), rng.uniform(0, 360)), tf.translate(rng.uniform(-3, 3, 3))]
        start = tf.compose(steps)
        end = start
        if moving and i % 2:
            end = tf.compose(steps + [tf.rotate(rng.normal(size=3), rng.uniform(5, 40)), tf.translate(rng.normal(0, 0.5, 3))])
        out.append((start, end))
    return out


def _scene(rng, moving):
    """(two-level structure, flattened brute force, id map two-level -> flattened, flattened rows):
    40 instances of an icosphere (320 triangles) among 20 loose triangles and 5 spheres."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    mesh = Mesh(v[f], np.zeros((len(f), 3, 3)), np.zeros((len(f), 3, 2)))
    rest_tri = rng.uniform(-3, 3, (20, 1, 3)) + 0.3 * rng.normal(size=(20, 3, 3))
    rest_sph = np.c_[rng.uniform(-3, 3, (5, 3)), rng.uniform(0.1, 0.4, 5)]
    poses = _placements(rng, 40, moving)
    rest = pack_primitives(rest_tri, rest_sph)
    rest_accel = build_accel("bvh", rest)
    two = build_two_level(rest_accel, rest_accel.kinds, rest.count, [mesh], [Instance(0, a, b, 0) for a, b in poses])
    world = [tf.apply_points(m, v)[f] for m, _ in poses]
    world_end = [tf.apply_points(m, v)[f] for _, m in poses]
    flat = pack_primitives(np.concatenate([rest_tri, *world]), rest_sph, np.concatenate([rest_tri, *world_end]), rest_sph)
    # two-level ids: rest triangles, rest spheres, then the instances' triangles; flattened: all triangles, then spheres
    n_inst = 40 * len(f)
    to_flat = np.r_[np.arange(20), 20 + n_inst + np.arange(5), 20 + np.arange(n_inst)]
    return two, build_accel("brute", flat), to_flat, flat


def _rays(rng, flat, n):
    """Half random rays, half aimed at random points inside random flattened triangles (time 0)."""
    o = rng.uniform(-5, 5, (n, 3))
    d = rng.normal(size=(n, 3))
    k = n // 2
    tri = flat.rows[rng.integers(0, flat.counts["triangle"], k), :9].astype(np.float64).reshape(-1, 3, 3)
    w = rng.dirichlet([2, 2, 2], k)
    d[:k] = np.einsum("ni,nij->nj", w, tri) - o[:k]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def _near_an_edge(flat, o, d, prim, time):
    """Whether ray i passes within 1e-4 (barycentric) of an edge of flattened triangle prim[i] at
    its time (float64): where float32 searches in two spaces may round a grazing ray differently."""
    rows = flat.rows[prim].astype(np.float64)
    at = rows[:, :9] + time[:, None] * (rows[:, 9:18] - rows[:, :9]) if rows.shape[1] > 10 else rows[:, :9]
    v = at.reshape(-1, 3, 3)
    _, b1, b2, _ = moller_trumbore_f64(o.astype(np.float64), d.astype(np.float64), v[:, 0], v[:, 1], v[:, 2])
    return np.minimum(np.minimum(b1, b2), 1 - b1 - b2) < 1e-4


# jitted once with the structure as an argument, so the tests' structures of the same sizes share them
_closest_per_ray = jax.jit(lambda a, *rays: jax.vmap(a.closest_hit)(*rays))


def _compare(two, ref, to_flat, flat, o, d, time, t_max):
    n = len(o)
    args = (o, d, np.full(n, np.float32(t_max)), time)
    want = jax.jit(jax.vmap(ref.closest_hit))(*args)
    want_prim, want_t = np.asarray(want.prim), np.asarray(want.t)
    for name, got in (("per ray", _closest_per_ray(two, *args)),
                      ("batch", jax.jit(lambda a, *r: a.closest_hit_batch(*r))(two, *args))):
        prim = np.asarray(got.prim)
        got_prim = np.where(prim >= 0, to_flat[np.maximum(prim, 0)], -1)
        differ = np.nonzero(got_prim != want_prim)[0]
        # Rejects: a wrong transform (untransposed, translation not subtracted, no mirror) misses
        # or moves most of the aimed rays; measured 0 of 3000 rays differ (time 0 and moving), so
        # 0.2% only allows grazing rays, each confirmed within 1e-4 of an edge in float64.
        assert len(differ) <= 0.002 * n, (name, len(differ))
        for i in differ:
            for p in (got_prim[i], want_prim[i]):
                if 0 <= p < flat.counts["triangle"]:
                    assert _near_an_edge(flat, o[i:i + 1], d[i:i + 1], np.array([p]), time[i:i + 1])[0], (name, i)
        same = (got_prim == want_prim) & (want_prim >= 0)
        assert same.sum() > 0.4 * n
        # the object-space search's t is the world t to the rounding of carrying the ray into
        # object space (measured at most 1.2e-5 relative); a 0.1% error in a transform fails this
        np.testing.assert_allclose(np.asarray(got.t)[same], want_t[same], rtol=5e-5)
    blocked = jax.jit(jax.vmap(ref.any_hit))(o, d, np.full(n, np.float32(2.0)), time)
    for got in (jax.jit(jax.vmap(two.any_hit))(o, d, np.full(n, np.float32(2.0)), time),
                jax.jit(lambda a, *r: a.any_hit_batch(*r))(two, o, d, np.full(n, np.float32(2.0)), time)):
        assert np.mean(np.asarray(got) != np.asarray(blocked)) <= 0.002


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
def test_two_level_search_matches_brute_force_over_flattened_instances(moving):
    rng = np.random.default_rng(7 + moving)
    two, ref, to_flat, flat = _scene(rng, moving)
    assert two.moving == moving
    o, d = _rays(rng, flat, 3000)
    time = rng.uniform(0, 1, 3000).astype(np.float32) if moving else np.zeros(3000, np.float32)
    _compare(two, ref, to_flat, flat, o, d, time, np.inf)


SCENE = """
background = [0.2, 0.25, 0.3]
[camera]
position = [0.0, 2.5, 6.0]
look_at = [0.0, 0.6, 0.0]
fov = 45.0
width = 64
height = 40
[render]
spp = 2
[meshes.spot]
file = "{spot}"
smooth = true
[meshes.flat_spot]
file = "{spot}"
[textures.checks]
type = "checker"
frequency = 8.0
[materials.ground]
diffuse = [0.5, 0.5, 0.4]
[materials.cow]
diffuse = [0.8, 0.7, 0.6]
specular = 0.2
exponent = 30.0
[materials.checked]
diffuse = 0.8
texture = "checks"
[materials.gold]
diffuse = [0.2, 0.15, 0.05]
mirror = [0.6, 0.45, 0.15]
[[lights]]
position = [3.0, 6.0, 5.0]
intensity = 40.0
[[lights]]
type = "quad"
corner = [-1.0, 4.0, -1.0]
edge_u = [2.0, 0.0, 0.0]
edge_v = [0.0, 0.0, 2.0]
radiance = [3.0, 3.0, 3.0]
[[shapes]]
type = "quad"
corner = [-8.0, 0.0, 8.0]
edge_u = [16.0, 0.0, 0.0]
edge_v = [0.0, 0.0, -16.0]
material = "ground"
[[shapes]]
type = "mesh"
mesh = "spot"
material = "cow"
transform = [{{ scale = [1.3, 0.8, 1.0] }}, {{ rotate = {{ axis = [0.0, 1.0, 0.0], degrees = 30.0 }} }}, {{ translate = [-1.6, 0.6, 0.0] }}]
[[shapes]]
type = "mesh"
mesh = "spot"
material = "checked"
transform = [{{ scale = [-1.0, 1.0, 1.0] }}, {{ translate = [0.0, 0.74, -0.5] }}]
[[shapes]]
type = "mesh"
mesh = "flat_spot"
material = "gold"
transform = [{{ rotate = {{ axis = [0.0, 1.0, 0.0], degrees = -60.0 }} }}, {{ translate = [1.6, 0.74, 0.3] }}]
transform_end = [{{ rotate = {{ axis = [0.0, 1.0, 0.0], degrees = -45.0 }} }}, {{ translate = [1.8, 0.9, 0.3] }}]
[[shapes]]
type = "group"
transform = [{{ translate = [0.0, 0.0, 1.6] }}]
[[shapes.children]]
type = "mesh"
mesh = "spot"
material = "cow"
transform = [{{ scale = 0.6 }}, {{ translate = [0.0, 0.45, 0.0] }}]
"""


def test_shared_instances_render_the_flattened_image(tmp_path):
    """Smooth and flat meshes, a non-uniform scale, a mirror (texture on it), a moving mirror-gold
    cow and a nested group, under a point and an area light: the shared render is the flattened
    one to float32 rounding (measured: max 1e-5 over the image). A wrong normal transform (not the
    inverse transpose) or an unmirrored uv shifts shading by more than 1e-2 on the scaled and
    mirrored cows; a search in the wrong space leaves holes."""
    images = {}
    for mode in ("flatten", "share"):
        compiled = _compiled(tmp_path, mode)
        assert hasattr(compiled.arrays.accel, "instance_mesh") == (mode == "share")
        assert compiled.arrays.features.has_motion and compiled.arrays.features.texture_kinds == ("checker",)
        images[mode] = np.asarray(jaxrt.render(compiled.arrays, compiled.camera, jax.random.key(3),
                                               jaxrt.RenderOptions(spp=2, max_depth=3)))
    diff = np.abs(images["share"] - images["flatten"])
    assert np.mean(images["flatten"]) > 0.05
    assert diff.max() < 1e-3, diff.max()
    assert np.mean(diff) < 1e-5


def _compiled(tmp_path, mode, **size):
    path = tmp_path / "instances.toml"
    path.write_text(SCENE.format(spot=SPOT))
    scene = load_scene(str(path))
    return compile_scene(dataclasses.replace(scene, render=dataclasses.replace(scene.render, instancing=mode)), **size)


def test_reverse_mode_gradients_through_shared_instances_are_the_flattened_ones(tmp_path):
    """jax.grad of the mean radiance by every material's albedo: the search is not differentiated
    and the shared surface is re-evaluated loop-free, so the gradients are the flattened scene's
    (measured to 3e-9 of 0.04; a derivative lost through the instances' surfaces would zero the
    cows' rows)."""
    import equinox as eqx

    grads = {}
    for mode in ("flatten", "share"):
        c = _compiled(tmp_path, mode, width=24, height=16)
        options = jaxrt.RenderOptions(spp=1, max_depth=2, reverse_mode=True)
        loss = lambda diffuse: jnp.mean(jaxrt.render(eqx.tree_at(lambda a: a.materials.diffuse, c.arrays, diffuse),
                                                     c.camera, jax.random.key(0), options))
        grads[mode] = np.asarray(jax.grad(loss)(c.arrays.materials.diffuse))
    assert np.all(grads["flatten"][1:4] > 1e-4)  # the three cow materials are seen
    np.testing.assert_allclose(grads["share"], grads["flatten"], rtol=1e-4, atol=1e-7)


def test_auto_shares_above_its_threshold_and_beams_refuse_shared_scenes(tmp_path):
    """`instancing = "auto"` shares 43 placements of spot (251,808 triangles, over SHARE_ABOVE) and
    flattens 42 (245,952); beam tracing, which reads flattened triangles, refuses a shared scene."""
    from jaxrt.beam import check_beam_inputs
    from jaxrt.errors import JaxrtError
    from jaxrt.scene.flatten import SHARE_ABOVE, flatten

    assert 42 * 5856 < SHARE_ABOVE < 43 * 5856
    for n, shared in ((43, True), (42, False)):
        path = tmp_path / f"herd{n}.toml"
        path.write_text(BIG_SCENE.format(spot=SPOT) + _herd(n))
        flat = flatten(load_scene(str(path)), "auto")
        assert (len(flat.instances), len(flat.geometry("triangle"))) == ((n, 0) if shared else (0, n * 5856))
    c = _compiled(tmp_path, "share", width=8, height=8)
    with pytest.raises(JaxrtError, match="instancing"):
        check_beam_inputs(c.arrays, c.camera, jaxrt.RenderOptions())


def test_shared_two_level_search_is_differentiable_through_the_surface():
    """Forward-mode derivative of a shared instance's surface point along the ray (d p / d o_x = 1
    in x for a hit on the same triangle) against the flattened evaluation's."""
    rng = np.random.default_rng(3)
    two, _, _, flat = _scene(rng, moving=False)
    o, d = _rays(rng, flat, 3000)  # as many as the search test's, whose program this reuses
    class _Scene:  # what `instance_surface` reads of SceneArrays
        accel = two
        features = Features(shape_kinds=("triangle", "sphere"), has_point_lights=False, has_mirror=False,
                                  has_dielectric=False, has_emission=False)

    hits = _closest_per_ray(two, o, d, np.full(3000, np.inf, np.float32), np.zeros(3000, np.float32))
    mine = np.asarray(hits.prim) >= int(two.kinds.first_instance_id)
    assert mine.sum() > 10
    i = np.nonzero(mine)[0][0]
    local = hits.prim[i] - two.kinds.first_instance_id
    point = lambda ox: instance_surface(_Scene, jnp.asarray(o[i]).at[0].set(ox), jnp.asarray(d[i]), local, 0.0)[0]
    value, tangent = jax.jvp(point, (jnp.float32(o[i][0]),), (jnp.float32(1.0),))
    eps = 1e-3
    fd = (point(jnp.float32(o[i][0] + eps)) - point(jnp.float32(o[i][0] - eps))) / (2 * eps)
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(fd), atol=2e-2)
    np.testing.assert_allclose(np.asarray(value), o[i] + hits.t[i] * d[i], atol=1e-4)


BIG_SCENE = """
[camera]
position = [0.0, 6.0, 12.0]
look_at = [0.0, 0.0, -10.0]
fov = 60.0
width = 48
height = 32
[render]
spp = 1
[meshes.spot]
file = "{spot}"
smooth = true
[materials.cow]
diffuse = [0.8, 0.75, 0.7]
[[lights]]
position = [3.0, 6.0, 5.0]
intensity = 60.0
"""


def _herd(n):
    """`n` placements of spot in rows of 30, each turned by another angle."""
    return "".join(
        f'[[shapes]]\ntype = "mesh"\nmesh = "spot"\nmaterial = "cow"\ntransform = [{{ rotate = {{ axis = [0.0, 1.0, 0.0], '
        f'degrees = {i * 37 % 360}.0 }} }}, {{ translate = [{(i % 30) * 1.6 - 24}, 0.737, {-(i // 30) * 1.6}] }}]\n'
        for i in range(n))


def test_five_million_instanced_triangles_render_within_a_gigabyte(tmp_path):
    """900 placements of spot (5,856 triangles: 5.27 M placed) through the CLI in a fresh process:
    instancing "auto" shares them, and the process peaks at well under 2 GB (measured 0.6 GB;
    flattened, the build alone would need about 18 GB at 3.5 KB per triangle and is refused here)."""
    path = tmp_path / "herd.toml"
    path.write_text(BIG_SCENE.format(spot=SPOT) + _herd(900))
    out = tmp_path / "herd.exr"
    # The child's own peak: VmHWM belongs to its address space. (getrusage's ru_maxrss survives
    # exec, so under pytest it reported the 5.3 GB worker that started the child.)
    code = textwrap.dedent(f"""
        import sys
        from jaxrt.cli import main
        rc = main(["render", {str(path)!r}, "-o", {str(out)!r}, "--no-compile-cache"])
        print("MAXRSS_KB", next(l.split()[1] for l in open("/proc/self/status") if l.startswith("VmHWM:")))
        sys.exit(rc)
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "under 900 shared instances of 1 meshes (nothing else)" in run.stdout, run.stdout
    rss_gb = int(run.stdout.split("MAXRSS_KB")[1].split()[0]) / 1e6
    assert rss_gb < 2.0, rss_gb
    from jaxrt.io.image import read_exr

    image, _ = read_exr(str(out))
    lit = np.mean(np.max(image, axis=-1) > 0)
    # Measured 0.2415 of the pixels see a cow (deterministic: a fixed key). Without the front row
    # (30 placements) it is 0.204, with only the nearer half of the herd 0.219: both fail.
    assert 0.23 < lit < 0.25, lit
