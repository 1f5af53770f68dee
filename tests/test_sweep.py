"""Sweeps and sharding: a sweep's variants against single renders and closed forms; the same bits on
one or two host devices (conftest forces two); bitwise equality with single renders when FMA
contraction is off (in a subprocess: the setting is read when JAX starts)."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt.render import DIM_FILM
from jaxrt.sampling.samplers import sample_2d

from conftest import REPO
from test_render import np_camera_ray

OPTS = jaxrt.RenderOptions(spp=2, tile_size=8, batch=64, replicates=2)  # replicates: for the adaptive render
FOCUS = np.array([2.5, 3.0, 3.7, 4.4, 5.0], np.float32)


@pytest.fixture(scope="module")
def lens_scene():
    return jaxrt.compile_scene(jaxrt.load_scene(os.path.join(REPO, "scenes", "distributed.toml")), width=16, height=16)


@pytest.fixture(scope="module")
def focus_sweep(lens_scene):
    return jaxrt.sweep(lens_scene, {"camera.focus_distance": FOCUS}, jax.random.key(3), OPTS)


def _ulps(a, b):
    return np.abs(a.view(np.int32).astype(np.int64) - b.view(np.int32).astype(np.int64))


def test_sweep_equals_single_renders_and_does_not_depend_on_its_size(lens_scene, focus_sweep):
    p = jaxrt.parameter(lens_scene, "camera.focus_distance")
    key = jax.random.key(3)
    for k, v in enumerate(FOCUS):
        single = jaxrt.render_tiles(*p.set(lens_scene.arrays, lens_scene.camera, jnp.float32(v)), key, OPTS).image
        # FMA contraction differs between the vmapped and the single program (bit for bit without
        # FMA: the subprocess test below). Measured: 0-7% of pixels differ, most by 1-7 ULP, at
        # most 84 ULP (7.7e-6 relative, where the rounding passes through a glossy reflection); a
        # variant rendered at another focus distance differs by far more (asserted below).
        rel = np.abs(focus_sweep.images[k] - single) / np.maximum(np.abs(single), 1e-6)
        assert rel.max() <= 1e-4, (k, rel.max(), _ulps(focus_sweep.images[k], single).max())
        assert np.mean(focus_sweep.images[k] == single) > 0.9
    assert not np.array_equal(focus_sweep.images[0], focus_sweep.images[-1])
    # a variant's bits do not depend on the other variants (chunks are always full)
    alone = jaxrt.sweep(lens_scene, {"camera.focus_distance": FOCUS[3:4]}, key, OPTS)
    np.testing.assert_array_equal(alone.images[0], focus_sweep.images[3])
    assert focus_sweep.complete and focus_sweep.values["camera.focus_distance"].shape == (5,)


def test_a_sweep_through_the_wavefront_equals_single_renders():
    """A mesh's BVH runs as the wavefront, whose sweep calls take whole queues of up to
    CALL_SAMPLES samples (not one 64-pixel batch: its 128 rays filled 1/64 of a wave). The
    variants match single renders as above, and the bits do not depend on the other variants."""
    from jaxrt.wavefront import uses_wavefront

    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "textured_focus.toml"))
    spot = jaxrt.MeshInstance(mesh="spot", material="plain", transform=({"translate": [-0.8, 0.5, 0.0]},))
    scene = scene.replace(materials={**scene.materials, "plain": jaxrt.Material(diffuse=0.7)},
                          meshes={"spot": jaxrt.MeshAsset(file=os.path.join(REPO, "jaxrt", "data", "spot.obj"))},
                          shapes=list(scene.shapes) + [spot])
    c = jaxrt.compile_scene(scene, width=24, height=16)
    assert uses_wavefront(c.arrays, OPTS)
    key, focus = jax.random.key(4), FOCUS[:3]
    swept = jaxrt.sweep(c, {"camera.focus_distance": focus}, key, OPTS)
    p = jaxrt.parameter(c, "camera.focus_distance")
    for k, v in enumerate(focus):
        single = jaxrt.render_tiles(*p.set(c.arrays, c.camera, jnp.float32(v)), key, OPTS).image
        rel = np.abs(swept.images[k] - single) / np.maximum(np.abs(single), 1e-6)
        assert rel.max() <= 1e-4 and np.mean(swept.images[k] == single) > 0.9, (k, rel.max())
    alone = jaxrt.sweep(c, {"camera.focus_distance": focus[1:2]}, key, OPTS)
    np.testing.assert_array_equal(alone.images[0], swept.images[1])


@pytest.mark.skipif(jax.local_device_count() < 2, reason="needs two host devices (tests/conftest.py forces them)")
def test_two_devices_give_the_same_bits_as_one(lens_scene, focus_sweep):
    key = jax.random.key(3)
    two = jaxrt.sweep(lens_scene, {"camera.focus_distance": FOCUS}, key, OPTS, devices=2)
    assert two.devices == 2
    np.testing.assert_array_equal(two.images, focus_sweep.images)
    adaptive = jaxrt.AdaptiveOptions(error=0.05, max_spp=8)
    one = jaxrt.render_tiles(lens_scene.arrays, lens_scene.camera, key, OPTS, adaptive=adaptive)
    both = jaxrt.render_tiles(lens_scene.arrays, lens_scene.camera, key, OPTS, adaptive=adaptive, devices=2)
    assert one.rounds > 0
    np.testing.assert_array_equal(both.image, one.image)
    np.testing.assert_array_equal(both.sample_count, one.sample_count)


def test_light_and_albedo_sweep_match_the_closed_form(key):
    """Zipped sweep of a point light's position and the albedo, each variant against
    L = albedo / pi * I cos(theta) / r^2 at the film samples the renderer used."""
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "quad_point_light.toml"))
    c = jaxrt.compile_scene(scene, width=16, height=16)
    spp = 4
    opts = jaxrt.RenderOptions(spp=spp, tile_size=8, batch=64)
    positions = np.array([[0.3, 1.0, 0.2], [-0.5, 0.7, 0.4], [0.6, 1.5, -0.6]])
    albedo = np.array([0.5, 0.2, 0.9])
    result = jaxrt.sweep(c, {"lights[0].position": positions, "materials.grey.diffuse": albedo}, key, opts)
    cam, intensity = dataclasses.replace(scene.camera, width=16, height=16), scene.lights[0].intensity[0]
    h, w = 16, 16
    pid = np.arange(h * w)
    n_points = opts.replicate_size  # the camera's point set is one replicate's
    u = np.asarray(jax.vmap(lambda p: jax.vmap(lambda s: sample_2d("sobol", key, p, s, n_points, jnp.uint32(DIM_FILM)))(
        jnp.arange(spp, dtype=jnp.uint32)))(pid))
    xs, ys = (pid % w)[:, None] + u[..., 0], (pid // w)[:, None] + u[..., 1]
    o, d = np_camera_ray(cam, xs, ys)
    p = o + (-o[1] / d[..., 1])[..., None] * d
    inside = (np.abs(p[..., 0]) <= 1) & (np.abs(p[..., 2]) <= 1)
    for k in range(3):
        to_l = positions[k] - p
        r2 = np.sum(to_l**2, -1)
        exact = np.where(inside, albedo[k] / np.pi * intensity * to_l[..., 1] / np.sqrt(r2) / r2, 0).mean(1).reshape(h, w)
        img = result.images[k][..., 0]
        interior = exact > 0.05 * exact.max()
        np.testing.assert_allclose(img[interior], exact[interior], rtol=1e-3)


def test_grid_crosses_and_bad_sweeps_are_refused(lens_scene):
    params, values = jaxrt.sweep_values(lens_scene, {"camera.fov": [30, 40, 50], "camera.aperture": [0.0, 0.1]}, grid=True)
    assert [len(v) for v in values] == [6, 6]
    np.testing.assert_array_equal(values[0], [30, 30, 40, 40, 50, 50])
    np.testing.assert_array_equal(values[1], np.float32([0, 0.1, 0, 0.1, 0, 0.1]))
    vec = jaxrt.parameter(lens_scene, "materials.red.diffuse").values([0.2, 0.4], "x")
    assert vec.shape == (2, 3) and np.all(vec[1] == np.float32(0.4))  # a scalar is grey
    cases = [
        ({"camera.fov": [30, 40], "camera.aperture": [0.0, 0.1, 0.2]}, "same number of values"),
        ({"shapes[0].radius": [1, 2]}, "geometry"),
        ({"materials.gold.diffuse": [1]}, "floor, red"),
        ({"camera.position": [[1, 2]]}, r"shape \(3,\)"),
        ({"lights[7].radiance": [1]}, r"3 light\(s\)"),
        ({"camera.fov": [np.nan]}, "finite"),
    ]
    for spec, fragment in cases:
        with pytest.raises(jaxrt.JaxrtError, match=fragment):
            jaxrt.sweep_values(lens_scene, spec)


def test_aperture_sweep_on_a_pinhole_scene_compiles_the_lens(key):
    c = jaxrt.compile_scene(jaxrt.load_scene(os.path.join(REPO, "scenes", "quad_point_light.toml")), width=8, height=8)
    assert not c.camera.thin_lens
    params, values = jaxrt.sweep_values(c, {"camera.aperture": [0.0, 0.3]})
    _, camera = jaxrt.params.prepare(c, params, values)
    assert camera.thin_lens


_BITWISE_SCRIPT = """
import sys, numpy as np, jax, jax.numpy as jnp
import jaxrt
jaxrt.configure_host(bitwise=True)
c = jaxrt.compile_scene(jaxrt.load_scene(sys.argv[1]), width=16, height=16)
opts = jaxrt.RenderOptions(spp=2, tile_size=8, batch=64)
focus = np.array([2.5, 3.7, 5.0], np.float32)
key = jax.random.key(3)
sweep = jaxrt.sweep(c, {"camera.focus_distance": focus}, key, opts)
p = jaxrt.parameter(c, "camera.focus_distance")
for k, v in enumerate(focus):
    single = jaxrt.render_tiles(*p.set(c.arrays, c.camera, jnp.float32(v)), key, opts).image
    assert np.array_equal(sweep.images[k], single), (k, float(np.abs(sweep.images[k] - single).max()))
print("bitwise", jaxrt.bitwise_mode())
"""


def test_without_fma_a_sweep_equals_single_renders_bit_for_bit():
    r = subprocess.run([sys.executable, "-c", _BITWISE_SCRIPT, os.path.join(REPO, "scenes", "distributed.toml")],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "bitwise True" in r.stdout


def test_configure_host_refuses_once_jax_has_started():
    jnp.zeros(1).block_until_ready()
    with pytest.raises(RuntimeError, match="before the first JAX computation"):
        jaxrt.configure_host(devices=5)


def test_cli_sweep_writes_every_variant_a_contact_sheet_and_a_manifest(tmp_path):
    out = tmp_path / "focus"
    scene = os.path.join(REPO, "scenes", "quad_point_light.toml")
    cmd = [sys.executable, "-m", "jaxrt.cli", "sweep", scene, "--param", "lights[0].position=-0.5,1,0:0.5,1,0:3",
           "--width", "16", "--height", "12", "--spp", "1", "-o", str(out), "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    images = [jaxrt.read_exr(str(out / f"variant_{k:03d}.exr"))[0] for k in range(3)]
    assert all(im.shape == (12, 16, 3) and np.isfinite(im).all() for im in images)
    # the light moves from -x to +x: the bright spot follows it
    col = [np.argmax(im[..., 0].sum(axis=0)) for im in images]
    assert col[0] < col[1] < col[2], col
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["sweep"]["values"]["lights[0].position"] == [[-0.5, 1, 0], [0, 1, 0], [0.5, 1, 0]]
    assert manifest["fma_contraction"] is False and manifest["complete"] is True
    assert (out / "contact_sheet.png").stat().st_size > 0
    bad = subprocess.run(cmd[:5] + ["--param", "shapes[0].corner=0:1:2", "-o", str(tmp_path / "no")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "geometry" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "no").exists()


def test_cli_value_syntax():
    from jaxrt.cli import parse_values

    np.testing.assert_allclose(parse_values("2:6:5", "x"), [2, 3, 4, 5, 6])
    np.testing.assert_allclose(parse_values("0,1,2:4,1,2:3", "x"), [[0, 1, 2], [2, 1, 2], [4, 1, 2]])
    np.testing.assert_allclose(parse_values("0.1,0.5,2", "x"), [0.1, 0.5, 2])
    np.testing.assert_allclose(parse_values("3:3:1", "x"), [3])
    for bad in ("2:6", "2:6:0", "a:b:3", "0,1:2:3", "1:2:3:4", ""):
        with pytest.raises(jaxrt.JaxrtError, match="--param p: expected START:STOP:COUNT"):
            parse_values(bad, "--param p")
