"""Path tracing (Kajiya 1986) with next-event estimation and multiple importance sampling.

`RenderOptions.integrator = "path"`. Each camera sample is one path. A call's paths wait in one
first-in-first-out queue (a ring buffer: a sample has at most one path in it); each loop trip
takes the next `wavefront.WAVE_RAYS` of them and advances each by one surface interaction: one
batched closest-hit search, the surfaces re-evaluated loop-free, the light samples' shadow rays
in one batched any-hit search (`wavefront.direct_batch`), then one BSDF sample per path
(`shading.materials.sample_scatter`: Lambert, the Phong highlight, the glossy lobe, mirror and
Fresnel reflection, refraction) gives the next ray, and the paths that go on are appended to the
queue's end (compacted, so ended paths cost nothing: measured 2x faster on the Cornell box than
waves that loop until their longest path ends). A path ends when it misses the scene, on a black
or absorbing lobe, by Russian roulette (from interaction `rr_depth` on, survival min(max
throughput, 0.95), as Mitsuba 3), or after `max_depth` interactions.

Light from lights (`RenderOptions.direct_sampling`):

* ``mis``: at every interaction each area light takes `light_samples` samples and the
  environment as many (`integrator.light_queries`), and the BSDF sample that continues the path
  also counts the emitter it hits; both are weighted by the power heuristic (Veach 1997,
  multi-sample form: n_L light samples against one BSDF sample). Point lights are delta lights:
  light samples only, weight 1. Emitters that are not lights (a material's own emission) and
  the plain background are found by BSDF samples only, weight 1.
* ``light``: light samples only (a BSDF sample that hits a light adds nothing, except after a
  delta lobe or from the camera, which no light sample can stand for).
* ``bsdf``: BSDF samples only (point lights still by light samples).

All three have the same expectation (tested); `mis` has the lowest variance or close to the
better of the other two (measured: experiments/mis.py). As in Mitsuba 3, the BSDF ray leaving
the last interaction is still traced, for the emitter it hits, so `max_depth = 1` is direct light
with MIS: Mitsuba's `direct` integrator (and Mitsuba's `path` with its max_depth one larger:
Mitsuba counts the camera ray's segment too).

Keys: interaction k of sample s draws from the sampler with the node (k, s, spp, dimension), the
dimension seed mixed anew per interaction, so paths are stratified across a pixel's samples per
decision. A path's arithmetic depends on nothing but its own inputs (whichever lane it takes),
and a sample's additions to its radiance come in the order of its path: the image does not
depend on tiles, batches, calls or devices (tested). Derivatives: searches are not differentiated (search,
then evaluate); with `RenderOptions.reverse_mode` the loop has a fixed trip count (the waves that
the call's paths need at most: samples x (max_depth + 1) / WAVE_RAYS), so `jax.grad` works
through it; forward mode needs nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrt.arrays import SceneArrays
from jaxrt.geometry.ray import max_component, offset_origin
from jaxrt.integrator import Context, Lobe, Node, emitted, environment_pdf, evaluate_hit
from jaxrt.options import RenderOptions
from jaxrt.sampling.hashing import combine
from jaxrt.sampling.samplers import sample_2d_seeded
from jaxrt.shading.lights import area_light_pdf
from jaxrt.shading.materials import Scatter, evaluate_scatter, sample_scatter, scatter
from jaxrt.wavefront import QUEUE_RAYS, WAVE_RAYS, direct_batch

# Dimension codes of a path's decisions at an interaction (after `integrator`'s 1-5 and 1000 + light).
_LOBE_AND_ROULETTE, _DIRECTION, _NEXT = 6, 7, 8
RR_MAX_SURVIVAL = 0.95


class _Paths(NamedTuple):
    """Paths waiting in the queue, or a wave of them taken from it (lanes first in every field)."""

    origin: jax.Array
    direction: jax.Array
    throughput: jax.Array
    dim: jax.Array  # uint32: the dimension seed of the interaction the ray goes to
    depth: jax.Array  # int32: interactions before the ray's hit (0: a camera ray)
    prev_point: jax.Array  # the interaction the ray left (for the light's density at its hit)
    prev_pdf: jax.Array  # the ray's continuous BSDF density; 0: a camera ray or a delta lobe (no MIS)
    prev_env_pdf: jax.Array  # the density with which the environment's light samples pick it
    sample: jax.Array  # int32: the camera sample the path belongs to


def _emitter_weight(scene: SceneArrays, s, p: _Paths, options: RenderOptions):
    """The weight of what the rays see (`integrator.emitted`) against the light samples of the
    interaction they left: 1 where no light sample could have found it (`direct_sampling`)."""
    feats, strategy = scene.features, options.direct_sampling
    ones = jnp.ones(p.prev_pdf.shape, jnp.float32)
    if strategy == "bsdf" or not (feats.has_area_lights or feats.has_environment):
        return ones
    sampled = p.prev_pdf > 0  # a continuous BSDF sample: the light samples stood for it as well
    light_pdf, found = jnp.zeros_like(ones), jnp.zeros(ones.shape, bool)
    if feats.has_area_lights:
        n_lights = scene.area_lights.shape[0]
        row = s.material - (scene.materials.diffuse.shape[0] - n_lights)  # `lights.emitter_material_id`
        on_light = s.hit & s.entering & (row >= 0)
        row = jnp.clip(row, 0, n_lights - 1)
        pdf = jax.vmap(lambda r, k, x, y: area_light_pdf(feats.area_light_kinds, r, k, x, y))(
            scene.area_lights[row], scene.area_light_kind[row], p.prev_point, s.p)
        light_pdf, found = jnp.where(on_light, pdf, light_pdf), on_light
    if feats.has_environment:
        light_pdf, found = jnp.where(~s.hit, p.prev_env_pdf, light_pdf), found | ~s.hit
    if strategy == "light":
        return jnp.where(found & sampled, 0.0, 1.0)
    r = options.light_samples * light_pdf / jnp.where(sampled, p.prev_pdf, 1.0)
    return jnp.where(found & sampled, 1.0 / (1.0 + r * r), 1.0)


def _path_lobe(strategy: str):
    """`wavefront.direct_batch`'s lobe maker: the BSDF, with its density where light samples are
    combined with BSDF samples (`mis`), without where they stand alone (`light`)."""
    def make(b: Scatter, s, wo):
        def evaluate(wi):
            fcos, pdf = evaluate_scatter(b, s, wo, wi)
            return fcos, (pdf if strategy == "mis" else 0.0)

        return Lobe(evaluate, s.hit & (b.p_diffuse + b.p_lobe > 0))

    return make


def _interaction(scene: SceneArrays, ctx: Context, point, count, p: _Paths, valid, options: RenderOptions):
    """One step of a wave of paths: trace the rays, add what they see; at the surfaces they hit
    (unless the path has had `max_depth` interactions) add the light samples' light and draw the
    BSDF sample that continues the path, with Russian roulette. Returns (radiance added (W, 3),
    the continued paths, which continue)."""
    feats = scene.features
    hit = scene.accel.closest_hit_batch(p.origin, p.direction, jnp.where(valid, jnp.inf, -1.0), ctx.time)
    s = jax.vmap(lambda o, d, prim, t, tm: evaluate_hit(scene, o, d, prim, t, tm))(
        p.origin, p.direction, hit.prim, hit.t, ctx.time)
    value = jax.vmap(lambda s_, d: emitted(scene, s_, d))(s, p.direction) * _emitter_weight(scene, s, p, options)[:, None]
    goes_on = valid & s.hit & (p.depth < options.max_depth)
    s = s._replace(hit=goes_on)  # no light samples and no lobes where the path ends here
    node = Node(p.depth.astype(jnp.uint32), point, count, p.dim)
    wo = -p.direction
    b = jax.vmap(lambda s_, d: scatter(scene, s_, d))(s, p.direction)
    sampled_lights = options.direct_sampling != "bsdf"
    if feats.has_point_lights or (sampled_lights and (feats.has_area_lights or feats.has_environment)):
        value = value + direct_batch(scene, s, wo, ctx, node, options, (b, _path_lobe(options.direct_sampling)),
                                     sampled_lights)
    draw = lambda code: jax.vmap(lambda seed, pt, c, dim: sample_2d_seeded(options.sampler, seed, pt, c, combine(dim, code)))(
        ctx.seed, point, count, p.dim)
    u, u_direction = draw(_LOBE_AND_ROULETTE), draw(_DIRECTION)
    wi, weight, pdf = jax.vmap(sample_scatter)(b, s, wo, u[:, 0], u_direction)
    throughput = p.throughput * weight
    # Russian roulette from interaction rr_depth on (depth counts from 0: the camera ray's hit)
    survival = jnp.minimum(max_component(throughput), RR_MAX_SURVIVAL)
    roulette = p.depth + 1 >= options.rr_depth
    throughput = jnp.where(roulette[:, None], throughput / jnp.where(survival > 0, survival, 1.0)[:, None], throughput)
    goes_on = goes_on & (~roulette | (u[:, 1] < survival)) & (jnp.max(throughput, axis=-1) > 0)
    next_dim = combine(p.dim, _NEXT)
    env_pdf = jax.vmap(lambda n, w: environment_pdf(scene, n, w))(s.n_shade, wi) if feats.has_environment else p.prev_env_pdf
    origin = jax.vmap(offset_origin)(s.p, s.n_geom, wi, s.extent)
    added = jnp.where(valid[:, None], p.throughput * value, 0.0)
    return added, _Paths(origin, wi, throughput, next_dim, p.depth + 1, s.p, pdf, env_pdf, p.sample), goes_on


class _Queue(NamedTuple):
    paths: _Paths  # a ring buffer of capacity samples + WAVE_RAYS
    head: jax.Array  # next path to take (a count; the slot is head % capacity)
    tail: jax.Array  # one past the last path
    radiance: jax.Array  # (samples + 1, 3): per sample (the last row takes padding lanes)


def _trace_queue(scene: SceneArrays, o, d, ctx: Context, node: Node, options: RenderOptions, live):
    """Radiance (n, 3) of the paths from camera rays `o`, `d` (n, 3), all through one queue."""
    n, wave = o.shape[0], WAVE_RAYS
    capacity = n + wave  # a sample has at most one path in the queue, and a wave appends at most `wave`
    pad = lambda x: jnp.concatenate([x, jnp.zeros((wave, *x.shape[1:]), x.dtype)])
    zeros = jnp.zeros(n, jnp.float32)
    paths = _Paths(o, d, jnp.ones_like(o), node.dim, jnp.zeros(n, jnp.int32), o, zeros, zeros,
                   jnp.where(live, jnp.arange(n, dtype=jnp.int32), n))  # padding samples: the dropped row n
    q = _Queue(jax.tree.map(pad, paths), jnp.int32(0), jnp.int32(n), jnp.zeros((n + 1, 3), jnp.float32))

    def step(q: _Queue) -> _Queue:
        lanes = q.head + jnp.arange(wave, dtype=jnp.int32)
        p = jax.tree.map(lambda a: a[lanes % capacity], q.paths)
        valid = (lanes < q.tail) & (p.sample < n)
        sample = jnp.minimum(p.sample, n - 1)
        lane_ctx = Context(ctx.seed[sample], ctx.time[sample])
        added, p_next, goes_on = _interaction(scene, lane_ctx, node.point[sample], node.count[sample], p, valid, options)
        # a sample's additions come in the order of its path (one of its paths is in the queue at a time)
        radiance = q.radiance.at[jnp.where(valid, p.sample, n)].add(added)
        slot = jnp.where(goes_on, (q.tail + jnp.cumsum(goes_on.astype(jnp.int32)) - 1) % capacity, capacity)
        paths = jax.tree.map(lambda a, v: a.at[slot].set(v, mode="drop"), q.paths, p_next)
        return _Queue(paths, jnp.minimum(q.head + wave, q.tail), q.tail + jnp.sum(goes_on.astype(jnp.int32)), radiance)

    more = lambda q_: q_.head < q_.tail
    if options.reverse_mode:  # a loop of fixed trip count has a reverse-mode derivative
        trips = -(-n * (options.max_depth + 1) // wave)
        q = jax.lax.fori_loop(0, trips, lambda _, q_: jax.lax.cond(more(q_), step, lambda x: x, q_), q)
    else:
        q = jax.lax.while_loop(more, step, q)
    return q.radiance[:n]


def trace_paths(scene: SceneArrays, o, d, ctx: Context, node: Node, options: RenderOptions, live=None):
    """Radiance `(N, 3)` of the paths from camera rays `o`, `d` `(N, 3)` (`ctx`, `node`: per-sample
    fields of shape (N,), as `wavefront.trace_wave` takes them); N is a multiple of `WAVE_RAYS`.
    Samples where `live` is False are padding: not traced, radiance 0. Calls of more than
    `QUEUE_RAYS` samples are split into queues of that many, one after another (bounded memory)."""
    n = o.shape[0]
    if n % WAVE_RAYS:
        raise ValueError(f"trace_paths takes a multiple of WAVE_RAYS = {WAVE_RAYS} rays, got {n}")
    live = jnp.ones(n, bool) if live is None else live
    if n <= QUEUE_RAYS:
        return _trace_queue(scene, o, d, ctx, node, options, live)
    pad = -n % QUEUE_RAYS
    padded = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]), (o, d, ctx, node))
    padded += (jnp.concatenate([live, jnp.zeros(pad, bool)]),)
    chunks = jax.tree.map(lambda x: x.reshape(-1, QUEUE_RAYS, *x.shape[1:]), padded)
    return jax.lax.map(lambda a: _trace_queue(scene, *a[:4], options, a[4]), chunks).reshape(-1, 3)[:n]
