"""Reproducibility records: a small JSON manifest next to every render, enough to make it again.

It holds the scene file's path and SHA-256 (and those of the mesh files it reads), every camera
and render setting as used (command-line overrides included), the seed, the resolution, the
acceleration structure, the jaxrt / jax / jaxlib versions, the device count and the times.
`jaxrt render --manifest M.json` re-renders exactly that image: same settings, same seed, so
the same bits with the same versions (a version mismatch is reported).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform

from jaxrt.devices import bitwise_mode
from jaxrt.errors import JaxrtError
from jaxrt.io.files import Writer, atomic_write, text_writer

MANIFEST_VERSION = 1


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _settings(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.name in obj._SPEC}


def make_manifest(scene, scene_path: str | None, *, seed: int, width: int, height: int, outputs: dict, times: dict,
                  extra: dict | None = None, defines: dict | None = None) -> dict:
    import jax
    import jaxlib

    import jaxrt

    meshes = {name: {"file": m.file, "sha256": file_sha256(m.file)} for name, m in scene.meshes.items() if m.file}
    return {
        "jaxrt_manifest": MANIFEST_VERSION,
        "scene": None if scene_path is None else os.path.abspath(scene_path),
        "scene_sha256": None if scene_path is None else file_sha256(scene_path),
        "meshes": meshes,
        "camera": _settings(scene.camera),
        "render": _settings(scene.render),
        "seed": seed,
        "width": width,
        "height": height,
        "versions": {"jaxrt": jaxrt.__version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
                     "python": platform.python_version()},
        "devices": [str(d) for d in jax.devices()],
        "fma_contraction": not bitwise_mode(),  # see jaxrt.devices: the bits depend on it
        "outputs": outputs,
        "times": times,
        **({"defines": dict(defines)} if defines else {}),  # a Mitsuba XML scene's parameters
        **(extra or {}),
    }


def write_manifest(path: str, manifest: dict) -> None:
    atomic_write(path, manifest_writer(manifest))


def manifest_writer(manifest: dict) -> Writer:
    return text_writer(json.dumps(manifest, indent=2, default=list) + "\n")


def read_manifest(path: str) -> dict:
    """Load and check a manifest; errors name the file and the key."""
    try:
        with open(path) as f:
            m = json.load(f)
    except FileNotFoundError:
        raise JaxrtError(f"{path}: manifest not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise JaxrtError(f"{path}: not a JSON manifest: {e}") from None
    if not isinstance(m, dict) or m.get("jaxrt_manifest") != MANIFEST_VERSION:
        raise JaxrtError(f"{path}: jaxrt_manifest: expected version {MANIFEST_VERSION} (a file written by jaxrt render)")
    for key in ("scene", "scene_sha256", "camera", "render", "seed", "width", "height", "versions"):
        if key not in m:
            raise JaxrtError(f"{path}: {key}: missing")
    return m


def scene_from_manifest(path: str, m: dict):
    """The scene exactly as rendered; refuses a scene or mesh file that changed since."""
    import jaxrt

    if m["scene"] is None:
        scene = jaxrt.default_scene()
    else:
        if not os.path.isfile(m["scene"]):
            raise JaxrtError(f"{path}: scene: {m['scene']} not found")
        if file_sha256(m["scene"]) != m["scene_sha256"]:
            raise JaxrtError(f"{path}: scene_sha256: {m['scene']} has changed since this manifest was written")
        scene = jaxrt.load_scene(m["scene"], m.get("defines"))
    for name, mesh in m.get("meshes", {}).items():
        if not os.path.isfile(mesh["file"]) or file_sha256(mesh["file"]) != mesh["sha256"]:
            raise JaxrtError(f"{path}: meshes.{name}: {mesh['file']} is missing or has changed")
    camera = jaxrt.Camera.from_dict({k: v for k, v in m["camera"].items() if v is not None}, f"{path}: camera")
    render = jaxrt.RenderSettings.from_dict(m["render"], f"{path}: render")
    return scene.replace(camera=camera, render=render)


def version_mismatch(m: dict) -> str | None:
    import jax
    import jaxlib

    import jaxrt

    now = {"jaxrt": jaxrt.__version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__}
    diff = [f"{k} {m['versions'].get(k)} -> {v}" for k, v in now.items() if m["versions"].get(k) != v]
    return ", ".join(diff) or None
