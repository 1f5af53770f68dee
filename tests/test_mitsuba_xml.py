"""Mitsuba 3 XML scenes: what they map to, what is refused (by line), and renders of the same file
by jaxrt and by Mitsuba 3 (references made by experiments/mitsuba_reference.py) agreeing."""

import json
import math
import os
import textwrap

import jax
import numpy as np
import pytest

import jaxrt
from jaxrt.errors import SceneError
from jaxrt.scene.flatten import flatten

from conftest import REPO, run_cli

XML = os.path.join(REPO, "scenes", "mitsuba")


def _rot_y(degrees):
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_the_cornell_box_maps_to_what_its_xml_describes():
    scene = jaxrt.load_scene(os.path.join(XML, "cornell_box.xml"))
    cam = scene.camera
    assert (cam.width, cam.height, cam.fov, cam.fov_axis) == (256, 256, 39.3, "y")
    np.testing.assert_allclose(cam.position, [0, 1, 3.9])
    np.testing.assert_allclose(np.subtract(cam.look_at, cam.position), [0, 0, -1], atol=1e-12)  # toward the target
    np.testing.assert_allclose(cam.up, [0, 1, 0], atol=1e-12)
    r = scene.render
    # Mitsuba's direct: light and BSDF samples with the power heuristic, one interaction
    assert (r.spp, r.sampler, r.filter, r.integrator, r.max_depth, r.light_samples, r.direct_sampling) == (
        64, "independent", "box", "path", 1, 1, "mis")
    # the light: a 0.5 x 0.4 rectangle at y = 1.99 emitting downward (rotated +90 degrees about x)
    light, = scene.lights
    normal = np.cross(light.edge_u, light.edge_v)
    np.testing.assert_allclose(normal / np.linalg.norm(normal), [0, -1, 0], atol=1e-12)
    assert math.isclose(np.linalg.norm(normal), 0.5 * 0.4)
    np.testing.assert_allclose(np.add(light.corner, np.add(light.edge_u, light.edge_v) / 2), [0, 1.99, 0], atol=1e-12)
    assert light.radiance == (17.0, 12.0, 4.0)
    flat = flatten(scene)
    # the tall block, from the transform steps written out independently: scale, rotate, translate
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    tall = corners * [0.3, 0.6, 0.3] @ _rot_y(20).T + [-0.35, 0.6, -0.35]
    tri = flat.geometry("triangle").reshape(-1, 3)
    found = [np.min(np.linalg.norm(tri - c, axis=1)) for c in tall]
    assert max(found) < 1e-6  # every corner of the tall block is a vertex
    # walls: 5 rectangles (2 triangles each), 2 cubes (12 each); the sphere; its diffuse 0.3 (a <spectrum>)
    assert len(flat.geometry("triangle")) == 5 * 2 + 2 * 12 + 2  # + the light's two emitter triangles
    np.testing.assert_allclose(flat.geometry("sphere")[0, :4], [0.4, 0.85, 0.3, 0.25])
    assert scene.materials["blue"].diffuse == (0.3, 0.3, 0.3)
    assert scene.materials["white"].diffuse == (0.73, 0.71, 0.68)  # twosided of diffuse


def test_integrators_and_smooth_bsdfs_map_as_documented(tmp_path):
    """Mitsuba counts the camera ray's segment in max_depth, jaxrt surface interactions: path with
    max_depth 4 is jaxrt's 3, -1 (and no integrator, Mitsuba's default) is `UNBOUNDED_DEPTH`;
    direct's emitter and bsdf samples choose the strategy. A smooth conductor is a mirror, a
    dielectric glass of the ratio of its indices (named ones from Mitsuba's table)."""
    from jaxrt.scene.mitsuba import UNBOUNDED_DEPTH

    cases = {'<integrator type="path"><integer name="max_depth" value="4"/><integer name="rr_depth" value="2"/>'
             '</integrator>': ("path", 3, 2, "mis"),
             '<integrator type="path"/>': ("path", UNBOUNDED_DEPTH, 5, "mis"), "": ("path", UNBOUNDED_DEPTH, 5, "mis"),
             '<integrator type="direct"><integer name="bsdf_samples" value="0"/></integrator>': ("path", 1, 5, "light"),
             '<integrator type="direct"><integer name="emitter_samples" value="0"/></integrator>': ("path", 1, 5, "bsdf")}
    for integrator, expected in cases.items():
        r = jaxrt.load_scene(_xml(tmp_path, SPHERE, integrator)).render
        assert (r.integrator, r.max_depth, r.rr_depth, r.direct_sampling) == expected, integrator
    body = ('<shape type="sphere"><bsdf type="conductor"><rgb name="specular_reflectance" value="0.9, 0.8, 0.7"/></bsdf>'
            '</shape><shape type="sphere"><bsdf type="dielectric"><string name="int_ior" value="water"/>'
            '<float name="ext_ior" value="1.1"/></bsdf></shape><shape type="sphere"><bsdf type="dielectric"/></shape>')
    # three anonymous BSDFs on one line: three materials (their names once collided)
    mirror, water, glass = jaxrt.load_scene(_xml(tmp_path, body)).materials.values()  # in file order
    assert (mirror.mirror, mirror.diffuse, max(mirror.transmission)) == ((0.9, 0.8, 0.7), (0.0, 0.0, 0.0), 0.0)
    assert math.isclose(water.ior, 1.3330 / 1.1) and water.transmission == (1.0, 1.0, 1.0) and water.diffuse == (0.0, 0.0, 0.0)
    assert math.isclose(glass.ior, 1.5046 / 1.00028)  # the defaults: bk7 inside, air outside


def test_an_envmap_maps_to_an_environment_light_with_its_file_scale_and_turn():
    scene = jaxrt.load_scene(os.path.join(XML, "envmap.xml"))
    sky, = scene.lights
    assert sky.file == os.path.join(XML, "sky_map.exr") and sky.radiance == (1.5, 1.5, 1.5)
    from jaxrt.geometry.transform import local_matrix, rotate

    np.testing.assert_allclose(local_matrix(sky.transform), rotate((0, 1, 0), 30), atol=1e-12)


def test_defaults_and_defines_substitute_names(tmp_path):
    path = os.path.join(XML, "cornell_box.xml")
    scene = jaxrt.load_scene(path, {"spp": "8", "width": "20"})
    assert (scene.render.spp, scene.camera.width, scene.camera.height) == (8, 20, 256)
    with pytest.raises(SceneError, match="defines .* Mitsuba XML"):
        jaxrt.load_scene(os.path.join(REPO, "scenes", "cornell_box.toml"), {"spp": "8"})


def _xml(tmp_path, body, integrator='<integrator type="direct"/>', sensor=None):
    """A scene file with `body` after a default sensor; returns its path."""
    sensor = sensor or """<sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/></transform>
    </sensor>"""
    text = f'<?xml version="1.0"?>\n<scene version="3.0.0">\n{integrator}\n{sensor}\n{textwrap.dedent(body)}\n</scene>\n'
    path = tmp_path / "s.xml"
    path.write_text(text)
    return str(path)


SPHERE = '<shape type="sphere"/>'

# (body, integrator, sensor, line of the element named, fragments of the message)
REFUSED = {
    "another integrator": (SPHERE, '<integrator type="volpath"/>', None, 3, ["integrator type 'volpath'",
                                                                             "supported: direct, path"]),
    "a path of emitters only": (SPHERE, '<integrator type="path"><integer name="max_depth" value="1"/></integrator>',
                                None, 3, ["max_depth 1", "at least one surface interaction"]),
    "a missing envmap": ('<emitter type="envmap"><string name="filename" value="nowhere.exr"/></emitter>', None, None, 8,
                         ["environment map file not found", "nowhere.exr"]),
    "a stretched envmap": ('<emitter type="envmap"><string name="filename" value="s.xml"/><transform name="to_world">'
                           '<scale y="2"/></transform></emitter>', None, None, 8, ["envmap's to_world must be a rotation"]),
    "a spot light": ('<emitter type="spot"/>' + SPHERE, None, None, 8, ["emitter type 'spot' is not supported",
                                                                        "supported: point, constant, envmap"]),
    "rough plastic": ('<shape type="sphere"><bsdf type="roughplastic"/></shape>', None, None, 8, ["bsdf type 'roughplastic'"]),
    "a metal's Fresnel": ('<shape type="sphere"><bsdf type="conductor"><string name="material" value="Au"/></bsdf>'
                          '</shape>', None, None, 8, ["material 'Au'", "mirror of specular_reflectance"]),
    "a tinted glass reflection": ('<shape type="sphere"><bsdf type="dielectric"><rgb name="specular_reflectance" '
                                  'value="0.5, 0.5, 0.5"/></bsdf></shape>', None, None, 8,
                                  ["specular_reflectance must be 1"]),
    "an unknown ior": ('<shape type="sphere"><bsdf type="dielectric"><string name="int_ior" value="glas"/></bsdf>'
                       '</shape>', None, None, 8, ["unknown index of refraction 'glas'", "bk7"]),
    "an unknown property": ('<shape type="sphere"><bsdf type="diffuse"><float name="alpha" value="0.1"/></bsdf></shape>',
                            None, None, 8, ['<float name="alpha">', 'not supported inside <bsdf type="diffuse">']),
    "a mesh light": ('<shape type="cube"><emitter type="area"/></shape>', None, None, 8, ["area lights on a cube"]),
    "an undefined name": ('<shape type="sphere"><float name="radius" value="$r"/></shape>', None, None, 8,
                          ["$r is not defined"]),
    "an include": ('<include filename="other.xml"/>', None, None, 8, ["<include>", "unsupported element"]),
    "a missing mesh": ('<shape type="obj"><string name="filename" value="nowhere.obj"/></shape>', None, None, 8,
                       ["mesh file not found", "nowhere.obj"]),
    "a BSDF given twice": ('<bsdf type="diffuse" id="a"/><shape type="sphere"><ref id="a"/><bsdf type="diffuse"/></shape>',
                           None, None, 8, ["'bsdf' is given twice inside <shape type=\"sphere\">"]),
    "two integrators": (SPHERE, '<integrator type="direct"/><integrator type="direct"/>', None, 3, ["more than one integrator"]),
    "an unknown id": ('<shape type="sphere"><ref id="gold"/></shape>', None, None, 8, ["no object with id 'gold'"]),
    "a textured sphere": ('<shape type="sphere"><bsdf type="diffuse"><texture type="bitmap" name="reflectance">'
                          '<string name="filename" value="s.xml"/></texture></bsdf></shape>', None, None, 8,
                          ["textures on a sphere"]),
    "a squashed sphere": ('<shape type="sphere"><transform name="to_world"><scale x="2"/></transform></shape>',
                          None, None, 8, ["rotation, uniform scale and translation"]),
    "a mirrored sensor": (SPHERE, None, '<sensor type="perspective"><transform name="to_world"><scale x="-1"/>'
                          '</transform></sensor>', 4, ["rotation and a translation"]),
    "clip planes": (SPHERE, None, '<sensor type="perspective"><float name="near_clip" value="0.5"/></sensor>', 4,
                    ["no clip planes"]),
    "a spectrum by wavelength": ('<shape type="sphere"><bsdf type="diffuse"><spectrum name="reflectance" '
                                 'value="400:0.1, 700:0.5"/></bsdf></shape>', None, None, 8, ["per wavelength"]),
    "a gaussian of another width": (SPHERE, None, '<sensor type="perspective"><film type="hdrfilm"><rfilter type="gaussian">'
                                    '<float name="stddev" value="1"/></rfilter></film></sensor>', 4, ["stddev 0.5"]),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_what_jaxrt_cannot_render_as_mitsuba_does_is_refused_by_line(tmp_path, case):
    body, integrator, sensor, line, fragments = REFUSED[case]
    path = _xml(tmp_path, body, *([integrator] if integrator is not None else []), sensor=sensor)
    with pytest.raises(SceneError) as e:
        jaxrt.load_scene(path)
    message = str(e.value)
    assert message.startswith(f"{path}:{line}: "), message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_malformed_xml_and_old_versions_name_the_line(tmp_path):
    path = tmp_path / "bad.xml"
    path.write_text('<scene version="3.0.0">\n<shape type="sphere">\n</scene>\n')
    with pytest.raises(SceneError, match=r"bad.xml:3: invalid XML: mismatched tag"):
        jaxrt.load_scene(path)
    path.write_text('<scene version="0.6.0">\n<shape type="sphere"/>\n</scene>\n')
    with pytest.raises(SceneError, match=r"bad.xml:1: <scene>: version '0.6.0'.*upgrade"):
        jaxrt.load_scene(path)


def test_cli_renders_an_xml_with_defines_and_its_manifest_replays_them(tmp_path, capsys):
    out = tmp_path / "cb.exr"
    args = ["render", os.path.join(XML, "cornell_box.xml"), "-o", out, "--define", "spp=2", "--define", "width=16",
            "--define", "height=12", "--no-progress", "--quiet"]
    r = run_cli(args, tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    image, header = jaxrt.read_exr(str(out))
    assert image.shape == (12, 16, 3) and image.max() > 0.1
    manifest = json.loads((tmp_path / "cb.json").read_text())
    assert manifest["defines"] == {"spp": "2", "width": "16", "height": "12"}
    r = run_cli(["render", "--manifest", tmp_path / "cb.json", "-o", tmp_path / "again.exr", "--no-progress", "--quiet"],
                tmp_path, capsys)
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(jaxrt.read_exr(str(tmp_path / "again.exr"))[0], image)
    # a define without "=", and one for a TOML scene: exit 2, one line naming the flag
    for bad in (["--define", "spp"], ["--define", "spp=2"]):
        scene = os.path.join(XML, "cornell_box.xml") if bad[1] == "spp" else os.path.join(REPO, "scenes", "cornell_box.toml")
        r = run_cli(["render", scene, "-o", tmp_path / "x.exr", *bad], tmp_path, capsys)
        assert r.returncode == 2 and "define" in r.stderr and "Traceback" not in r.stderr, r.stderr


def _reference(name):
    image, header = jaxrt.read_exr(os.path.join(REPO, "scenes", "reference", f"{name}_xml_mitsuba.exr"))
    variance = np.stack([header["channels_data"][f"variance.{c}"] for c in "RGB"], axis=-1)  # 8 runs: 7 dof
    return image, variance, int(header["spp"])


def _render(scene, spp, key):
    compiled = jaxrt.compile_scene(scene)
    options, _ = jaxrt.options_from_settings(scene.render, "test")
    result = jaxrt.render_tiles(compiled.arrays, compiled.camera, key, options)
    return np.asarray(result.image), np.asarray(result.variance)


def _accepted(image, variance, ref, ref_var, n_ref, spp, beyond2):
    """The README's criteria (`jaxrt.compare.passes`): each channel's mean within 0.5% of Mitsuba's,
    and per-pixel z-scores distributed as they should be."""
    from jaxrt.compare import agreement, floored_variance, passes

    a = agreement(image, floored_variance(variance, ref_var, n_ref, spp), ref, ref_var)
    return passes(a, beyond2), a


# Measured (3 keys each, jaxrt's independent sampler; the reference 32768 spp):
#   cornell_box at 2048 spp: mean ratios 0.9984-0.9996 (their sd 0.1%: 0.5% is 5 sd), z_mean -2.1..-0.6,
#     beyond2 0.041-0.046 (a normal: 0.0455), beyond4 0-1e-4;
#   textured_thinlens at 256 spp: ratios within 0.04% (sd 0.03%), beyond2 0.064-0.068, beyond4
#     0.0024-0.0032 (the excess over a normal: skewed pixels, rare bright samples through the lens).
# So the beyond2 windows below and beyond4 < 0.008 sit 5-10 sd (sd about 0.002) from what was
# measured: a chance failure is rarer than 1e-4. Rejected (measured): +5% everywhere (ratio; z_mean
# 71-255), +2% in blue only (ratio; beyond2 0.20-0.23), a 1-pixel shift (beyond2 0.69-0.87), the
# variance doubled (beyond2 0.030 textured, about 0.01 Cornell) or halved (0.13 textured), the
# texture's v flipped (below), the thin lens read as a pinhole (beyond2 0.19, beyond4 0.06).
#   cornell_box_path at 512 spp (under path; the other three now map Mitsuba's direct to jaxrt's
#     path integrator at one interaction): ratios 0.9984-1.0016, z_mean -1.05..1.07, beyond2
#     0.046-0.054, beyond4 0.0003-0.0008;
#   glass_and_mirror at 256 spp, 4 keys: ratios 0.9999-1.0003, z_mean -0.59..2.66, beyond2
#     0.041-0.048, beyond4 0.0004-0.0016. Before the sphere's normal was normalized its image mean
#     was 0.02-0.03% low at every key (z_mean -3.2..-4.1): rays reflected inside the glass hit the
#     surface they left, which a glass sphere in a white furnace showed as 1.01 (tests/test_path.py);
#   envmap at 256 spp, 4 keys: ratios within 0.05%, z_mean -0.45..1.77, beyond2 0.033-0.0385 (sd
#     about 0.0023; its window is set 5 sd from these), beyond4 0.0002-0.0003;
#   sky at 128 spp with 8 light samples (the file says 1): ratios within 0.03%, beyond2 0.041-0.051,
#     beyond4 0.0003-0.001. With 1 light sample per spp many pixels' samples never met the few
#     directions the sphere and block hide near the horizon, and reported a variance far too small
#     (beyond4 up to 0.011): jaxrt's cosine-weighted sky samples are exact where nothing occludes
#     them, so the rare occluded ones decide the variance.
@pytest.mark.parametrize("name,spp,beyond2,light_samples", [("cornell_box", 2048, (0.03, 0.07), None),
                                                             ("textured_thinlens", 256, (0.045, 0.09), None),
                                                             ("sky", 128, (0.03, 0.07), 8),
                                                             ("cornell_box_path", 512, (0.03, 0.07), None),
                                                             ("envmap", 256, (0.02, 0.055), None),
                                                             ("glass_and_mirror", 256, (0.03, 0.07), None)])
def test_jaxrt_renders_the_xml_as_mitsuba_does(name, spp, beyond2, light_samples):
    import dataclasses

    ref, ref_var, n_ref = _reference(name)
    h, w = ref.shape[:2]
    scene = jaxrt.load_scene(os.path.join(XML, f"{name}.xml"), {"width": str(w), "height": str(h), "spp": str(spp)})
    if light_samples:
        scene = scene.replace(render=dataclasses.replace(scene.render, light_samples=light_samples))
    assert scene.render.sampler == "independent"  # its variance has spp - 1 degrees of freedom
    image, variance = _render(scene, spp, jax.random.key(7))
    ok, a = _accepted(image, variance, ref, ref_var, n_ref, spp, beyond2)
    assert ok, a
    for wrong in (image * 1.05, image * [1, 1, 1.02], np.roll(image, 1, axis=1)):
        assert not _accepted(wrong, variance, ref, ref_var, n_ref, spp, beyond2)[0]
    assert not any(_accepted(image, variance * f, ref, ref_var, n_ref, spp, beyond2)[0] for f in (0.5, 2.0))
    if scene.textures:  # the uv convention: the same scene with v flipped is far off (mean ratio 0.79 in blue)
        flipped = scene.replace(textures={k: dataclasses.replace(t, scale=(t.scale[0], -t.scale[1]))
                                          for k, t in scene.textures.items()})
        assert not _accepted(*_render(flipped, spp, jax.random.key(7)), ref, ref_var, n_ref, spp, beyond2)[0]


def test_angle_weighted_normals_do_not_depend_on_how_faces_are_split():
    """At a cube's corner three square faces meet at 90 degrees each, however each square is split
    into triangles, so angle weighting (Mitsuba's) gives (+-1, +-1, +-1) / sqrt(3) at every corner.
    Area weighting counts a corner that two triangles of one square share twice, and tilts it."""
    from jaxrt.io.mesh import vertex_normals
    from jaxrt.scene.mitsuba import _cube

    v, f = (np.array(x) for x in _cube())
    expected = v / np.sqrt(3)
    np.testing.assert_allclose(vertex_normals(v, f, "angle"), expected, atol=1e-12)
    tilt = np.degrees(np.arccos(np.clip(np.sum(vertex_normals(v, f, "area") * expected, axis=1), -1, 1)))
    assert tilt.max() > 5  # measured 19.5 degrees at the six corners the triangles share unevenly
