"""Mesh loading through trimesh (OBJ, PLY, STL, OFF, GLB ...); polygons are split into triangles."""

from __future__ import annotations

import os

import numpy as np

from jaxrt.errors import SceneError
from jaxrt.geometry.transform import face_normals


def load_mesh(path: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh: vertices `(V, 3)` float64 and faces `(F, 3)` int64.

    `where` names the scene key that asked for the file, for error messages.
    """
    import trimesh

    if not os.path.isfile(path):
        raise SceneError(where, f"mesh file not found: {path}")
    try:
        # process=False keeps the file's vertices and faces as written (no merging or reordering).
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for malformed files
        raise SceneError(where, f"cannot read mesh file {path}: {e}") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise SceneError(where, f"mesh file {path} holds no triangles")
    if not np.isfinite(vertices).all():
        raise SceneError(where, f"mesh file {path} has non-finite vertex coordinates")
    return vertices, faces


def load_mesh_uvs(path: str, n_vertices: int) -> np.ndarray | None:
    """Per-vertex texture coordinates `(V, 2)` of a mesh file, or None if it has none."""
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)
    uv = getattr(getattr(mesh, "visual", None), "uv", None)
    if uv is None or len(uv) != n_vertices:
        return None
    return np.asarray(uv, np.float64)


NORMAL_WEIGHTINGS = ("area", "angle")


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, weighting: str = "area") -> np.ndarray:
    """Unit vertex normals: the incident faces' normals weighted by their area, or by their angle
    at the vertex (Thürmer and Wüthrich; what Mitsuba 3 computes for a mesh without normals).
    Zero-area fans fall back to +z."""
    tri = vertices[faces]
    if weighting == "angle":
        face_n = face_normals(tri)
    else:
        face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    n = np.zeros_like(vertices)
    for k in range(3):
        weight = 1.0
        if weighting == "angle":
            a, b = tri[:, (k + 1) % 3] - tri[:, k], tri[:, (k + 2) % 3] - tri[:, k]
            weight = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))[:, None]
        np.add.at(n, faces[:, k], weight * face_n)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.where(length > 0, length, 1), np.array([0.0, 0.0, 1.0]))
