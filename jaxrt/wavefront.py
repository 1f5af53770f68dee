"""The render path built for throughput: a call's camera samples traced as one queue of rays.

`integrator.trace` follows one sample's ray tree with its own stack, and `vmap` runs every lane
of a batch until the batch's slowest tree (and, inside it, its slowest traversal) is done. Here
every ray of every sample of a call waits in one first-in-first-out queue instead:

1. the camera rays of all samples are made at once (flat array code) and fill the queue;
2. a loop takes the next `WAVE_RAYS` rays from the queue and, for all of them together: finds
   their closest hits in one batched search (`closest_hit_batch`: the work queue for the BVH and
   the trees, one vectorized scan for brute force), re-evaluates the surfaces (loop-free), makes
   every light sample's shadow ray and traces them in one batched any-hit search, adds what each
   ray carries to its sample, and appends the children that are deep and bright enough to the
   queue's end (compacted, so finished rays cost nothing later).

A ray's arithmetic depends only on its own inputs (its sample's seed and its node of the ray
tree, the same sampler dimensions as `integrator.trace`), and the queue keeps every sample's rays
in the order of its own tree (breadth first, children in `_children` order), however the
samples of the call interleave: a ray's children are appended when it is taken, so a sample's
rays enter and leave the queue in that order, and they are added to its radiance in that order
(a scatter-add, which runs in index order). So a sample's radiance is the same bits whatever
else is in the call: the image does not depend on tiles, batches, calls or devices.

It is not the same bits as `trace`, which adds a tree's rays depth first and traces shadow
rays one light at a time (same arithmetic per ray, another order of the sum; programs also
contract multiply-adds differently). `RenderOptions.schedule` chooses (`uses_wavefront`).

The queue holds a call's whole trees at worst (`tree_size` rays per sample), so a call whose
trees would not fit in `QUEUE_RAYS` is split into sub-calls of fewer samples (`lax.map`).
Derivatives: searches are not differentiated (search, then evaluate); with
`RenderOptions.reverse_mode` the loop has a fixed trip count (the queue's capacity in waves), so
`jax.grad` works through it; forward mode needs nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.accel.queue import AbstractQueuedAccel
from jaxrt.arrays import SceneArrays
from jaxrt.geometry.ray import offset_origin
from jaxrt.integrator import (Context, Node, _children, emitted, evaluate_hit, light_queries, light_total,
                              tree_branching, tree_size)
from jaxrt.options import RenderOptions

# Rays taken from the queue per loop trip: XLA:CPU amortizes a trip's fixed cost (some hundreds
# of small kernels) over the wave. Measured on the default scene (BVH, 160x120, 4 spp, one run of
# each): waves of 1024, 2048, 4096 and 8192 rays ran 1.25x, 0.95x, 2.0x and 2.55x the per-sample
# schedule's speed (a shared machine: differences under ~30% are noise).
WAVE_RAYS = 8192
# Most rays one queue holds (a call's samples times their full tree); larger calls are split.
QUEUE_RAYS = 1 << 20


class _Queue(NamedTuple):
    origin: jax.Array  # (capacity + wave, 3)
    direction: jax.Array
    throughput: jax.Array
    node: jax.Array  # (capacity + wave, 4) uint32: the ray's `Node`
    sample: jax.Array  # (capacity + wave,) int32: the camera sample it belongs to
    head: jax.Array  # next ray to take
    tail: jax.Array  # one past the last ray
    radiance: jax.Array  # (samples + 1, 3): per sample (the last row takes padding lanes)


def uses_wavefront(scene: SceneArrays, options: RenderOptions) -> bool:
    """The schedule `options.schedule` names; "auto": the wavefront where the structure is searched
    by the work queue (the BVHs, grids and trees), whose lanes a big wave keeps busy: measured
    1.3-3.2x faster on meshes (the bunny, instancing), 0.7-2.5x between runs on the others, and
    0.3-1.0x with brute force, whose per-ray scan has nothing to balance and runs best in the
    per-sample schedule's small cache-resident batches (experiments/schedules.py). Not where one
    wave's full trees overflow `QUEUE_RAYS` (many glossy rays per hit, deep): the per-sample
    stack holds such a tree in depth x branching rays. The path integrator always runs as waves
    (`jaxrt.path`)."""
    if options.integrator == "path":
        return True
    if options.schedule == "auto":
        return isinstance(scene.accel, AbstractQueuedAccel) and WAVE_RAYS * _tree_rays(scene, options) <= QUEUE_RAYS
    return options.schedule == "wavefront"


def _tree_rays(scene: SceneArrays, options: RenderOptions) -> int:
    """The most rays one sample's tree holds (the queue's capacity per sample)."""
    branching = tree_branching(scene.features, options)
    return tree_size(branching, options.max_depth) if branching else 1


def _stack_nodes(node: Node):
    return jnp.stack([node.depth, node.point, node.count, node.dim], axis=-1)


def direct_batch(scene: SceneArrays, s, wo, ctx: Context, node: Node, options: RenderOptions, lobe=None,
                 sampled_lights: bool = True):
    """Direct light of a wave of hits: every light sample's shadow ray in one batched any-hit search.
    `lobe` (None: the cook integrator's) is `(per-lane pytree, make)`: `make(pytree, surface, wo)`
    gives each lane's `integrator.Lobe`; `sampled_lights`: see `light_queries`."""
    def queries_of(s_, wo_, c, n, b):
        return light_queries(scene, s_, wo_, c, n, options, None if lobe is None else lobe[1](b, s_, wo_), sampled_lights)

    kinds = jax.vmap(queries_of)(s, wo, ctx, node, None if lobe is None else lobe[0])
    queries = [q for q in kinds if q is not None]

    def rays(q):  # a kind's queries (wave, ...) as flat rays, each at its sample's time
        n = q.lit.size
        time = jnp.broadcast_to(ctx.time.reshape(-1, *[1] * (q.lit.ndim - 1)), q.lit.shape)
        return q.origin.reshape(n, 3), q.direction.reshape(n, 3), q.t_max.reshape(n), time.reshape(n)

    blocked = scene.accel.any_hit_batch(*(jnp.concatenate(x) for x in zip(*map(rays, queries))))
    ends = np.cumsum([q.lit.size for q in queries])[:-1]
    seen = iter(q.lit & ~b.reshape(q.lit.shape) for q, b in zip(queries, jnp.split(blocked, ends)))
    seen = [None if q is None else next(seen) for q in kinds]  # each kind's, None where it has none
    return jax.vmap(light_total)(kinds[0], seen[0], kinds[1], seen[1], kinds[2], seen[2])


def _take(q: _Queue, wave: int):
    """The next `wave` rays of the queue (past its tail: padding, `valid` False)."""
    take = lambda a: jax.lax.dynamic_slice_in_dim(a, q.head, wave)
    sample = take(q.sample)
    valid = (q.head + jnp.arange(wave, dtype=jnp.int32) < q.tail) & (sample < q.radiance.shape[0] - 1)
    return take(q.origin), take(q.direction), take(q.throughput), take(q.node), sample, valid


def _wave(scene: SceneArrays, ctx: Context, options: RenderOptions, q: _Queue, wave: int, branching: int) -> _Queue:
    """Take a wave of rays, shade it, queue its children."""
    o, d, thr, nodes, sample, valid = _take(q, wave)
    n_samples = q.radiance.shape[0] - 1
    sample_ctx = Context(ctx.seed[sample], ctx.time[sample])
    node = Node(*(nodes[:, k] for k in range(4)))
    hit = scene.accel.closest_hit_batch(o, d, jnp.where(valid, jnp.inf, -1.0), sample_ctx.time)
    s = jax.vmap(lambda o_, d_, p, t, tm: evaluate_hit(scene, o_, d_, p, t, tm))(o, d, hit.prim, hit.t, sample_ctx.time)
    value = jax.vmap(lambda s_, d_: emitted(scene, s_, d_))(s, d)
    if scene.features.has_lights:
        value = value + direct_batch(scene, s, -d, sample_ctx, node, options)
    radiance = q.radiance.at[jnp.where(valid, sample, n_samples)].add(thr * value)
    if branching == 0 or options.max_depth <= 1:
        return q._replace(head=jnp.minimum(q.head + wave, q.tail), radiance=radiance)

    # children, ray after ray and in `_children` order within a ray, compacted onto the tail
    kids = jax.vmap(lambda d_, s_, n_, c: _children(scene, d_, s_, n_, c, options))(d, s, node, sample_ctx)
    dirs = jnp.stack([k[0] for k in kids], axis=1)  # (wave, branching, 3)
    weights = jnp.stack([jnp.broadcast_to(k[1], thr.shape) for k in kids], axis=1)
    child_nodes = jnp.stack([_stack_nodes(k[2]) for k in kids], axis=1)
    child_thr = thr[:, None, :] * weights
    push = (valid & s.hit)[:, None] & (child_nodes[..., 0] < options.max_depth) & (jnp.max(child_thr, axis=-1) > options.min_throughput)
    origins = jax.vmap(lambda p, n, e, dd: jax.vmap(lambda x: offset_origin(p, n, x, e))(dd))(s.p, s.n_geom, s.extent, dirs)
    push = push.reshape(-1)
    slot = jnp.where(push, q.tail + jnp.cumsum(push.astype(jnp.int32)) - 1, q.origin.shape[0])  # out of range: dropped
    put = lambda a, v: a.at[slot].set(v.reshape(-1, *a.shape[1:]), mode="drop")
    return _Queue(put(q.origin, origins), put(q.direction, dirs), put(q.throughput, child_thr),
                  put(q.node, child_nodes), put(q.sample, jnp.broadcast_to(sample[:, None], (wave, branching))),
                  jnp.minimum(q.head + wave, q.tail), q.tail + jnp.sum(push.astype(jnp.int32)), radiance)


def trace_wave(scene: SceneArrays, o, d, ctx: Context, node: Node, options: RenderOptions, live=None):
    """Radiance `(N, 3)` along the camera rays `o`, `d` `(N, 3)`, each the root of its sample's ray
    tree (`ctx`, `node`: per-sample fields of shape (N,)), as `integrator.trace` defines it; N is a
    multiple of `WAVE_RAYS`. Samples where `live` (N,) is False are padding: not traced, radiance 0.
    Every wave has `WAVE_RAYS` lanes, whatever N: XLA:CPU was measured here to round the same
    computation differently at other array sizes (1 ulp in camera rays, which moved a few edge
    pixels by 1e-3), so no arithmetic runs at a shape that depends on the call."""
    n, wave = o.shape[0], WAVE_RAYS
    if n % wave:
        raise ValueError(f"trace_wave takes a multiple of WAVE_RAYS = {wave} rays, got {n}")
    live = jnp.ones(n, bool) if live is None else live
    branching, rays = tree_branching(scene.features, options), _tree_rays(scene, options)
    per_queue = max(1, QUEUE_RAYS // (rays * wave)) * wave
    if n > per_queue:  # several queues one after another: the same bits, bounded memory
        pad = -n % per_queue
        padded = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]), (o, d, ctx, node))
        padded += (jnp.concatenate([live, jnp.zeros(pad, bool)]),)
        chunks = jax.tree.map(lambda x: x.reshape(-1, per_queue, *x.shape[1:]), padded)
        return jax.lax.map(lambda a: trace_wave(scene, *a[:4], options, a[4]), chunks).reshape(-1, 3)[:n]
    capacity = n * rays
    pad = lambda x, fill=0: jnp.concatenate([x, jnp.full((capacity + wave - n, *x.shape[1:]), fill, x.dtype)])
    # padding samples start as already-taken rays of the sample index n (a row that is dropped)
    q = _Queue(pad(o), pad(d), pad(jnp.ones_like(o)), pad(_stack_nodes(node)),
               pad(jnp.where(live, jnp.arange(n, dtype=jnp.int32), n), n),
               jnp.int32(0), jnp.int32(n), jnp.zeros((n + 1, 3), jnp.float32))
    step = lambda q_: _wave(scene, ctx, options, q_, wave, branching)
    more = lambda q_: q_.head < q_.tail
    if options.reverse_mode:  # a loop of fixed trip count has a reverse-mode derivative
        trips = -(-capacity // wave)
        q = jax.lax.fori_loop(0, trips, lambda _, q_: jax.lax.cond(more(q_), step, lambda x: x, q_), q)
    else:
        q = jax.lax.while_loop(more, step, q)
    return q.radiance[:n]


def camera_waves(make_ray, pixel_ids, first_sample, n_samples: int):
    """Camera rays of samples ``first .. first + n_samples - 1`` of each pixel (negative ids:
    padding), in waves of `WAVE_RAYS`: `make_ray(pid, sample)` per sample, and which are live
    (not padding; the rest of the last wave is padding too)."""
    n = pixel_ids.shape[0] * n_samples
    pid = jnp.repeat(pixel_ids, n_samples)
    sample = (first_sample[:, None] + jnp.arange(n_samples, dtype=jnp.uint32)[None, :]).reshape(-1)
    pad = -n % WAVE_RAYS
    live = jnp.concatenate([pid >= 0, jnp.zeros(pad, bool)])
    pid, sample = (jnp.concatenate([x, jnp.repeat(x[:1], pad)]).reshape(-1, WAVE_RAYS) for x in (jnp.maximum(pid, 0), sample))
    rays = jax.lax.map(lambda a: jax.vmap(make_ray)(*a), (pid, sample))
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), rays), live
