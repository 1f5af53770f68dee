"""Spheres: host packing, bounds and box overlap; on the device the ray-sphere intersection with
the numerically robust quadratic (Haines et al., Ray Tracing Gems ch. 7) and the differentiable
re-evaluation of a found hit as a surface (longitude / latitude as uv).

Sphere rows are ``[cx, cy, cz, r]`` (the first 4 of a primitive row's 9 floats). Directions are
unit length.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrt.errors import SceneError
from jaxrt.geometry import transform as tf
from jaxrt.geometry.ray import max_component, normalize, safe_sqrt
from jaxrt.shapes.base import RowArrays, ShapeSet, row_arrays
from jaxrt.shapes.motion import pose_at

GEOMETRY_SHAPE = (4,)  # center and radius, what `pack` takes
ATTRIBUTE_SHAPES = {}


def _world(sphere, m, where):
    k = tf.similarity_scale(m)
    if k is None:
        raise SceneError(where, "a sphere (with its enclosing groups) may only be rotated, translated and scaled "
                         "uniformly; use a mesh for an ellipsoid")
    return np.r_[tf.apply_points(m, np.asarray(sphere.center, np.float64)[None])[0], sphere.radius * k]


def flatten(sphere, matrix, matrix_end, material: int, where: str) -> ShapeSet:
    """A scene's `Sphere` placed by `matrix` (time 0) and `matrix_end` (time 1): similarities only."""
    return ShapeSet(_world(sphere, matrix, f"{where}.transform")[None], _world(sphere, matrix_end, f"{where}.transform_end")[None],
                    np.array([material], np.int32))


def device_arrays(s: ShapeSet, moving: bool) -> RowArrays:
    """`SceneArrays.shapes["sphere"]`: the rows, at both ends where the scene moves, and the materials."""
    return row_arrays(s, moving, 4)


def pack(spheres: np.ndarray) -> np.ndarray:
    """Rows (N, 9) of spheres (N, 4) center and radius (the last 5 floats unused)."""
    spheres = np.asarray(spheres).reshape(-1, 4)
    rows = np.zeros((len(spheres), 9), spheres.dtype)
    rows[:, :4] = spheres
    return rows


def bounds(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 3) min and max of rows (N, 9)."""
    r = rows[:, 3:4]
    return rows[:, :3] - r, rows[:, :3] + r


def volume_points(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3, 3) and radii (N, 3) whose balls a bounding volume must hold: the center (three
    times, as a triangle has three vertices) and the radius."""
    return np.repeat(rows[:, None, :3], 3, axis=1), np.repeat(rows[:, 3:4], 3, axis=1)


def box_overlap(rows: np.ndarray, center: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Whether spheres (rows (M, 9), float64) touch boxes (M, 3) center / half size: (M,) bool
    (the radius grown by 1e-6, so that a sphere touching a cell's face is listed there)."""
    q = np.clip(rows[:, :3], center - half, center + half)
    return np.sum((q - rows[:, :3]) ** 2, axis=1) <= (rows[:, 3] * (1 + 1e-6)) ** 2


def _roots(o, d, c, r):
    fx, fy, fz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    b = fx * d[0] + fy * d[1] + fz * d[2]
    cc = fx * fx + fy * fy + fz * fz - r * r
    # Discriminant from the distance of the center to the ray line (no cancellation in b^2 - c).
    lx, ly, lz = fx - b * d[0], fy - b * d[1], fz - b * d[2]
    disc = r * r - (lx * lx + ly * ly + lz * lz)
    ok = disc >= 0
    q = -b - jnp.where(b >= 0, 1.0, -1.0) * safe_sqrt(disc)
    q_safe = jnp.where(q == 0, 1.0, q)
    t0 = jnp.where(q == 0, 0.0, cc / q_safe)
    t1 = q
    return ok, jnp.minimum(t0, t1), jnp.maximum(t0, t1)


def intersect_sphere(o, d, row, t_max):
    """Nearest root in (0, t_max) of the sphere `row` (4,). Returns (hit, t)."""
    ok, t_near, t_far = _roots(o, d, (row[0], row[1], row[2]), row[3])
    use_near = t_near > 0
    t = jnp.where(use_near, t_near, t_far)
    hit = ok & (t > 0) & (t < t_max)
    return hit, t


def evaluate_sphere(o, d, center, radius, t_search):
    """Differentiable re-evaluation of a known hit: (t, outward normal). Picks the root nearest `t_search`."""
    ok, t_near, t_far = _roots(o, d, center, radius)
    t = jnp.where(jnp.abs(t_near - t_search) <= jnp.abs(t_far - t_search), t_near, t_far)
    p = o + t * d
    # normalized, not divided by the radius: o + t d is off the sphere by float32's rounding of t
    # (and of a direction's length), and a normal of length 1 + 1.3e-6 put hit points (c + r n)
    # outside the sphere by more than the ray offset, so a ray reflected inside glass hit the
    # surface it left and was taken for one entering (measured: a glass sphere in a white furnace
    # came out 1.01, where it must be at most 1)
    n = normalize(p - center)
    return t, n


def intersect(rc, row, t_max):
    """The search's test of one packed row: (hit, t)."""
    return intersect_sphere(rc.o, rc.d, row, t_max)


def surface(scene, o, d, k, t_search, time, mine):
    """Sphere `k` of `scene` (`SceneArrays`) re-evaluated at the root nearest `t_search`, at
    `time`: (point, outward normal twice, material, extent, uv); uv only with textures. `mine`:
    the lanes whose primitive is a sphere (the others are discarded by the caller)."""
    feats, spheres = scene.features, scene.shapes["sphere"]
    k = jnp.clip(k, 0, spheres.rows.shape[0] - 1)
    sph = pose_at(spheres.rows, spheres.rows_end, k, time, feats.has_motion)
    _, n = evaluate_sphere(o, d, sph[:3], sph[3], t_search)
    p = sph[:3] + sph[3] * n  # on the surface exactly, not o + t d
    uv = jnp.zeros(2, jnp.float32)
    if feats.texture_kinds:  # longitude, latitude
        # of the equator point on other lanes: arcsin's infinite slope at a clipped +-1 (and
        # arctan2's at 0, 0) would turn their zero cotangents into NaN under reverse mode
        n_uv = jnp.where(mine & (jnp.abs(n[1]) < 1.0), n, jnp.array([1.0, 0.0, 0.0]))
        uv = jnp.stack([0.5 + jnp.arctan2(n_uv[2], n_uv[0]) / (2 * jnp.pi), 0.5 + jnp.arcsin(n_uv[1]) / jnp.pi])
    return p, n, n, spheres.material[k], max_component(jnp.abs(sph[:3])) + jnp.abs(sph[3]), uv
