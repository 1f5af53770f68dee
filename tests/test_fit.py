"""Textures against numpy references and a closed form; fitting focus parameters back from renders."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt.render import DIM_FILM
from jaxrt.sampling.samplers import sample_2d
from jaxrt.scene.compile import pack_textures
from jaxrt.shading.textures import TEXTURE_KINDS, texture_color

from conftest import REPO, run_cli
from test_render import np_camera_ray

TEXTURED = os.path.join(REPO, "scenes", "textured_focus.toml")


def _np_texture(t: jaxrt.Texture, u, v, image=None):
    a, b = np.asarray(t.color_a), np.asarray(t.color_b)
    u, v = u * t.scale[0], v * t.scale[1]
    if t.type == "image":
        h, w = image.shape[:2]
        x = (u % 1.0) * w - 0.5
        y = (1.0 - v % 1.0) * h - 0.5
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        px = lambda yy, xx: image[yy % h, xx % w]
        return (px(y0, x0) * (1 - fx) * (1 - fy) + px(y0, x0 + 1) * fx * (1 - fy)
                + px(y0 + 1, x0) * (1 - fx) * fy + px(y0 + 1, x0 + 1) * fx * fy)
    if t.type == "sine":
        c = 0.5 + 0.5 * np.sin(2 * np.pi * t.frequency * u) * np.sin(2 * np.pi * t.frequency * v)
    else:
        def square(x):  # +1 within a quarter period of the integers, -1 elsewhere; linear ramps at the edges
            dist = np.abs((x % 1.0) - 0.5) - 0.25  # > 0 on the +1 squares; the ramp spans +-smoothness/4
            if t.smoothness == 0:
                return np.where(dist >= 0, 1.0, -1.0)
            return np.clip(dist * 4 / t.smoothness, -1, 1)
        c = 0.5 - 0.5 * square(t.frequency * u) * square(t.frequency * v)
    return a + (b - a) * c[:, None]


def test_every_texture_kind_matches_its_numpy_reference(tmp_path, rng):
    from PIL import Image

    pixels = rng.integers(0, 256, (5, 7, 3)).astype(np.uint8)
    Image.fromarray(pixels).save(tmp_path / "t.png")
    linear = (pixels / 255.0)
    linear = np.where(linear <= 0.04045, linear / 12.92, ((linear + 0.055) / 1.055) ** 2.4)
    textures = {
        "sharp": jaxrt.Texture(type="checker", frequency=3.0, smoothness=0.0),
        "soft": jaxrt.Texture(type="checker", frequency=2.0, smoothness=0.4, scale=(2.0, 0.5)),
        "sine": jaxrt.Texture(type="sine", frequency=1.5, color_a=(1, 0, 0), color_b=(0, 0, 1)),
        "image": jaxrt.Texture(type="image", file=str(tmp_path / "t.png"), scale=(1.0, 2.0)),
    }
    names, rows, images, sizes = (jnp.asarray(x) if i else x for i, x in enumerate(pack_textures(textures, "test")))
    uv = rng.uniform(-1.5, 2.5, (4000, 2)).astype(np.float32)
    fn = jax.jit(jax.vmap(lambda k, uv: texture_color(TEXTURE_KINDS, rows, images, sizes, k, uv), in_axes=(None, 0)))
    for k, name in enumerate(names):
        got = np.asarray(fn(k, uv))
        want = _np_texture(textures[name], uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64), linear)
        if name == "sharp":  # exactly on an edge float32 and float64 may disagree
            fu = (3.0 * uv.astype(np.float64)) % 1.0
            away = np.all(np.abs(np.abs(fu - 0.5) - 0.25) > 1e-4, axis=1)
            np.testing.assert_allclose(got[away], want[away], atol=1e-5)
        else:
            np.testing.assert_allclose(got, want, atol=2e-5)


def _textured_quad_scene(material_texture="waves", mesh=False, uvs=True):
    base = jaxrt.load_scene(os.path.join(REPO, "scenes", "quad_point_light.toml"))
    corner, eu, ev = np.array([-1.0, 0.0, 1.0]), np.array([2.0, 0.0, 0.0]), np.array([0.0, 0.0, -2.0])
    textures = {"waves": jaxrt.Texture(type="sine", frequency=2.0, color_a=(0.2, 0.2, 0.2), color_b=(1.0, 1.0, 1.0))}
    materials = {"grey": jaxrt.Material(diffuse=0.5, texture=material_texture)}
    if not mesh:
        return base.replace(textures=textures, materials=materials)
    verts = np.stack([corner, corner + eu, corner + eu + ev, corner + ev])
    asset = jaxrt.MeshAsset(vertices=verts.tolist(), faces=[[0, 1, 2], [0, 2, 3]],
                            uvs=[[0, 0], [1, 0], [1, 1], [0, 1]] if uvs else None)
    return base.replace(textures=textures, materials=materials, meshes={"q": asset},
                        shapes=(jaxrt.MeshInstance(mesh="q", material="grey"),))


def test_textured_quad_matches_the_closed_form_and_a_mesh_with_uvs_renders_the_same(key):
    """L = albedo * tex(u, v) / pi * I cos / r^2 at the renderer's film samples; (u, v) along the edges."""
    spp = 2
    opts = jaxrt.RenderOptions(spp=spp, tile_size=8, batch=64)
    scene = _textured_quad_scene()
    c = jaxrt.compile_scene(scene, width=16, height=16)
    assert c.arrays.features.texture_kinds == ("sine",)
    img = jaxrt.render_tiles(c.arrays, c.camera, key, opts).image
    cam = dataclasses.replace(scene.camera, width=16, height=16)
    pid = np.arange(256)
    n_points = opts.replicate_size  # the camera's point set is one replicate's
    u = np.asarray(jax.vmap(lambda p: jax.vmap(lambda s: sample_2d("sobol", key, p, s, n_points, jnp.uint32(DIM_FILM)))(
        jnp.arange(spp, dtype=jnp.uint32)))(pid))
    o, d = np_camera_ray(cam, (pid % 16)[:, None] + u[..., 0], (pid // 16)[:, None] + u[..., 1])
    p = o + (-o[1] / d[..., 1])[..., None] * d
    inside = (np.abs(p[..., 0]) <= 1) & (np.abs(p[..., 2]) <= 1)
    tu, tv = (p[..., 0] + 1) / 2, (1 - p[..., 2]) / 2
    tex = _np_texture(scene.textures["waves"], tu.ravel(), tv.ravel())[:, 0].reshape(tu.shape)
    to_l = np.asarray(scene.lights[0].position) - p
    r2 = np.sum(to_l**2, -1)
    exact = np.where(inside, 0.5 * tex / np.pi * scene.lights[0].intensity[0] * to_l[..., 1] / np.sqrt(r2) / r2, 0)
    exact = exact.mean(1).reshape(16, 16)
    interior = exact > 0.05 * exact.max()
    np.testing.assert_allclose(img[..., 0][interior], exact[interior], rtol=1e-3)
    assert exact.std() > 0.2 * exact.mean()  # the texture is visible, not a constant
    m = jaxrt.compile_scene(_textured_quad_scene(mesh=True), width=16, height=16)
    np.testing.assert_allclose(jaxrt.render_tiles(m.arrays, m.camera, key, opts).image, img, rtol=1e-6, atol=1e-7)


def test_texture_errors_name_the_key(tmp_path):
    with pytest.raises(jaxrt.SceneError, match=r"materials.grey.texture.*no texture named 'nope'"):
        _textured_quad_scene(material_texture="nope")
    with pytest.raises(jaxrt.SceneError, match=r"shapes\[0\].mesh.*no texture coordinates"):
        jaxrt.compile_scene(_textured_quad_scene(mesh=True, uvs=False))
    with pytest.raises(jaxrt.SceneError, match="needs `file`"):
        jaxrt.Texture.from_dict({"type": "image"}, "t")
    bad = tmp_path / "s.toml"
    bad.write_text(open(TEXTURED).read().replace('type = "sine"', 'type = "image"\nfile = "missing.png"'))
    with pytest.raises(jaxrt.SceneError, match=r"textures.waves.file.*not found"):
        jaxrt.load_scene(str(bad))


FIT_OPTS = jaxrt.RenderOptions(spp=4, tile_size=8, batch=64)


def _target(c, key, focus, aperture, options=FIT_OPTS):
    pf, pa = jaxrt.parameter(c, "camera.focus_distance"), jaxrt.parameter(c, "camera.aperture")
    a, cam = pa.set(*pf.set(c.arrays, c.camera, jnp.float32(focus)), jnp.float32(aperture))
    return np.asarray(jax.jit(jaxrt.render, static_argnums=3)(a, cam, key, options))


# what `jaxrt fit scenes/textured_focus.toml --spp 16` renders with: the fits below and the CLI
# test share their compiled programs
FIT16, _ = jaxrt.options_from_settings(dataclasses.replace(jaxrt.load_scene(TEXTURED).render, spp=16))


@pytest.fixture(scope="module")
def textured_48x36():
    return jaxrt.compile_scene(jaxrt.load_scene(TEXTURED), width=48, height=36)


def test_fit_recovers_focus_distance_and_aperture_from_a_far_start(textured_48x36):
    """With the target's own key the noise is common to both images: the truth is an exact zero
    of the residual, found from the scene's start (3.5, 0.08; truth 2.6, 0.15)."""
    c = textured_48x36
    key = jax.random.key(3)
    target = _target(c, key, 2.6, 0.15, FIT16)
    result = jaxrt.fit_focus(c, target, key=key, options=FIT16, multistart=1, objective="squared", verbose=False)
    assert result.method == "levenberg-marquardt"
    np.testing.assert_allclose(result.values["camera.focus_distance"], 2.6, rtol=1e-3)
    np.testing.assert_allclose(result.values["camera.aperture"], 0.15, rtol=1e-3)
    assert all(np.isfinite(s) and s < 1e-2 for s in result.stderr.values())
    assert result.rmse < 1e-4 and result.history[-1][1] < result.history[0][1]
    assert result.image.shape == (36, 48, 3)


@pytest.fixture(scope="module")
def textured_96x72():
    return jaxrt.compile_scene(jaxrt.load_scene(TEXTURED), width=96, height=72)


@pytest.mark.parametrize("target_key", [7, 11])
def test_fit_to_a_target_with_other_samples_is_accurate_from_a_far_start(textured_96x72, target_key):
    """Issue 21's target on one small case: against a target rendered with another key at 4x the
    fit's samples (64 spp), a 16-spp fit (the default "cross" objective) from the scene's start
    (focus 35% long, aperture half the truth) lands within 0.5% in focus and 2% in aperture, in
    at most 20 renders, and its 95% intervals cover the truth. At this size the spread over 12
    keys was 0.18% (focus) and 1.0% (aperture), so each limit is 2-3 sd: a random key fails one
    about 1 time in 20 (the keys here are fixed, the result deterministic). The "squared"
    objective's aperture bias at this size, -1.6% (its intervals covered the truth 3 times in
    12), is what the interval check rejects."""
    c = textured_96x72
    target = _target(c, jax.random.key(target_key), 2.6, 0.15, dataclasses.replace(FIT16, spp=64))
    result = jaxrt.fit_focus(c, target, key=jax.random.key(3), options=FIT16, multistart=1, verbose=False)
    assert result.objective == "cross" and result.method == "levenberg-marquardt" and result.steps <= 20, result
    assert abs(result.values["camera.focus_distance"] / 2.6 - 1) < 0.005, result
    assert abs(result.values["camera.aperture"] / 0.15 - 1) < 0.02, result
    for path, truth in (("camera.focus_distance", 2.6), ("camera.aperture", 0.15)):
        lo, hi = result.interval[path]
        assert lo < truth < hi, (path, lo, hi)


def test_a_mask_hides_pixels_and_the_exposure_is_fitted(textured_48x36):
    """The target is the fit's own render (same key, "squared": the truth is an exact zero) at
    0.6x the exposure, with a corner overwritten: masked out, the corner changes nothing, and
    focus, aperture and exposure come back to 1e-3 from a far start. The same fit without the mask
    is pulled off by the corner (checked: more than 1% in some value), so the mask is what works."""
    c = textured_48x36
    key = jax.random.key(3)
    target = 0.6 * _target(c, key, 2.6, 0.15, FIT16)
    target[-12:, :16] = 5.0  # on the floor's texture (the top rows are black sky, which no parameter changes)
    mask = np.ones(target.shape[:2], bool)
    mask[-12:, :16] = False
    fit = lambda m: jaxrt.fit_focus(c, target, key=key, options=FIT16, multistart=1, objective="squared", mask=m,
                                    fit_exposure=True, verbose=False)
    result = fit(mask)
    want = {"camera.focus_distance": 2.6, "camera.aperture": 0.15, "exposure": 0.6}
    for path, truth in want.items():
        np.testing.assert_allclose(result.values[path], truth, rtol=1e-3, err_msg=path)
    unmasked = fit(None).values
    assert max(abs(unmasked[p] / truth - 1) for p, truth in want.items()) > 0.01, unmasked
    with pytest.raises(jaxrt.JaxrtError, match="fit mask"):
        jaxrt.fit_focus(c, target, key=key, mask=np.zeros(target.shape[:2]))
    with pytest.raises(jaxrt.JaxrtError, match="fit mask"):
        jaxrt.fit_focus(c, target, key=key, mask=np.ones((4, 4)))


def test_fit_falls_back_to_nelder_mead_where_the_image_carries_no_derivative():
    """A pinhole image does not depend on the focus distance: no Jacobian, Nelder-Mead, no error
    bar, and the fit says the value is not determined instead of reporting one as found."""
    scene = jaxrt.load_scene(TEXTURED)
    scene = scene.replace(camera=dataclasses.replace(scene.camera, aperture=0.0))
    c = jaxrt.compile_scene(scene, width=16, height=12)
    key = jax.random.key(0)
    target = np.asarray(jax.jit(jaxrt.render, static_argnums=3)(c.arrays, c.camera, key, FIT_OPTS))
    result = jaxrt.fit_focus(c, target, key=key, params=("camera.focus_distance",), options=FIT_OPTS, multistart=1,
                             max_steps=5, verbose=False)
    assert result.method == "nelder-mead"
    assert not np.isfinite(result.stderr["camera.focus_distance"])
    assert any("focus_distance" in w for w in result.warnings), result.warnings


def test_fit_refuses_bad_input():
    c = jaxrt.compile_scene(jaxrt.load_scene(TEXTURED), width=16, height=12)
    key = jax.random.key(0)
    with pytest.raises(jaxrt.JaxrtError, match="compile the scene at the target's size"):
        jaxrt.fit_focus(c, np.zeros((10, 10, 3)), key=key)
    with pytest.raises(jaxrt.JaxrtError, match=r"expected an \(H, W, 3\) image"):
        jaxrt.fit_focus(c, np.zeros((12, 16)), key=key)
    with pytest.raises(jaxrt.JaxrtError, match="lo < hi"):
        jaxrt.fit_focus(c, np.zeros((12, 16, 3)), key=key, bounds={"camera.aperture": (0.2, 0.1)})
    with pytest.raises(jaxrt.JaxrtError, match="scalar parameters"):
        jaxrt.fit_focus(c, np.zeros((12, 16, 3)), key=key, params=("camera.position",))
    with pytest.raises(jaxrt.JaxrtError, match="objective"):
        jaxrt.fit_focus(c, np.zeros((12, 16, 3)), key=key, objective="l1")
    with pytest.raises(jaxrt.JaxrtError, match="exposure"):
        jaxrt.fit_focus(c, np.zeros((12, 16, 3)), key=key, init={"exposure": 2.0})
    with pytest.raises(jaxrt.JaxrtError, match="init exposure: expected a value > 0"):
        jaxrt.fit_focus(c, np.zeros((12, 16, 3)), key=key, init={"exposure": -1.0}, fit_exposure=True, multistart=1)


def test_cli_fit_prints_the_result_and_writes_the_fitted_render(tmp_path, capsys, textured_48x36):
    # the target in-process: what `jaxrt render --width 48 --height 36 --spp 16 --seed 5
    # --focus-distance 2.8 --aperture 0.12` writes
    target = tmp_path / "target.exr"
    jaxrt.write_exr(str(target), _target(textured_48x36, jax.random.key(5), 2.8, 0.12, FIT16))
    out = tmp_path / "fit.exr"
    fit = ["fit", TEXTURED, str(target), "--spp", "16", "--seed", "5",
           "--init", "camera.focus_distance=3.3", "--multistart", "1", "--objective", "squared", "-o", str(out)]
    r = run_cli(fit, tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    record = json.loads((tmp_path / "fit.json").read_text())
    # the same key as the target: the truth is recovered, and what is printed is what is recorded
    values, stderr = record["values"], record["stderr"]
    assert abs(values["camera.focus_distance"] / 2.8 - 1) < 1e-3 and abs(values["camera.aperture"] / 0.12 - 1) < 1e-3
    for path in ("camera.focus_distance", "camera.aperture"):
        lo, hi = record["interval_95"][path]
        line = f"  {path} = {values[path]:.6g} +- {stderr[path]:.2g}  (95%: {lo:.6g} .. {hi:.6g})"
        assert line in r.stdout.splitlines(), r.stdout
    assert record["history"] and "step" in r.stdout
    assert jaxrt.read_exr(str(out))[0].shape == (36, 48, 3)
    bad = run_cli(fit[:-2] + ["--init", "camera.fov=30", "-o", str(out)], tmp_path, capsys)
    assert bad.returncode == 2 and "--init" in bad.stderr and "Traceback" not in bad.stderr
    # a darker target with a spoiled corner, a PNG mask that hides it, and the exposure fitted
    image = 0.5 * _target(textured_48x36, jax.random.key(5), 2.8, 0.12, FIT16)
    image[-12:, :16] = 5.0
    jaxrt.write_exr(str(target), image)
    mask = np.full((36, 48, 3), 255, np.uint8)
    mask[-12:, :16] = 0
    from PIL import Image
    Image.fromarray(mask).save(tmp_path / "mask.png")
    r = run_cli(fit[:-2] + ["--mask", str(tmp_path / "mask.png"), "--fit-exposure", "-o", str(out)], tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    record = json.loads((tmp_path / "fit.json").read_text())
    assert abs(record["values"]["exposure"] / 0.5 - 1) < 1e-3 and record["mask"].endswith("mask.png"), record
    assert abs(record["values"]["camera.aperture"] / 0.12 - 1) < 1e-3, record
    Image.fromarray(mask[:30]).save(tmp_path / "small.png")
    bad = run_cli(fit[:-2] + ["--mask", str(tmp_path / "small.png"), "-o", str(out)], tmp_path, capsys)
    assert bad.returncode == 2 and "--mask" in bad.stderr and "48x30" in bad.stderr, bad.stderr
    bad = run_cli(fit[:-2] + ["--init", "exposure=2", "-o", str(out)], tmp_path, capsys)
    assert bad.returncode == 2 and "--fit-exposure" in bad.stderr, bad.stderr


CENTRAL_DIFFERENCES = {"camera.fov": 0.05, "lights[0].position": 0.01, "materials.floor.diffuse": 0.01}  # path: step


def test_forward_mode_derivatives_match_central_differences():
    """Pixel derivatives by jax.jvp against central differences at the same key, for each path of
    CENTRAL_DIFFERENCES (one jvp program serves them all: the tangent is nonzero in one path's
    first component at a time, and its primal is the image the differences take). Visibility changes (a shadow edge or
    silhouette crossing a pixel's samples) are discontinuities the derivative does not see, so
    pixels where the differences at h and h/2 disagree are left out; the rest are compared."""
    c = jaxrt.compile_scene(jaxrt.load_scene(TEXTURED), width=24, height=18)
    params = [jaxrt.parameter(c, path) for path in CENTRAL_DIFFERENCES]
    key = jax.random.key(2)

    def render_at(xs):
        arrays, cam = c.arrays, c.camera
        for p, x in zip(params, xs):
            arrays, cam = p.set(arrays, cam, x)
        return jaxrt.render(arrays, cam, key, FIT_OPTS)

    both = jax.jit(lambda xs, ts: jax.jvp(render_at, (xs,), (ts,)))
    jvp = lambda xs, ts: both(xs, ts)[1]
    x0 = tuple(jnp.asarray(p.get(c.arrays, c.camera), jnp.float32) for p in params)
    image = lambda xs: both(xs, jax.tree.map(jnp.zeros_like, x0))[0]
    for i, (path, h) in enumerate(CENTRAL_DIFFERENCES.items()):
        direction = tuple((jnp.zeros_like(x).at[0].set(1.0) if x.ndim else jnp.float32(1.0)) if j == i
                          else jnp.zeros_like(x) for j, x in enumerate(x0))
        tangent = np.asarray(jvp(x0, direction))
        shifted = lambda step: tuple(x + step * d for x, d in zip(x0, direction))
        fd = lambda step: (np.asarray(image(shifted(step))) - np.asarray(image(shifted(-step)))) / (2 * step)
        fd1, fd2 = fd(h), fd(h / 2)
        scale = np.abs(fd1).max()
        signal = np.abs(fd1) > 0.02 * scale
        smooth = signal & (np.abs(fd1 - fd2) <= 0.1 * np.abs(fd1))
        assert smooth.sum() >= 0.5 * signal.sum() and smooth.sum() > 50, path
        rel = np.abs(tangent[smooth] - fd1[smooth]) / np.abs(fd1[smooth])
        assert rel.mean() <= 0.05, (path, rel.mean())
