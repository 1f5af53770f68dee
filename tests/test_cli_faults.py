"""Faults outside the scene file: output paths, shared flags, memory, swept and fitted values,
deep nesting. Each must end with exit status 2 and one line that names the flag, file or value,
before any work (no stage line "jaxrt: building ..." and nothing written), never a traceback."""

import errno
import os
import re

import numpy as np
import pytest

import jaxrt
from jaxrt.errors import JaxrtError

from conftest import REPO, run_cli

QUAD = os.path.join(REPO, "scenes", "quad_point_light.toml")  # materials.grey, lights[0] a point light
SMALL = ["--width", 16, "--height", 16, "--spp", 1, "--no-progress"]


def _refused(r, *fragments):
    """Exit 2 with exactly one error line on stderr, naming every fragment, and no work begun:
    no structure built or program compiled (a stage line saying the scene is being flattened may
    come first; in this process JAX has started before the CLI runs, which it warns about)."""
    lines = [line for line in r.stderr.strip().splitlines() if "JAX has already started" not in line]
    errors = [line for line in lines if line.startswith("jaxrt: error: ")]
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(errors) == 1 and all(line in errors or line.startswith("jaxrt: flattening ") for line in lines), r.stderr
    for fragment in fragments:
        assert fragment in errors[0], (fragment, errors[0])
    assert "Traceback" not in r.stderr and "jaxrt: building" not in r.stderr and "jaxrt: compiling" not in r.stderr


def _files(folder):
    return sorted(os.listdir(folder))


@pytest.mark.parametrize("case", ["output is a folder", "png is a folder", "manifest is a folder", "no folder",
                                  "unwritable folder"])
def test_every_output_is_checked_before_any_work(tmp_path, capsys, case):
    out, expect = tmp_path / "out.exr", []
    if case == "output is a folder":
        out.mkdir()
        expect = ["-o/--output", "is a folder"]
    elif case == "png is a folder":
        (tmp_path / "out.png").mkdir()
        expect = ["PNG preview", "out.png", "is a folder"]
    elif case == "manifest is a folder":
        (tmp_path / "out.json").mkdir()
        expect = ["manifest", "out.json", "is a folder"]
    elif case == "no folder":
        out = tmp_path / "missing" / "out.exr"
        expect = ["-o/--output", "does not exist"]
    else:  # /proc takes no new files, even from root (a chmod would not stop root)
        out = "/proc/out.exr"
        expect = ["-o/--output", "cannot write in /proc"]
    before = _files(tmp_path)
    _refused(run_cli(["render", QUAD, "-o", out, *SMALL], tmp_path, capsys), *expect)
    assert _files(tmp_path) == before


def test_a_failed_write_leaves_none_of_the_three_outputs(tmp_path, capsys, monkeypatch):
    """A full disk while the PNG is written: no EXR, PNG or manifest, and no temporary files."""
    import jaxrt.io.image

    def full_disk(image, exposure=0.0):
        def write(path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return write

    monkeypatch.setattr(jaxrt.io.image, "png_writer", full_disk)
    r = run_cli(["render", QUAD, "-o", tmp_path / "out.exr", *SMALL], tmp_path, capsys)
    assert r.returncode == 2 and "No space left on device" in r.stderr and "out.png" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert _files(tmp_path) == []  # (the EXR's finished temporary file removed too)


def test_write_together_renames_only_when_every_file_is_complete(tmp_path):
    from jaxrt.io.files import write_together

    (tmp_path / "b.txt").write_text("old")

    def fail(path):
        raise OSError(errno.EIO, "I/O error")

    with pytest.raises(JaxrtError, match="c.txt.*I/O error.*nothing written"):
        write_together([(tmp_path / "a.txt", lambda p: open(p, "w").write("a")),
                        (tmp_path / "b.txt", lambda p: open(p, "w").write("b")), (tmp_path / "c.txt", fail)])
    assert _files(tmp_path) == ["b.txt"] and (tmp_path / "b.txt").read_text() == "old"
    write_together([(tmp_path / "a.txt", lambda p: open(p, "w").write("a")),
                    (tmp_path / "b.txt", lambda p: open(p, "w").write("b"))])
    assert (tmp_path / "a.txt").read_text() == "a" and (tmp_path / "b.txt").read_text() == "b"
    assert _files(tmp_path) == ["a.txt", "b.txt"]


@pytest.mark.parametrize("flags,expect", [
    (["--devices", 0], ["--devices", "got 0"]),
    (["--seed", 2**32], ["--seed", "[0, 2**32)", str(2**32)]),  # 2**32 + 5 rendered what 5 renders
    (["--seed", -1], ["--seed", "-1"]),
    (["--exposure", "nan"], ["--exposure", "finite"]),
    (["--width", 100000, "--height", 100000], ["--width/--height", "100000x100000", "GB", "available"]),
])
def test_shared_flags_are_checked_before_any_work(tmp_path, capsys, flags, expect):
    args = ["render", QUAD, "-o", tmp_path / "out.exr", "--spp", 1, "--no-progress", *flags]
    if "--width" not in flags:
        args += ["--width", 16, "--height", 16]
    _refused(run_cli(args, tmp_path, capsys), *expect)
    assert _files(tmp_path) == []


def test_host_memory_estimate_refuses_what_does_not_fit():
    from jaxrt.driver import HOST_BYTES_PER_PIXEL, check_host_memory

    check_host_memory(1000, 1000, "w/h", available=HOST_BYTES_PER_PIXEL * 10**6)  # exactly fits
    gb = lambda n: re.escape(f"{n / 1e9:,.1f} GB")
    with pytest.raises(JaxrtError, match=rf"w/h: a 1000x1001 image needs about {gb(1001e3 * HOST_BYTES_PER_PIXEL)} "
                                         rf".* {gb(1e6 * HOST_BYTES_PER_PIXEL)} is available"):
        check_host_memory(1000, 1001, "w/h", available=HOST_BYTES_PER_PIXEL * 10**6)


def test_a_program_larger_than_memory_is_refused_before_it_runs():
    """XLA's own count of a compiled program's arrays against the memory available (the wavefront
    at 5,000,000 spp asked for 78 GB of it and died with RESOURCE_EXHAUSTED)."""
    import jax
    import jax.numpy as jnp

    from jaxrt.render import check_program_memory

    program = jax.jit(lambda x: jnp.sin(x)[:, None] * x[None, :]).lower(jnp.ones(1024, jnp.float32)).compile()
    need = 1024 * 1024 * 4 + 1024 * 4  # the (1024, 1024) float32 output and the argument
    check_program_memory(program, "outer", available=need)
    with pytest.raises(JaxrtError, match=r"the outer program needs 0\.0 GB for one call.*lower spp"):
        check_program_memory(program, "outer", available=need - 1)


def test_too_many_sample_indices_for_the_sampler_name_the_scene(tmp_path, capsys):
    scene = tmp_path / "many.toml"
    scene.write_text(open(QUAD).read().replace("spp = 16", "spp = 1000000000000"))
    _refused(run_cli(["render", scene, "-o", tmp_path / "o.exr", "--width", 8, "--height", 8], tmp_path, capsys),
             "many.toml", "below 2^32", "sobol")


@pytest.mark.parametrize("param,expect", [
    ("camera.fov=-10:500:3", "camera.fov value 0 (-10): expected a positive number"),
    ("camera.fov=100,200", "camera.fov value 1 (200): expected a number <= 179"),
    ("camera.aperture=0,-0.1", "camera.aperture value 1 (-0.1)"),
    ("materials.grey.diffuse=0.5,1.5", "materials.grey.diffuse value 1 (1.5,1.5,1.5)"),  # creates energy
    ("lights[0].intensity=1,-1", "lights[0].intensity value 1 (-1,-1,-1): expected a number >= 0"),
    ("background=-1,0", "background value 0 (-1,-1,-1)"),
])
def test_swept_values_follow_the_scene_files_rules(tmp_path, capsys, param, expect):
    r = run_cli(["sweep", QUAD, "--param", param, "-o", tmp_path / "sw", *SMALL], tmp_path, capsys)
    assert r.returncode == 2 and expect in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "sw").exists()


def test_the_same_values_in_range_are_accepted():
    """The rules refuse only what the scene file refuses: the bounds themselves pass."""
    compiled = jaxrt.compile_scene(jaxrt.load_scene(QUAD), width=8, height=8)
    _, values = jaxrt.sweep_values(compiled, {"camera.fov": [1e-3, 179.0], "materials.grey.diffuse": [0.0, 1.0]})
    assert np.allclose(values[0], [1e-3, 179.0]) and np.allclose(values[1][:, 0], [0.0, 1.0])


@pytest.mark.parametrize("flag,expect", [
    (["--init", "camera.focus_distance=-2"], "fit init camera.focus_distance (-2): expected a positive number"),
    (["--bounds", "camera.focus_distance=0.5:2", "--init", "camera.focus_distance=1",
      "--params", "camera.focus_distance,camera.fov", "--bounds", "camera.fov=10:200"],
     "fit bounds camera.fov: the upper bound (200): expected a number <= 179"),
])
def test_fitted_values_follow_the_scene_files_rules(tmp_path, capsys, flag, expect):
    target = tmp_path / "target.exr"
    jaxrt.write_exr(str(target), np.zeros((8, 8, 3), np.float32))
    r = run_cli(["fit", QUAD, target, "-o", tmp_path / "fit.exr", "--multistart", 1, *flag], tmp_path, capsys)
    assert r.returncode == 2 and expect in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "fit.exr").exists()


def _nested_groups(n: int) -> str:
    inner = '{ type = "sphere", center = [0, 0, 0], radius = 1 }'
    for _ in range(n):
        inner = '{ type = "group", children = [' + inner + '], transform = [{ translate = [0.001, 0, 0] }] }'
    return f'[materials.m]\n[[shapes]]\ntype = "group"\nmaterial = "m"\nchildren = [{inner}]\n'


@pytest.mark.parametrize("case", ["groups 300 deep", "inline tables 400 deep", "groups 62 deep"])
def test_deep_nesting_is_refused_in_one_line(tmp_path, capsys, case):
    scene = tmp_path / "deep.toml"
    if case == "inline tables 400 deep":  # deep inside the TOML reader itself
        value = "1"
        for _ in range(400):
            value = "{ a = " + value + " }"
        scene.write_text(f"x = {value}\n")
    else:
        scene.write_text(_nested_groups(300 if "300" in case else 62))
    expect = "at most 128 levels" if case != "groups 62 deep" else "nested 130 levels deep; at most 128"
    _refused(run_cli(["render", scene, "-o", tmp_path / "o.exr", *SMALL], tmp_path, capsys), "deep.toml", expect)


def test_sixty_nested_groups_load_and_place_their_sphere(tmp_path):
    """The limit leaves room: 60 nested groups (126 levels) load and flatten, each group's
    translation applied once (60 x 0.001 in x)."""
    from jaxrt.scene.flatten import flatten

    scene = tmp_path / "deep.toml"
    scene.write_text(_nested_groups(60))
    flat = flatten(jaxrt.load_scene(scene))
    np.testing.assert_allclose(flat.geometry("sphere")[0, :4], [0.06, 0, 0, 1], atol=1e-6)


def test_a_manifest_takes_no_scene_settings(tmp_path, capsys):
    manifest = tmp_path / "m.json"
    manifest.write_text("{}")
    _refused(run_cli(["render", "--manifest", manifest, "--width", 64, "--spp", 8, "-o", tmp_path / "o.exr"],
                     tmp_path, capsys), "--manifest", "--width, --spp")


def test_another_renderers_scene_is_named_as_such(tmp_path, capsys):
    (tmp_path / "scene.pbrt").write_text('LookAt 0 0 5  0 0 0  0 1 0\nWorldBegin\n')
    _refused(run_cli(["render", tmp_path / "scene.pbrt", "-o", tmp_path / "o.exr"], tmp_path, capsys),
             "scene.pbrt", "invalid TOML", "looks like a pbrt scene")
    # a Mitsuba XML scene is read (tests/test_mitsuba_xml.py); an empty one says what it lacks, by line
    (tmp_path / "scene.xml").write_text('<?xml version="1.0"?>\n<scene version="3.0.0"/>\n')
    _refused(run_cli(["render", tmp_path / "scene.xml", "-o", tmp_path / "o.exr"], tmp_path, capsys),
             "scene.xml:2: <scene>", "no <sensor>")


def test_a_scene_too_large_to_flatten_is_refused_before_it_is_built(tmp_path, capsys, monkeypatch):
    """The triangles the instances will make are counted first (each mesh loaded once): 2
    instances of spot.obj are 11,712 triangles, refused with the estimate when 10 MB is all the
    memory there is, before a triangle is flattened or a structure built."""
    import jaxrt.driver
    from jaxrt.scene.flatten import HOST_BYTES_PER_TRIANGLE, check_build_memory

    from conftest import BUILTIN_SPOT

    scene = tmp_path / "two.toml"
    scene.write_text(f'[materials.m]\n[meshes.spot]\nfile = "{BUILTIN_SPOT}"\n' + "".join(
        f'[[shapes]]\ntype = "mesh"\nmesh = "spot"\nmaterial = "m"\ntransform = [{{ translate = [{x}, 0, 0] }}]\n'
        for x in (0, 2)))
    monkeypatch.setattr(jaxrt.driver, "available_memory_bytes", lambda: 10_000_000)
    _refused(run_cli(["render", scene, "-o", tmp_path / "o.exr", *SMALL], tmp_path, capsys),
             "two.toml: shapes", "11,712 triangles", "0.0 GB is available")
    assert _files(tmp_path) == ["two.toml"]
    check_build_memory(11_712, "w", available=11_712 * HOST_BYTES_PER_TRIANGLE)  # exactly fits
    with pytest.raises(JaxrtError, match="11,713 triangles"):
        check_build_memory(11_713, "w", available=11_712 * HOST_BYTES_PER_TRIANGLE)
