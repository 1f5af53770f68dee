"""Scene files (TOML) -> validated `Scene`. The format is documented in docs/scene-format.md."""

from __future__ import annotations

import os
import tomllib

from jaxrt.errors import SceneError
from jaxrt.scene.description import Scene

TOP_LEVEL_KEYS = ("camera", "render", "background", "materials", "meshes", "textures", "lights", "shapes")
# Tables and arrays nested deeper than this are refused with one line: validation and flattening
# recurse per level (a group is a table in an array: two levels), and 300 nested groups ended in
# a RecursionError traceback. 128 levels is about 60 groups, far more than a modelling hierarchy needs.
MAX_NESTING = 128


def nesting_depth(data) -> int:
    """How deeply tables and arrays nest in `data` (a scalar: 0), without recursing."""
    deepest, stack = 0, [(data, 0)]
    while stack:
        value, depth = stack.pop()
        children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else None
        if children is not None:
            deepest = max(deepest, depth + 1)
            stack.extend((c, depth + 1) for c in children)
    return deepest


def load_scene(path: str | os.PathLike, defines: dict | None = None) -> Scene:
    """Read and validate a scene file: jaxrt's TOML, or a Mitsuba 3 XML scene (``.xml``, the subset
    docs/mitsuba.md lists; `defines` set its ``$name`` parameters). Mesh and texture paths are
    taken relative to the file's folder."""
    path = os.fspath(path)
    if _is_xml(path):
        from jaxrt.scene.mitsuba import load_mitsuba

        return load_mitsuba(path, defines)
    if defines:
        raise SceneError(path, "defines (--define) set parameters of Mitsuba XML scenes; this is a TOML scene")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise SceneError(path, "scene file not found") from None
    except IsADirectoryError:
        raise SceneError(path, "is a directory, expected a scene file (.toml)") from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError(path, f"invalid TOML: {e}{_foreign_format_hint(path)}") from None
    except UnicodeDecodeError as e:
        raise SceneError(path, f"not a text file: {e}") from None
    except RecursionError:  # inside the TOML reader: inline tables or arrays nested hundreds deep
        raise SceneError(path, f"tables or arrays nested too deeply to read (at most {MAX_NESTING} levels)") from None
    depth = nesting_depth(data)
    if depth > MAX_NESTING:
        raise SceneError(path, f"tables and arrays nested {depth} levels deep; at most {MAX_NESTING} "
                         "(about 60 nested groups)")
    return scene_from_dict(data, path)


def _head(path: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(4096).lstrip()
    except OSError:
        return b""


def _is_xml(path: str) -> bool:
    return path.lower().endswith(".xml") or (os.path.isfile(path) and _head(path).startswith((b"<?xml", b"<scene")))


def _foreign_format_hint(path: str) -> str:
    """A hint when the file is another renderer's scene that jaxrt does not read."""
    if path.lower().endswith(".pbrt") or any(w in _head(path) for w in (b"WorldBegin", b"LookAt", b"Camera \"")):
        return " (this looks like a pbrt scene; jaxrt reads its own TOML scene format, docs/scene-format.md, and Mitsuba 3 XML)"
    return ""


def scene_from_dict(data: dict, source: str) -> Scene:
    unknown = sorted(set(data) - set(TOP_LEVEL_KEYS))
    if unknown:
        raise SceneError(f"{source}: {unknown[0]}", f"unknown key; expected one of {', '.join(TOP_LEVEL_KEYS)}")
    base = os.path.dirname(os.path.abspath(source))

    def with_file(m, where: str, what: str):
        """Entry `m` with its `file` made relative to the scene file's folder, and checked to exist."""
        if isinstance(m, dict) and isinstance(m.get("file"), str):
            m = dict(m, file=os.path.normpath(os.path.join(base, os.path.expanduser(m["file"]))))
            if not os.path.isfile(m["file"]):
                raise SceneError(f"{source}: {where}.file", f"{what} file not found: {m['file']}")
        return m

    def with_files(table: str, what: str):
        entries = data.get(table, {})
        if not isinstance(entries, dict):
            return entries
        return {name: with_file(m, f"{table}.{name}", what) for name, m in entries.items()}

    meshes = with_files("meshes", "mesh")
    kwargs = {k: data[k] for k in TOP_LEVEL_KEYS if k in data and k != "meshes"}
    if "textures" in data:
        kwargs["textures"] = with_files("textures", "texture")
    if isinstance(data.get("lights"), list):
        kwargs["lights"] = [with_file(m, f"lights[{i}]", "environment map") for i, m in enumerate(data["lights"])]
    return Scene(meshes=meshes, source=source, **kwargs)
