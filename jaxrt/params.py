"""Continuous scene parameters by name, for sweeps and fits: ``camera.focus_distance``,
``lights[0].position``, ``materials.red.diffuse``, ...

A `Parameter` reads and writes one traced leaf of (`SceneArrays`, `ThinLensCamera`) with pure
functions, so ``jax.vmap`` over values of any of them works::

    p = jaxrt.parameter(compiled, "camera.focus_distance")
    images = jax.vmap(lambda v: jaxrt.render(*p.set(compiled.arrays, compiled.camera, v), key, opts))(values)

Only what the acceleration structure does not depend on can be swept in one compiled program.
Geometry (shape sizes and poses, object motion, area-light size) is built into the structure on
the host, so those are refused with a message: compile one scene per value instead.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from jaxrt.camera import ThinLensCamera
from jaxrt.errors import JaxrtError, SceneError
from jaxrt.arrays import MATERIAL_FEATURE, MATERIAL_FIELDS
from jaxrt.scene.compile import CompiledScene, SceneArrays
from jaxrt.scene.description import AREA_LIGHTS, EnvironmentLight, PointLight
import jaxrt.validate as validate
from jaxrt.shading.lights import emitter_material_id

CAMERA_FIELDS = {"position": 3, "look_at": 3, "up": 3, "fov": 0, "aperture": 0, "focus_distance": 0, "shutter": 2}
_GEOMETRY = ("shapes", "meshes", "groups", "transform", "radius", "center", "corner", "edge_u", "edge_v", "normal", "size")


@dataclass(frozen=True)
class Parameter:
    """One sweepable value: `shape` is its shape (``()`` or ``(n,)``); `get`/`set` are pure."""

    path: str
    shape: tuple
    get: Callable[[SceneArrays, ThinLensCamera], jnp.ndarray]
    set: Callable[[SceneArrays, ThinLensCamera, jnp.ndarray], tuple]
    # static settings a value needs so that its effect is compiled: v -> (scene features, camera fields)
    needs: Callable[[np.ndarray], tuple] = lambda v: ({}, {})
    ident: tuple = ()  # what `set` writes (fields and rows): equal idents, equal programs
    # the scene file's rules for one value (a SceneError when the file would refuse it); see `_scene_rules`
    rules: Callable[[object], None] = lambda value: None

    def values(self, raw, where: str) -> np.ndarray:
        """Values as float32 `(K, *shape)`; a scalar per value broadcasts over a vector's channels."""
        v = np.asarray(raw, np.float64)
        size = int(np.prod(self.shape))
        if v.ndim == 1 and self.shape:
            v = np.repeat(v[:, None], size, axis=1)
        if v.ndim < 1 or v.shape[1:] != self.shape or len(v) == 0:
            raise JaxrtError(f"{where}: {self.path} takes values of shape {self.shape or 'scalar'}, got an array of "
                             f"shape {v.shape} (expected (count,{' ' + str(size) if self.shape else ''}))")
        if not np.all(np.isfinite(v)):
            raise JaxrtError(f"{where}: {self.path}: values must be finite")
        for k, value in enumerate(v):
            self.check(value, f"{where} value {k} ({_fmt_value(value)})")
        return v.astype(np.float32)

    def check(self, value, where: str) -> None:
        """Refuse a value the scene file would refuse for this field, naming `where`."""
        value = np.asarray(value, np.float64)
        try:
            self.rules(tuple(value.tolist()) if value.ndim else float(value))
        except SceneError as e:
            raise JaxrtError(f"{where}: {e.message}") from None


def _fmt_value(value) -> str:
    return ",".join(f"{x:.6g}" for x in np.atleast_1d(value))


def _scene_rules(obj, field: str, **also) -> Callable[[object], None]:
    """The rules a scene file applies to `obj.field`: the dataclass rebuilt with the value (and
    `also`), so its validators and cross-field checks run (a material's energy bound, a
    camera's positive fov)."""
    return lambda value: dataclasses.replace(obj, **{field: value}, **also)


def _camera_parameter(field: str, camera) -> Parameter:
    n = CAMERA_FIELDS[field]
    extra = {"needs": lambda v: ({}, {"thin_lens": True} if np.any(v > 0) else {})} if field == "aperture" else {}
    # an aperture replaces the scene's f-number and focal length, as --aperture does
    also = dict(f_number=None, focal_length=None) if field == "aperture" else {}
    return Parameter(f"camera.{field}", (n,) if n else (), lambda s, c: getattr(c, field),
                     lambda s, c, v: (s, eqx.tree_at(lambda k: getattr(k, field), c, jnp.asarray(v, jnp.float32))),
                     ident=("camera", field), rules=_scene_rules(camera, field, **also), **extra)


def _row_parameter(path: str, fields: tuple, row: int, n: int, feature: str | None = None) -> Parameter:
    """Row `row` of one or more `SceneArrays` fields (dotted, e.g. "materials.diffuse"), set together."""
    def set_(s, c, v):
        v = jnp.asarray(v, jnp.float32)
        for f in fields:
            s = eqx.tree_at(lambda x: _dotted(x, f), s, _dotted(s, f).at[row].set(v))
        return s, c

    needs = (lambda v: ({feature: True} if np.any(v > 0) else {}, {})) if feature else (lambda v: ({}, {}))
    return Parameter(path, (n,) if n else (), lambda s, c: _dotted(s, fields[0])[row], set_, needs, (fields, row))


def _dotted(obj, dotted: str):
    for name in dotted.split("."):
        obj = getattr(obj, name)
    return obj


def parameter_paths(compiled: CompiledScene) -> list[str]:
    """Every path `parameter` accepts for this scene."""
    scene = compiled.scene
    sky = compiled.arrays.features.has_environment
    paths = [f"camera.{f}" for f in CAMERA_FIELDS] + ([] if sky else ["background"])
    for i, light in enumerate(scene.lights):
        if not isinstance(light, EnvironmentLight):
            paths += [f"lights[{i}].position", f"lights[{i}].intensity"] if isinstance(light, PointLight) else [f"lights[{i}].radiance"]
    paths += [f"materials.{name}.{f}" for name in scene.materials for f in MATERIAL_FIELDS]
    return paths


def parameter(compiled: CompiledScene, path: str) -> Parameter:
    """The parameter named `path` (see `parameter_paths`), or a `JaxrtError` that says what exists."""
    scene = compiled.scene
    fail = lambda why: JaxrtError(f"parameter {path!r}: {why}")
    m = re.fullmatch(r"camera\.(\w+)", path)
    if m:
        if m.group(1) not in CAMERA_FIELDS:
            raise fail(f"the camera's sweepable fields are {', '.join(CAMERA_FIELDS)}")
        return _camera_parameter(m.group(1), scene.camera)
    if path == "background":
        if compiled.arrays.features.has_environment:
            raise fail("with an environment light, missed rays see its radiance, which is not a parameter yet")
        return Parameter("background", (3,), lambda s, c: s.background,
                         lambda s, c, v: (eqx.tree_at(lambda x: x.background, s, jnp.asarray(v, jnp.float32)), c),
                         ident=("background",), rules=lambda value: validate.color(value, "background"))
    m = re.fullmatch(r"lights\[(\d+)\]\.(\w+)", path)
    if m:
        i, field = int(m.group(1)), m.group(2)
        if i >= len(scene.lights):
            raise fail(f"the scene has {len(scene.lights)} light(s)")
        light = scene.lights[i]
        before = scene.lights[:i]
        if isinstance(light, EnvironmentLight):
            raise fail("the environment light's radiance is not a sweep or fit parameter yet")
        if isinstance(light, PointLight):
            row = sum(isinstance(l, PointLight) for l in before)
            if field not in ("position", "intensity"):
                raise fail("a point light's sweepable fields are position, intensity")
            return dataclasses.replace(_row_parameter(path, (f"light_{field}",), row, 3),
                                       rules=_scene_rules(light, field))
        if field != "radiance":
            raise fail(f"an area light's sweepable field is radiance (its size and pose are geometry, built into "
                       f"the acceleration structure: compile one scene per value)")
        row = sum(isinstance(l, AREA_LIGHTS) for l in before)
        emitter = emitter_material_id(len(scene.materials), row)
        radiance = _row_parameter(path, ("area_light_radiance",), row, 3)
        emission = _row_parameter(path, ("materials.emission",), emitter, 3)
        return dataclasses.replace(radiance, set=lambda s, c, v: emission.set(*radiance.set(s, c, v), v),
                                   ident=(radiance.ident, emission.ident), rules=_scene_rules(light, "radiance"))
    m = re.fullmatch(r"materials\.([^.]+)\.(\w+)", path)
    if m:
        name, field = m.groups()
        if name not in scene.materials:
            raise fail(f"no material {name!r}; the scene's materials are {', '.join(scene.materials) or 'none'}")
        if field not in MATERIAL_FIELDS:
            raise fail(f"a material's sweepable fields are {', '.join(MATERIAL_FIELDS)}")
        row = list(scene.materials).index(name)
        return dataclasses.replace(
            _row_parameter(path, (f"materials.{field}",), row, MATERIAL_FIELDS[field], MATERIAL_FEATURE.get(field)),
            rules=_scene_rules(scene.materials[name], field))
    if any(part in path for part in _GEOMETRY):
        raise fail("geometry (shapes, their transforms and motion, light sizes) is built into the acceleration "
                   "structure on the host and cannot be swept in one program: compile one scene per value")
    raise fail(f"unknown path; this scene's parameters are: {', '.join(parameter_paths(compiled))}")


def prepare(compiled: CompiledScene, params: list[Parameter], values: list[np.ndarray]) -> tuple:
    """The scene arrays and camera with every static setting the values need (e.g. a lens when an
    aperture > 0 is swept on a pinhole scene), so that one program renders all of them."""
    arrays, camera = compiled.arrays, compiled.camera
    features, cam = {}, {}
    for p, v in zip(params, values):
        f, c = p.needs(v)
        features.update(f)
        cam.update(c)
    if features:
        arrays = dataclasses.replace(arrays, features=dataclasses.replace(arrays.features, **features))
    if cam:
        camera = dataclasses.replace(camera, **cam)
    return arrays, camera


def apply(params: list[Parameter], arrays: SceneArrays, camera: ThinLensCamera, values: tuple) -> tuple:
    """(arrays, camera) with each parameter set to its value (pure: traceable, vmappable)."""
    for p, v in zip(params, values):
        arrays, camera = p.set(arrays, camera, v)
    return arrays, camera
