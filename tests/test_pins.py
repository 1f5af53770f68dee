"""Regression pins: every example scene renders the very bits it rendered when the pins were
recorded (a small image with the scene's own options, adaptive rounds included). They guard
refactors that must not change an image (issue 19: shapes, lights and materials re-homed).

A pin is not a truth: the other tests check that the images are right. Bits depend on the XLA
version and the instruction set XLA:CPU compiles for, so a pin is checked only on the platform
that recorded it (otherwise the test skips and says why). The digests are computed in a process
of their own with that instruction set capped at AVX2 (`ISA_CAP`): an AVX-512 CPU then computes
what an AVX2 one does, so the pins are checked on both kinds of machine (CI has had both).
Checked on 2026-12-21: the pins recorded on an AVX2 Xeon, all 12 the same bits on an AVX-512 EPYC
with the cap, and 5 of them different without it. Re-record with

    python tests/test_pins.py --update

only for a change that is meant to change images, and say why in the commit message.
"""

import glob
import hashlib
import json
import os
import platform
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
SHARED_MESHES = os.path.join(os.path.dirname(REPO), "shared", "meshes")
PIN_FILE = os.path.join(HERE, "pins", "example_scenes.json")
SCENES = sorted(glob.glob(os.path.join(REPO, "scenes", "*.toml")))
WIDTH, HEIGHT = 16, 12  # every pixel still goes through the scene's full program; compile dominates
ISA_CAP = "AVX2"  # XLA:CPU's --xla_cpu_max_isa in the process that computes digests (x86 only)
CAPPED_AWAY = {"avx512f", "avx512bw", "avx512vl"}  # what the cap leaves XLA unable to use


def platform_tag() -> dict:
    """What the bits depend on, as the digest process sees it: JAX's versions and the instruction
    set XLA may use (the CPU's, less what `ISA_CAP` takes away on x86)."""
    import jax
    import jaxlib

    flags = set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    isa = flags & {"avx512f", "avx512bw", "avx512vl", "avx2", "fma", "avx", "sse4_2", "neon", "asimd"}
    if platform.machine() == "x86_64":
        isa -= CAPPED_AWAY
    isa = sorted(isa)
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "machine": platform.machine(), "isa": isa}


def renders_here(path: str) -> bool:
    """False for a scene that needs ../shared/meshes where they are absent."""
    return "shared/meshes" not in open(path).read() or os.path.isdir(SHARED_MESHES)


def image_digest(path: str) -> str:
    """sha256 of the render's image, per-pixel variance and sample counts (float32 / int bytes)."""
    import jax

    import jaxrt

    scene = jaxrt.load_scene(path)
    c = jaxrt.compile_scene(scene, width=WIDTH, height=HEIGHT)
    options, adaptive = jaxrt.options_from_settings(scene.render)
    r = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(7), options, adaptive=adaptive)
    h = hashlib.sha256()
    for a in (r.image, r.variance, r.sample_count):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def rendered_digests():
    """{scene file name: digest} of every example scene that renders here, computed by this file
    run as a script (`--digests`), which caps XLA:CPU at `ISA_CAP` before JAX starts. Requested
    only by tests that get past their skips, so a skipping platform starts no process."""
    run = subprocess.run([sys.executable, os.path.abspath(__file__), "--digests"], capture_output=True, text=True, cwd=REPO)
    if run.returncode:
        raise RuntimeError(f"the digest process failed (exit {run.returncode}):\n{run.stderr[-6000:]}")
    return json.loads(run.stdout.splitlines()[-1])


def load_pins() -> dict:
    if not os.path.exists(PIN_FILE):
        return {}
    with open(PIN_FILE) as f:
        return json.load(f)


@pytest.mark.parametrize("path", SCENES, ids=os.path.basename)
def test_example_scene_renders_its_pinned_bits(path, request):
    pins = load_pins()
    name = os.path.basename(path)
    if not renders_here(path):
        pytest.skip("needs ../shared/meshes")
    if pins.get("platform") != platform_tag():
        pytest.skip(f"pins recorded on {pins.get('platform')}, this is {platform_tag()}: bits are per platform")
    assert name in pins["digests"], f"{name} has no pin: run python tests/test_pins.py --update"
    assert request.getfixturevalue("rendered_digests")[name] == pins["digests"][name], (
        f"{name}: the image's bits changed since the pin was recorded; if that is intended, re-record "
        "(python tests/test_pins.py --update) and say why")


def test_every_pin_names_an_example_scene():
    pins = load_pins()
    assert pins, f"no pins at {PIN_FILE}"
    assert set(pins["digests"]) <= {os.path.basename(p) for p in SCENES}


if __name__ == "__main__":
    if sys.argv[1:] not in (["--update"], ["--digests"]):
        sys.exit("usage: python tests/test_pins.py --update | --digests")
    if platform.machine() == "x86_64":  # before JAX starts (it is imported in the functions above)
        os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + f" --xla_cpu_max_isa={ISA_CAP}"
    if sys.argv[1] == "--digests":  # for the test: one JSON line
        print(json.dumps({os.path.basename(p): image_digest(p) for p in SCENES if renders_here(p)}))
        sys.exit(0)
    digests = {}
    for p in SCENES:
        if not renders_here(p):
            sys.exit(f"{p} needs ../shared/meshes: record pins where every scene renders")
        digests[os.path.basename(p)] = image_digest(p)
        print(os.path.basename(p), digests[os.path.basename(p)])
    os.makedirs(os.path.dirname(PIN_FILE), exist_ok=True)
    with open(PIN_FILE + ".tmp", "w") as f:
        json.dump({"platform": platform_tag(), "size": [WIDTH, HEIGHT], "seed": 7, "digests": digests}, f, indent=1)
        f.write("\n")
    os.replace(PIN_FILE + ".tmp", PIN_FILE)
