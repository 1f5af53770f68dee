"""Scene files (TOML) -> validated `Scene`. The format is documented in docs/scene-format.md."""

from __future__ import annotations

import os
import tomllib

from jaxrt.errors import SceneError
from jaxrt.scene.description import Scene

TOP_LEVEL_KEYS = ("camera", "render", "background", "materials", "meshes", "lights", "shapes")


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a scene file. Mesh paths are taken relative to the file's folder."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise SceneError(path, "scene file not found") from None
    except IsADirectoryError:
        raise SceneError(path, "is a directory, expected a scene file (.toml)") from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError(path, f"invalid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise SceneError(path, f"not a text file: {e}") from None
    return scene_from_dict(data, path)


def scene_from_dict(data: dict, source: str) -> Scene:
    unknown = sorted(set(data) - set(TOP_LEVEL_KEYS))
    if unknown:
        raise SceneError(f"{source}: {unknown[0]}", f"unknown key; expected one of {', '.join(TOP_LEVEL_KEYS)}")
    meshes = data.get("meshes", {})
    if isinstance(meshes, dict):
        base = os.path.dirname(os.path.abspath(source))
        resolved = {}
        for name, m in meshes.items():
            if isinstance(m, dict) and isinstance(m.get("file"), str):
                m = dict(m, file=os.path.normpath(os.path.join(base, os.path.expanduser(m["file"]))))
                if not os.path.isfile(m["file"]):
                    raise SceneError(f"{source}: meshes.{name}.file", f"mesh file not found: {m['file']}")
            resolved[name] = m
        meshes = resolved
    kwargs = {k: data[k] for k in TOP_LEVEL_KEYS if k in data and k != "meshes"}
    return Scene(meshes=meshes, source=source, **kwargs)
