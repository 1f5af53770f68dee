"""Path tracing (Kajiya 1986) with next-event estimation and multiple importance sampling.

`RenderOptions.integrator = "path"`. Each camera sample is one path; a call's paths are traced
in waves of `wavefront.WAVE_RAYS` lanes, all of a wave's paths one surface interaction per loop
trip: one batched closest-hit search, the surfaces re-evaluated loop-free, the light samples'
shadow rays in one batched any-hit search (`wavefront.direct_batch`), then one BSDF sample per
path (`shading.materials.sample_scatter`: Lambert, the Phong highlight, the glossy lobe, mirror
and Fresnel reflection, refraction) gives the next ray. The loop ends when every path of the wave
has ended: missed the scene, a black or absorbed lobe, Russian roulette (from interaction
`rr_depth` on, survival min(max throughput, 0.95), as Mitsuba 3), or `max_depth` interactions.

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
decision, and a path's arithmetic depends on nothing but its own inputs: the image does not
depend on tiles, batches, calls or devices. Derivatives: searches are not differentiated (search,
then evaluate); with `RenderOptions.reverse_mode` the loop has a fixed trip count (`max_depth`),
so `jax.grad` works through it; forward mode needs nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrt.arrays import SceneArrays
from jaxrt.geometry.ray import offset_origin
from jaxrt.integrator import Context, Lobe, Node, emitted, environment_pdf, evaluate_hit
from jaxrt.options import RenderOptions
from jaxrt.sampling.hashing import combine
from jaxrt.sampling.samplers import sample_2d_seeded
from jaxrt.shading.lights import area_light_pdf
from jaxrt.shading.materials import Scatter, evaluate_scatter, sample_scatter, scatter
from jaxrt.wavefront import WAVE_RAYS, direct_batch

# Dimension codes of a path's decisions at an interaction (after `integrator`'s 1-5 and 1000 + light).
_LOBE_AND_ROULETTE, _DIRECTION, _NEXT = 6, 7, 8
RR_MAX_SURVIVAL = 0.95


class _Paths(NamedTuple):
    """One wave of paths (every field has the wave's lanes first)."""

    origin: jax.Array
    direction: jax.Array
    throughput: jax.Array
    radiance: jax.Array
    alive: jax.Array
    dim: jax.Array  # uint32: the dimension seed of the interaction the ray goes to
    prev_point: jax.Array  # the interaction the ray left (for the light's density at its hit)
    prev_pdf: jax.Array  # the ray's continuous BSDF density; 0: a camera ray or a delta lobe (no MIS)
    prev_env_pdf: jax.Array  # the density with which the environment's light samples pick it


def _emitter_weight(scene: SceneArrays, s, p: _Paths, options: RenderOptions):
    """The weight of what the rays see (`integrator.emitted`) against the light samples of the
    interaction they left: 1 where no light sample could have found it (`direct_sampling`)."""
    feats, strategy = scene.features, options.direct_sampling
    if strategy == "bsdf" or not (feats.has_area_lights or feats.has_environment):
        return jnp.ones(p.alive.shape, jnp.float32)
    sampled = p.prev_pdf > 0  # a continuous BSDF sample: the light samples stood for it as well
    light_pdf = jnp.zeros(p.alive.shape, jnp.float32)
    found = jnp.zeros(p.alive.shape, bool)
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


def _arrive(scene: SceneArrays, ctx: Context, p: _Paths, options: RenderOptions):
    """Trace the rays: (their surfaces, the paths with what they see added; missed rays end)."""
    hit = scene.accel.closest_hit_batch(p.origin, p.direction, jnp.where(p.alive, jnp.inf, -1.0), ctx.time)
    s = jax.vmap(lambda o, d, prim, t, tm: evaluate_hit(scene, o, d, prim, t, tm))(
        p.origin, p.direction, hit.prim, hit.t, ctx.time)
    seen = jax.vmap(lambda s_: emitted(scene, s_))(s) * _emitter_weight(scene, s, p, options)[:, None]
    radiance = p.radiance + jnp.where(p.alive[:, None], p.throughput * seen, 0.0)
    return s, p._replace(radiance=radiance, alive=p.alive & s.hit)


def _path_lobe(strategy: str):
    """`wavefront.direct_batch`'s lobe maker: the BSDF, with its density where light samples are
    combined with BSDF samples (`mis`), without where they stand alone (`light`)."""
    def make(b: Scatter, s, wo):
        def evaluate(wi):
            fcos, pdf = evaluate_scatter(b, s, wo, wi)
            return fcos, (pdf if strategy == "mis" else 0.0)

        return Lobe(evaluate, s.hit & (b.p_diffuse + b.p_lobe > 0))

    return make


def _leave(scene: SceneArrays, ctx: Context, point, count, k, s, p: _Paths, options: RenderOptions) -> _Paths:
    """Interaction `k` of the live paths at surfaces `s`: light samples, then the BSDF sample that
    continues the path (and Russian roulette)."""
    feats = scene.features
    node = Node(jnp.broadcast_to(jnp.asarray(k, jnp.uint32), point.shape), point, count, p.dim)
    wo = -p.direction
    b = jax.vmap(lambda s_, d: scatter(scene, s_, d))(s, p.direction)  # ended paths missed: no lobes
    sampled_lights = options.direct_sampling != "bsdf"
    radiance = p.radiance
    if feats.has_point_lights or (sampled_lights and (feats.has_area_lights or feats.has_environment)):
        direct = direct_batch(scene, s, wo, ctx, node, options, (b, _path_lobe(options.direct_sampling)), sampled_lights)
        radiance = radiance + jnp.where(p.alive[:, None], p.throughput * direct, 0.0)
    draw = lambda code: jax.vmap(lambda seed, pt, c, dim: sample_2d_seeded(options.sampler, seed, pt, c, combine(dim, code)))(
        ctx.seed, point, count, p.dim)
    u, u_direction = draw(_LOBE_AND_ROULETTE), draw(_DIRECTION)
    wi, weight, pdf = jax.vmap(sample_scatter)(b, s, wo, u[:, 0], u_direction)
    throughput = p.throughput * weight
    # Russian roulette from interaction rr_depth on (k counts from 0: the camera ray's hit)
    survival = jnp.minimum(jnp.max(throughput, axis=-1), RR_MAX_SURVIVAL)
    roulette = k + 1 >= options.rr_depth
    survives = ~roulette | (u[:, 1] < survival)
    throughput = jnp.where(roulette, throughput / jnp.where(survival > 0, survival, 1.0)[:, None], throughput)
    alive = p.alive & survives & (jnp.max(throughput, axis=-1) > 0)
    origin = jax.vmap(offset_origin)(s.p, s.n_geom, wi, s.extent)
    return _Paths(origin, wi, throughput, radiance, alive, jax.vmap(combine)(p.dim, jnp.full_like(p.dim, _NEXT)), s.p, pdf,
                  jax.vmap(environment_pdf)(s.n_shade, wi) if feats.has_environment else p.prev_env_pdf)


def _trace_wave(scene: SceneArrays, o, d, ctx: Context, node: Node, options: RenderOptions, live):
    """Radiance (WAVE_RAYS, 3) of one wave of paths from camera rays `o`, `d`."""
    zeros = jnp.zeros_like(o)
    n = o.shape[0]
    p = _Paths(o, d, jnp.ones_like(o), zeros, live, node.dim, o, jnp.zeros(n, jnp.float32), jnp.zeros(n, jnp.float32))

    def vertex(k, p_):
        s, p_ = _arrive(scene, ctx, p_, options)
        return _leave(scene, ctx, node.point, node.count, k, s, p_, options)

    if options.reverse_mode:  # a loop of fixed trip count has a reverse-mode derivative
        more = lambda k, p_: jax.lax.cond(jnp.any(p_.alive), lambda q: vertex(k, q), lambda q: q, p_)
        p = jax.lax.fori_loop(0, options.max_depth, more, p)
    else:
        _, p = jax.lax.while_loop(lambda c: (c[0] < options.max_depth) & jnp.any(c[1].alive),
                                  lambda c: (c[0] + 1, vertex(c[0], c[1])), (jnp.int32(0), p))
    return _arrive(scene, ctx, p, options)[1].radiance  # the last BSDF rays, for the emitters they hit


def trace_paths(scene: SceneArrays, o, d, ctx: Context, node: Node, options: RenderOptions, live=None):
    """Radiance `(N, 3)` of the paths from camera rays `o`, `d` `(N, 3)` (`ctx`, `node`: per-sample
    fields of shape (N,), as `wavefront.trace_wave` takes them); N is a multiple of `WAVE_RAYS`,
    and every wave is traced at that shape whatever N (the same bits for any call size).
    Samples where `live` is False are padding: not traced, radiance 0."""
    n = o.shape[0]
    if n % WAVE_RAYS:
        raise ValueError(f"trace_paths takes a multiple of WAVE_RAYS = {WAVE_RAYS} rays, got {n}")
    live = jnp.ones(n, bool) if live is None else live
    waves = jax.tree.map(lambda x: x.reshape(-1, WAVE_RAYS, *x.shape[1:]), (o, d, ctx, node, live))
    return jax.lax.map(lambda a: _trace_wave(scene, *a[:4], options, a[4]), waves).reshape(n, 3)
