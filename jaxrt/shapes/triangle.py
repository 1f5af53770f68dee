"""Triangles: host packing, bounds and box overlap; on the device the watertight ray-triangle
intersection (Woop, Benthin, Wald 2013), used by every structure's search, and the
differentiable re-evaluation of a found hit as a surface.

The search kernel works on scalars per ray (vmapped by the caller), so batched it operates on
separate x/y/z arrays. Triangles are packed rows ``[v0 xyz, v1 xyz, v2 xyz]`` (9 floats).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.geometry import transform as tf
from jaxrt.geometry.ray import max_component, normalize
from jaxrt.shapes.base import ShapeSet, device_rows
from jaxrt.shapes.motion import pose_at

GEOMETRY_SHAPE = (3, 3)  # a triangle's vertices, what `pack` takes
ATTRIBUTE_SHAPES = {"normals": (3, 3), "normals_end": (3, 3), "uv": (3, 2)}  # corner shading normals at both ends, uvs


def from_mesh(vertices, faces, vertex_normals, uvs, matrix, matrix_end, material: int) -> ShapeSet:
    """A mesh (object-space `vertices` (V, 3), `faces` (F, 3), optional per-vertex normals and
    uvs) placed by the 4x4 `matrix` at time 0 and `matrix_end` at time 1, every face of
    `material`. Without vertex normals a face's corners take its face normal; without uvs, zeros."""
    poses = []
    for m in (matrix, matrix_end):
        t = tf.apply_points(m, vertices)[faces]
        if vertex_normals is None:
            poses.append((t, np.repeat(tf.face_normals(t)[:, None, :], 3, axis=1)))
        else:  # inverse transpose: right under mirroring and shear too
            poses.append((t, tf.apply_normals(m, vertex_normals)[faces]))
    uv = np.zeros((len(faces), 3, 2)) if uvs is None else uvs[faces]
    return ShapeSet(poses[0][0], poses[1][0], np.full(len(faces), material, np.int32),
                    {"normals": poses[0][1], "normals_end": poses[1][1], "uv": uv})


def flatten(quad, matrix, matrix_end, material: int, where: str) -> ShapeSet:
    """A scene's `Quad` (the description type whose KIND is "triangle"): two triangles sharing
    their diagonal, with uvs (0, 0) to (1, 1) over the corners."""
    c, u, w = (np.asarray(x, np.float64) for x in (quad.corner, quad.edge_u, quad.edge_v))
    vertices = np.stack([c, c + u, c + u + w, c + w])
    uvs = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return from_mesh(vertices, np.array([[0, 1, 2], [0, 2, 3]]), None, uvs, matrix, matrix_end, material)


class Arrays(eqx.Module):
    """The device's triangles (`SceneArrays.shapes["triangle"]`), in id order."""

    vertices: jax.Array  # (T, 9) world space (original order, for re-evaluating hits)
    normals: jax.Array  # (T, 9) shading normals at the corners
    vertices_end: jax.Array  # (T, 9) at time 1 (not kept when static: (1, 9))
    normals_end: jax.Array
    material: jax.Array  # (T,)
    uv: jax.Array  # (T, 6) texture coordinates at the corners


def device_arrays(s: ShapeSet, moving: bool) -> Arrays:
    """`s` on the device (float32); the end pose only where the scene moves."""
    end = (lambda a: a) if moving else (lambda a: np.zeros((0, 9)))
    return Arrays(device_rows(s.geometry, 9), device_rows(s.attributes["normals"], 9),
                  device_rows(end(s.geometry_end), 9), device_rows(end(s.attributes["normals_end"]), 9),
                  device_rows(s.material), device_rows(s.attributes["uv"], 6))


def pack(triangles: np.ndarray) -> np.ndarray:
    """Rows (N, 9) of triangles (N, 3, 3) (vertex, xyz)."""
    return np.asarray(triangles).reshape(-1, 9)


def bounds(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 3) min and max of rows (N, 9)."""
    tri = rows.reshape(-1, 3, 3)
    return tri.min(axis=1), tri.max(axis=1)


def volume_points(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3, 3) and radii (N, 3) whose balls a bounding volume must hold: the vertices."""
    return rows.reshape(-1, 3, 3), np.zeros((len(rows), 3))


def box_overlap(rows: np.ndarray, center: np.ndarray, half: np.ndarray) -> np.ndarray:
    """SAT test of rows (M, 9) (float64) against boxes (M, 3) center / half size: (M,) bool."""
    v = rows.reshape(-1, 3, 3) - center[:, None, :]
    e = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], axis=1)  # (M, 3 edges, 3)
    ok = np.ones(len(v), bool)
    # 9 axes: box axis x edge
    for a in range(3):
        unit = np.zeros(3)
        unit[a] = 1.0
        axes = np.cross(unit[None, None, :], e)  # (M, 3, 3)
        proj = np.einsum("mkj,mij->mki", axes, v)  # (M, axis k, vertex i)
        r = np.einsum("mkj,mj->mk", np.abs(axes), half)
        ok &= ~((proj.min(axis=2) > r) | (proj.max(axis=2) < -r)).any(axis=1)
    # 3 box face normals
    ok &= ~((v.min(axis=1) > half) | (v.max(axis=1) < -half)).any(axis=1)
    # triangle plane
    n = np.cross(e[:, 0], e[:, 1])
    d = np.einsum("mj,mj->m", n, v[:, 0])
    r = np.einsum("mj,mj->m", np.abs(n), half)
    ok &= np.abs(d) <= r
    return ok


def _pick(k, a0, a1, a2):
    return jnp.where(k == 0, a0, jnp.where(k == 1, a1, a2))


def _edge(px, py, qx, qy):
    """Twice the 2D edge function ``px*qy - py*qx``, written so that ``_edge(q, p) == -_edge(p, q)`` exactly.

    XLA:CPU contracts ``a*b - c*d`` into an FMA, which rounds the two products differently, so the
    plain form is not antisymmetric and a ray through a shared edge can miss both neighbours
    (measured: 23 of 4000 rays leaked through an icosphere). Swapping p and q swaps the two
    bracketed terms of this form, whatever the compiler fuses, and IEEE subtraction is exactly
    antisymmetric.
    """
    return (px * qy - py * qx) - (py * qx - px * qy)


class WatertightRay(NamedTuple):
    """Per-ray constants of the watertight test: the permuted axes and shear."""

    ox: jnp.ndarray
    oy: jnp.ndarray
    oz: jnp.ndarray
    kx: jnp.ndarray
    ky: jnp.ndarray
    kz: jnp.ndarray
    sx: jnp.ndarray
    sy: jnp.ndarray
    sz: jnp.ndarray


def watertight_ray(o, d) -> WatertightRay:
    """Precompute the shear for ray origin `o` and direction `d` (each `(3,)`)."""
    ax, ay, az = jnp.abs(d[0]), jnp.abs(d[1]), jnp.abs(d[2])
    kz = jnp.where((ax >= ay) & (ax >= az), 0, jnp.where(ay >= az, 1, 2))
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    dz = _pick(kz, d[0], d[1], d[2])
    # Swap kx and ky when dz < 0 so the winding (and so the sign of det) is preserved.
    kx, ky = jnp.where(dz < 0, ky, kx), jnp.where(dz < 0, kx, ky)
    dx = _pick(kx, d[0], d[1], d[2])
    dy = _pick(ky, d[0], d[1], d[2])
    # |dz| is the largest component of a nonzero direction, so the division is safe.
    sz = 1.0 / dz
    return WatertightRay(o[0], o[1], o[2], kx, ky, kz, dx * sz, dy * sz, sz)


def intersect_triangle(r: WatertightRay, row, t_max):
    """Intersect one packed triangle `row` (9,). Returns (hit, t, b1, b2) with barycentrics of v1, v2.

    Edges are shared exactly between neighbouring triangles (the edge functions depend only on the
    edge's two vertices and are exactly antisymmetric, see `_edge`), and zero edge functions count
    as inside, so closed meshes do not leak.
    """
    ax, ay, az = row[0] - r.ox, row[1] - r.oy, row[2] - r.oz
    bx, by, bz = row[3] - r.ox, row[4] - r.oy, row[5] - r.oz
    cx, cy, cz = row[6] - r.ox, row[7] - r.oy, row[8] - r.oz
    a_x, a_y, a_z = _pick(r.kx, ax, ay, az), _pick(r.ky, ax, ay, az), _pick(r.kz, ax, ay, az)
    b_x, b_y, b_z = _pick(r.kx, bx, by, bz), _pick(r.ky, bx, by, bz), _pick(r.kz, bx, by, bz)
    c_x, c_y, c_z = _pick(r.kx, cx, cy, cz), _pick(r.ky, cx, cy, cz), _pick(r.kz, cx, cy, cz)
    ax_ = a_x - r.sx * a_z
    ay_ = a_y - r.sy * a_z
    bx_ = b_x - r.sx * b_z
    by_ = b_y - r.sy * b_z
    cx_ = c_x - r.sx * c_z
    cy_ = c_y - r.sy * c_z
    u = _edge(cx_, cy_, bx_, by_)
    v = _edge(ax_, ay_, cx_, cy_)
    w = _edge(bx_, by_, ax_, ay_)
    inside = ((u >= 0) & (v >= 0) & (w >= 0)) | ((u <= 0) & (v <= 0) & (w <= 0))
    det = u + v + w
    t_scaled = (u * a_z + v * b_z + w * c_z) * r.sz
    # Compare t*det against the range without dividing: sign-correct for both windings.
    sgn = jnp.where(det < 0, -1.0, 1.0)
    in_range = (t_scaled * sgn > 0) & (t_scaled * sgn < t_max * det * sgn)
    hit = inside & (det != 0) & in_range
    inv_det = 1.0 / jnp.where(det == 0, 1.0, det)
    return hit, t_scaled * inv_det, v * inv_det, w * inv_det


def evaluate_triangle(o, d, v0, v1, v2):
    """Loop-free, differentiable re-evaluation of a known hit: (t, b1, b2, geometric normal).

    `o, d, v*` are `(3,)`. Used after the search so that derivatives flow to the ray
    (camera) and the shading inputs; the search itself is not differentiated.
    """
    e1 = v1 - v0
    e2 = v2 - v0
    n = jnp.cross(e1, e2)
    denom = jnp.dot(n, d)
    safe = jnp.where(denom == 0, 1.0, denom)
    t = jnp.dot(n, v0 - o) / safe
    p = o + t * d
    # Barycentrics by areas of the sub-triangles, relative to the full (signed) area.
    nn = jnp.dot(n, n)
    nn = jnp.where(nn == 0, 1.0, nn)
    b1 = jnp.dot(jnp.cross(p - v0, e2), n) / nn
    b2 = jnp.dot(jnp.cross(e1, p - v0), n) / nn
    return t, b1, b2, n


def intersect(rc, row, t_max):
    """The search's test of one packed row (see `intersect_triangle`): (hit, t)."""
    return intersect_triangle(rc.wt, row, t_max)[:2]


def surface(scene, o, d, k, t_search, time, mine):
    """Triangle `k` of `scene` (`SceneArrays`) re-evaluated where the ray meets it, at `time`:
    (point, geometric normal, shading normal, material, extent, uv). Normals are unit, not yet
    turned to face the ray; uv only when the scene has textures. (`mine`, the lanes whose
    primitive is a triangle, is not needed here: every lane's evaluation is finite.)"""
    feats, tri = scene.features, scene.shapes["triangle"]
    k = jnp.clip(k, 0, tri.vertices.shape[0] - 1)
    v = pose_at(tri.vertices, tri.vertices_end, k, time, feats.has_motion).reshape(3, 3)
    vn = pose_at(tri.normals, tri.normals_end, k, time, feats.has_motion).reshape(3, 3)
    uv_corners = tri.uv[k] if feats.texture_kinds else None
    p, n_g, n_s, extent, uv = triangle_surface(o, d, v, vn, uv_corners)
    return p, n_g, n_s, tri.material[k], extent, uv


def triangle_surface(o, d, v, vn, uv_corners=None):
    """Where the ray (o, d) meets the triangle of world-space vertices `v` (3, 3) with corner
    shading normals `vn` (3, 3): (point, unit geometric normal, unit shading normal on its side,
    extent, uv interpolated from `uv_corners` (6,), or zeros without them)."""
    _, b1, b2, n = evaluate_triangle(o, d, v[0], v[1], v[2])
    b0 = 1.0 - b1 - b2
    p = b0 * v[0] + b1 * v[1] + b2 * v[2]
    n_g = normalize(n)
    n_s = normalize(b0 * vn[0] + b1 * vn[1] + b2 * vn[2])
    n_s = jnp.where(jnp.dot(n_s, n_g) < 0, -n_s, n_s)
    uv = jnp.zeros(2, jnp.float32)
    if uv_corners is not None:
        c = uv_corners.reshape(3, 2)
        uv = b0 * c[0] + b1 * c[1] + b2 * c[2]
    return p, n_g, n_s, max_component(jnp.abs(v).reshape(-1)), uv
