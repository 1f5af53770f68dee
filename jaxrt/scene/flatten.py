"""Flatten the transformation hierarchy: a `Scene` -> world-space numpy arrays (host side)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrt.errors import SceneError
from jaxrt.geometry import transform as tf
from jaxrt.io.mesh import load_mesh, vertex_normals
from jaxrt.scene.description import Group, MeshInstance, Quad, Scene, Sphere


@dataclass(frozen=True)
class FlatScene:
    triangles: np.ndarray  # (T, 3, 3) world-space vertices
    triangle_normals: np.ndarray  # (T, 3, 3) shading normals at the corners (unit)
    triangle_material: np.ndarray  # (T,) int32
    spheres: np.ndarray  # (S, 4) center, radius
    sphere_material: np.ndarray  # (S,) int32
    material_names: tuple
    hierarchy: list  # the scene tree: a shape is an array of global primitive ids, a group a list


def step_matrix(step: dict) -> np.ndarray:
    (kind, value), = step.items()
    if kind == "translate":
        return tf.translate(value)
    if kind == "scale":
        return tf.scale(value)
    if kind == "rotate":
        return tf.rotate(value["axis"], value["degrees"])
    m = np.eye(4)
    m[:3, :] = np.asarray(value, np.float64)
    return m


def local_matrix(steps) -> np.ndarray:
    return tf.compose([step_matrix(s) for s in steps])


def flatten(scene: Scene) -> FlatScene:
    names = tuple(scene.materials)
    index = {n: i for i, n in enumerate(names)}
    tris, tri_n, tri_m, sph, sph_m = [], [], [], [], []
    cache = {}

    def mesh_data(name, where):
        if name not in cache:
            asset = scene.meshes[name]
            if asset.file is not None:
                v, f = load_mesh(asset.file, f"{scene.source}: meshes.{name}.file")
            else:
                v, f = np.asarray(asset.vertices, np.float64), np.asarray(asset.faces, np.int64)
            cache[name] = (v, f, vertex_normals(v, f) if asset.smooth else None)
        return cache[name]

    n_tris = [0]

    def add_triangles(v, f, vn, m, mat):
        start = n_tris[0]
        n_tris[0] += len(f)
        wv = tf.apply_points(m, v)
        t = wv[f]
        if vn is None:
            fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            length = np.linalg.norm(fn, axis=1, keepdims=True)
            fn = np.where(length > 0, fn / np.where(length > 0, length, 1), 0.0)
            n = np.repeat(fn[:, None, :], 3, axis=1)
        else:
            n = tf.apply_normals(m, vn)[f]  # inverse transpose: right under mirroring and shear too
        tris.append(t)
        tri_n.append(n)
        tri_m.append(np.full(len(f), index[mat], np.int32))
        return ("tri", start, start + len(f))

    def walk(shapes, path, m_parent, inherited):
        nodes = []
        for i, s in enumerate(shapes):
            p = f"{path}[{i}]"
            m = m_parent @ local_matrix(s.transform)
            mat = s.material if s.material is not None else inherited
            if isinstance(s, Group):
                nodes.append(walk(s.children, f"{p}.children", m, mat))
            elif isinstance(s, Sphere):
                k = tf.similarity_scale(m)
                if k is None:
                    raise SceneError(f"{scene.source}: {p}.transform",
                                     "a sphere (with its enclosing groups) may only be rotated, translated and scaled "
                                     "uniformly; use a mesh for an ellipsoid")
                c = tf.apply_points(m, np.asarray(s.center, np.float64)[None])[0]
                nodes.append(("sphere", len(sph)))
                sph.append(np.r_[c, s.radius * k])
                sph_m.append(index[mat])
            elif isinstance(s, Quad):
                c, u, w = (np.asarray(x, np.float64) for x in (s.corner, s.edge_u, s.edge_v))
                v = np.stack([c, c + u, c + u + w, c + w])
                nodes.append(add_triangles(v, np.array([[0, 1, 2], [0, 2, 3]]), None, m, mat))
            elif isinstance(s, MeshInstance):
                v, f, vn = mesh_data(s.mesh, f"{scene.source}: {p}.mesh")
                nodes.append(add_triangles(v, f, vn, m, mat))
            else:  # pragma: no cover - the description only makes the four types
                raise SceneError(f"{scene.source}: {p}", f"unknown shape {type(s).__name__}")
        return nodes

    tree = walk(scene.shapes, "shapes", np.eye(4), None)

    def ids(node):  # global primitive ids: triangles first, then spheres
        if isinstance(node, list):
            return [ids(c) for c in node]
        if node[0] == "tri":
            return np.arange(node[1], node[2])
        return np.array([n_tris[0] + node[1]])

    cat = lambda xs, shape, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt)
    flat = FlatScene(
        triangles=cat(tris, (0, 3, 3), np.float64),
        triangle_normals=cat(tri_n, (0, 3, 3), np.float64),
        triangle_material=cat(tri_m, (0,), np.int32),
        spheres=np.asarray(sph, np.float64).reshape(-1, 4),
        sphere_material=np.asarray(sph_m, np.int32),
        material_names=names,
        hierarchy=ids(tree),
    )
    for name, arr in (("triangle vertices", flat.triangles), ("spheres", flat.spheres)):
        if not np.isfinite(arr).all() or np.abs(arr).max(initial=0) > 1e30:
            raise SceneError(scene.source, f"{name} are not finite in float32 after applying the transforms")
    return flat
