"""Scene files, the builder API, flattening of transform hierarchies, and every kind of bad input."""

import dataclasses
import glob
import os
import textwrap

import numpy as np
import pytest

import jaxrt
from jaxrt.scene.flatten import flatten

from conftest import REPO, SHARED_MESHES, run_cli

SCENES = sorted(glob.glob(os.path.join(REPO, "scenes", "*.toml")))

MINIMAL = """
[camera]
position = [0.0, 0.0, 5.0]
look_at = [0.0, 0.0, 0.0]
width = 8
height = 8

[materials.m]
diffuse = 0.5

[[lights]]
position = [0.0, 3.0, 3.0]
intensity = 1.0

[[shapes]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 1.0
material = "m"
"""


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return str(p)


@pytest.mark.parametrize("path", SCENES, ids=os.path.basename)
def test_example_scenes_load_and_flatten(path):
    if "shared/meshes" in open(path).read() and not os.path.isdir(SHARED_MESHES):
        pytest.skip("needs ../shared/meshes")
    scene = jaxrt.load_scene(path)
    flat = flatten(scene)
    assert sum(len(s) for s in flat.shapes.values()) > 0
    assert all(np.isfinite(s.geometry).all() for s in flat.shapes.values())


def test_minimal_scene_round_trip(tmp_path):
    scene = jaxrt.load_scene(write(tmp_path, MINIMAL))
    assert scene.camera.width == 8 and scene.materials["m"].diffuse == (0.5, 0.5, 0.5)
    assert scene.shapes[0] == jaxrt.Sphere(center=(0, 0, 0), radius=1.0, material="m")


BAD = [
    # (what to change, expected fragment of "where", expected fragment of the message)
    ("unknown top-level key", MINIMAL + "\n[extra]\nx = 1\n", ": extra", "unknown key"),
    ("unknown shape key", MINIMAL.replace('radius = 1.0', 'radius = 1.0\ncolour = 1'), "shapes[0].colour", "unknown key"),
    ("wrong type", MINIMAL.replace("radius = 1.0", 'radius = "big"'), "shapes[0].radius", "expected a number"),
    ("negative radius", MINIMAL.replace("radius = 1.0", "radius = -1.0"), "shapes[0].radius", "positive"),
    ("nan", MINIMAL.replace("radius = 1.0", "radius = nan"), "shapes[0].radius", "finite"),
    ("inf", MINIMAL.replace("center = [0.0, 0.0, 0.0]", "center = [0.0, inf, 0.0]"), "shapes[0].center[1]", "finite"),
    ("short vector", MINIMAL.replace("center = [0.0, 0.0, 0.0]", "center = [0.0, 0.0]"), "shapes[0].center", "3 numbers"),
    ("bool for number", MINIMAL.replace("width = 8", "width = true"), "camera.width", "integer"),
    ("zero width", MINIMAL.replace("width = 8", "width = 0"), "camera.width", ">= 1"),
    ("unknown shape type", MINIMAL.replace('type = "sphere"', 'type = "torus"'), "shapes[0].type", "expected one of"),
    ("missing material", MINIMAL.replace('material = "m"', 'material = "nope"'), "shapes[0].material", "no material named"),
    ("no material at all", MINIMAL.replace('material = "m"', ''), "shapes[0].material", "missing"),
    ("empty scene", MINIMAL[: MINIMAL.index("[[shapes]]")], "shapes", "empty"),
    ("energy", MINIMAL.replace("diffuse = 0.5", "diffuse = 0.8\nmirror = 0.5"), "materials.m", "creates energy"),
    ("missing mesh file", MINIMAL + '\n[meshes.b]\nfile = "no_such.obj"\n', "meshes.b.file", "not found"),
    ("unknown mesh", MINIMAL.replace('type = "sphere"\ncenter = [0.0, 0.0, 0.0]\nradius = 1.0', 'type = "mesh"\nmesh = "b"'),
     "shapes[0].mesh", "no mesh named"),
    ("bad transform", MINIMAL.replace("radius = 1.0", "radius = 1.0\ntransform = [{ spin = 3 }]"), "shapes[0].transform[0].spin",
     "unknown transform"),
    ("two steps in one", MINIMAL.replace("radius = 1.0", "radius = 1.0\ntransform = [{ scale = 2, translate = [1, 0, 0] }]"),
     "shapes[0].transform[0]", "exactly one"),
    ("zero scale", MINIMAL.replace("radius = 1.0", "radius = 1.0\ntransform = [{ scale = 0 }]"), "transform[0].scale", "nonzero"),
    ("projective matrix", MINIMAL.replace("radius = 1.0", "radius = 1.0\ntransform = [{ matrix = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]] }]"),
     "transform[0].matrix[3]", "affine"),
    ("up parallel to view", MINIMAL.replace("[camera]", "[camera]\nup = [0.0, 0.0, 1.0]"), "camera.up", "parallel"),
    ("bad fov axis", MINIMAL.replace("[camera]", '[camera]\nfov_axis = "z"'), "camera.fov_axis", "expected one of"),
    ("bad accel", MINIMAL + '\n[render]\naccel = "octree9"\n', "render.accel", "expected one of"),
    ("accel parameter of another structure", MINIMAL + '\n[render]\naccel = "kdtree"\n[render.accel_params]\ndensity = 2.0\n',
     "render.accel_params.density", "not a parameter of accel 'kdtree'"),
    ("accel parameter type", MINIMAL + '\n[render]\naccel = "octree"\n[render.accel_params]\nkeep_at_intermediate = 1\n',
     "render.accel_params.keep_at_intermediate", "true or false"),
    ("invalid toml", MINIMAL.replace("radius = 1.0", "radius = = 1.0"), "scene.toml", "invalid TOML"),
    ("group child error", MINIMAL.replace('[[shapes]]\ntype = "sphere"', '[[shapes]]\ntype = "group"\n[[shapes.children]]\ntype = "sphere"')
     .replace("radius = 1.0", "radius = 0.0"), "shapes[0].children[0].radius", "positive"),
    ("ellipsoid", MINIMAL.replace("radius = 1.0", "radius = 1.0\ntransform = [{ scale = [1, 2, 1] }]"), "shapes[0].transform",
     "uniformly"),
    ("ellipsoid at shutter close", MINIMAL.replace("radius = 1.0", "radius = 1.0\ntransform_end = [{ scale = [1, 2, 1] }]"),
     "shapes[0].transform_end", "uniformly"),
    ("aperture and f-number", MINIMAL.replace("[camera]", "[camera]\naperture = 0.1\nf_number = 2.0\nfocal_length = 0.05"),
     "camera.aperture", "either"),
    ("f-number alone", MINIMAL.replace("[camera]", "[camera]\nf_number = 2.0"), "camera.focal_length", "go together"),
    ("negative aperture", MINIMAL.replace("[camera]", "[camera]\naperture = -0.1"), "camera.aperture", ">= 0"),
    ("shutter order", MINIMAL.replace("[camera]", "[camera]\nshutter = [0.8, 0.2]"), "camera.shutter", "open <= close"),
    ("unknown light type", MINIMAL + '\n[[lights]]\ntype = "laser"\n', "lights[1].type", "expected one of"),
    ("disk light radius", MINIMAL + '\n[[lights]]\ntype = "disk"\nradius = 0.0\n', "lights[1].radius", "positive"),
    ("degenerate quad light", MINIMAL + '\n[[lights]]\ntype = "quad"\nedge_u = [1, 0, 0]\nedge_v = [2, 0, 0]\n',
     "lights[1].edge_v", "parallel"),
    ("glossy energy", MINIMAL.replace("diffuse = 0.5", "diffuse = 0.5\nglossy = 0.6"), "materials.m", "creates energy"),
    ("bad sampler", MINIMAL + '\n[render]\nsampler = "halton"\n', "render.sampler", "expected one of"),
    ("bad filter", MINIMAL + '\n[render]\nfilter = "mitchell"\n', "render.filter", "expected one of"),
    ("max_spp below spp", MINIMAL + '\n[render]\nspp = 8\nadaptive_error = 0.05\nmax_spp = 4\n', "render.max_spp", ">= spp"),
]


@pytest.mark.parametrize("name,text,where,message", BAD, ids=[b[0] for b in BAD])
def test_bad_input_names_file_key_and_expectation(tmp_path, name, text, where, message):
    path = write(tmp_path, text)
    with pytest.raises(jaxrt.SceneError) as err:
        flatten(jaxrt.load_scene(path))
    text = str(err.value)
    assert text.startswith(path), text
    assert where in text, text
    assert message in text, text


def test_missing_scene_file(tmp_path):
    with pytest.raises(jaxrt.SceneError, match="scene file not found"):
        jaxrt.load_scene(str(tmp_path / "nope.toml"))


def test_unreadable_mesh_file(tmp_path):
    (tmp_path / "broken.obj").write_text("this is not a mesh\n")
    path = write(tmp_path, MINIMAL + '\n[meshes.b]\nfile = "broken.obj"\n'.replace("", "") +
                 '\n[[shapes]]\ntype = "mesh"\nmesh = "b"\nmaterial = "m"\n')
    with pytest.raises(jaxrt.SceneError) as err:
        flatten(jaxrt.load_scene(path))
    assert "meshes.b.file" in str(err.value)


def test_builder_api_validates_too():
    with pytest.raises(jaxrt.SceneError, match=r"<python>: Sphere.radius: expected a positive number"):
        jaxrt.Sphere(radius=-2.0, material="m")
    with pytest.raises(jaxrt.SceneError, match="empty"):
        jaxrt.Scene(materials={"m": jaxrt.Material()})


def test_flatten_applies_nested_transforms_in_order():
    """A sphere in two nested groups lands where the composed transforms (computed by hand) put it."""
    inner = jaxrt.Group(transform=({"rotate": {"axis": (0, 0, 1), "degrees": 90.0}},),
                        children=(jaxrt.Sphere(center=(1.0, 0.0, 0.0), radius=0.5, transform=({"scale": (2.0, 2.0, 2.0)},)),))
    outer = jaxrt.Group(material="m", transform=({"translate": (0.0, 0.0, 3.0)},), children=(inner,))
    scene = jaxrt.Scene(materials={"m": jaxrt.Material()}, shapes=(outer,))
    flat = flatten(scene)
    # scale 2: center (2, 0, 0), radius 1; rotate 90 about z: (0, 2, 0); translate: (0, 2, 3)
    np.testing.assert_allclose(flat.geometry("sphere")[0], [0.0, 2.0, 3.0, 1.0], atol=1e-12)


def test_instances_share_one_asset_and_place_it_independently():
    tri = jaxrt.MeshAsset(vertices=((0, 0, 0), (1, 0, 0), (0, 1, 0)), faces=((0, 1, 2),))
    shapes = tuple(jaxrt.MeshInstance(mesh="t", material="m", transform=({"translate": (float(k), 0.0, 0.0)},)) for k in range(3))
    flat = flatten(jaxrt.Scene(materials={"m": jaxrt.Material()}, meshes={"t": tri}, shapes=shapes))
    assert flat.geometry("triangle").shape == (3, 3, 3)
    np.testing.assert_allclose(flat.geometry("triangle")[:, 0, 0], [0.0, 1.0, 2.0])
    np.testing.assert_allclose(flat.shapes["triangle"].attributes["normals"][:, 0], [[0, 0, 1]] * 3)


def test_quad_mesh_file_is_split_into_triangles():
    path = os.path.join(SHARED_MESHES, "suzanne.obj")
    if not os.path.isfile(path):
        pytest.skip("needs ../shared/meshes")
    from jaxrt.io.mesh import load_mesh

    v, f = load_mesh(path, "suzanne")
    assert f.shape == (968, 3)


@pytest.mark.parametrize("name,text,where,message", [BAD[3], BAD[10], BAD[12], BAD[14]], ids=lambda x: str(x)[:20])
def test_cli_rejects_bad_scene_without_traceback_or_output(tmp_path, capsys, name, text, where, message):
    path = write(tmp_path, text)
    out = tmp_path / "out.exr"
    r = run_cli(["render", path, "-o", str(out), "--no-progress"], tmp_path, capsys)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and where in r.stderr and message in r.stderr
    assert not out.exists() and not (tmp_path / "out.png").exists()


def test_the_option_names_are_the_registries():
    from jaxrt.accel.bvh_build import MAX_LEAF_SIZE
    from jaxrt.cli import ACCEL_NAMES
    from jaxrt.options import BVH_SPLITS

    assert sorted(ACCEL_NAMES) == sorted(jaxrt.accel.ACCEL_BUILDERS)
    assert jaxrt.options.MAX_LEAF_SIZE == MAX_LEAF_SIZE
    assert set(jaxrt.accel.bvh_build.SPLIT_METHODS) | {"hierarchy"} == set(BVH_SPLITS)


def test_scene_table_cli_flags_and_manifest_are_made_from_the_option_definitions():
    """Each [render] key is a field of RenderOptions, AccelSpec or AdaptiveOptions: the scene
    table's default is the definition's (replicates and adaptive_error say "automatic" / "off"
    instead), the CLI has its flag and states that default, and a manifest records the key.
    Rejects a default or a help text written twice and let drift (the --tile-size help once said 32)."""
    import argparse
    import dataclasses

    from jaxrt.cli import _parser
    from jaxrt.manifest import _settings
    from jaxrt.options import RENDER_TABLE, table_setting

    settings = jaxrt.RenderSettings()
    render_help = {a.dest: a.help for a in _parser()._subparsers._group_actions[0].choices["render"]._actions}
    for key, (cls, name, override) in RENDER_TABLE.items():
        definition = next(f for f in dataclasses.fields(cls) if f.name == name)
        default = definition.default_factory() if definition.default is dataclasses.MISSING else definition.default
        assert getattr(settings, key) == table_setting(key)["default"] == override.get("default", default), key
        dest = "accel_param" if key == "accel_params" else key
        assert dest in render_help, key
        if key != "accel_params":
            assert f"else {getattr(settings, key)}" in render_help[dest], (key, render_help[dest])
    assert set(_settings(settings)) == set(RENDER_TABLE)
    assert {f.name for f in dataclasses.fields(jaxrt.RenderSettings)} == set(RENDER_TABLE)
    # a RenderOptions field that is not a scene key is a Python-only setting, said so at its definition
    python_only = {f.name for f in dataclasses.fields(jaxrt.RenderOptions)} - {n for c, n, _ in RENDER_TABLE.values() if c is jaxrt.RenderOptions}
    assert python_only == {"batch", "reverse_mode"}
    assert isinstance(_parser(), argparse.ArgumentParser)
    # the scene-format document's [render] table lists every key with the same default
    import re
    import tomllib

    text = open(os.path.join(REPO, "docs", "scene-format.md")).read()
    section = text.split("## `[render]`")[1].split("\n## ")[0]
    rows = dict(re.findall(r"^\| `(\w+)` \|[^|]*\| `([^`]*)`", section, flags=re.M))
    assert set(rows) == set(RENDER_TABLE)
    for key, cell in rows.items():
        assert tomllib.loads(f"x = {cell}")["x"] == getattr(settings, key), key


def test_compile_scene_keeps_the_scenes_structure_settings_under_explicit_parameters():
    """compile_scene(scene, accel=..., **params): the scene's settings that apply to the structure
    stay, the arguments win, and a parameter the build lacks is an error naming it."""
    scene = jaxrt.default_scene()
    scene = scene.replace(render=dataclasses.replace(scene.render, accel="bvh", bvh_split="median", bvh_leaf_size=1))
    c = jaxrt.compile_scene(scene, accel="bvh_stack", volume="kdop", width=8, height=8)
    assert (c.accel_name, c.accel_params) == ("bvh_stack", {"method": "median", "max_leaf_size": 1, "volume": "kdop"})
    c = jaxrt.compile_scene(scene, max_leaf_size=3, width=8, height=8)
    assert (c.accel_name, c.accel_params) == ("bvh", {"method": "median", "max_leaf_size": 3})
    with pytest.raises(jaxrt.SceneError, match="compile_scene.volum: not a parameter of accel 'bvh_stack'"):
        jaxrt.compile_scene(scene, accel="bvh_stack", volum="kdop")
    with pytest.raises(jaxrt.SceneError, match="compile_scene: accel: expected one of"):
        jaxrt.compile_scene(scene, accel="bhv")


def test_a_structures_setting_without_accel_asks_for_that_structure(tmp_path, capsys):
    """accel defaults to auto, which takes no parameters: a bvh_* or grid_density key (or flag)
    without accel asks for the BVH or the grid instead of being ignored; both at once is an error."""
    from jaxrt.cli import _parser, _with_overrides

    assert jaxrt.load_scene(write(tmp_path, MINIMAL)).render.accel == "auto"
    for extra, accel in (('bvh_split = "median"', "bvh"), ("bvh_leaf_size = 3", "bvh"), ("grid_density = 3.0", "grid"),
                         ('accel = "brute"\ngrid_density = 3.0', "brute")):
        text = MINIMAL + f"\n[render]\n{extra}\n"
        assert jaxrt.load_scene(write(tmp_path, text)).render.accel == accel, extra
    text = MINIMAL + '\n[render]\nbvh_split = "median"\ngrid_density = 3.0\n'
    with pytest.raises(jaxrt.SceneError, match=r"render.accel: bvh_split and grid_density are settings of different structures"):
        jaxrt.load_scene(write(tmp_path, text))
    scene = jaxrt.load_scene(write(tmp_path, MINIMAL))
    over = lambda *argv: _with_overrides(scene, _parser().parse_args(["render", *argv])).render
    assert (over("--bvh-split", "median").accel, over("--bvh-split", "median").bvh_split) == ("bvh", "median")
    assert over("--grid-density", "3").accel == "grid" and over().accel == "auto"
    with pytest.raises(jaxrt.JaxrtError, match="command line: bvh_leaf_size and grid_density"):
        over("--bvh-leaf-size", "3", "--grid-density", "3")


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    path = write(tmp_path, MINIMAL)
    for args, fragment in ((["--spp", "0"], "command line.spp"), (["-o", str(tmp_path / "x.png")], ".exr"),
                           (["--light-samples", "0"], "command line.light_samples"),
                           (["--aperture", "-1"], "command line.aperture"),
                           (["--adaptive-error", "0.1", "--max-spp", "2", "--spp", "4"], "command line.max_spp"),
                           (["--accel", "grid", "--grid-density", "0"], "command line.grid_density"),
                           (["--bvh-leaf-size", "0"], "command line.bvh_leaf_size"),
                           (["--bvh-leaf-size", "8"], "<= 7"),
                           (["--accel", "octree", "--accel-param", "max_leaf_size=0"], "command line.accel_params.max_leaf_size"),
                           (["--accel", "kdtree", "--accel-param", "density=2"], "not a parameter of accel 'kdtree'"),
                           (["--accel-param", "max_leaf_size"], "NAME=VALUE"),
                           (["-o", str(tmp_path / "missing" / "x.exr")], "does not exist")):
        r = run_cli(["render", path, "--no-progress", *args], tmp_path, capsys)
        assert r.returncode == 2 and fragment in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == [tmp_path / "scene.toml"]


def _jaxrt_imports(module: str) -> set:
    """jaxrt modules that `module`'s source imports (read with ast, nothing executed)."""
    import ast
    import importlib.util

    tree = ast.parse(open(importlib.util.find_spec(module).origin).read())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxrt"):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names
                         if importlib.util.find_spec(node.module).submodule_search_locations is not None
                         and importlib.util.find_spec(f"{node.module}.{a.name}") is not None)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("jaxrt"))
    return found


def test_the_device_side_imports_no_host_code():
    """The integrator and the device-side scene types reach, through their own imports (package
    __init__ files, which re-export everything, aside), no scene file handling, flattening,
    structure build or image reading: device code once imported the host bridge for its types.
    Rejects an import of jaxrt.scene.*, jaxrt.io.* or a *_build module anywhere in that closure."""
    seen, todo = set(), ["jaxrt.arrays", "jaxrt.integrator", "jaxrt.shading.textures", "jaxrt.shading.materials",
            "jaxrt.shading.lights", "jaxrt.camera"]
    while todo:
        module = todo.pop()
        if module not in seen:
            seen.add(module)
            todo.extend(_jaxrt_imports(module))
    host = sorted(m for m in seen if m.startswith(("jaxrt.scene", "jaxrt.io")) or m.endswith("_build"))
    assert not host, host
