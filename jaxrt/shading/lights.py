"""Area lights from one kind table: how the host packs each kind into a device row, what geometry
rays see of it (an emitter of its own material), and how the device samples a direction to it.

A new kind of area light is one `AreaLightKind` here plus one entry in `AREA_LIGHTS` (and its
description class in `jaxrt.scene.description.LIGHT_TYPES`, under the same name, or the
description's `device_kind` naming it). The device code
compiles only the kinds a scene has (`Features.area_light_kinds`).

Device row (`ROW` floats): point, u, v, unit normal, area, radius. A point on a quad is
``p + a u + b v`` with (a, b) in the unit square, on a disk with (a, b) in the unit disk; a
sphere uses p (center) and radius. Quads and disks are sampled by area, spheres uniformly in
their cone. A quad light with ``sampling = "solid_angle"`` (a rectangle) is the device kind
``rectangle``: the quad's row and emitter, sampled uniformly in the solid angle it subtends where
that is not small. Host functions take the description object (duck-typed: this
module imports no scene handling, so device code can import it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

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


_sample_parallelogram = _sample_by_area(lambda u: u)


def _pdf_by_area(row, x, y):
    """Area sampling's solid-angle density: distance^2 / (cos at the light * area)."""
    n, area = row[9:12], row[12]
    w = y - x
    dist2 = jnp.dot(w, w)
    cos_l = -jnp.dot(n, w) / jnp.sqrt(jnp.where(dist2 > 0, dist2, 1.0))
    return jnp.where(cos_l > 0, dist2 / jnp.where(cos_l > 0, cos_l * area, 1.0), 0.0)


# Solid angles (steradians) below which a rectangle is sampled by area: there its four inner
# angles less 2 pi lose float32 digits (an error of about 1e-6 sr, so 5e-5 relative here), and
# area sampling's density is nearly uniform in solid angle anyway (a small or far light).
MIN_SPHERICAL_SOLID_ANGLE = 0.02


def _safe_arccos(c):
    """arccos with a finite derivative everywhere: at |c| = 1 (a shading point in the light's
    plane) the slope is infinite, which a zero cotangent turns into NaN under reverse mode."""
    inside = jnp.abs(c) < 1.0 - 1e-7
    return jnp.where(inside, jnp.arccos(jnp.where(inside, c, 0.0)), jnp.where(c > 0, 0.0, jnp.pi))


def _safe_div(a, b):
    return a / jnp.where(b != 0, b, 1.0)


class _SphericalRectangle(NamedTuple):
    """A rectangle light as seen from x, in the frame of Urena, Fajardo & King (2013): x at the
    origin, the light in the plane z = z0 < 0 over [x0, x1] x [y0, y1] (`axes`: the unit edge
    directions, then the normal pointing away from x), and the solid angle it subtends."""

    axes: jnp.ndarray
    z0: jnp.ndarray
    x0: jnp.ndarray
    x1: jnp.ndarray
    y0: jnp.ndarray
    y1: jnp.ndarray
    b0: jnp.ndarray  # the z components of the normals of the edge planes y = y0 and y = y1
    b1: jnp.ndarray
    g2g3: jnp.ndarray  # the inner angles at (x1, y1) and (x0, y1) summed
    solid_angle: jnp.ndarray
    used: jnp.ndarray  # x on the lit side, and a solid angle large enough


def _spherical_rectangle(row, x) -> _SphericalRectangle:
    corner, eu, ev, n = row[:3], row[3:6], row[6:9], row[9:12]
    lu, lv = safe_sqrt(jnp.dot(eu, eu)), safe_sqrt(jnp.dot(ev, ev))
    ax, ay = normalize(eu), normalize(ev)  # edges are nonzero (the scene checks them)
    d = corner - x
    z0 = jnp.dot(d, n)
    # the light emits along n, so x sees it from the side z0 < 0; elsewhere a unit square one
    # below stands in, so that nothing here is infinite, forward or backward, on unused lanes
    lit = z0 < 0
    z0 = jnp.where(lit, z0, -1.0)
    x0, y0 = jnp.where(lit, jnp.dot(d, ax), 0.0), jnp.where(lit, jnp.dot(d, ay), 0.0)
    x1, y1 = x0 + jnp.where(lit, lu, 1.0), y0 + jnp.where(lit, lv, 1.0)
    z2 = z0 * z0
    r_x0, r_x1, r_y0, r_y1 = (safe_sqrt(z2 + c * c) for c in (x0, x1, y0, y1))
    # the edge planes' normals are (0, z0, -y0) / r_y0, (-z0, 0, x1) / r_x1, (0, -z0, y1) / r_y1
    # and (z0, 0, -x0) / r_x0; each inner angle is that between one's negation and the next
    g0 = _safe_arccos(_safe_div(x1 * y0, r_x1 * r_y0))
    g1 = _safe_arccos(_safe_div(-x1 * y1, r_x1 * r_y1))
    g2 = _safe_arccos(_safe_div(x0 * y1, r_x0 * r_y1))
    g3 = _safe_arccos(_safe_div(-x0 * y0, r_x0 * r_y0))
    solid_angle = g0 + g1 + g2 + g3 - 2.0 * jnp.pi
    used = lit & (solid_angle > MIN_SPHERICAL_SOLID_ANGLE)
    return _SphericalRectangle(jnp.stack([ax, ay, -n]), z0, x0, x1, y0, y1, _safe_div(-y0, r_y0), _safe_div(y1, r_y1),
                               g2 + g3, solid_angle, used)


def _sample_spherical_rectangle(r: _SphericalRectangle, x, u):
    """The light point whose direction from x is uniform in the solid angle (Urena et al. 2013,
    as pbrt-v4's SampleSphericalRectangle): u[0] picks the angle swept from the x = x0 edge,
    u[1] the height along the chord there, uniform in the cosine of the angle to the normal."""
    au = u[0] * r.solid_angle - r.g2g3
    sin_au = jnp.sin(au)
    sin_au = jnp.where(jnp.abs(sin_au) > 1e-20, sin_au, 1e-20)
    fu = (jnp.cos(au) * r.b0 - r.b1) / sin_au
    cu = jnp.where(fu < 0, -1.0, 1.0) / jnp.sqrt(jnp.maximum(fu * fu + r.b0 * r.b0, 1e-30))
    cu = jnp.clip(cu, -1.0 + 1e-7, 1.0 - 1e-7)
    xu = jnp.clip(-(cu * r.z0) / jnp.sqrt(1.0 - cu * cu), r.x0, r.x1)
    dd2 = xu * xu + r.z0 * r.z0
    dd = jnp.sqrt(dd2)
    h0 = r.y0 / jnp.sqrt(dd2 + r.y0 * r.y0)
    h1 = r.y1 / jnp.sqrt(dd2 + r.y1 * r.y1)
    hv = h0 + u[1] * (h1 - h0)
    yv = jnp.clip(hv * dd / jnp.sqrt(jnp.maximum(1.0 - hv * hv, 1e-12)), r.y0, r.y1)
    return x + xu * r.axes[0] + yv * r.axes[1] - r.z0 * r.axes[2]


def _sample_rectangle(row, x, u):
    """A rectangle that looks large from x is sampled uniformly in its solid angle (the factor is
    the solid angle): that leaves area sampling's distance and light-cosine variation out of the
    estimate, which is most of its noise near the light. Where it looks small, by area."""
    r = _spherical_rectangle(row, x)
    w = _sample_spherical_rectangle(r, x, u) - x
    dist = safe_sqrt(jnp.dot(w, w))
    spherical = (_safe_div(w, dist), dist, r.solid_angle, dist > 0)
    return _select(r.used, spherical, _sample_parallelogram(row, x, u))


def _pdf_rectangle(row, x, y):
    r = _spherical_rectangle(row, x)
    return jnp.where(r.used, 1.0 / jnp.where(r.used, r.solid_angle, 1.0), _pdf_by_area(row, x, y))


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
    "quad": AreaLightKind(_pack_quad, _quad_emitter, _sample_parallelogram, _pdf_by_area),
    "disk": AreaLightKind(_pack_disk, _disk_emitter, _sample_by_area(concentric_disk), _pdf_by_area),
    "sphere": AreaLightKind(_pack_sphere, _sphere_emitter, _sample_sphere, _pdf_sphere),
    # not a light type of its own: a quad light with sampling = "solid_angle" (edges at right angles)
    "rectangle": AreaLightKind(_pack_quad, _quad_emitter, _sample_rectangle, _pdf_rectangle),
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
