"""A persistent work queue for batched traversal on XLA:CPU.

`vmap` of a per-ray `while_loop` runs every lane until the slowest ray of the batch is done
(measured here: mean 25 trips, max 257). Instead a fixed number of lanes step through their rays;
every `refill_every` trips, lanes whose ray is done write its result and take the next ray from
the queue, and the loop condition is checked only then (design.md: 1.8-2.3x from load balance,
~10% from checking less often).

A traversal plugs in as four per-lane functions (batched by `vmap` here):
``init(ray_index) -> state``, ``step(state) -> state`` (must leave a finished state unchanged),
``finished(state) -> bool`` and ``emit(state) -> result pytree``. Each ray's result depends only
on its own inputs, so it is the same bit for bit whatever the lane count or the order of rays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def run_queue(init, step, finished, emit, n_rays: int, *, lanes: int = 1024, refill_every: int = 8, unroll: int = 1):
    """Run all `n_rays` through the traversal; returns the stacked results of `emit`."""
    if n_rays < 1:
        raise ValueError("run_queue needs at least one ray (callers handle empty batches)")
    n_lanes = min(lanes, n_rays)
    v_init, v_step, v_finished, v_emit = (jax.vmap(f) for f in (init, step, finished, emit))
    ray = jnp.arange(n_lanes, dtype=jnp.int32)
    state = v_init(ray)
    shapes = jax.eval_shape(v_emit, state)
    outputs = jax.tree.map(lambda s: jnp.zeros((n_rays, *s.shape[1:]), s.dtype), shapes)

    def body(carry):
        state, ray, next_ray, outputs, _ = carry
        state = jax.lax.fori_loop(0, refill_every, lambda _, s: v_step(s), state, unroll=unroll)
        done = v_finished(state) & (ray < n_rays)
        slot = jnp.where(done, ray, n_rays)  # out of range: dropped
        outputs = jax.tree.map(lambda out, v: out.at[slot].set(v, mode="drop"), outputs, v_emit(state))
        new_ray = next_ray + jnp.cumsum(done.astype(jnp.int32)) - 1
        take = done & (new_ray < n_rays)
        fresh = v_init(jnp.minimum(new_ray, n_rays - 1))
        state = jax.tree.map(lambda f, s: jnp.where(take.reshape(-1, *[1] * (s.ndim - 1)), f, s), fresh, state)
        ray = jnp.where(done, jnp.where(take, new_ray, n_rays), ray)
        next_ray = next_ray + jnp.sum(done.astype(jnp.int32))
        return state, ray, next_ray, outputs, jnp.any(ray < n_rays)

    carry = (state, ray, jnp.int32(n_lanes), outputs, jnp.asarray(True))
    return jax.lax.while_loop(lambda c: c[4], body, carry)[3]
