"""The device-side scene: `SceneArrays` (a pytree of jax arrays) and its static `Features`.

What a render reads, and nothing that builds it: this module imports no host code (scene files,
flattening, structure builds, image reading), so the device side (integrator, render, beams)
depends on these types only. `jaxrt.scene.compile` makes them from a `Scene`.

`Features` is decided on the host from what the scene contains: a program is compiled only with
the code paths it needs (no lens sampling without an aperture, no time sampling without motion,
no area-light loop without area lights, no glossy rays without glossy materials).
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax

from jaxrt.accel.primitives import AbstractAccel


@dataclass(frozen=True)
class Features:
    """What the compiled program must contain; absent features are skipped at trace time."""

    shape_kinds: tuple  # which of `jaxrt.shapes.SHAPES` the scene has (outside shared instances)
    has_point_lights: bool
    has_mirror: bool
    has_dielectric: bool
    has_emission: bool
    has_glossy: bool = False
    has_motion: bool = False
    has_environment: bool = False
    has_environment_map: bool = False  # the environment light is a map (`shading.environment`), not uniform
    area_light_kinds: tuple = ()  # which of `shading.lights.AREA_LIGHT_KINDS` the scene has
    texture_kinds: tuple = ()  # which of `shading.textures.TEXTURE_KINDS` its materials use

    @property
    def has_area_lights(self) -> bool:
        return bool(self.area_light_kinds)

    @property
    def has_lights(self) -> bool:
        """Whether a hit takes light samples at all."""
        return self.has_point_lights or self.has_area_lights or self.has_environment


# The materials' numeric fields: name -> components (3: RGB, 0: a scalar), as the host packs them
# from `scene.description.Material` and sweeps and fits address them ("materials.NAME.FIELD").
MATERIAL_FIELDS = {"diffuse": 3, "specular": 3, "exponent": 0, "mirror": 3, "glossy": 3, "transmission": 3, "ior": 0,
                   "emission": 3}
# fields whose nonzero values need a code path that is compiled only when a material uses it
MATERIAL_FEATURE = {"mirror": "has_mirror", "glossy": "has_glossy", "transmission": "has_dielectric",
                    "emission": "has_emission"}


class Materials(eqx.Module):
    """Per-material arrays, indexed by material id (the fields of `MATERIAL_FIELDS`, then the
    texture index). All but the texture index are differentiable."""

    diffuse: jax.Array  # (M, 3)
    specular: jax.Array  # (M, 3)
    exponent: jax.Array  # (M,)
    mirror: jax.Array  # (M, 3)
    glossy: jax.Array  # (M, 3)
    transmission: jax.Array  # (M, 3)
    ior: jax.Array  # (M,)
    emission: jax.Array  # (M, 3)
    texture: jax.Array = None  # (M,) int32 index into SceneArrays.texture_rows, -1 for none


class SceneArrays(eqx.Module):
    """Everything a render reads, as arrays; `features` is static and decides what is compiled."""

    accel: AbstractAccel
    shapes: dict  # {kind name: that kind's device arrays (its module's `device_arrays`)}, every kind of `SHAPES`
    materials: Materials
    light_position: jax.Array  # (L, 3)
    light_intensity: jax.Array  # (L, 3)
    area_lights: jax.Array  # (A, lights.ROW): point, u, v, unit normal, area, radius (`jaxrt.shading.lights`)
    area_light_kind: jax.Array  # (A,) index into `jaxrt.shading.lights.AREA_LIGHT_KINDS`
    area_light_radiance: jax.Array  # (A, 3)
    background: jax.Array  # (3,) what missed rays see: the background, or the environment light's radiance
    texture_rows: jax.Array = None  # (X, textures.ROW)
    images: jax.Array = None  # (I, H, W, 3) linear, padded to the largest
    image_size: jax.Array = None  # (I, 2) rows, columns of each
    environment: jax.Array = None  # (3,) the uniform environment light's radiance (zeros without one, or with a map)
    environment_map: object = None  # `shading.environment.EnvironmentMap` (None without a map)
    features: Features = eqx.field(static=True, default=None)
