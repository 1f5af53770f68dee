"""Flatten the transformation hierarchy: a `Scene` -> world-space numpy arrays (host side).

Motion: every shape has a pose at time 0 (`transform`, composed with its groups') and at time 1
(`transform_end`, default the same). Vertices and sphere centers move linearly between the two
world-space poses (as in Embree's linear motion blur), so the union of the two bounding boxes
bounds the primitive over the whole interval. Area lights become emissive geometry (one
material per light) so that rays see them; they do not move."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrt.errors import SceneError
from jaxrt.geometry.transform import local_matrix
from jaxrt.io.mesh import face_normals, load_mesh, load_mesh_uvs, vertex_normals
from jaxrt.scene.description import Group, Material, MeshInstance, Quad, Scene, area_lights
from jaxrt.accel.instances import Instance, Mesh
from jaxrt.shading.lights import AREA_LIGHTS
from jaxrt.shapes import SHAPES, first_ids, triangle
from jaxrt.shapes.base import ShapeSet



@dataclass(frozen=True)
class FlatScene:
    shapes: dict  # {kind name: `jaxrt.shapes.base.ShapeSet`}, every kind of `SHAPES` (empty where absent)
    materials: tuple  # Material objects by id: the scene's, then one emitter per area light
    hierarchy: list  # the scene tree: a shape is an array of global primitive ids, a group a list
    # shared instances (`instancing`): the distinct meshes in object space and their placements
    # (`jaxrt.accel.instances.Mesh` / `Instance`); their triangles are in none of the sets above
    instance_meshes: tuple = ()
    instances: tuple = ()

    @property
    def moving(self) -> bool:
        return any(s.moving for s in self.shapes.values()) or any(np.any(i.start != i.end) for i in self.instances)

    @property
    def instanced_triangles(self) -> int:
        """Triangles of the shared instances, as many as flattening them would make."""
        return sum(len(self.instance_meshes[i.mesh].triangles) for i in self.instances)

    def geometry(self, kind: str) -> np.ndarray:
        """The world-space geometry (at time 0) of the primitives of `kind`: what its `pack` takes
        ("triangle": (T, 3, 3) vertices, "sphere": (S, 4), "disk": (D, 3, 3) center, u, v)."""
        return self.shapes[kind].geometry


# instancing "auto" shares a scene's mesh placements when flattening them would make more than
# this many triangles (and at least twice the distinct meshes' own). Measured side by side
# (experiments/instancing.py, herds of spot, 128x96 at 4 spp): shared, a sample cost 1.53x the
# flattened one at 59k placed triangles, 1.11x at 234k and 0.61x at 937k, where the flattened BVH
# (740 MB) no longer fits in cache; the shared build took 0.5 s against 11.7 and 45.9 s.
SHARE_ABOVE = 250_000

# Host memory of flattening and building per world-space triangle: float64 vertices, normals and
# uvs at both shutter ends, their concatenation, the packed rows and the structure's build.
# Measured 2026-12-20 as the growth of peak RSS from 20 to 60 instances of spot.obj (5,856
# triangles each; `jaxrt render`, auto: the BVH): 3.37 KB per triangle. Instances are copied when
# flattened, so 30 instances of a 269k-triangle mesh need about 28 GB (it used to end in a
# MemoryError after 140 s); shared (`instancing`), a mesh is stored once however often it is placed.
HOST_BYTES_PER_TRIANGLE = 3500


def check_build_memory(n_triangles: int, where: str, available: int | None = None) -> None:
    """Refuse, before anything is flattened, a scene whose triangles would not fit in memory."""
    from jaxrt.driver import gb, memory_shortfall

    need = n_triangles * HOST_BYTES_PER_TRIANGLE
    available = memory_shortfall(need, available)
    if available is not None:
        raise SceneError(where, f"the scene flattens to {n_triangles:,} triangles, about {gb(need)} of host "
                         f"memory to build ({HOST_BYTES_PER_TRIANGLE} B per triangle); {gb(available)} is "
                         "available (use fewer or smaller meshes; a mesh placed many times is stored once with "
                         "instancing = \"share\")")


def flatten(scene: Scene, instancing: str = "flatten") -> FlatScene:
    """`instancing`: "flatten" copies every mesh placement into world space; "share" keeps each
    distinct mesh once, in object space, with its placements (`FlatScene.instances`, traced by
    `jaxrt.accel.instances`); "auto" shares when flattening would make more than `SHARE_ABOVE`
    triangles. A placement whose transform is singular is flattened either way (it has no inverse
    to carry rays into its object space; its triangles are degenerate)."""
    names = tuple(scene.materials)
    index = {n: i for i, n in enumerate(names)}
    materials = [scene.materials[n] for n in names]
    parts = {kind: [] for kind in SHAPES}  # each kind's ShapeSets, in id order
    counts = {kind: 0 for kind in SHAPES}
    cache = {}
    shared_meshes, shared_index, placed = [], {}, []

    def mesh_data(name, where):
        if name not in cache:
            asset = scene.meshes[name]
            if asset.file is not None:
                v, f = load_mesh(asset.file, f"{scene.source}: meshes.{name}.file")
                uv = load_mesh_uvs(asset.file, len(v))
            else:
                v, f = np.asarray(asset.vertices, np.float64), np.asarray(asset.faces, np.int64)
                uv = None if asset.uvs is None else np.asarray(asset.uvs, np.float64)
            cache[name] = (v, f, vertex_normals(v, f, asset.normals) if asset.smooth else None, uv)
        return cache[name]

    def add(kind, shape_set):
        """A tree node: the kind and the range of its new primitives' ids within the kind."""
        parts[kind].append(shape_set)
        counts[kind] += len(shape_set)
        return (kind, counts[kind] - len(shape_set), counts[kind])

    def walk(shapes, path, m_parent, m_parent_end, inherited):
        nodes = []
        for i, s in enumerate(shapes):
            p = f"{path}[{i}]"
            m = m_parent @ local_matrix(s.transform)
            m_end = m_parent_end @ local_matrix(s.transform if s.transform_end is None else s.transform_end)
            mat = s.material if s.material is not None else inherited
            if isinstance(s, Group):
                nodes.append(walk(s.children, f"{p}.children", m, m_end, mat))
            elif isinstance(s, MeshInstance):
                v, f, vn, uv = mesh_data(s.mesh, f"{scene.source}: {p}.mesh")
                if uv is None and scene.materials[mat].texture is not None:
                    raise SceneError(f"{scene.source}: {p}.mesh", f"material {mat!r} has a texture but mesh {s.mesh!r} "
                                     "has no texture coordinates (OBJ `vt`, or `uvs` inline)")
                if share and all(abs(np.linalg.det(x[:3, :3])) > 0 for x in (m, m_end)):
                    nodes.append(("instance", len(placed)))
                    placed.append(Instance(shared_mesh(s.mesh, v, f, vn, uv), m, m_end, index[mat]))
                else:
                    nodes.append(add("triangle", triangle.from_mesh(v, f, vn, uv, m, m_end, index[mat])))
            elif getattr(s, "KIND", None) in SHAPES:  # a primitive kind's own description type
                nodes.append(add(s.KIND, SHAPES[s.KIND].flatten(s, m, m_end, index[mat], f"{scene.source}: {p}")))
            else:  # pragma: no cover - the description only makes these types
                raise SceneError(f"{scene.source}: {p}", f"unknown shape {type(s).__name__}")
        return nodes

    def shared_mesh(name, v, f, vn, uv) -> int:
        if name not in shared_index:
            tri = v[f]
            if vn is None:  # flat: the face normal at every corner (object space)
                normals = np.repeat(face_normals(tri)[:, None, :], 3, axis=1)
            else:
                normals = vn[f]
            shared_index[name] = len(shared_meshes)
            shared_meshes.append(Mesh(tri, normals, np.zeros((len(f), 3, 2)) if uv is None else uv[f]))
        return shared_index[name]

    def count_triangles(shapes) -> tuple[int, dict]:
        """What `walk` will make apart from mesh placements, and the placements of each mesh
        (meshes loaded once, into the cache)."""
        others, placements = 0, {}
        for s in shapes:
            if isinstance(s, Group):
                n, inner = count_triangles(s.children)
                others += n
                for name, k in inner.items():
                    placements[name] = placements.get(name, 0) + k
            elif isinstance(s, Quad):
                others += 2
            elif isinstance(s, MeshInstance):
                placements[s.mesh] = placements.get(s.mesh, 0) + 1
        return others, placements

    others, placements = count_triangles(scene.shapes)
    sizes = {name: len(mesh_data(name, "")[1]) for name in placements}
    copies, distinct = sum(k * sizes[n] for n, k in placements.items()), sum(sizes.values())
    share = instancing == "share" or (instancing == "auto" and copies > SHARE_ABOVE and copies >= 2 * distinct)
    check_build_memory(others + (distinct if share else copies), f"{scene.source}: shapes")
    tree = walk(scene.shapes, "shapes", np.eye(4), np.eye(4), None)
    # Area lights: emissive, non-reflecting geometry, one material each (static, world space),
    # the shape each kind's `emitter` gives
    for kind, light in area_lights(scene):
        materials.append(Material(diffuse=0.0, emission=light.radiance))
        tree.append(add(*AREA_LIGHTS[kind].emitter(light, len(materials) - 1)))

    starts = dict(zip(SHAPES, first_ids(counts)))

    def ids(node):  # global primitive ids: kind after kind in SHAPES order (shared instances have none here)
        if isinstance(node, list):
            return [i for i in map(ids, node) if i is not None]
        if node[0] == "instance":
            return None
        return starts[node[0]] + np.arange(node[1], node[2])

    flat = FlatScene(
        shapes={kind: ShapeSet.concatenate(SHAPES[kind], parts[kind]) for kind in SHAPES},
        materials=tuple(materials),
        hierarchy=ids(tree),
        instance_meshes=tuple(shared_meshes),
        instances=tuple(placed),
    )
    for kind, shape_set in flat.shapes.items():
        for pose, arr in (("", shape_set.geometry), (" at transform_end", shape_set.geometry_end)):
            if not np.isfinite(arr).all() or np.abs(arr).max(initial=0) > 1e30:
                raise SceneError(scene.source, f"{kind} geometry{pose} is not finite in float32 after applying the transforms")
    return flat
