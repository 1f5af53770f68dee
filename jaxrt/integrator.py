"""Distributed ray tracing (Cook 1984) as a bounded loop over an explicit ray stack.

A camera ray is traced; at each hit the emitted radiance and the direct light are added: point
lights with one any-hit shadow ray each (hard shadows), area lights with `light_samples` shadow
rays each (soft shadows). Then the children are pushed onto a fixed-size stack: the mirror and
Fresnel reflection / refraction rays, and `glossy_samples` rays drawn from the glossy lobe.
Adaptive depth control: a child is traced only if its throughput exceeds `min_throughput`
(max over channels) and the path is shorter than `max_depth` surface interactions.

Every random decision draws from the sampler with the identity of its ray: a node of the ray
tree is (depth, point index, point count, dimension seed). The camera ray of sample s is point s
of spp; the j-th glossy child of point p of n is point p*G + j of n*G, so the children of all the
pixel's samples form one stratified / low-discrepancy set; the shadow rays likewise.

Diffuse and Phong-highlight light comes only from the lights (direct lighting, no indirect
diffuse); mirror, glass and glossy light comes only from their rays, which also see emitters.
So nothing is counted twice.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrt.geometry.ray import offset_origin, safe_sqrt
from jaxrt.shading import environment
from jaxrt.shading.lights import sample_area_light
from jaxrt.shading.materials import brdf_times_cos, glossy_child, reflectance, specular_children
from jaxrt.options import RenderOptions
from jaxrt.sampling.hashing import combine
from jaxrt.sampling.keys import pixel_seed
from jaxrt.sampling.samplers import sample_2d_seeded
from jaxrt.sampling.warps import sample_phong_direction
from jaxrt.arrays import SceneArrays

# Shadow rays stop this fraction short of the light, so a light on a surface is not self-blocked.
SHADOW_SHORTEN = 1e-4
# Dimension codes mixed into a node's seed (see `Node`).
_MIRROR, _REFRACT, _GLOSSY_DIRECTION, _GLOSSY_CHILD, _ENVIRONMENT, _AREA_LIGHT = 1, 2, 3, 4, 5, 1000
ROOT_DIMENSION = 4  # the dimension seed of a camera ray (render.py draws film, lens, time from 1, 2, 3)


class Node(NamedTuple):
    """The identity of one ray of a sample's ray tree, for the sampler (all uint32 scalars)."""

    depth: jnp.ndarray
    point: jnp.ndarray
    count: jnp.ndarray
    dim: jnp.ndarray

    def child(self, code, branching: int = 1, j=0) -> "Node":
        return Node(self.depth + 1, self.point * branching + j, self.count * branching, combine(self.dim, code))


class Context(NamedTuple):
    """What every sampling decision of one camera sample shares."""

    seed: jax.Array  # the pixel's seed (`keys.pixel_seed`)
    time: jnp.ndarray


class Surface(NamedTuple):
    hit: jnp.ndarray
    p: jnp.ndarray  # hit point (from barycentrics for triangles)
    n_geom: jnp.ndarray  # unit geometric normal, facing the incoming ray
    n_shade: jnp.ndarray  # unit shading normal, on the same side as n_geom
    entering: jnp.ndarray  # the ray hit the front (outside) of the surface
    material: jnp.ndarray
    uv: jnp.ndarray = None  # texture coordinates (only computed when the scene has textures)
    extent: jnp.ndarray = 0.0  # magnitude of the coordinates p is computed from (bounds its rounding)


def evaluate_hit(scene: SceneArrays, o, d, prim, t_search, time=0.0) -> Surface:
    """Re-evaluate the found primitive loop-free (its kind's `surface`, `jaxrt.shapes`), so
    derivatives reach rays, lights and materials."""
    hit = prim >= 0
    kinds = scene.accel.kinds
    if kinds.present:
        p, n_g, n_s, mat, extent, uv = kinds.surfaces(scene, o, d, prim, t_search, time)
    else:  # an empty scene: every ray misses
        p, n_g, mat, extent = jnp.zeros(3, jnp.float32), jnp.array([0.0, 0.0, 1.0]), jnp.int32(0), jnp.float32(0.0)
        n_s, uv = n_g, jnp.zeros(2, jnp.float32)
    entering = jnp.dot(d, n_g) < 0
    flip = jnp.where(entering, 1.0, -1.0)
    return Surface(hit, p, n_g * flip, n_s * flip, entering, mat, uv, extent)


class ShadowQuery(NamedTuple):
    """One light sample of a hit: what it adds if the light is seen, and the any-hit ray that decides it.
    Queries with `lit` False add nothing and get t_max < 0 (their search ends in one trip)."""

    value: jnp.ndarray  # (3,) reflected radiance when unblocked
    lit: jnp.ndarray  # the sample can light the point at all (above the surface, the lobe not zero)
    origin: jnp.ndarray
    direction: jnp.ndarray
    t_max: jnp.ndarray


def _shadow_query(s: Surface, target, lit, value) -> ShadowQuery:
    """The any-hit ray from the offset hit point to the light point `target`, stopping just short
    of it. The ray is aimed from the offset origin: aimed from the hit point, the offset would carry
    it into an area light's surface before its end (measured: blocked at grazing offsets)."""
    origin = offset_origin(s.p, s.n_geom, target - s.p, s.extent)
    w = target - origin
    dist = safe_sqrt(jnp.dot(w, w))
    direction = w / jnp.where(dist > 0, dist, 1.0)
    t_max = jnp.where(lit & (dist > 0), dist * (1.0 - SHADOW_SHORTEN), -1.0)
    return ShadowQuery(value, lit, origin, direction, t_max)


def _lobes(scene: SceneArrays, s: Surface):
    lobes = reflectance(scene, s.material, s.uv)
    return lobes, s.hit & lobes.reflects


class Lobe(NamedTuple):
    """What a light sample is weighed against at a hit: `evaluate(wi) -> (f cos_i (3,), the
    density with which the hit's BSDF sampling picks wi)` and whether the hit reflects at all.
    The cook integrator's (`cook_lobe`) has density 0: its light samples are not combined with
    BSDF samples, so each weighs 1. The path integrator's (`jaxrt.path`) combines them."""

    evaluate: object
    reflects: jnp.ndarray


def cook_lobe(scene: SceneArrays, s: Surface, wo) -> Lobe:
    """Lambert + the Phong highlight (the lobes the cook integrator takes from the lights only)."""
    (kd, ks, exponent), needs = _lobes(scene, s)
    return Lobe(lambda wi: (brdf_times_cos(kd, ks, exponent, s.n_shade, wo, wi), 0.0), needs)


def light_sample_weight(factor, n_samples: int, bsdf_pdf):
    """The power heuristic's weight (Veach 1997) of one of `n_samples` light samples whose density
    is 1 / `factor`, against one BSDF sample of density `bsdf_pdf`:
    (n p_L)^2 / ((n p_L)^2 + p_B^2), written without dividing by p_L (0 for a missed light)."""
    r = bsdf_pdf * factor / n_samples
    return 1.0 / (1.0 + r * r)


def point_light_query(scene: SceneArrays, s: Surface, wo, pos, intensity, lobe: Lobe | None = None) -> ShadowQuery:
    """The light of the point light at `pos` reflected at hit `s` towards `wo` (a delta light: no
    BSDF sample can find it, so its samples weigh 1)."""
    lobe = cook_lobe(scene, s, wo) if lobe is None else lobe
    to_light = pos - s.p
    dist2 = jnp.dot(to_light, to_light)
    dist = safe_sqrt(dist2)
    wi = to_light / jnp.where(dist > 0, dist, 1.0)
    fcos = lobe.evaluate(wi)[0]
    lit = lobe.reflects & (jnp.dot(s.n_geom, wi) > 0) & (jnp.max(fcos) > 0)
    return _shadow_query(s, pos, lit, fcos * intensity / jnp.where(dist2 > 0, dist2, 1.0))


def area_light_query(scene: SceneArrays, s: Surface, wo, ctx: Context, node: Node, options: RenderOptions,
                     row, kind, radiance, index, j, lobe: Lobe | None = None) -> ShadowQuery:
    """Sample `j` of `options.light_samples` of area light `index` (its packed `row`, `kind`,
    `radiance`), reflected at hit `s` towards `wo`; weighed against `lobe`'s BSDF sampling when
    that has a density (`light_sample_weight`)."""
    combined = lobe is not None
    lobe = cook_lobe(scene, s, wo) if lobe is None else lobe
    n_samples = options.light_samples
    seed = combine(node.dim, _AREA_LIGHT + index)
    u = sample_2d_seeded(options.sampler, ctx.seed, node.point * n_samples + j, node.count * n_samples, seed)
    wi, dist, factor, ok = sample_area_light(scene.features.area_light_kinds, row, kind, s.p, u)
    fcos, bsdf_pdf = lobe.evaluate(wi)
    lit = lobe.reflects & ok & (jnp.dot(s.n_geom, wi) > 0) & (jnp.max(fcos) > 0)
    value = fcos * radiance * factor
    if combined:
        value = value * light_sample_weight(factor, n_samples, bsdf_pdf)
    return _shadow_query(s, s.p + dist * wi, lit, value)


def environment_query(scene: SceneArrays, s: Surface, wo, ctx: Context, node: Node, options: RenderOptions, j,
                      lobe: Lobe | None = None) -> ShadowQuery:
    """Sample `j` of `options.light_samples` of the environment light reflected at hit `s` towards
    `wo`, and its shadow ray to infinity: a uniform sky's direction drawn cosine-weighted about the
    shading normal (pdf cos / pi, so a Lambertian sample carries exactly albedo * radiance), a
    map's by its luminance (`shading.environment.sample`)."""
    combined = lobe is not None
    lobe = cook_lobe(scene, s, wo) if lobe is None else lobe
    n_samples = options.light_samples
    u = sample_2d_seeded(options.sampler, ctx.seed, node.point * n_samples + j, node.count * n_samples,
                         combine(node.dim, _ENVIRONMENT))
    if scene.features.has_environment_map:
        wi, density = environment.sample(scene.environment_map, u)
        factor = jnp.where(density > 0, 1.0 / jnp.where(density > 0, density, 1.0), 0.0)
        sky, above = environment.radiance(scene.environment_map, wi), density > 0
    else:
        wi = sample_phong_direction(u, s.n_shade, 1.0)
        cos_t = jnp.dot(s.n_shade, wi)
        factor, sky, above = jnp.pi / jnp.where(cos_t > 0, cos_t, 1.0), scene.environment, cos_t > 0
    fcos, bsdf_pdf = lobe.evaluate(wi)
    lit = lobe.reflects & above & (jnp.dot(s.n_geom, wi) > 0) & (jnp.max(fcos) > 0)
    value = fcos * factor * sky
    if combined:
        value = value * light_sample_weight(factor, n_samples, bsdf_pdf)
    origin = offset_origin(s.p, s.n_geom, wi, s.extent)
    return ShadowQuery(value, lit, origin, wi, jnp.where(lit, jnp.inf, -1.0))


def environment_pdf(scene: SceneArrays, s_n_shade, wi):
    """The density with which `environment_query` at a hit of shading normal `s_n_shade` draws `wi`."""
    if scene.features.has_environment_map:
        return environment.pdf(scene.environment_map, wi)
    return jnp.maximum(jnp.dot(s_n_shade, wi), 0.0) / jnp.pi


def _area_lights(scene: SceneArrays):
    """Each area light's (row, kind, radiance, index): the per-light arguments of `area_light_query`."""
    return (scene.area_lights, scene.area_light_kind, scene.area_light_radiance,
            jnp.arange(scene.area_lights.shape[0], dtype=jnp.uint32))


def light_queries(scene: SceneArrays, s: Surface, wo, ctx: Context, node: Node, options: RenderOptions,
                  lobe: Lobe | None = None, sampled_lights: bool = True):
    """All light samples of hit `s` at once: (point-light queries stacked (L_point,), area-light
    queries stacked (L_area, light_samples), environment queries (1, light_samples)); None for a
    kind the scene lacks, and for the area and environment lights without `sampled_lights`
    (`jaxrt.wavefront`, `jaxrt.path`). `lobe`: see `Lobe` (None: the cook integrator's)."""
    feats = scene.features
    point = area = sky = None
    samples = jnp.arange(options.light_samples, dtype=jnp.uint32)
    if feats.has_point_lights:
        point = jax.vmap(lambda pos, i: point_light_query(scene, s, wo, pos, i, lobe))(scene.light_position,
                                                                                       scene.light_intensity)
    if feats.has_area_lights and sampled_lights:
        one = lambda *light: jax.vmap(lambda j: area_light_query(scene, s, wo, ctx, node, options, *light, j, lobe))(samples)
        area = jax.vmap(one)(*_area_lights(scene))
    if feats.has_environment and sampled_lights:
        sky = jax.tree.map(lambda x: x[None], jax.vmap(
            lambda j: environment_query(scene, s, wo, ctx, node, options, j, lobe))(samples))
    return point, area, sky


def light_total(point: ShadowQuery | None, point_seen, area: ShadowQuery | None, area_seen,
                sky: ShadowQuery | None = None, sky_seen=None):
    """Direct light from `light_queries` and whether each one's light is seen: the point lights
    one after another, then each area light's mean over its samples, then the environment's (the
    order `direct_light` adds them in)."""
    total = jnp.zeros(3, jnp.float32)
    running_sum = lambda start, values: jax.lax.scan(lambda acc, v: (acc + v, None), start, values)[0]
    if point is not None:
        total = running_sum(total, jnp.where(point_seen[:, None], point.value, 0.0))
    def one_light(acc, light):  # a light's mean over its samples
        value, light_seen = light
        return acc + running_sum(jnp.zeros(3, jnp.float32), jnp.where(light_seen[:, None], value, 0.0)) / value.shape[0], None

    for lights, seen in ((area, area_seen), (sky, sky_seen)):
        if lights is not None:
            total = jax.lax.scan(one_light, total, (lights.value, seen))[0]
    return total


def direct_light(scene: SceneArrays, s: Surface, wo, ctx: Context, node: Node, options: RenderOptions):
    """Radiance reflected (diffuse + Phong highlight) from point lights and area lights, light
    after light and sample after sample, each shadow ray traced on its own (the per-sample
    schedule; `jaxrt.wavefront` makes every query at once and traces them in one batch)."""
    feats = scene.features
    seen = lambda q: q.lit & ~scene.accel.any_hit(q.origin, q.direction, q.t_max, ctx.time)
    add = lambda acc, q: acc + jnp.where(seen(q), q.value, 0.0)
    total = jnp.zeros(3, jnp.float32)
    if feats.has_point_lights:
        total, _ = jax.lax.scan(lambda acc, light: (add(acc, point_light_query(scene, s, wo, *light)), None), total,
                                (scene.light_position, scene.light_intensity))
    def sample_mean(query):  # a light's mean over its `light_samples` queries `query(j)`
        samples = jnp.arange(options.light_samples, dtype=jnp.uint32)
        acc_l, _ = jax.lax.scan(lambda acc_l, j: (add(acc_l, query(j)), None), jnp.zeros(3, jnp.float32), samples)
        return acc_l / options.light_samples

    if feats.has_area_lights:
        one_area_light = lambda acc, light: (acc + sample_mean(
            lambda j: area_light_query(scene, s, wo, ctx, node, options, *light, j)), None)
        total, _ = jax.lax.scan(one_area_light, total, _area_lights(scene))
    if feats.has_environment:
        total = total + sample_mean(lambda j: environment_query(scene, s, wo, ctx, node, options, j))
    return total


def emitted(scene: SceneArrays, s: Surface, d):
    """What the ray of direction `d` sees without any light sample: the background (and the
    environment) on a miss, an emitter's front."""
    radiance = jnp.where(s.hit, 0.0, scene.background)
    if scene.features.has_environment_map:
        radiance = radiance + jnp.where(s.hit, 0.0, environment.radiance(scene.environment_map, d))
    if scene.features.has_emission:
        radiance = radiance + jnp.where(s.hit & s.entering, scene.materials.emission[s.material], 0.0)
    return radiance


def shade(scene: SceneArrays, o, d, ctx: Context, node: Node, options: RenderOptions, prim=None):
    """Trace one ray: (radiance at this hit, Surface). With `prim` the ray is known to reach that
    primitive first (beam tracing found it), so there is no search; a sphere's nearer root is taken."""
    if prim is None:
        h = scene.accel.closest_hit(o, d, jnp.inf, ctx.time)
        prim, t_search = h.prim, h.t
    else:
        t_search = jnp.float32(0.0)
    s = evaluate_hit(scene, o, d, prim, t_search, ctx.time)
    radiance = emitted(scene, s, d)
    if scene.features.has_lights:
        radiance = radiance + direct_light(scene, s, -d, ctx, node, options)
    return radiance, s


class _Stack(NamedTuple):
    rays: jnp.ndarray  # (S, 9): origin, direction, throughput
    nodes: jnp.ndarray  # (S, 4) uint32: the ray's Node
    size: jnp.ndarray
    radiance: jnp.ndarray


def _children(scene: SceneArrays, d, s: Surface, node: Node, ctx: Context, options: RenderOptions):
    """The rays a hit spawns: [(direction, weight, node)], mirror / Fresnel first, then glossy."""
    feats, m = scene.features, scene.materials
    out = []
    if feats.has_mirror or feats.has_dielectric:
        d_refl, w_refl, d_refr, w_refr = specular_children(
            d, s.n_shade, s.entering, m.mirror[s.material], m.transmission[s.material], m.ior[s.material])
        out.append((d_refl, w_refl, node.child(_MIRROR)))
        if feats.has_dielectric:
            out.append((d_refr, w_refr, node.child(_REFRACT)))
    if feats.has_glossy:
        g = options.glossy_samples
        seed = combine(node.dim, _GLOSSY_DIRECTION)
        for j in range(g):
            u = sample_2d_seeded(options.sampler, ctx.seed, node.point * g + j, node.count * g, seed)
            wi, w = glossy_child(scene, s.material, d, s.n_shade, s.n_geom, u, g)
            out.append((wi, w, node.child(_GLOSSY_CHILD, g, j)))
    return out


def _push_children(scene, rays, nodes, size, capacity: int, d, s: Surface, node: Node, thr, ctx, options):
    """Push the rays hit `s` spawns (those deep and bright enough) onto the ray stack."""
    for dir_, w, child in _children(scene, d, s, node, ctx, options):
        child_thr = thr * w
        push = s.hit & (child.depth < options.max_depth) & (jnp.max(child_thr) > options.min_throughput) & (size < capacity)
        slot = jnp.minimum(size, capacity - 1)
        row = jnp.concatenate([offset_origin(s.p, s.n_geom, dir_, s.extent), dir_, child_thr])
        rays = jnp.where(push, rays.at[slot].set(row), rays)
        nodes = jnp.where(push, nodes.at[slot].set(jnp.stack(child)), nodes)
        size = size + push.astype(jnp.int32)
    return rays, nodes, size


def trace(scene: SceneArrays, o, d, ctx: Context, node: Node, options: RenderOptions, prim=None):
    """Radiance along the camera ray (o, d): the ray tree as a loop over a ray stack. With `prim`,
    the camera ray's first hit is known to be that primitive (see `shade`)."""
    branching = tree_branching(scene.features, options)
    if options.max_depth <= 1 or branching == 0:
        return shade(scene, o, d, ctx, node, options, prim)[0]
    capacity = options.max_depth * branching + 1  # depth first: each level leaves < branching rays

    def body(st: _Stack):
        top = st.size - 1
        ray, nd = st.rays[top], st.nodes[top]
        o_, d_, thr = ray[:3], ray[3:6], ray[6:9]
        here = Node(*(nd[k] for k in range(4)))
        radiance, s = shade(scene, o_, d_, ctx, here, options)
        rays, nodes, size = _push_children(scene, st.rays, st.nodes, top, capacity, d_, s, here, thr, ctx, options)
        return _Stack(rays, nodes, size, st.radiance + thr * radiance)

    rays = jnp.zeros((capacity, 9), jnp.float32)
    nodes = jnp.zeros((capacity, 4), jnp.uint32)
    if prim is None:
        first = jnp.concatenate([o, d, jnp.ones(3, jnp.float32)])
        init = _Stack(rays.at[0].set(first), nodes.at[0].set(jnp.stack(node)), jnp.int32(1), jnp.zeros(3, jnp.float32))
    else:  # the camera ray is shaded here, on its known primitive; the loop traces its children
        radiance, s = shade(scene, o, d, ctx, node, options, prim)
        rays, nodes, size = _push_children(scene, rays, nodes, jnp.int32(0), capacity, d, s, node, jnp.ones(3, jnp.float32),
                                           ctx, options)
        init = _Stack(rays, nodes, size, radiance)
    if options.reverse_mode:
        # A while_loop has no reverse-mode derivative; a loop of fixed trip count does. Every ray
        # of the tree is one trip, so the full tree's size bounds the trips; finished lanes idle.
        trips = tree_size(branching, options.max_depth)
        idle = lambda st: st
        return jax.lax.fori_loop(0, trips, lambda _, st: jax.lax.cond(st.size > 0, body, idle, st), init).radiance
    return jax.lax.while_loop(lambda st: st.size > 0, body, init).radiance


def tree_branching(features, options: RenderOptions) -> int:
    """The most children a hit spawns (`_children`): mirror / Fresnel reflection, refraction, glossy rays."""
    branching = int(features.has_mirror or features.has_dielectric) + int(features.has_dielectric)
    return branching + (options.glossy_samples if features.has_glossy else 0)


def tree_size(branching: int, max_depth: int) -> int:
    """Rays in a full ray tree: one camera ray, `branching` children per hit, `max_depth` levels."""
    return max_depth if branching == 1 else (branching**max_depth - 1) // (branching - 1)


def trace_ray(scene: SceneArrays, o, d, options: RenderOptions = RenderOptions(), key=None, *, pixel=0, sample=0, time=0.0):
    """Radiance along one ray as the root of a ray tree (point `sample` of `options.spp` of `pixel`)."""
    key = jax.random.key(0) if key is None else key
    node = Node(jnp.uint32(0), jnp.asarray(sample, jnp.uint32), jnp.uint32(options.spp), jnp.uint32(ROOT_DIMENSION))
    ctx = Context(pixel_seed(key, jnp.asarray(pixel, jnp.int32)), jnp.asarray(time, jnp.float32))
    return trace(scene, o, d, ctx, node, options)
