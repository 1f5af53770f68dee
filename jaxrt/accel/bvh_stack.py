"""Stack-based BVH traversal (the first formulation; kept as a reference and for the formulation
study): near-child-first, fixed-size stack, one `lax.while_loop` per ray (vmapped by callers).

Each loop trip handles either an inner node (both child boxes come in one gathered row) or a
leaf (its at most `max_leaf_size` primitives are unrolled and masked). The traversal never
returns early from closest-hit: a far child is culled only by the box test against the current
best t, so a closer hit in it is always found.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.accel.bvh_build import make_tree, two_child_layout
from jaxrt.accel.primitives import AbstractAccel, Counters, Hit, PrimitiveRows, keep_closer, ray_constants
from jaxrt.geometry.slab import safe_inverse, slab_entry

_DONE = np.int32(np.iinfo(np.int32).min)


class StackBVH(AbstractAccel, strict=True):
    node_boxes: jax.Array  # (n_inner, 12)
    node_children: jax.Array  # (n_inner, 2)
    leaves: jax.Array  # (n_leaves, 2)
    rows: jax.Array  # (n_prims (>= 1), 9 or 18) primitive rows in leaf order
    ids: jax.Array  # (n_prims (>= 1),) global primitive id of each row
    n_triangles: int = eqx.field(static=True)
    n_primitives: int = eqx.field(static=True)
    stack_size: int = eqx.field(static=True)
    max_leaf_size: int = eqx.field(static=True)

    def _search(self, o, d, t_max, time, any_hit: bool):
        rc = ray_constants(o, d, time)
        inv = safe_inverse(d)
        n_rows = self.rows.shape[0]

        def cond(s):
            go = s["cur"] != _DONE
            if any_hit:
                go = go & (s["prim"] < 0)
            return go

        def body(s):
            cur, sp, stack, t = s["cur"], s["sp"], s["stack"], s["t"]
            is_leaf = cur < 0
            # inner node: test both children against the current best distance
            b = self.node_boxes[jnp.maximum(cur, 0)]
            ch = self.node_children[jnp.maximum(cur, 0)]
            l_near, l_hit = slab_entry(o[0], o[1], o[2], inv[0], inv[1], inv[2], *[b[k] for k in range(6)], t)
            r_near, r_hit = slab_entry(o[0], o[1], o[2], inv[0], inv[1], inv[2], *[b[k] for k in range(6, 12)], t)
            l_hit = l_hit & ~is_leaf
            r_hit = r_hit & ~is_leaf
            # leaf: unrolled, masked primitive tests
            leaf = self.leaves[jnp.maximum(~cur, 0)]
            prim, b1, b2 = s["prim"], s["b1"], s["b2"]
            for k in range(self.max_leaf_size):
                valid = is_leaf & (k < leaf[1])
                r = jnp.minimum(leaf[0] + k, n_rows - 1)
                t, prim, b1, b2 = keep_closer(rc, self.rows[r], self.ids[r], valid, t, (t, prim, b1, b2), self.n_triangles,
                                              self.has_triangles, self.has_spheres)
            # next node: the nearer child; the farther one is pushed when both are entered
            both = l_hit & r_hit
            left_first = l_near <= r_near
            near = jnp.where(both, jnp.where(left_first, ch[0], ch[1]), jnp.where(l_hit, ch[0], ch[1]))
            far = jnp.where(left_first, ch[1], ch[0])
            stack = jnp.where(both, stack.at[sp].set(far), stack)
            sp_pushed = sp + both.astype(jnp.int32)
            descend = l_hit | r_hit
            top = stack[jnp.maximum(sp_pushed - 1, 0)]
            popped = jnp.where(sp_pushed > 0, top, _DONE)
            cur = jnp.where(descend, near, popped)
            sp = jnp.where(descend, sp_pushed, jnp.maximum(sp_pushed - 1, 0))
            return dict(
                cur=cur, sp=sp, stack=stack, t=t, prim=prim, b1=b1, b2=b2,
                steps=s["steps"] + 1,
                boxes=s["boxes"] + 2 * (~is_leaf).astype(jnp.int32),
                tests=s["tests"] + jnp.where(is_leaf, leaf[1], 0),
            )

        init = dict(
            cur=jnp.int32(0),
            sp=jnp.int32(0),
            stack=jnp.zeros(self.stack_size, jnp.int32),
            t=jnp.asarray(t_max, jnp.float32),
            prim=jnp.int32(-1),
            b1=jnp.float32(0),
            b2=jnp.float32(0),
            steps=jnp.int32(0),
            boxes=jnp.int32(0),
            tests=jnp.int32(0),
        )
        s = jax.lax.while_loop(cond, body, init)
        t = jnp.where(s["prim"] >= 0, s["t"], jnp.inf)
        return Hit(t, s["prim"], s["b1"], s["b2"]), Counters(s["steps"], s["boxes"], s["tests"])

    def closest_hit_counted(self, o, d, t_max, time=0.0):
        return self._search(o, d, t_max, time, any_hit=False)

    def any_hit(self, o, d, t_max, time=0.0):
        return self._search(o, d, t_max, time, any_hit=True)[0].prim >= 0


def build_stack_bvh(prims: PrimitiveRows, *, max_leaf_size: int = 4, method: str = "sah") -> StackBVH:
    """Host build of the two-child layout over the packed primitives."""
    tree = make_tree(prims.lo, prims.hi, method=method, max_leaf_size=max_leaf_size, hierarchy=prims.hierarchy)
    boxes, children, leaves = two_child_layout(tree)
    rows = prims.rows[tree.order] if prims.count else np.zeros((1, prims.rows.shape[1]), np.float32)
    ids = tree.order if prims.count else np.full(1, -1, np.int32)
    return StackBVH(
        node_boxes=jnp.asarray(boxes),
        node_children=jnp.asarray(children),
        leaves=jnp.asarray(leaves),
        rows=jnp.asarray(rows),
        ids=jnp.asarray(ids),
        n_triangles=prims.n_triangles,
        n_primitives=prims.count,
        stack_size=tree.depth + 1,
        max_leaf_size=tree.max_leaf_size,
    )
