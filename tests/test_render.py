"""Renders against closed-form radiance, predicted image positions, analytic series, and themselves
(determinism, tiling, interrupts, derivatives)."""

import dataclasses
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt.integrator import trace_ray
from jaxrt.render import DIM_FILM
from jaxrt.sampling.samplers import sample_2d

from conftest import REPO, run_cli


def small_options(**kw):
    return jaxrt.RenderOptions(**{"spp": 1, "tile_size": 16, **kw})


# ---------------------------------------------------------------- camera model, independent numpy


def np_camera_frame(cam: jaxrt.Camera):
    """float64 reference of the documented camera: eye, forward, right, up, tan half-extents x and y."""
    pos, at, up = (np.asarray(v, np.float64) for v in (cam.position, cam.look_at, cam.up))
    f = (at - pos) / np.linalg.norm(at - pos)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = np.tan(np.deg2rad(cam.fov) / 2)
    tx, ty = (t * cam.width / cam.height, t) if cam.fov_axis == "y" else (t, t * cam.height / cam.width)
    return pos, f, r, u, tx, ty


def np_camera_ray(cam: jaxrt.Camera, x, y):
    """Rays of the documented pixel convention (row 0 at the top, +x to the right)."""
    pos, f, r, u, tx, ty = np_camera_frame(cam)
    sx = (2 * x / cam.width - 1) * tx
    sy = (1 - 2 * y / cam.height) * ty
    d = f + sx[..., None] * r + sy[..., None] * u
    return pos, d / np.linalg.norm(d, axis=-1, keepdims=True)


def np_project(cam: jaxrt.Camera, p):
    pos, f, r, u, tx, ty = np_camera_frame(cam)
    q = np.asarray(p) - pos
    return (q @ r / (q @ f) / tx + 1) * cam.width / 2, (1 - q @ u / (q @ f) / ty) * cam.height / 2


def mean_at_film_samples(radiance, cam: jaxrt.Camera, key, options):
    """Each pixel's mean of `radiance(x, y)` (film coordinates) over the very film samples the
    renderer takes (the documented key derivation; the camera's point set is one replicate's): (h, w)."""
    h, w = cam.height, cam.width
    pid = np.arange(h * w)
    film = lambda p, s: sample_2d("sobol", key, p, s, options.replicate_size, jnp.uint32(DIM_FILM))
    u = np.asarray(jax.vmap(lambda p: jax.vmap(lambda s: film(p, s))(jnp.arange(options.spp, dtype=jnp.uint32)))(pid))
    return radiance((pid % w)[:, None] + u[..., 0], (pid // w)[:, None] + u[..., 1]).mean(axis=1).reshape(h, w)


def pixel_integrals(radiance, cam: jaxrt.Camera, n: int):
    """Each pixel's mean of `radiance(x, y)` over n x n stratified points: (h, w)."""
    g = (np.arange(n) + 0.5) / n
    gx, gy = np.meshgrid(g, g)
    return np.array([[radiance(i + gx, j + gy).mean() for i in range(cam.width)] for j in range(cam.height)])


def blob_centroid(image):
    w = image.sum(axis=-1)
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    return (w * (xs + 0.5)).sum() / w.sum(), (w * (ys + 0.5)).sum() / w.sum()


# ---------------------------------------------------------------- radiometry


def test_diffuse_quad_under_point_light_matches_closed_form(key):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "quad_point_light.toml"))
    c = jaxrt.compile_scene(scene)
    spp = 16
    # RenderOptions is static pytree data: jit needs no static_argnums, and gives the same bits
    img = np.asarray(jax.jit(jaxrt.render)(c.arrays, c.camera, key, small_options(spp=spp)))
    np.testing.assert_array_equal(img, jax.jit(jaxrt.render, static_argnums=3)(c.arrays, c.camera, key, small_options(spp=spp)))
    cam, light = scene.camera, scene.lights[0]
    albedo, intensity = 0.5, light.intensity[0]
    lp = np.asarray(light.position)

    def radiance(x, y):
        o, d = np_camera_ray(cam, x, y)
        t = -o[1] / d[..., 1]
        p = o + t[..., None] * d
        inside = (np.abs(p[..., 0]) <= 1) & (np.abs(p[..., 2]) <= 1)
        to_l = lp - p
        r2 = np.sum(to_l**2, -1)
        cos = to_l[..., 1] / np.sqrt(r2)
        return np.where(inside, albedo / np.pi * intensity * cos / r2, 0.0)

    # (1) the same film samples the renderer used (documented key derivation): float32 vs float64 only
    same = mean_at_film_samples(radiance, cam, key, small_options(spp=spp))
    interior = same > 0.05 * same.max()
    np.testing.assert_allclose(img[..., 0][interior], same[interior], rtol=1e-3)
    # (2) converged: against the pixel integral (64 x 64 stratified points per pixel), image mean within 1%
    exact = pixel_integrals(radiance, cam, 64)
    assert abs(img[..., 0].mean() / exact.mean() - 1) < 0.01
    np.testing.assert_allclose(img[..., 0], img[..., 1])


def test_mirror_shows_reflection_at_predicted_position(key):
    cam = jaxrt.Camera(position=(0.0, 0.0, 4.0), look_at=(0.0, 0.0, 0.0), fov=40.0, width=64, height=48)
    scene = jaxrt.Scene(
        camera=cam,
        materials={"mirror": jaxrt.Material(diffuse=0.0, mirror=1.0), "lamp": jaxrt.Material(diffuse=0.0, emission=1.0)},
        shapes=(jaxrt.Quad(corner=(-10, -10, 0), edge_u=(20, 0, 0), edge_v=(0, 20, 0), material="mirror"),
                # behind the camera: visible only in the mirror z = 0, as its image at z = -5
                jaxrt.Sphere(center=(0.6, 0.35, 5.0), radius=0.08, material="lamp")),
    )
    c = jaxrt.compile_scene(scene)
    img = np.asarray(jaxrt.render(c.arrays, c.camera, key, small_options(spp=16, max_depth=2)))
    x, y = np_project(cam, np.array([0.6, 0.35, -5.0]))
    cx, cy = blob_centroid(img)
    assert abs(cx - x) < 0.25 and abs(cy - y) < 0.25, ((cx, cy), (x, y))
    # with max_depth 1 the mirror's reflection is not traced: nothing is visible
    img1 = np.asarray(jaxrt.render(c.arrays, c.camera, key, small_options(max_depth=1)))
    assert img1.max() == 0.0


def test_transform_hierarchy_places_object_at_predicted_position(key):
    cam = jaxrt.Camera(position=(0.0, 0.0, 6.0), look_at=(0.0, 0.0, 0.0), fov=45.0, width=64, height=64)
    leaf = jaxrt.Sphere(center=(0.5, 0.0, 0.0), radius=0.1, transform=({"scale": 1.5},))
    mid = jaxrt.Group(transform=({"rotate": {"axis": (0, 0, 1), "degrees": 90.0}}, {"translate": (0.0, 0.0, 1.0)}), children=(leaf,))
    top = jaxrt.Group(material="lamp", transform=({"translate": (-0.8, -0.3, 0.0)},), children=(mid,))
    scene = jaxrt.Scene(camera=cam, materials={"lamp": jaxrt.Material(diffuse=0.0, emission=1.0)}, shapes=(top,))
    c = jaxrt.compile_scene(scene)
    img = np.asarray(jaxrt.render(c.arrays, c.camera, key, small_options(spp=16)))
    # by hand: scale 1.5 -> (0.75, 0, 0); rotate 90 deg about z -> (0, 0.75, 0); + (0, 0, 1); + (-0.8, -0.3, 0)
    world = np.array([-0.8, 0.45, 1.0])
    x, y = np_project(cam, world)
    cx, cy = blob_centroid(img)
    assert abs(cx - x) < 0.25 and abs(cy - y) < 0.25, ((cx, cy), (x, y))
    # the image of the sphere (radius 0.15 after scaling) covers the predicted area in pixels
    area = (img[..., 0] > 0).sum()
    focal = cam.height / 2 / np.tan(np.deg2rad(cam.fov) / 2)
    predicted = np.pi * (0.15 * focal / (6.0 - 1.0)) ** 2
    assert abs(img[..., 0].sum() / predicted - 1) < 0.1 and area > 0.8 * predicted


def _center_ray_radiance(scene, **kw):
    c = jaxrt.compile_scene(scene)
    o, d = jnp.array([0.0, 0.0, 0.0]), jnp.array([0.0, 0.0, -1.0])
    return float(jax.jit(lambda s: trace_ray(s, o, d, jaxrt.RenderOptions(**kw)))(c.arrays)[0])


@pytest.mark.parametrize("max_depth,min_throughput", [(5, 0.0), (64, 0.01), (64, 0.2), (1, 0.0)])
def test_adaptive_depth_control_truncates_the_mirror_series(max_depth, min_throughput):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "hall_of_mirrors.toml"))
    r, le = 0.8, 0.1
    # interactions at depths k = 0, 1, ... with throughput r^k; a child is traced while
    # k < max_depth and r^k > min_throughput
    k = 0
    while k + 1 < max_depth and r ** (k + 1) > min_throughput:
        k += 1
    expected = le * sum(r**j for j in range(k + 1))
    got = _center_ray_radiance(scene, max_depth=max_depth, min_throughput=min_throughput)
    assert got == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("max_depth", [3, 5, 9])
def test_glass_slab_follows_both_fresnel_branches(max_depth):
    """Whitted's two rays per hit: transmission through a slab is (1-F)^2 * sum F^(2j) at normal incidence."""
    n = 1.5
    box = jaxrt.MeshAsset(vertices=((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),
                          faces=((0, 2, 1), (0, 3, 2), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4), (3, 7, 6), (3, 6, 2),
                                 (0, 4, 7), (0, 7, 3), (1, 2, 6), (1, 6, 5)))
    scene = jaxrt.Scene(
        materials={"glass": jaxrt.Material(diffuse=0.0, transmission=1.0, ior=n), "lamp": jaxrt.Material(diffuse=0.0, emission=1.0)},
        meshes={"box": box},
        shapes=(jaxrt.MeshInstance(mesh="box", material="glass",
                                   transform=({"translate": (-0.5, -0.5, 0.0)}, {"scale": (10.0, 10.0, 0.5)}, {"translate": (0.0, 0.0, -1.5)})),
                jaxrt.Quad(corner=(-5, -5, -4), edge_u=(10, 0, 0), edge_v=(0, 10, 0), material="lamp")),
    )
    f = ((n - 1) / (n + 1)) ** 2
    # camera ray: front face (depth 0), back face (1), 2j more internal bounces, the lamp at depth 2 + 2j
    expected = sum((1 - f) ** 2 * f ** (2 * j) for j in range(max_depth) if 2 + 2 * j < max_depth)
    got = _center_ray_radiance(scene, max_depth=max_depth, min_throughput=0.0)
    assert got == pytest.approx(expected, rel=1e-5)


# ---------------------------------------------------------------- purity, determinism, tiling


@pytest.fixture(scope="module")
def materials_scene():
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "materials.toml"))
    return jaxrt.compile_scene(scene, width=40, height=24)


def test_same_key_same_bits_and_tiling_does_not_matter(materials_scene, key):
    c = materials_scene
    opts = small_options(spp=2, tile_size=16)
    a = jaxrt.render_tiles(c.arrays, c.camera, key, opts)
    b = jaxrt.render_tiles(c.arrays, c.camera, key, opts)
    assert a.complete and np.array_equal(a.image, b.image)
    other_tiles = jaxrt.render_tiles(c.arrays, c.camera, key, small_options(spp=2, tile_size=8))
    assert np.array_equal(a.image, other_tiles.image)
    # batches of 64 (another compiled program) and the default 256: the same bits
    other_batch = jaxrt.render_tiles(c.arrays, c.camera, key, small_options(spp=2, tile_size=8, batch=64))
    assert opts.batch == 256 and np.array_equal(a.image, other_batch.image)
    # one batch per host call, or several one after another in a call (the default here: 8 of its 15): the same bits
    one_per_call = jaxrt.render_tiles(c.arrays, c.camera, key, small_options(spp=2, tile_size=8, batch=64),
                                      batches_per_call=1)
    assert other_batch.tiles_total < one_per_call.tiles_total and np.array_equal(a.image, one_per_call.image)
    pure = np.asarray(jax.jit(jaxrt.render, static_argnums=3)(c.arrays, c.camera, key, opts))
    assert np.array_equal(a.image, pure)
    other_key = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(99), opts)
    assert not np.array_equal(a.image, other_key.image)
    assert np.isfinite(a.image).all()


def test_the_wavefront_traces_the_ray_trees_of_the_stack_path_and_a_split_queue_gives_its_bits(materials_scene, key,
                                                                                               monkeypatch):
    """`jaxrt.wavefront` against the per-sample stack path (`schedule="per_sample"`) on a
    scene with mirror, glass and glossy rays to depth 5: the same rays, their radiance summed in
    another order (breadth first, not depth first), so the images agree to float32 rounding
    except where a 1-ulp change of a ray flips a hit at an edge, which refraction amplifies
    (measured over keys 0-2: 4-10 of 960 pixels off by more than 0.1%, the image means 1.5e-6 to
    5.8e-6 apart). A queue that lost a level of the trees (a bug met while writing it: the
    grandchildren of a wave were skipped) moved 8% of the pixels by up to 1.8 and the mean by
    4.6%; it fails both checks. A call split into several queues (`QUEUE_RAYS`) gives the same bits."""
    c = materials_scene
    opts = small_options(spp=2, max_depth=5, schedule="wavefront")
    wave = jaxrt.render_tiles(c.arrays, c.camera, key, opts).image
    stack = jaxrt.render_tiles(c.arrays, c.camera, key, dataclasses.replace(opts, schedule="per_sample")).image
    relative = np.abs(wave - stack).max(axis=-1) / np.maximum(np.abs(stack).max(axis=-1), 1e-3)
    assert (relative > 1e-3).mean() <= 0.02, (relative > 1e-3).mean()
    assert abs(wave.mean() - stack.mean()) <= 2e-5 * stack.mean()
    from jaxrt import wavefront

    monkeypatch.setattr(wavefront, "QUEUE_RAYS", wavefront.WAVE_RAYS * 4)  # several queues per call
    split = np.asarray(jax.jit(lambda s, cam, k: jaxrt.render(s, cam, k, opts))(c.arrays, c.camera, key))
    assert np.array_equal(wave, split)


def test_interrupt_keeps_finished_tiles(materials_scene, key):
    c = materials_scene
    opts = small_options(spp=2, tile_size=8, batch=64)  # a batch is one 8 x 8 tile, one per call
    # (one call per batch for both: one compiled program; that the split into calls does not
    # change the bits is test_same_key_same_bits_and_tiling_does_not_matter's)
    full = jaxrt.render_tiles(c.arrays, c.camera, key, opts, batches_per_call=1)

    def stop_after_two(done, total):
        if done == 2:
            raise KeyboardInterrupt

    part = jaxrt.render_tiles(c.arrays, c.camera, key, opts, on_tile=stop_after_two, batches_per_call=1)
    assert part.interrupted and part.tiles_done == 2 and not part.complete
    assert part.done.sum() == 2 * 64
    np.testing.assert_array_equal(part.image[part.done], full.image[part.done])
    assert (part.image[~part.done] == 0).all()


@pytest.mark.parametrize("devices", [1, 2])
def test_cli_interrupt_writes_partial_exr(tmp_path, monkeypatch, capsys, devices):
    import jaxrt.cli

    if devices > jax.local_device_count():
        pytest.skip("needs two host devices (tests/conftest.py forces them)")
    real = jaxrt.render_tiles

    def interrupted(*args, **kw):
        def stop(done, total):
            if done == 1:
                raise KeyboardInterrupt
        return real(*args, **kw, on_tile=stop, batches_per_call=1)  # (32 x 32 is one call by default)

    monkeypatch.setattr(jaxrt, "render_tiles", interrupted)
    out = tmp_path / "part.exr"
    code = jaxrt.cli.main(["render", os.path.join(REPO, "scenes", "hall_of_mirrors.toml"), "-o", str(out),
                           "--width", "32", "--height", "32", "--tile-size", "16", "--no-progress",
                           "--devices", str(devices)])
    assert code == 130
    image, header = jaxrt.read_exr(str(out))
    # a batch of 256 pixels is one 16 x 16 tile and a call takes one per device: the first call's
    # tiles are written, the rest are 0
    assert header["jaxrt_partial"] == "1" and header["jaxrt_tiles_done"] == f"1/{4 // devices}"
    width = 16 * devices
    assert (image[:16, :width] > 0).all() and (image[16:, :] == 0).all() and (image[:16, width:] == 0).all()
    assert (tmp_path / "part.png").exists()
    assert "interrupted" in capsys.readouterr().err


def test_exr_round_trip_and_png_preview(tmp_path):
    img = np.random.default_rng(0).uniform(0, 4, (5, 7, 3)).astype(np.float32)
    p = tmp_path / "x.exr"
    jaxrt.write_exr(str(p), img, extra_channels={"spp": np.full((5, 7), 3.0)}, attributes={"note": "hi"})
    back, header = jaxrt.read_exr(str(p))
    assert np.array_equal(back, img) and header["note"] == "hi"
    np.testing.assert_array_equal(header["channels_data"]["spp"], 3.0)
    assert oct(p.stat().st_mode & 0o777) != "0o600"
    from PIL import Image

    png = tmp_path / "x.png"
    jaxrt.write_png(str(png), np.array([[[0.0, 0.5, 1.0], [np.nan, 2.0, 0.0031308]]], np.float32))
    px = np.asarray(Image.open(png))
    assert px[0, 0].tolist() == [0, 188, 255]  # sRGB(0.5) = 0.7354 -> 188
    assert px[0, 1].tolist() == [255, 0, 255]  # NaN is flagged magenta
    assert [f.name for f in tmp_path.iterdir() if f.name.startswith(".tmp")] == []


# ---------------------------------------------------------------- derivatives and sweeps


def test_forward_mode_derivatives_match_finite_differences(key):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "quad_point_light.toml"))
    c = jaxrt.compile_scene(scene, width=16, height=16)
    opts = small_options(spp=2)

    def image_at(cam_y, intensity_scale):
        cam = eqx.tree_at(lambda k: k.position, c.camera, c.camera.position.at[1].set(cam_y))
        arrays = eqx.tree_at(lambda a: a.light_intensity, c.arrays, c.arrays.light_intensity * intensity_scale)
        return jaxrt.render(arrays, cam, key, opts)

    f = jax.jit(image_at)
    y0 = 3.0
    _, d_int = jax.jvp(lambda s: f(y0, s), (1.0,), (1.0,))
    eps = 0.25
    fd_int = (f(y0, 1 + eps) - f(y0, 1 - eps)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(d_int), np.asarray(fd_int), rtol=1e-4, atol=1e-6)
    _, d_cam = jax.jvp(lambda y: f(y, 1.0), (y0,), (1.0,))
    h = 1e-2
    fd_cam = np.asarray((f(y0 + h, 1.0) - f(y0 - h, 1.0)) / (2 * h))
    base = np.asarray(f(y0, 1.0))
    # away from the quad's silhouette (where visibility changes), the derivative is smooth
    inner = np.zeros(base.shape[:2], bool)
    inner[4:12, 4:12] = True
    np.testing.assert_allclose(np.asarray(d_cam)[inner], fd_cam[inner], rtol=2e-2, atol=1e-4)
    assert np.abs(np.asarray(d_cam)[inner]).max() > 1e-3


def test_vmapped_sweep_equals_loop_of_renders(key):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "quad_point_light.toml"))
    c = jaxrt.compile_scene(scene, width=12, height=12)
    opts = small_options()
    fovs = jnp.array([30.0, 50.0, 70.0])

    def with_fov(fov):
        cam = eqx.tree_at(lambda k: k.fov, c.camera, jnp.asarray(fov, jnp.float32))
        return jaxrt.render(c.arrays, cam, key, opts)

    batch = np.asarray(jax.jit(jax.vmap(with_fov))(fovs))
    single = jax.jit(with_fov)
    for i, fov in enumerate(fovs):
        np.testing.assert_allclose(batch[i], np.asarray(single(fov)), rtol=1e-6, atol=1e-7)
    assert not np.allclose(batch[0], batch[2])


# ---------------------------------------------------------------- the CLI's default scene


def test_cli_default_scene_writes_finite_exr_and_png_and_a_second_run_compiles_nothing(tmp_path):
    """The README's first command, as a fresh process: the installed entry point, with nothing
    shared with other tests but an empty compile cache of its own. Run again in another fresh
    process, it loads every program from that cache, compiles none, and writes the same bits."""
    import re
    import subprocess
    import sys

    def run(folder):
        folder.mkdir()
        r = subprocess.run([sys.executable, "-m", "jaxrt.cli", "render", "--no-progress",
                            "--compile-cache", str(tmp_path / "cache")], cwd=folder,
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr
        hits, compiled = map(int, re.search(r"\((\d+) programs? from the cache, (\d+) compiled\)", r.stdout).groups())
        return r, hits, compiled

    r, hits, compiled = run(tmp_path / "first")
    assert hits == 0 and compiled > 0, r.stdout
    image, header = jaxrt.read_exr(str(tmp_path / "first" / "render.exr"))
    assert image.shape == (240, 320, 3) and np.isfinite(image).all() and image.mean() > 0.01
    assert header["jaxrt_partial"] == "0"
    assert (tmp_path / "first" / "render.png").stat().st_size > 1000
    assert "compile" in r.stdout and "render" in r.stdout

    r, hits, compiled_again = run(tmp_path / "second")
    assert (hits, compiled_again) == (compiled, 0), r.stdout
    np.testing.assert_array_equal(jaxrt.read_exr(str(tmp_path / "second" / "render.exr"))[0], image)


def test_every_structure_renders_the_brute_force_image(key):
    """Selected from the scene's [render] table (as the CLI's --accel does), each structure finds the
    same primitives, so the images agree with brute force's (pixels at exact ties aside, none here)."""
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "materials.toml"))
    images = {}
    params = {"octree": dict(keep_at_intermediate=True, max_leaf_size=2), "kdtree": dict(intersection_cost=20.0),
              "bvh_stack": dict(volume="obb")}
    # nested_grid and bsp share the k-d tree's and octree's traversal (their builds are checked against brute force)
    names = [n for n in jaxrt.accel.ACCEL_BUILDERS if n not in ("nested_grid", "bsp")]
    for name in names:
        s = scene.replace(render=jaxrt.RenderSettings(accel=name, max_depth=3, accel_params=params.get(name, {})))
        c = jaxrt.compile_scene(s, width=32, height=16)
        images[name] = np.asarray(jaxrt.render(c.arrays, c.camera, key, small_options(max_depth=3)))
    for name in names:
        np.testing.assert_allclose(images[name], images["brute"], rtol=1e-5, atol=1e-6, err_msg=name)
    assert images["brute"].max() > 0.1


def test_cli_adaptive_render_writes_sample_count_and_variance_channels(tmp_path, capsys):
    out = tmp_path / "cb.exr"
    r = run_cli(["render", os.path.join(REPO, "scenes", "cornell_area_light.toml"),
                 "-o", out, "--width", "16", "--height", "16", "--spp", "4", "--adaptive-error", "0.05",
                 "--max-spp", "16", "--sampler", "stratified", "--replicates", "2", "--filter", "tent", "--light-samples", "2",
                 "--no-progress", "--no-png"], tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    image, header = jaxrt.read_exr(str(out))
    spp = header["channels_data"]["spp"]
    assert spp.min() == 4 and spp.max() == 16 and int(header["jaxrt_adaptive_rounds"]) >= 1
    var = header["channels_data"]["variance.G"]
    assert np.isfinite(var).all() and (var >= 0).all() and var.max() > 0  # 2 replicates of 2 at least: finite
    assert header["jaxrt_replicate_size"] == "2"
    assert header["jaxrt_sampler"] == "stratified" and "adaptive" in r.stdout
    assert not (tmp_path / "cb.png").exists()


def test_manifest_re_renders_the_same_image_and_refuses_a_changed_scene(tmp_path, capsys):
    import json
    import shutil

    scene = tmp_path / "scene.toml"
    shutil.copy(os.path.join(REPO, "scenes", "soft_shadows.toml"), scene)
    cli = lambda *a: run_cli(["render", *a, "--no-progress", "--no-png"], tmp_path, capsys)
    first = tmp_path / "first.exr"
    r = cli(str(scene), "-o", str(first), "--width", "12", "--height", "10", "--spp", "2", "--seed", "7",
            "--aperture", "0.05", "--sampler", "stratified")
    assert r.returncode == 0, r.stderr
    record = json.loads((tmp_path / "first.json").read_text())
    assert record["seed"] == 7 and record["render"]["spp"] == 2 and record["camera"]["aperture"] == 0.05
    assert record["versions"]["jax"] == jax.__version__ and len(record["scene_sha256"]) == 64
    again = tmp_path / "again.exr"
    r = cli("--manifest", str(tmp_path / "first.json"), "-o", str(again))
    assert r.returncode == 0, r.stderr
    a, _ = jaxrt.read_exr(str(first))
    b, _ = jaxrt.read_exr(str(again))
    assert a.shape == (10, 12, 3) and np.array_equal(a, b)
    scene.write_text(scene.read_text().replace("radius = 0.35", "radius = 0.36"))
    r = cli("--manifest", str(tmp_path / "first.json"), "-o", str(tmp_path / "third.exr"))
    assert r.returncode == 2 and "scene_sha256" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "third.exr").exists()
