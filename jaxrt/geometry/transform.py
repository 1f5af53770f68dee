"""Affine transforms as 4x4 float64 numpy matrices (host side, used when flattening scenes).

A list of transform steps is applied in the order written: ``[scale, rotate, translate]``
scales first, then rotates, then translates, i.e. ``M = T @ R @ S``.
"""

from __future__ import annotations

import numpy as np


def translate(offset) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = np.asarray(offset, dtype=np.float64)
    return m


def scale(factor) -> np.ndarray:
    f = np.broadcast_to(np.asarray(factor, dtype=np.float64), (3,))
    return np.diag([f[0], f[1], f[2], 1.0])


def rotate(axis, degrees: float) -> np.ndarray:
    """Right-handed rotation by `degrees` about `axis` (Rodrigues' formula)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    theta = np.deg2rad(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    r = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)
    m = np.eye(4)
    m[:3, :3] = r
    return m


def compose(steps) -> np.ndarray:
    """Matrix of a list of 4x4 steps applied in order (first step applied first)."""
    m = np.eye(4)
    for s in steps:
        m = s @ m
    return m


def apply_points(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


def apply_normals(m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Normals transform by the inverse transpose; the result is renormalized."""
    out = n @ np.linalg.inv(m[:3, :3])
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-300)


def similarity_scale(m: np.ndarray, tol: float = 1e-6) -> float | None:
    """The uniform scale of `m` if its linear part is a rotation times a uniform scale, else None."""
    lin = m[:3, :3]
    g = lin.T @ lin
    s2 = np.trace(g) / 3.0
    if s2 <= 0 or not np.allclose(g, s2 * np.eye(3), rtol=tol, atol=tol * s2):
        return None
    return float(np.sqrt(s2))


def step_matrix(step: dict) -> np.ndarray:
    """The 4x4 matrix of one validated transform step (`scene.description.transform_list`)."""
    (kind, value), = step.items()
    if kind == "translate":
        return translate(value)
    if kind == "scale":
        return scale(value)
    if kind == "rotate":
        return rotate(value["axis"], value["degrees"])
    m = np.eye(4)
    m[:3, :] = np.asarray(value, np.float64)
    return m


def local_matrix(steps) -> np.ndarray:
    """The matrix of a list of validated transform steps, applied in order."""
    return compose([step_matrix(s) for s in steps])


def face_normals(tri: np.ndarray) -> np.ndarray:
    """Unit normals (T, 3) of triangles (T, 3, 3) by their winding; 0 for degenerate ones."""
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(fn, axis=1, keepdims=True)
    return np.where(length > 0, fn / np.where(length > 0, length, 1), 0.0)
