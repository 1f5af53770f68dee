"""The one host -> device step: a `Scene` becomes `SceneArrays` (a pytree of jax arrays with static
`Features`, defined in `jaxrt.arrays`) and a `ThinLensCamera`.

`Features` is decided here, on the host, from what the scene contains: a program is compiled
only with the code paths it needs (no lens sampling without an aperture, no time sampling
without motion, no area-light loop without area lights, no glossy rays without glossy materials).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxrt.accel import ACCEL_BUILDERS, build_accel, pack_shapes, resolve_auto
from jaxrt.accel.instances import build_two_level
from jaxrt.shapes import SHAPES, PrimitiveKinds
from jaxrt.shapes.base import device_rows
from jaxrt.arrays import MATERIAL_FEATURE, MATERIAL_FIELDS, Features, Materials, SceneArrays  # noqa: F401 (re-exported)
from jaxrt.camera import ThinLensCamera
from jaxrt.errors import JaxrtError, SceneError
from jaxrt.options import accel_spec
from jaxrt.scene.description import EnvironmentLight, PointLight, Scene, area_lights, check_accel_params
from jaxrt.scene.flatten import FlatScene, flatten
from jaxrt.geometry.transform import local_matrix
from jaxrt.io.image import read_linear_image
from jaxrt.shading import environment
from jaxrt.shading.lights import AREA_LIGHT_KINDS, area_light_rows
from jaxrt.shading.textures import ROW as TEXTURE_ROW, TEXTURE_KINDS

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CompiledScene:
    arrays: SceneArrays
    camera: ThinLensCamera
    scene: Scene
    build_seconds: float
    accel_name: str = ""  # the structure built (with accel "auto": the one it chose)
    accel_params: dict = None  # its build parameters (those given; the chosen ones with "auto")


def make_camera(scene: Scene, width: int | None = None, height: int | None = None) -> ThinLensCamera:
    c = scene.camera
    return ThinLensCamera.create(c.position, c.look_at, c.up, c.fov, width=width or c.width, height=height or c.height,
                                 fov_axis=c.fov_axis, aperture=c.lens_radius, focus_distance=c.focus, shutter=c.shutter)


def pack_textures(textures: dict, source: str) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """Textures as `jaxrt.shading.textures` reads them: (names in order, rows (X, ROW), images (I, H, W, 3),
    sizes (I, 2)); image files are read here."""
    names = list(textures)
    rows = np.zeros((max(len(names), 1), TEXTURE_ROW), np.float32)
    images = []
    for i, name in enumerate(names):
        t = textures[name]
        rows[i, 0] = TEXTURE_KINDS.index(t.type)
        rows[i, 1:4], rows[i, 4:7] = t.color_a, t.color_b
        rows[i, 7], rows[i, 8], rows[i, 9:11] = t.frequency, t.smoothness, t.scale
        if t.type == "image":
            rows[i, 11] = len(images)
            images.append(read_linear_image(t.file, f"{source}: textures.{name}.file"))
    if not images:
        return names, rows, np.zeros((1, 1, 1, 3), np.float32), np.ones((1, 2), np.int32)
    h = max(im.shape[0] for im in images)
    w = max(im.shape[1] for im in images)
    stack = np.zeros((len(images), h, w, 3), np.float32)
    for k, im in enumerate(images):
        stack[k, : im.shape[0], : im.shape[1]] = im
    return names, rows, stack, np.array([im.shape[:2] for im in images], np.int32)


def compile_scene(scene: Scene, *, accel: str | None = None, width: int | None = None, height: int | None = None,
                  **accel_params) -> CompiledScene:
    """Flatten, build the acceleration structure (host), and move everything to the device.

    The structure is the scene's ([render] accel and its parameters) unless `accel` names
    another; keyword `accel_params` are parameters of its build, over the scene's."""
    start = time.perf_counter()
    _log.info("flattening %s (meshes loaded, transforms applied)",
              "the scene" if not scene.source or scene.source.startswith("<") else scene.source)
    spec = accel_spec(scene.render)
    flat: FlatScene = flatten(scene, spec.instancing)
    name = accel or spec.accel
    if accel is not None and accel not in ACCEL_BUILDERS:
        raise SceneError("compile_scene: accel", f"expected one of {', '.join(map(repr, ACCEL_BUILDERS))}, got {accel!r}")
    # the scene's settings that apply to this structure, then the arguments' ("auto" refuses any, below)
    explicit = accel_params if name == "auto" else check_accel_params(name, accel_params, "compile_scene")
    accel_params = {**spec.params_for(name), **explicit}
    moving = flat.moving
    prims = pack_shapes({k: s.geometry for k, s in flat.shapes.items()}, {k: s.geometry_end for k, s in flat.shapes.items()})
    prims = prims._replace(hierarchy=flat.hierarchy)
    try:  # "auto": what its cost model chooses, recorded in the CompiledScene
        name, accel_params = resolve_auto(name, prims, accel_params)
    except ValueError as e:
        raise JaxrtError(f"compile_scene: {e}") from None
    built_at = time.perf_counter()
    if flat.instances and not prims.count:  # nothing but shared instances: no structure under them
        structure, name, accel_params = None, "none", {}
    else:
        _log.info("building %s over %d primitives", name, prims.count)
        structure = build_accel(name, prims, **accel_params)
    if flat.instances:  # the shared instances' two levels, over the structure of everything else
        _log.info("building %d instances of %d meshes (%d triangles placed, %d stored)", len(flat.instances),
                  len(flat.instance_meshes), flat.instanced_triangles, sum(len(m.triangles) for m in flat.instance_meshes))
        structure = build_two_level(structure, PrimitiveKinds.of_counts(prims.counts), prims.count,
                                    list(flat.instance_meshes), list(flat.instances))
    _log.info("built %s in %.1f s", name if not flat.instances else f"{name} and the instances' two levels",
              time.perf_counter() - built_at)
    mats = list(flat.materials)
    arr = lambda attr, width: jnp.asarray(np.array([getattr(m, attr) for m in mats], np.float32).reshape(-1, *((width,) if width else ())))
    tex_names, tex_rows, images, image_size = pack_textures(scene.textures, scene.source)
    tex_index = np.array([tex_names.index(m.texture) if m.texture is not None else -1 for m in mats], np.int32)
    materials = Materials(**{f: arr(f, width) for f, width in MATERIAL_FIELDS.items()}, texture=jnp.asarray(tex_index))
    point_lights = [l for l in scene.lights if isinstance(l, PointLight)]
    skies = [l for l in scene.lights if isinstance(l, EnvironmentLight)]
    sky_map = None
    if skies and skies[0].file is not None:
        where = f"{scene.source}: lights[{scene.lights.index(skies[0])}].file"
        sky_map = environment.build(read_linear_image(skies[0].file, where), skies[0].radiance,
                                    local_matrix(skies[0].transform)[:3, :3])
    sky = np.asarray(skies[0].radiance if skies and sky_map is None else (0.0, 0.0, 0.0), np.float32)
    area_rows, area_kinds, area_radiance = area_light_rows(area_lights(scene))
    used = set().union(*(s.material.tolist() for s in flat.shapes.values())) | {i.material for i in flat.instances}
    used_mats = [mats[i] for i in sorted(used)]
    features = Features(
        shape_kinds=tuple(k for k, s in flat.shapes.items() if len(s)),
        has_point_lights=len(point_lights) > 0,
        **{flag: any(np.max(getattr(m, f)) > 0 for m in used_mats) for f, flag in MATERIAL_FEATURE.items()},
        has_motion=moving,
        has_environment=bool(skies),
        has_environment_map=sky_map is not None,
        area_light_kinds=tuple(k for i, k in enumerate(AREA_LIGHT_KINDS) if i in set(area_kinds.tolist())),
        texture_kinds=tuple(k for k in TEXTURE_KINDS if any(m.texture is not None and scene.textures[m.texture].type == k
                                                            for m in used_mats)),
    )
    f32 = np.float32
    arrays = SceneArrays(
        accel=structure,
        shapes={k: SHAPES[k].device_arrays(s, moving) for k, s in flat.shapes.items()},
        materials=materials,
        light_position=device_rows(np.array([l.position for l in point_lights], f32), 3),
        light_intensity=device_rows(np.array([l.intensity for l in point_lights], f32), 3),
        area_lights=device_rows(area_rows),
        area_light_kind=device_rows(area_kinds),
        area_light_radiance=device_rows(area_radiance),
        background=jnp.asarray(np.asarray(scene.background, np.float32) + sky),  # (the background is black with a sky)
        texture_rows=jnp.asarray(tex_rows),
        images=jnp.asarray(images),
        image_size=jnp.asarray(image_size),
        environment=jnp.asarray(sky),
        environment_map=sky_map,
        features=features,
    )
    return CompiledScene(arrays, make_camera(scene, width, height), scene, time.perf_counter() - start, name,
                         dict(accel_params))
