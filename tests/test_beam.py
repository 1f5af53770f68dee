"""Beam tracing of primary visibility (jaxrt.beam): exact coverage against an independent
column-exact integration, shared edges without seams, sphere images, triangles that reach behind
the camera, shading through the integrator, and refusals."""

import jax
import numpy as np
import pytest

import jaxrt
from jaxrt.beam import BeamOptions, beam_pixels, padded_pixel_ids, render_beams
from jaxrt.errors import JaxrtError

from coverage_truth import coverage_image, polygon_columns, sphere_columns

DIRECT = jaxrt.RenderOptions(spp=1, max_depth=1)
# One compiled program for every scene of the same shape (the scene and camera are arguments).
_render = jax.jit(lambda arrays, camera, key, options, beam: render_beams(arrays, camera, key, options, beam),
                  static_argnums=(3, 4))


def _emissive_scene(shapes, width=32, height=24, position=(0.3, 0.2, 5.0), fov=30.0):
    colors = {"a": (1.0, 0.5, 0.25), "b": (0.2, 1.0, 0.3), "c": (0.4, 0.3, 1.0)}
    return jaxrt.Scene(
        camera=jaxrt.Camera(position=position, look_at=(0, 0, 0), fov=fov, width=width, height=height),
        background=(0.0, 0.0, 0.0), lights=(),
        materials={k: jaxrt.Material(diffuse=0.0, emission=v) for k, v in colors.items()}, shapes=shapes)


def _quad_corners(q):
    c, u, v = (np.asarray(x, float) for x in (q.corner, q.edge_u, q.edge_v))
    return [c, c + u, c + u + v, c + v]


def test_coverage_of_a_sphere_in_front_of_a_quad_is_exact():
    quad = jaxrt.Quad(corner=(-1.0, -0.8, 0.0), edge_u=(1.7, 0.3, 0.0), edge_v=(-0.2, 1.4, 0.1), material="a")
    sphere = jaxrt.Sphere(center=(0.2, 0.1, 0.8), radius=0.45, material="b")
    c = jaxrt.compile_scene(_emissive_scene((quad, sphere)))
    truth = coverage_image(c.camera, [
        (lambda xs: sphere_columns(c.camera, sphere.center, sphere.radius, xs), (0.2, 1.0, 0.3)),
        (lambda xs: polygon_columns(c.camera, _quad_corners(quad), xs), (1.0, 0.5, 0.25))])
    r = _render(c.arrays, c.camera, jax.random.key(0), DIRECT, BeamOptions())
    err = np.abs(np.asarray(r.image) - truth).max(axis=-1)
    edges = (truth.max(axis=-1) > 0) & (truth.max(axis=-1) < 0.99)  # the silhouettes
    assert edges.sum() > 40
    assert err.max() < 1e-3 and err.mean() < 2e-5, (err.max(), err.mean())
    assert float(np.asarray(r.unresolved).max()) == 0.0
    # what supersampling gets at 16 stratified samples, for scale: far worse on the edges
    rays = jaxrt.render(c.arrays, c.camera, jax.random.key(0), jaxrt.RenderOptions(spp=16, max_depth=1, sampler="stratified"))
    assert np.abs(np.asarray(rays) - truth).max(axis=-1)[edges].mean() > 20 * err[edges].mean()


def test_small_off_axis_spheres_cover_their_exact_area():
    # images of 1 to 6 pixels across, off the axis (ellipses), one in front of another
    spheres = (jaxrt.Sphere(center=(-1.2, 0.5, 0.0), radius=0.12, material="a"),
               jaxrt.Sphere(center=(1.1, -0.4, 1.0), radius=0.05, material="b"),
               jaxrt.Sphere(center=(0.3, 0.2, 2.0), radius=0.3, material="c"),
               jaxrt.Sphere(center=(0.45, 0.3, 0.5), radius=0.35, material="a"))
    c = jaxrt.compile_scene(_emissive_scene(spheres, width=24, height=16, position=(0.0, 0.0, 5.0), fov=40.0))
    near_first = sorted(spheres, key=lambda s: -s.center[2])
    colors = {"a": (1.0, 0.5, 0.25), "b": (0.2, 1.0, 0.3), "c": (0.4, 0.3, 1.0)}
    truth = coverage_image(c.camera, [(lambda xs, s=s: sphere_columns(c.camera, s.center, s.radius, xs), colors[s.material])
                                      for s in near_first])
    for beam, tol in ((BeamOptions(), 3e-3), (BeamOptions(sphere_vertices=8, pieces=8), 3e-4)):
        r = _render(c.arrays, c.camera, jax.random.key(0), DIRECT, beam)
        err = np.abs(np.asarray(r.image) - truth).max(axis=-1)
        assert err.max() < tol, (beam, err.max())
        assert abs(float(np.asarray(r.image).sum()) - truth.sum()) < 10 * tol, beam
        assert float(np.asarray(r.unresolved).max()) < 1e-6


def test_shared_edges_are_covered_once():
    # a quad is two triangles sharing a diagonal; two quads meet along a shared edge like two walls.
    # Coverage used as alpha would show the background through both: 1 - c (1 - c) on those pixels.
    floor = jaxrt.Quad(corner=(-8.0, -1.0, 3.0), edge_u=(16.0, 0.0, 0.0), edge_v=(0.0, 0.0, -6.0), material="a")
    wall = jaxrt.Quad(corner=(-8.0, -1.0, -3.0), edge_u=(16.0, 0.0, 0.0), edge_v=(0.0, 6.0, 0.0), material="a")
    c = jaxrt.compile_scene(_emissive_scene((floor, wall), position=(0.4, 0.5, 4.0), fov=50.0))
    r = _render(c.arrays, c.camera, jax.random.key(0), DIRECT, BeamOptions())
    img = np.asarray(r.image)
    edge_pixels = np.asarray(r.layers_used) >= 2
    assert edge_pixels.sum() > 30  # the diagonals and the corner line run through the image
    np.testing.assert_allclose(img, np.broadcast_to(np.array([1.0, 0.5, 0.25], np.float32), img.shape), atol=2e-5)
    # a pixel's value does not depend on the other pixels of the call: the ids reversed, same bits
    n = c.camera.width * c.camera.height
    ids = padded_pixel_ids(n, 4096)
    reverse = np.where(np.arange(len(ids)) < n, n - 1 - np.arange(len(ids)), -1).astype(np.int32)
    values = jax.jit(lambda a, cam, k, ids: beam_pixels(a, cam, k, ids, DIRECT, BeamOptions())[0])(
        c.arrays, c.camera, jax.random.key(0), reverse)
    np.testing.assert_array_equal(np.asarray(values)[:n][::-1].reshape(img.shape), img)


def test_a_panel_standing_on_a_floor_is_resolved_where_their_depth_order_flips():
    # The floor runs on behind the panel, so along the panel's base the floor is nearer below the
    # line and the panel above it, inside one pixel: no depth order of the two is right there.
    floor = jaxrt.Quad(corner=(-6.0, -1.0, 3.0), edge_u=(12.0, 0.0, 0.0), edge_v=(0.0, 0.0, -12.0), material="a")
    panel = jaxrt.Quad(corner=(-0.9, -1.0, -0.4), edge_u=(1.6, 0.0, 0.7), edge_v=(0.05, 1.2, 0.0), material="b")
    c = jaxrt.compile_scene(_emissive_scene((floor, panel), position=(0.3, 0.6, 4.0), fov=40.0))
    truth = coverage_image(c.camera, [(lambda xs: polygon_columns(c.camera, _quad_corners(panel), xs), (0.2, 1.0, 0.3)),
                                      (lambda xs: polygon_columns(c.camera, _quad_corners(floor), xs), (1.0, 0.5, 0.25))])
    r = _render(c.arrays, c.camera, jax.random.key(0), DIRECT, BeamOptions())
    err = np.abs(np.asarray(r.image) - truth).max(axis=-1)
    assert err.max() < 1e-4, err.max()


def test_a_floor_reaching_behind_the_camera_and_shading_match_supersampling():
    # The floor's triangles have vertices behind the camera (homogeneous edge functions need no
    # clipping); diffuse shading from a point light; a mirror sphere shades through the integrator.
    scene = jaxrt.Scene(
        camera=jaxrt.Camera(position=(0.0, 1.0, 2.0), look_at=(0.0, 0.4, 0.0), fov=50.0, width=32, height=24),
        background=(0.05, 0.05, 0.1), lights=(jaxrt.PointLight(position=(0.5, 3.0, 2.5), intensity=(8.0, 8.0, 8.0)),),
        materials={"floor": jaxrt.Material(diffuse=0.6), "mirror": jaxrt.Material(diffuse=0.0, mirror=0.9),
                   "panel": jaxrt.Material(diffuse=0.0, emission=(2.0, 1.5, 1.0))},
        shapes=(jaxrt.Quad(corner=(-5.0, 0.0, 6.0), edge_u=(10.0, 0.0, 0.0), edge_v=(0.0, 0.0, -10.0), material="floor"),
                jaxrt.Sphere(center=(0.0, 0.45, 0.0), radius=0.45, material="mirror"),
                jaxrt.Quad(corner=(-0.6, 0.8, 1.6), edge_u=(1.2, 0.0, 0.0), edge_v=(0.0, 0.5, 0.0), material="panel")))
    c = jaxrt.compile_scene(scene)
    options = jaxrt.RenderOptions(spp=1, max_depth=3)
    r = _render(c.arrays, c.camera, jax.random.key(0), options, BeamOptions())
    ref = np.asarray(jaxrt.render(c.arrays, c.camera, jax.random.key(1),
                                  jaxrt.RenderOptions(spp=256, max_depth=3, sampler="stratified")))
    err = np.abs(np.asarray(r.image) - ref).max(axis=-1)
    # the floor is smooth: beams match there to the reference's own noise; the mirror's pixels
    # (a reflected edge inside a pixel is point-sampled) and the horizon are allowed more
    assert np.median(err) < 2e-3 and err.mean() < 0.01, (np.median(err), err.mean())
    assert np.isfinite(np.asarray(r.image)).all()


def test_more_primitives_than_layers_is_reported_unresolved():
    # four overlapping quads (eight triangles): one layer cannot resolve their edges; 8 layers and 32 pieces can
    quads = tuple(jaxrt.Quad(corner=(-0.5 + 0.01 * i, -0.5, 0.1 * i), edge_u=(1.0, 0.0, 0.0), edge_v=(0.0, 1.0, 0.0),
                             material="abc"[i % 3]) for i in range(4))
    c = jaxrt.compile_scene(_emissive_scene(quads, width=16, height=12))
    r = _render(c.arrays, c.camera, jax.random.key(0), DIRECT, BeamOptions(layers=1))
    assert float(np.asarray(r.unresolved).max()) > 0.1
    full = _render(c.arrays, c.camera, jax.random.key(0), DIRECT, BeamOptions(layers=8, pieces=32))
    assert float(np.asarray(full.unresolved).max()) < 1e-6


def test_beam_refusals_name_the_setting():
    c = jaxrt.compile_scene(jaxrt.load_scene("scenes/beams.toml"), width=16, height=12)
    lens = jaxrt.ThinLensCamera.create((0, 1.2, 4), (0, 0.7, 0), width=16, height=12, aperture=0.1)
    with pytest.raises(JaxrtError, match="aperture"):
        render_beams(c.arrays, lens, jax.random.key(0), DIRECT)
    with pytest.raises(JaxrtError, match="filter"):
        render_beams(c.arrays, c.camera, jax.random.key(0), jaxrt.RenderOptions(filter="tent"))
    inside = jaxrt.ThinLensCamera.create((-0.7, 0.5, 0.2), (0, 0.7, -1), width=16, height=12)
    with pytest.raises(JaxrtError, match="sphere 0"):
        render_beams(c.arrays, inside, jax.random.key(0), DIRECT)
    with pytest.raises(ValueError, match="BeamOptions.pieces"):
        BeamOptions(pieces=0)
    with pytest.raises(ValueError, match="multiple of edge_batch"):
        BeamOptions(batch=100, edge_batch=64)


def test_cli_beams_writes_outputs_replays_its_manifest_and_keeps_finished_batches(tmp_path, monkeypatch, capsys):
    import os

    import jaxrt.beam
    import jaxrt.cli

    scene = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "beams.toml")
    size = ["--width", "32", "--height", "24", "--no-progress"]
    out = tmp_path / "b.exr"
    assert jaxrt.cli.main(["render", scene, "--beams", "--beam-option", "batch=256", "-o", str(out)] + size) == 0
    image, header = jaxrt.read_exr(str(out))
    assert header["jaxrt_primary"] == "beams" and header["jaxrt_partial"] == "0"
    assert "beam_unresolved" in header["channels_data"] and np.isfinite(image).all() and image.max() > 0
    again = tmp_path / "again.exr"
    assert jaxrt.cli.main(["render", "--manifest", str(tmp_path / "b.json"), "-o", str(again), "--no-progress"]) == 0
    np.testing.assert_array_equal(jaxrt.read_exr(str(again))[0], image)

    real = jaxrt.beam.render_beams_host

    def interrupted(*args, **kw):
        def stop(done, total):
            if done == 1:
                raise KeyboardInterrupt
        return real(*args, **kw, on_batch=stop)

    monkeypatch.setattr(jaxrt.beam, "render_beams_host", interrupted)
    part = tmp_path / "part.exr"
    assert jaxrt.cli.main(["render", scene, "--beams", "--beam-option", "batch=256", "-o", str(part)] + size) == 130
    partial, header = jaxrt.read_exr(str(part))
    assert header["jaxrt_partial"] == "1" and header["jaxrt_batches_done"] == "1/3"
    flat, whole = partial.reshape(-1, 3), image.reshape(-1, 3)
    np.testing.assert_array_equal(flat[:256], whole[:256])  # the first batch: the first 256 pixels, row-major
    assert (flat[256:] == 0).all()
    assert "interrupted" in capsys.readouterr().err
    for bad, says in ((["--beam-option", "pieces=0"], "pieces"), (["--beam-option", "wings=2"], "NAME=VALUE"),
                      (["--aperture", "0.1"], "aperture")):
        assert jaxrt.cli.main(["render", scene, "--beams", "-o", str(tmp_path / "x.exr")] + size + bad) == 2
        assert says in capsys.readouterr().err
    assert not (tmp_path / "x.exr").exists()
