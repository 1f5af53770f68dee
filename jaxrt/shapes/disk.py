"""Disks (and the ellipses any affine transform makes of them): host packing, bounds and box
overlap; on the device the ray-plane intersection tested against the ellipse, and the
differentiable re-evaluation of a found hit as a surface (polar uv, as Mitsuba 3's disk).

A disk row is ``[center xyz, u xyz, v xyz]``: the points ``center + a u + b v`` with
``a^2 + b^2 <= 1``; its geometric normal is along ``u x v``. A disk of `radius` about a unit
`normal` has u and v perpendicular, of length `radius`; a transform applies to the center as a
point and to u and v as vectors, which is exact for every affine map (a sheared or unevenly
scaled disk is an ellipse), so unlike a sphere a disk takes any transform.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrt.geometry import transform as tf
from jaxrt.geometry.ray import max_component, normalize
from jaxrt.shapes.base import RowArrays, ShapeSet, row_arrays
from jaxrt.shapes.motion import pose_at

GEOMETRY_SHAPE = (3, 3)  # center, u, v: what `pack` takes
ATTRIBUTE_SHAPES = {}


def disk_frame(normal):
    """The unit normal and two unit in-plane axes (t, b) of a disk, with t x b = the normal."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    t = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    t /= np.linalg.norm(t)
    return n, t, np.cross(n, t)


def _placed(disk, m) -> np.ndarray:
    """Center, u and v (3, 3) of the description `disk` under the 4x4 `m`."""
    _, t, b = disk_frame(disk.normal)
    center = tf.apply_points(m, np.asarray(disk.center, np.float64)[None])[0]
    return np.stack([center, disk.radius * t @ m[:3, :3].T, disk.radius * b @ m[:3, :3].T])


def flatten(disk, matrix, matrix_end, material: int, where: str) -> ShapeSet:
    """A scene's `Disk` placed by `matrix` (time 0) and `matrix_end` (time 1)."""
    return ShapeSet(_placed(disk, matrix)[None], _placed(disk, matrix_end)[None], np.array([material], np.int32))


def device_arrays(s: ShapeSet, moving: bool) -> RowArrays:
    """`SceneArrays.shapes["disk"]`: the rows, at both ends where the scene moves, and the materials."""
    return row_arrays(s, moving, 9)


def pack(disks: np.ndarray) -> np.ndarray:
    """Rows (N, 9) of disks (N, 3, 3) (center, u, v)."""
    return np.asarray(disks).reshape(-1, 9)


def bounds(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 3) min and max of rows (N, 9): the ellipse's own box, center +- sqrt(u_i^2 + v_i^2)."""
    half = np.sqrt(rows[:, 3:6] ** 2 + rows[:, 6:9] ** 2)
    return rows[:, :3] - half, rows[:, :3] + half


def volume_points(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3, 3) and radii (N, 3) whose balls a bounding volume must hold: the corners of the
    triangle circumscribed about the ellipse (the unit disk's equilateral one, corners 2 from the
    center, carried by the same affine map), radius 0."""
    angles = np.radians([90.0, 210.0, 330.0])
    a, b = 2 * np.cos(angles), 2 * np.sin(angles)
    c, u, v = rows[:, None, :3], rows[:, None, 3:6], rows[:, None, 6:9]
    return c + a[None, :, None] * u + b[None, :, None] * v, np.zeros((len(rows), 3))


def box_overlap(rows: np.ndarray, center: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Whether disks (rows (M, 9), float64) may touch boxes (M, 3) center / half size: (M,) bool.
    Conservative (a build lists the disk in every cell it reports): the ellipse's box overlaps
    the box, and its plane passes through the box (both with a relative margin of 1e-6)."""
    lo, hi = bounds(rows)
    margin = 1e-6 * np.maximum(np.max(np.abs(center) + half, axis=1), np.max(np.abs(hi), axis=1) + np.max(np.abs(lo), axis=1))
    boxes = np.all((lo <= center + half + margin[:, None]) & (hi >= center - half - margin[:, None]), axis=1)
    n = np.cross(rows[:, 3:6], rows[:, 6:9])
    dist = np.abs(np.einsum("mj,mj->m", n, rows[:, :3] - center))
    reach = np.einsum("mj,mj->m", np.abs(n), half)
    return boxes & (dist <= reach + margin * np.linalg.norm(n, axis=1))


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _plane(o, d, row):
    """The ray's crossing of the disk's plane: (t, a, b, n, |n|^2) with the hit point c + a u + b v
    and n = u x v (a tuple). Written per component: the searches pass rows and rays as tuples of
    lane arrays."""
    c, u, v = (row[0], row[1], row[2]), (row[3], row[4], row[5]), (row[6], row[7], row[8])
    n = _cross(u, v)
    nn = _dot(n, n)
    denom = _dot(d, n)
    co = (c[0] - o[0], c[1] - o[1], c[2] - o[2])
    t = _dot(co, n) / jnp.where(denom == 0, 1.0, denom)
    w = (t * d[0] - co[0], t * d[1] - co[1], t * d[2] - co[2])  # o + t d - c
    nn_safe = jnp.where(nn > 0, nn, 1.0)
    a = _dot(_cross(w, v), n) / nn_safe
    b = _dot(_cross(u, w), n) / nn_safe
    return jnp.where(denom == 0, jnp.inf, t), a, b, n, nn


def intersect(rc, row, t_max):
    """The search's test of one packed row: (hit, t)."""
    t, a, b, _, nn = _plane(rc.o, rc.d, row)
    return (t > 0) & (t < t_max) & (a * a + b * b <= 1.0) & (nn > 0), t


def surface(scene, o, d, k, t_search, time, mine):
    """Disk `k` of `scene` (`SceneArrays`) where the ray meets its plane, at `time`: (point, unit
    normal twice, material, extent, uv); uv (radius fraction, angle / 2 pi) only with textures.
    `mine`: the lanes whose primitive is a disk (the others are discarded by the caller)."""
    feats, disks = scene.features, scene.shapes["disk"]
    k = jnp.clip(k, 0, disks.rows.shape[0] - 1)
    row = pose_at(disks.rows, disks.rows_end, k, time, feats.has_motion)
    _, a, b, n, _ = _plane(o, d, row)
    p = row[:3] + a * row[3:6] + b * row[6:9]  # on the plane exactly, not o + t d
    n = normalize(jnp.stack(n))
    uv = jnp.zeros(2, jnp.float32)
    if feats.texture_kinds:
        # of (1, 0) on other lanes and at the center: sqrt's and arctan2's infinite slopes at 0
        # would turn their zero cotangents into NaN under reverse mode
        safe = mine & (a * a + b * b > 0)
        a_uv, b_uv = jnp.where(safe, a, 1.0), jnp.where(safe, b, 0.0)
        uv = jnp.stack([jnp.sqrt(a_uv * a_uv + b_uv * b_uv), jnp.mod(jnp.arctan2(b_uv, a_uv) / (2 * jnp.pi), 1.0)])
    extent = max_component(jnp.abs(row[:3])) + max_component(jnp.abs(row[3:6])) + max_component(jnp.abs(row[6:9]))
    return p, n, n, disks.material[k], extent, uv
