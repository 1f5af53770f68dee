"""The one host -> device step: a `Scene` becomes `SceneArrays` (a pytree of jax arrays with static
`Features`) and a `PinholeCamera`."""

from __future__ import annotations

import time
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.accel import AbstractAccel, build_accel, pack_primitives
from jaxrt.camera import PinholeCamera
from jaxrt.scene.description import Scene
from jaxrt.scene.flatten import FlatScene, flatten


@dataclass(frozen=True)
class Features:
    """What the compiled program must contain; absent features are skipped at trace time."""

    has_triangles: bool
    has_spheres: bool
    has_point_lights: bool
    has_mirror: bool
    has_dielectric: bool
    has_emission: bool


class Materials(eqx.Module):
    """Per-material arrays, indexed by material id. All are differentiable."""

    diffuse: jax.Array  # (M, 3)
    specular: jax.Array  # (M, 3)
    exponent: jax.Array  # (M,)
    mirror: jax.Array  # (M, 3)
    transmission: jax.Array  # (M, 3)
    ior: jax.Array  # (M,)
    emission: jax.Array  # (M, 3)


class SceneArrays(eqx.Module):
    """Everything a render reads, as arrays; `features` is static and decides what is compiled."""

    accel: AbstractAccel
    triangles: jax.Array  # (T, 9) world-space vertices (original order, for re-evaluating hits)
    triangle_normals: jax.Array  # (T, 9) shading normals at the corners
    triangle_material: jax.Array  # (T,)
    spheres: jax.Array  # (S, 4)
    sphere_material: jax.Array  # (S,)
    materials: Materials
    light_position: jax.Array  # (L, 3)
    light_intensity: jax.Array  # (L, 3)
    background: jax.Array  # (3,)
    features: Features = eqx.field(static=True)


@dataclass(frozen=True)
class CompiledScene:
    arrays: SceneArrays
    camera: PinholeCamera
    scene: Scene
    build_seconds: float


def _nonempty(a: np.ndarray, shape) -> jax.Array:
    """jax arrays need at least one row to be gathered from; padding rows are never referenced."""
    return jnp.asarray(a if len(a) else np.zeros(shape, a.dtype))


def make_camera(scene: Scene, width: int | None = None, height: int | None = None) -> PinholeCamera:
    c = scene.camera
    return PinholeCamera.create(c.position, c.look_at, c.up, c.fov, width=width or c.width,
                                height=height or c.height, fov_axis=c.fov_axis)


def compile_scene(scene: Scene, *, accel: str | None = None, width: int | None = None, height: int | None = None,
                  **accel_params) -> CompiledScene:
    """Flatten, build the acceleration structure (host), and move everything to the device."""
    start = time.perf_counter()
    flat: FlatScene = flatten(scene)
    r = scene.render
    name = accel or r.accel
    if name in ("bvh", "bvh_stack") and not accel_params:
        accel_params = dict(method=r.bvh_split, max_leaf_size=r.bvh_leaf_size)
    if name == "grid" and not accel_params:
        accel_params = dict(density=r.grid_density)
    prims = pack_primitives(flat.triangles, flat.spheres)._replace(hierarchy=flat.hierarchy)
    structure = build_accel(name, prims, **accel_params)
    mats = [scene.materials[n] for n in flat.material_names]
    arr = lambda attr, shape=(3,): jnp.asarray(np.array([getattr(m, attr) for m in mats], np.float32).reshape(-1, *shape))
    materials = Materials(arr("diffuse"), arr("specular"), arr("exponent", ()), arr("mirror"),
                          arr("transmission"), arr("ior", ()), arr("emission"))
    used = set(flat.triangle_material.tolist()) | set(flat.sphere_material.tolist())
    used_mats = [mats[i] for i in sorted(used)]
    features = Features(
        has_triangles=len(flat.triangles) > 0,
        has_spheres=len(flat.spheres) > 0,
        has_point_lights=len(scene.lights) > 0,
        has_mirror=any(max(m.mirror) > 0 for m in used_mats),
        has_dielectric=any(m.is_dielectric for m in used_mats),
        has_emission=any(max(m.emission) > 0 for m in used_mats),
    )
    f32 = np.float32
    arrays = SceneArrays(
        accel=structure,
        triangles=_nonempty(flat.triangles.reshape(-1, 9).astype(f32), (1, 9)),
        triangle_normals=_nonempty(flat.triangle_normals.reshape(-1, 9).astype(f32), (1, 9)),
        triangle_material=_nonempty(flat.triangle_material, (1,)),
        spheres=_nonempty(flat.spheres.astype(f32), (1, 4)),
        sphere_material=_nonempty(flat.sphere_material, (1,)),
        materials=materials,
        light_position=_nonempty(np.array([l.position for l in scene.lights], f32).reshape(-1, 3), (1, 3)),
        light_intensity=_nonempty(np.array([l.intensity for l in scene.lights], f32).reshape(-1, 3), (1, 3)),
        background=jnp.asarray(scene.background, jnp.float32),
        features=features,
    )
    return CompiledScene(arrays, make_camera(scene, width, height), scene, time.perf_counter() - start)
