"""Instancing as a two-level structure: a mesh placed N times is stored once.

The top level is a BVH over the instances' world boxes (one instance per leaf); below it each
distinct mesh has one BVH over its triangles in object space. A ray that enters an instance's
leaf is carried into object space by the inverse of the instance's transform (the direction is
not renormalized, so a distance t along it is the same t in world space) and continues through
that mesh's BVH; when the mesh's nodes are done it returns to the top level where it left it.
Both levels live in one table of stackless octant layouts (`jaxrt.accel.bvh`): the top level's
nodes first, then each mesh's, with skip links offset to their place, so one loop trip visits
one node of either level. Everything that is not a shared instance (quads, spheres, meshes
placed with `instancing = "flatten"`, the area lights' emitters) is searched by the scene's own
structure (`rest`) first; the instances' search then only looks for closer hits.

Ids: the rest's primitives keep theirs (triangles, then spheres); the triangles of instance i
follow, from ``first_instance_id + instance_first[i]`` in the mesh's order. A hit is evaluated
(`instance_surface`) from the mesh's object-space triangle and the instance's transform at the
ray's time, so derivatives reach rays, lights and materials as for flattened triangles.

Moving instances (a `transform_end`): their vertices move linearly between the two world poses,
as flattened ones do, i.e. the transform at time tau is the interpolation of the two matrices,
and the ray is carried by its inverse (computed per ray; static scenes use the host's float64
inverse).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.accel.bvh_build import LEAF_COUNT_BITS, build_bvh, octant_layout
from jaxrt.accel.primitives import (AbstractAccel, Counters, Hit, RayConstants, _batch_args, keep_closer,
                                    pack_primitives, padded, padded_length)
from jaxrt.accel.queue import AbstractQueuedAccel
from jaxrt.geometry.bounds import round_outward
from jaxrt.geometry.slab import safe_inverse, slab_entry
from jaxrt.shapes import PrimitiveKinds
from jaxrt.shapes.triangle import WatertightRay, triangle_surface, watertight_ray

_bits = lambda x: jax.lax.bitcast_convert_type(x, jnp.int32)
_as_float = lambda a: np.asarray(a, np.int32).view(np.float32)
MESH_LEAF_SIZE = 2  # as the BVH's default (`jaxrt.accel.bvh.build_bvh_accel`)
# Top-level boxes are widened by this fraction of their coordinates' magnitude: the world ray is
# tested against them, the object-space ray against the triangles, and the two are rounded apart.
BOX_MARGIN = 1e-6


class InstanceKinds(eqx.Module):
    """The kinds behind a two-level structure's ids: the rest's (`PrimitiveKinds`), then the instances'
    triangles from `first_instance_id` on. Only the integrator's re-evaluation (`surfaces`) uses it;
    each search tests its own table with its own kinds."""

    rest: PrimitiveKinds
    first_instance_id: jax.Array  # int32 scalar

    @property
    def present(self) -> tuple:
        return (*self.rest.present, "instance")

    def surfaces(self, scene, o, d, prim, t_search, time):
        mine = prim >= self.first_instance_id
        inst = instance_surface(scene, o, d, prim - self.first_instance_id, time)
        if not self.rest.present:
            return inst
        rest = self.rest.surfaces(scene, o, d, prim, t_search, time)
        return tuple(jnp.where(mine, b, a) for a, b in zip(rest, inst))


class _Lane(NamedTuple):
    """One ray's state: the world ray, the ray of the level it is in (object space inside an
    instance), where it is in the node table, and the best hit so far."""

    world: tuple  # (origin, direction, 1 / direction, octant base) of the world ray
    o: tuple  # the current level's ray (object space inside an instance): origin, direction, 1 / direction
    d: tuple
    inv: tuple
    wt: WatertightRay
    base: jax.Array  # first row of the current ray's octant layout
    node: jax.Array  # next node to visit
    end: jax.Array  # the current level's end: n_top at the top, the mesh's last node + 1 inside one
    resume: jax.Array  # the top-level node to return to after the instance
    instance: jax.Array  # -1 at the top level
    time: jax.Array
    t: jax.Array
    prim: jax.Array
    steps: jax.Array
    tests: jax.Array


class TwoLevel(AbstractQueuedAccel, strict=True):
    rest: AbstractAccel | None  # the scene's structure over everything else (None: nothing else)
    nodes: jax.Array  # (8 * stride, 8) octant layouts: the top level's nodes, then each mesh's
    n_top: jax.Array  # int32: top-level nodes
    mesh_root: jax.Array  # (M,) each mesh's first node
    mesh_end: jax.Array  # (M,) one past its last
    rows: jax.Array  # (padded, 10) object-space triangle rows in leaf order; last column: index in the mesh
    instance_mesh: jax.Array  # (I,)
    instance_first: jax.Array  # (I,) first id of each instance's triangles, from first_instance_id
    instance_material: jax.Array  # (I,)
    world_from_object: jax.Array  # (I, 2, 3, 4) the transform at time 0 and 1
    normal_matrix: jax.Array  # (I, 2, 3, 3) inverse transposes at time 0 and 1 (shading normals; static
    # scenes carry rays into object space by the transpose of the first, the host's float64 inverse)
    mesh_first: jax.Array  # (M,) each mesh's first row in the mesh tables
    mesh_triangles: jax.Array  # (T, 9) object-space vertices, meshes one after another, in their order
    mesh_normals: jax.Array  # (T, 9) object-space corner normals (unit)
    mesh_uv: jax.Array  # (T, 6)
    kinds: InstanceKinds
    n_primitives: jax.Array
    moving: bool = eqx.field(static=True, default=False)
    lanes: int = eqx.field(static=True, default=1024)  # the work queue's, as the BVH's
    refill_every: int = eqx.field(static=True, default=4)

    # ---------------------------------------------------------------- the instances' search

    def _object_ray(self, instance, o, d, time):
        """The ray (o, d) (tuples of scalars) in instance `instance`'s object space at `time`, and
        whether it is defined (a moving instance's interpolated transform can be singular at some
        time: then nothing is hit). Written out per component: batched 3x3 products as dot_general
        were measured several times slower on XLA:CPU than the sums."""
        if self.moving:
            m = self.world_from_object[instance]
            m = m[0] + time * (m[1] - m[0])
            c0, c1, c2 = m[:, 0], m[:, 1], m[:, 2]
            rows = (jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1))  # the adjugate's rows
            det = jnp.sum(c0 * rows[0])
            ok = det != 0
            inv = [r / jnp.where(ok, det, 1.0) for r in rows]
        else:  # the inverse's rows are the columns of its transpose, the normal matrix
            m, ok = self.world_from_object[instance, 0], jnp.asarray(True)
            nm = self.normal_matrix[instance, 0]
            inv = [nm[:, 0], nm[:, 1], nm[:, 2]]
        rel = [o[j] - m[j, 3] for j in range(3)]
        oo = tuple(inv[k][0] * rel[0] + inv[k][1] * rel[1] + inv[k][2] * rel[2] for k in range(3))
        dd = tuple(inv[k][0] * d[0] + inv[k][1] * d[1] + inv[k][2] * d[2] for k in range(3))
        dd = (jnp.where(ok, dd[0], 1.0), jnp.where(ok, dd[1], 0.0), jnp.where(ok, dd[2], 0.0))
        return oo, dd, ok

    def _init(self, o, d, t_max, time) -> _Lane:
        o, d = (o[0], o[1], o[2]), (d[0], d[1], d[2])
        base = _octant(d) * (self.nodes.shape[0] // 8)
        inv = _inverse(d)
        z = jnp.int32(0)
        return _Lane((o, d, inv, base), o, d, inv, watertight_ray(o, d), base, z, self.n_top, z, jnp.int32(-1),
                     jnp.asarray(time, jnp.float32), jnp.asarray(t_max, jnp.float32), jnp.int32(-1), z, z)

    def _step(self, s: _Lane, any_hit: bool) -> _Lane:
        top = s.instance < 0
        done = self._finished(s)
        row = self.nodes[s.base + jnp.minimum(s.node, self.nodes.shape[0] // 8 - 1)]
        skip, info = _bits(row[6]), _bits(row[7])
        _, enter = slab_entry(*s.o, *s.inv, row[0], row[1], row[2], row[3], row[4], row[5], s.t)
        enter = enter & ~done
        is_leaf = info >= 0
        # a mesh leaf: its triangles, in the object space of the instance the ray is in
        count = jnp.where(enter & is_leaf & ~top, info & ((1 << LEAF_COUNT_BITS) - 1), 0)
        first = info >> LEAF_COUNT_BITS
        rc = RayConstants(s.o, s.d, s.wt, s.time)
        id0 = self.instance_first[jnp.maximum(s.instance, 0)] + self.kinds.first_instance_id
        t, prim = s.t, s.prim
        triangles = PrimitiveKinds.of_counts({"triangle": 1})  # the mesh tables hold triangles only
        for k in range(MESH_LEAF_SIZE):
            r = self.rows[jnp.minimum(first + k, self.rows.shape[0] - 1)]
            t, prim = keep_closer(rc, r, id0 + _bits(r[-1]), k < count, t, (t, prim), triangles)
        node = jnp.where(done, s.node, jnp.where(enter & ~is_leaf, s.node + 1, skip))
        # a top-level leaf entered: into its instance's mesh, in object space
        into = enter & is_leaf & top
        new = jnp.where(into, first, 0)  # a top-level leaf's "first" is its instance
        oo, dd, defined = self._object_ray(new, s.world[0], s.world[1], s.time)
        into = into & defined
        mesh = self.instance_mesh[new]
        # leaving the instance's mesh: back to the top level's next node, in world space
        out = ~top & (node >= s.end)
        pick = lambda inside, world, current: jax.tree.map(
            lambda a, b, c: jnp.where(into, a, jnp.where(out, b, c)), inside, world, current)
        o, d, inv = pick((oo, dd, _inverse(dd)), s.world[:3], (s.o, s.d, s.inv))
        wt = jax.tree.map(lambda a, b: jnp.where(into | out, a, b), watertight_ray(o, d), s.wt)
        base = pick(_octant(dd) * (self.nodes.shape[0] // 8), s.world[3], s.base)
        instance = pick(new, jnp.int32(-1), s.instance)
        node = pick(self.mesh_root[mesh], s.resume, node)
        end = pick(self.mesh_end[mesh], self.n_top, s.end)
        resume = jnp.where(into, skip, s.resume)
        if any_hit:  # the first blocker ends the search
            node, instance, end = (jnp.where(prim >= 0, a, b) for a, b in
                                   ((self.n_top, node), (-1, instance), (self.n_top, end)))
        return s._replace(o=o, d=d, inv=inv, wt=wt, base=base, node=node, end=end, resume=resume,
                          instance=instance, t=t, prim=prim, steps=s.steps + (~done).astype(jnp.int32),
                          tests=s.tests + count)

    def _finished(self, s: _Lane):
        return (s.instance < 0) & (s.node >= self.n_top)

    @staticmethod
    def _counters(s: _Lane) -> Counters:
        return Counters(s.steps, s.steps, s.tests)  # one box test per trip

    # ---------------------------------------------------------------- the interface: the rest, then the instances

    def _rest(self, o, d, t_max, time, batched: bool):
        """The rest's closest hit and counters (a miss and no work when there is no rest)."""
        if self.rest is None:
            shape = jnp.shape(t_max)
            zero = jnp.zeros(shape, jnp.int32)
            return Hit(jnp.full(shape, jnp.inf, jnp.float32), zero - 1), Counters(zero, zero, zero)
        search = self.rest.closest_hit_batch_counted if batched else self.rest.closest_hit_counted
        return search(o, d, t_max, time)

    @staticmethod
    def _closer(hit: Hit, c: Counters, s):
        """The rest's hit unless the instances' search (result `s`: Hit, Counters) found a closer one."""
        (h, ci) = s
        closer = h.prim >= 0
        return (Hit(jnp.where(closer, h.t, hit.t), jnp.where(closer, h.prim, hit.prim)),
                Counters(c.steps + ci.steps, c.box_tests + ci.box_tests, c.prim_tests + ci.prim_tests))

    def _blocked_by_rest(self, o, d, t_max, time, batched: bool):
        if self.rest is None:
            return jnp.zeros(jnp.shape(t_max), bool)
        return (self.rest.any_hit_batch if batched else self.rest.any_hit)(o, d, t_max, time)

    def closest_hit_counted(self, o, d, t_max, time=0.0):
        t_max = jnp.asarray(t_max, jnp.float32)
        hit, c = self._rest(o, d, t_max, time, batched=False)
        s = self._search(o, d, jnp.where(hit.prim >= 0, hit.t, t_max), time, any_hit=False)
        return self._closer(hit, c, (self._hit(s), self._counters(s)))

    def any_hit(self, o, d, t_max, time=0.0):
        t_max = jnp.asarray(t_max, jnp.float32)
        blocked = self._blocked_by_rest(o, d, t_max, time, batched=False)
        # a ray the rest already blocks ends at the root (t_max < 0 enters no box)
        return blocked | (self._search(o, d, jnp.where(blocked, -1.0, t_max), time, any_hit=True).prim >= 0)

    def closest_hit_batch_counted(self, o, d, t_max, time=0.0):
        o, d, t_max, time = _batch_args(o, d, t_max, time)
        hit, c = self._rest(o, d, t_max, time, batched=True)
        limit = jnp.where(hit.prim >= 0, hit.t, t_max)
        return self._closer(hit, c, self._batch(o, d, limit, time, False, lambda s: (self._hit(s), self._counters(s))))

    def closest_hit_batch(self, o, d, t_max, time=0.0):
        return self.closest_hit_batch_counted(o, d, t_max, time)[0]

    def any_hit_batch(self, o, d, t_max, time=0.0):
        o, d, t_max, time = _batch_args(o, d, t_max, time)
        blocked = self._blocked_by_rest(o, d, t_max, time, batched=True)
        return blocked | self._batch(o, d, jnp.where(blocked, -1.0, t_max), time, True, lambda s: s.prim >= 0)

    def any_hit_batch_counted(self, o, d, t_max, time=0.0):
        raise NotImplementedError("the two-level structure does not count any-hit work")


def _octant(d):
    neg = [(x < 0).astype(jnp.int32) for x in d]
    return neg[0] | (neg[1] << 1) | (neg[2] << 2)


def _inverse(d: tuple) -> tuple:
    return tuple(safe_inverse(x) for x in d)


def instance_surface(scene, o, d, local_id, time):
    """The instanced triangle `local_id` (counted from the first instance's first triangle) where
    the ray meets it at `time`: (point, geometric normal, shading normal, material, extent, uv), as
    `jaxrt.shapes.triangle.surface` gives for a flattened one."""
    acc: TwoLevel = scene.accel
    n = acc.instance_first.shape[0]
    i = jnp.clip(jnp.searchsorted(acc.instance_first, local_id, side="right") - 1, 0, n - 1)
    mesh = acc.instance_mesh[i]
    k = jnp.clip(acc.mesh_first[mesh] + local_id - acc.instance_first[i], 0, acc.mesh_triangles.shape[0] - 1)
    m, nm = acc.world_from_object[i], acc.normal_matrix[i]
    v_obj, n_obj = acc.mesh_triangles[k].reshape(3, 3), acc.mesh_normals[k].reshape(3, 3)
    world = lambda mat: v_obj @ mat[:, :3].T + mat[None, :, 3]
    normals = lambda mat: _unit_rows(n_obj @ mat.T)
    if acc.moving:  # the vertices' and normals' world poses at both ends, interpolated (as flattened)
        v = world(m[0]) + time * (world(m[1]) - world(m[0]))
        vn = normals(nm[0]) + time * (normals(nm[1]) - normals(nm[0]))
    else:
        v, vn = world(m[0]), normals(nm[0])
    uv_corners = acc.mesh_uv[k] if scene.features.texture_kinds else None
    p, n_g, n_s, extent, uv = triangle_surface(o, d, v, vn, uv_corners)
    return p, n_g, n_s, acc.instance_material[i], extent, uv


def _unit_rows(a):
    return a / jnp.maximum(jnp.linalg.norm(a, axis=-1, keepdims=True), 1e-30)


# ------------------------------------------------------------------------------------ host build


class Mesh(NamedTuple):
    """One distinct mesh in object space: triangles (T, 3, 3), corner normals (T, 3, 3) and uvs (T, 3, 2)."""

    triangles: np.ndarray
    normals: np.ndarray
    uv: np.ndarray


class Instance(NamedTuple):
    """One placement: the mesh's index, its 4x4 transforms at time 0 and 1 (float64), its material."""

    mesh: int
    start: np.ndarray
    end: np.ndarray
    material: int


def build_two_level(rest: AbstractAccel | None, rest_kinds: PrimitiveKinds, rest_count: int, meshes: list,
                    instances: list) -> TwoLevel:
    """Host build: one BVH per mesh (object space), the top level over the instances' world boxes
    (both poses), and the tables the surface evaluation reads."""
    mesh_sizes = np.array([len(m.triangles) for m in meshes], np.int64)
    inst_sizes = mesh_sizes[[i.mesh for i in instances]]
    total = rest_count + int(inst_sizes.sum())
    if total >= 2**31:
        raise ValueError(f"the scene has {total:,} primitives with its instances; ids are int32 (at most 2^31 - 1)")
    # each mesh's tree, its octant layout placed after the top level's and the meshes' before it
    trees, obj_lo, obj_hi = [], [], []
    for m in meshes:
        prims = pack_primitives(m.triangles, np.zeros((0, 4)))
        trees.append((build_bvh(prims.lo, prims.hi, max_leaf_size=MESH_LEAF_SIZE), prims))
        obj_lo.append(prims.lo.min(axis=0))
        obj_hi.append(prims.hi.max(axis=0))
    lo, hi = [], []
    for inst in instances:
        corners = np.array(np.meshgrid(*zip(obj_lo[inst.mesh], obj_hi[inst.mesh]), indexing="ij")).reshape(3, -1).T
        world = np.concatenate([corners @ mat[:3, :3].T + mat[:3, 3] for mat in (inst.start, inst.end)])
        margin = BOX_MARGIN * np.abs(world).max() + 1e-30
        lo.append(world.min(axis=0) - margin)
        hi.append(world.max(axis=0) + margin)
    top = build_bvh(*round_outward(np.array(lo), np.array(hi)), max_leaf_size=1)
    n_top = top.n_nodes
    layouts = [_leaves_to_instances(octant_layout(top).reshape(8, n_top, 8), top.order)]
    roots, ends, rows = [], [], []
    node_at, row_at = n_top, 0
    for tree, prims in trees:
        layouts.append(_shifted(octant_layout(tree).reshape(8, tree.n_nodes, 8), node_at, row_at))
        roots.append(node_at)
        node_at += tree.n_nodes
        ends.append(node_at)
        leaf_rows = np.zeros((prims.count, 10), np.float32)
        leaf_rows[:, :9] = prims.rows[tree.order]
        leaf_rows[:, 9] = _as_float(tree.order)
        rows.append(leaf_rows)
        row_at += prims.count
    stride = padded_length(node_at)
    nodes = np.zeros((8, stride, 8), np.float32)
    nodes[:, :node_at] = np.concatenate(layouts, axis=1)
    rows = padded(np.concatenate(rows), 0.0)
    starts = np.stack([i.start for i in instances])
    ends_m = np.stack([i.end for i in instances])
    moving = bool(np.any(starts != ends_m))
    both = np.stack([starts, ends_m], axis=1)  # (I, 2, 4, 4)
    linear = both[:, :, :3, :3]
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))
    i32 = lambda a: jnp.asarray(np.asarray(a, np.int32))
    return TwoLevel(
        rest=rest, nodes=f32(nodes.reshape(-1, 8)), n_top=jnp.int32(n_top), mesh_root=i32(roots), mesh_end=i32(ends),
        rows=f32(rows), instance_mesh=i32([i.mesh for i in instances]),
        instance_first=i32(np.r_[0, np.cumsum(inst_sizes)[:-1]]), instance_material=i32([i.material for i in instances]),
        world_from_object=f32(both[:, :, :3, :]), normal_matrix=f32(np.swapaxes(np.linalg.inv(linear), -1, -2)),
        mesh_first=i32(np.r_[0, np.cumsum(mesh_sizes)[:-1]]),
        mesh_triangles=f32(np.concatenate([m.triangles for m in meshes]).reshape(-1, 9)),
        mesh_normals=f32(np.concatenate([m.normals for m in meshes]).reshape(-1, 9)),
        mesh_uv=f32(np.concatenate([m.uv for m in meshes]).reshape(-1, 6)),
        kinds=InstanceKinds(rest_kinds, jnp.int32(rest_count)), n_primitives=jnp.int32(total), moving=moving)


def _leaves_to_instances(layout: np.ndarray, order: np.ndarray) -> np.ndarray:
    """A top-level layout whose leaves name their instance (leaf position -> `order`) in place of
    the position of their first primitive."""
    info = layout[..., 7].view(np.int32)
    leaf = info >= 0
    info = np.where(leaf, (order[np.maximum(info, 0) >> LEAF_COUNT_BITS].astype(np.int64) << LEAF_COUNT_BITS)
                    | (info & ((1 << LEAF_COUNT_BITS) - 1)), info)
    out = layout.copy()
    out[..., 7] = info.astype(np.int32).view(np.float32)
    return out


def _shifted(layout: np.ndarray, node_offset: int, row_offset: int) -> np.ndarray:
    """A mesh's layout placed at node `node_offset` of the table, its leaves' rows at `row_offset`."""
    out = layout.copy()
    skip = layout[..., 6].view(np.int32).astype(np.int64) + node_offset
    info = layout[..., 7].view(np.int32).astype(np.int64)
    info = np.where(info >= 0, info + (row_offset << LEAF_COUNT_BITS), info)
    out[..., 6] = skip.astype(np.int32).view(np.float32)
    out[..., 7] = info.astype(np.int32).view(np.float32)
    return out
