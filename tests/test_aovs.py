"""AOVs (jaxrt/aovs.py): depth, normal, albedo and primitive id of the camera rays' first hits,
against the closed forms of a sphere before a quad, and drawn from the very camera samples of the
radiance render."""

import dataclasses
import json
import os

import jax
import numpy as np
from conftest import run_cli

import jaxrt
from jaxrt.aovs import render_aovs

ALBEDO = (0.5, 0.3, 0.8)


def _scene(emissive=False):
    """A unit sphere at the origin (id 2) before a 4 x 4 quad at z = -2 (ids 0, 1); the image's
    corners see past the quad. `emissive`: both emit their albedo."""
    glow = lambda albedo: albedo if emissive else (0.0, 0.0, 0.0)
    return jaxrt.Scene(
        camera=jaxrt.Camera(position=(0, 0, 4), look_at=(0, 0, 0), fov=30, width=24, height=16),
        materials={"m": jaxrt.Material(diffuse=ALBEDO, emission=glow(ALBEDO)),
                   "q": jaxrt.Material(diffuse=(0.2, 0.2, 0.2), emission=glow((0.2, 0.2, 0.2)))},
        shapes=(jaxrt.Quad(corner=(-2, -2, -2), edge_u=(4, 0, 0), edge_v=(0, 4, 0), material="q"),
                jaxrt.Sphere(radius=1.0, material="m")),
        render=jaxrt.RenderSettings(spp=8, max_depth=1, sampler="independent"))


def test_aovs_are_the_closed_forms_of_the_first_hits(key):
    scene = _scene()
    c = jaxrt.compile_scene(scene)
    options, _ = jaxrt.options_from_settings(scene.render, "test")
    # stratified: 256 samples in 16 x 16 strata average a smooth function over the square to O(1/256)
    a = render_aovs(c.arrays, c.camera, key, dataclasses.replace(options, sampler="stratified", spp=256))
    # each pixel's mean over its square (a 12 x 12 grid of rays, float64) of the sphere's distance and
    # normal, for the pixels whose whole square sees the sphere
    eye = np.array([0.0, 0.0, 4.0])
    rows, cols = np.mgrid[0:16, 0:24]

    forward, right, up = (np.asarray(v, np.float64) for v in c.camera.basis())
    tx, ty = (float(v) for v in c.camera.half_extent())

    def ray(x, y):  # the pinhole ray through film point (x, y), as camera.generate_ray makes it
        d = forward + (2.0 * x / 24 - 1.0) * tx * right + (1.0 - 2.0 * y / 16) * ty * up
        return d / np.linalg.norm(d)

    def sphere_t(d):
        b = np.dot(eye, d)
        disc = b * b - (np.dot(eye, eye) - 1.0)
        return -b - np.sqrt(disc) if disc > 0 else np.nan

    inside = np.zeros((16, 24), bool)
    depth, normal = np.zeros((16, 24)), np.zeros((16, 24, 3))
    grid = (np.arange(12) + 0.5) / 12
    for r, q in zip(rows.ravel(), cols.ravel()):
        corners = [sphere_t(ray(q + dx, r + dy)) for dx in (0, 1) for dy in (0, 1)]
        if np.all(np.isfinite(corners)):
            hits = [(t, eye + t * d) for d in (ray(q + gx, r + gy) for gx in grid for gy in grid) for t in [sphere_t(d)]]
            inside[r, q] = True
            depth[r, q] = np.mean([t for t, _ in hits])
            normal[r, q] = np.mean([p for _, p in hits], axis=0)
    assert inside.sum() > 40
    # against the square's mean: measured within 5.5e-5 relative in depth and 1.8e-4 in the normals;
    # a one-pixel shift is off by 0.01-0.1 in depth near the rim, and depth from the film instead of
    # the eye by 4
    np.testing.assert_allclose(a["depth"][inside], depth[inside], rtol=5e-4)
    got_n = np.stack([a[f"normal.{k}"] for k in "XYZ"], axis=-1)
    np.testing.assert_allclose(got_n[inside], normal[inside], atol=2e-3)
    albedo = np.stack([a[f"albedo.{k}"] for k in "RGB"], axis=-1)
    np.testing.assert_allclose(albedo[inside], np.broadcast_to(ALBEDO, albedo[inside].shape), rtol=1e-6)
    assert set(np.unique(a["prim_id"][inside])) == {2.0}
    # the corners miss everything: zeros, id -1; the quad's pixels: its albedo, ids 0 or 1
    for aov in ("depth", "normal.Z", "albedo.R"):
        assert a[aov][0, 0] == 0.0
    assert a["prim_id"][0, 0] == -1.0
    def on_quad(x, y):  # the ray through film point (x, y) reaches the quad, past the sphere
        d = ray(x, y)
        p = eye + (-6.0 / d[2]) * d
        return np.isnan(sphere_t(d)) and abs(p[0]) < 2 and abs(p[1]) < 2

    quad = np.array([[all(on_quad(q + dx, r + dy) for dx in (0, 1) for dy in (0, 1)) for q in range(24)] for r in range(16)])
    assert quad.sum() > 40
    np.testing.assert_allclose(a["albedo.G"][quad], 0.2, rtol=1e-6)
    assert set(np.unique(a["prim_id"][quad])) <= {0.0, 1.0}


def test_aovs_see_the_radiance_renders_camera_samples(key):
    """Emitters of radiance = their albedo, with no lights: each radiance sample is the albedo AOV's
    sample, so the two images agree on every pixel, edges included (where they average a random
    mix of hits and misses). Other samples, another key or another sample index, would differ
    there (asserted: another key moves some edge pixel by more than 0.05)."""
    scene = _scene(emissive=True)
    c = jaxrt.compile_scene(scene)
    options, _ = jaxrt.options_from_settings(scene.render, "test")
    image = np.asarray(jaxrt.render_tiles(c.arrays, c.camera, key, options).image)
    a = render_aovs(c.arrays, c.camera, key, options, ("albedo",))
    albedo = np.stack([a[f"albedo.{k}"] for k in "RGB"], axis=-1)
    edges = ~np.isin(np.round(image[..., 0], 5), [0.0, 0.2, ALBEDO[0]])  # mixed pixels
    assert edges.sum() > 10
    np.testing.assert_allclose(image, albedo, atol=1e-6)
    other = render_aovs(c.arrays, c.camera, jax.random.key(99), options, ("albedo",))
    assert np.abs(other["albedo.R"] - a["albedo.R"])[edges].max() > 0.05


def test_cli_writes_the_aovs_asked_for_and_the_manifest_replays_them(tmp_path, capsys):
    out = tmp_path / "a.exr"
    scene = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "cornell_box.toml")
    r = run_cli(["render", scene, "-o", out, "--width", 16, "--height", 12, "--spp", 2, "--aov", "depth",
                 "--aov", "prim_id", "--no-progress", "--quiet"], tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    _, header = jaxrt.read_exr(str(out))
    channels = header["channels_data"]
    assert {"depth", "prim_id"} <= set(channels) and "normal.X" not in channels
    assert channels["depth"].max() > 0 and channels["prim_id"].max() >= 0
    assert json.loads((tmp_path / "a.json").read_text())["aovs"] == ["depth", "prim_id"]
    r = run_cli(["render", "--manifest", tmp_path / "a.json", "-o", tmp_path / "b.exr", "--no-progress", "--quiet"],
                tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    again = jaxrt.read_exr(str(tmp_path / "b.exr"))[1]["channels_data"]
    np.testing.assert_array_equal(again["depth"], channels["depth"])
    r = run_cli(["render", scene, "-o", tmp_path / "c.exr", "--beams", "--aov", "depth"], tmp_path, capsys)
    assert r.returncode == 2 and "--aov: not with --beams" in r.stderr
    from jaxrt.cli import _parser

    render_parser = _parser()._subparsers._group_actions[0].choices["render"]
    aov = next(a for a in render_parser._actions if a.dest == "aov")
    assert tuple(aov.choices) == jaxrt.AOV_NAMES  # the flag's choices are the module's names
