"""Area lights from one kind table: how the host packs each kind into a device row, what geometry
rays see of it (an emitter of its own material), and how the device samples a direction to it.

A new kind of area light is one `AreaLightKind` here plus one entry in `AREA_LIGHTS` (and its
description class in `jaxrt.scene.description.LIGHT_TYPES`, under the same name). The device code
compiles only the kinds a scene has (`Features.area_light_kinds`).

Device row (`ROW` floats): point, u, v, unit normal, area, radius. A point on a quad is
``p + a u + b v`` with (a, b) in the unit square, on a disk with (a, b) in the unit disk; a
sphere uses p (center) and radius. Host functions take the description object (duck-typed: this
module imports no scene handling, so device code can import it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.geometry.ray import normalize, safe_sqrt
from jaxrt.sampling.warps import concentric_disk, to_world, uniform_cone
from jaxrt.shapes import triangle
from jaxrt.shapes.base import ShapeSet
from jaxrt.shapes.disk import disk_frame

ROW = 14


@dataclass(frozen=True)
class AreaLightKind:
    """pack(light) -> (ROW,) float64; emitter(light, material) -> (the name of a primitive kind in
    `jaxrt.shapes.SHAPES`, its `ShapeSet`: the static world-space shape rays see); sample(row, x, u) -> (wi, distance to the light
    point, factor, valid), where the reflected radiance estimate is ``f cos_i * radiance * factor``
    (factor = 1 / the solid-angle pdf); pdf(row, x, y) -> the solid-angle density with which
    `sample` from `x` picks the direction to the light point `y` (for multiple importance sampling)."""

    pack: Callable
    emitter: Callable
    sample: Callable
    pdf: Callable


def _pack_quad(light):
    u, v = np.asarray(light.edge_u, np.float64), np.asarray(light.edge_v, np.float64)
    cross = np.cross(u, v)
    return np.r_[light.corner, u, v, cross / np.linalg.norm(cross), np.linalg.norm(cross), 0.0]


def _pack_disk(light):
    n, t, b = disk_frame(light.normal)
    return np.r_[light.center, light.radius * t, light.radius * b, n, np.pi * light.radius**2, light.radius]


def _pack_sphere(light):
    return np.r_[light.center, np.zeros(9), 4 * np.pi * light.radius**2, light.radius]


def _quad_emitter(light, material):
    c, u, w = (np.asarray(x, np.float64) for x in (light.corner, light.edge_u, light.edge_v))
    return "triangle", triangle.from_mesh(np.stack([c, c + u, c + u + w, c + w]), np.array([[0, 1, 2], [0, 2, 3]]),
                                          None, None, np.eye(4), np.eye(4), material)


def _disk_emitter(light, material):
    """The disk itself (`jaxrt.shapes.disk`), with the in-plane axes `_pack_disk` samples by, so
    that rays see exactly the light that is sampled."""
    _, t, b = disk_frame(light.normal)
    c = np.asarray(light.center, np.float64)
    return "disk", ShapeSet.static(np.stack([c, light.radius * t, light.radius * b])[None], material)


def _sphere_emitter(light, material):
    return "sphere", ShapeSet.static(np.r_[np.asarray(light.center, np.float64), light.radius][None], material)


def _sample_by_area(warp):
    """Area sampling of a planar light: the point ``p + a u + b v`` with (a, b) = warp(u)."""

    def sample(row, x, u):
        p, eu, ev, n, area = row[:3], row[3:6], row[6:9], row[9:12], row[12]
        ab = warp(u)
        w = p + ab[0] * eu + ab[1] * ev - x
        dist2 = jnp.dot(w, w)
        dist = jnp.sqrt(jnp.where(dist2 > 0, dist2, 1.0))
        wi = w / dist
        cos_l = -jnp.dot(n, wi)
        factor = jnp.where(cos_l > 0, cos_l * area / jnp.where(dist2 > 0, dist2, 1.0), 0.0)
        return wi, dist, factor, (cos_l > 0) & (dist2 > 0)

    return sample


def _pdf_by_area(row, x, y):
    """Area sampling's solid-angle density: distance^2 / (cos at the light * area)."""
    n, area = row[9:12], row[12]
    w = y - x
    dist2 = jnp.dot(w, w)
    cos_l = -jnp.dot(n, w) / jnp.sqrt(jnp.where(dist2 > 0, dist2, 1.0))
    return jnp.where(cos_l > 0, dist2 / jnp.where(cos_l > 0, cos_l * area, 1.0), 0.0)


def _cone_one_minus(row, x):
    """1 - cos of the half angle of the cone the sphere light subtends from `x`, and whether x is outside."""
    p, radius = row[:3], row[13]
    dc = p - x
    d2 = jnp.dot(dc, dc)
    outside = d2 > radius * radius
    sin2 = jnp.where(outside, radius * radius / jnp.where(d2 > 0, d2, 1.0), 1.0)
    return sin2 / (1.0 + safe_sqrt(1.0 - sin2)), outside


def _pdf_sphere(row, x, y):
    one_minus, outside = _cone_one_minus(row, x)
    return jnp.where(outside, 1.0 / (2.0 * jnp.pi * jnp.where(outside, one_minus, 1.0)), 0.0)


def _sample_sphere(row, x, u):
    """Uniform in the cone the sphere subtends (a point inside it gets nothing)."""
    p, radius = row[:3], row[13]
    dc = p - x
    d2 = jnp.dot(dc, dc)
    one_minus, outside = _cone_one_minus(row, x)
    axis = dc / jnp.sqrt(jnp.where(d2 > 0, d2, 1.0))
    wi = normalize(to_world(uniform_cone(u, one_minus), axis))
    b = jnp.dot(wi, dc)
    perp = dc - b * wi  # not d2 - b^2, which cancels catastrophically for small, far spheres
    dist = b - safe_sqrt(radius * radius - jnp.dot(perp, perp))
    return wi, dist, 2.0 * jnp.pi * one_minus, outside


# name (as in the scene file's light `type`) -> kind; the order is the device's kind index
AREA_LIGHTS = {
    "quad": AreaLightKind(_pack_quad, _quad_emitter, _sample_by_area(lambda u: u), _pdf_by_area),
    "disk": AreaLightKind(_pack_disk, _disk_emitter, _sample_by_area(concentric_disk), _pdf_by_area),
    "sphere": AreaLightKind(_pack_sphere, _sphere_emitter, _sample_sphere, _pdf_sphere),
}
AREA_LIGHT_KINDS = tuple(AREA_LIGHTS)


def area_light_rows(lights: list[tuple[str, object]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows (A, ROW), kind indices (A,), radiance (A, 3)) of the area lights, given as (kind
    name, light) in scene order."""
    rows = [AREA_LIGHTS[kind].pack(light) for kind, light in lights]
    return (np.asarray(rows, np.float32).reshape(-1, ROW), np.array([AREA_LIGHT_KINDS.index(k) for k, _ in lights], np.int32),
            np.asarray([light.radiance for _, light in lights], np.float32).reshape(-1, 3))


def emitter_material_id(n_scene_materials: int, row: int) -> int:
    """The material id of area light `row`'s emitter: flattening appends one emissive material per
    area light, in order, after the scene's own."""
    return n_scene_materials + row


def _by_kind(kinds: tuple, kind, results: list):
    """The result of the kind with index `kind` among the compiled `kinds`' `results`."""
    out = results[0]
    for name, other in zip(kinds[1:], results[1:]):
        out = _select(kind == AREA_LIGHT_KINDS.index(name), other, out)
    return out


def _select(cond, a, b):
    """`a` where `cond`, else `b`, leaf by leaf."""
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def sample_area_light(kinds: tuple, row, kind, x, u):
    """A direction from `x` towards the area light `row` of kind index `kind`, drawn with `u`;
    `kinds` are the compiled kinds (only those are traced). See `AreaLightKind.sample`."""
    return _by_kind(kinds, kind, [AREA_LIGHTS[name].sample(row, x, u) for name in kinds])


def area_light_pdf(kinds: tuple, row, kind, x, y):
    """The solid-angle density with which `sample_area_light` from `x` picks the light point `y`."""
    return _by_kind(kinds, kind, [AREA_LIGHTS[name].pdf(row, x, y) for name in kinds])
