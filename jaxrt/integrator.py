"""Whitted-style ray tracing as a bounded loop over an explicit ray stack (no Python recursion).

A camera ray is traced; at each hit the emitted radiance and the direct light of the point lights
(any-hit shadow rays) are added, and the mirror / Fresnel children are pushed onto a fixed-size
stack. Adaptive depth control: a child is traced only if its throughput exceeds `min_throughput`
(max over channels) and the path is shorter than `max_depth` surface interactions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrt.geometry.ray import normalize, offset_origin
from jaxrt.geometry.sphere import evaluate_sphere
from jaxrt.geometry.triangle import evaluate_triangle
from jaxrt.materials import brdf_times_cos, specular_children
from jaxrt.scene.compile import SceneArrays

# Shadow rays stop this fraction short of the light, so a light on a surface is not self-blocked.
SHADOW_SHORTEN = 1e-4


class Surface(NamedTuple):
    hit: jnp.ndarray
    p: jnp.ndarray  # hit point (from barycentrics for triangles)
    n_geom: jnp.ndarray  # unit geometric normal, facing the incoming ray
    n_shade: jnp.ndarray  # unit shading normal, on the same side as n_geom
    entering: jnp.ndarray  # the ray hit the front (outside) of the surface
    material: jnp.ndarray


def evaluate_hit(scene: SceneArrays, o, d, prim, t_search) -> Surface:
    """Re-evaluate the found primitive loop-free, so derivatives reach rays, lights and materials."""
    feats = scene.features
    n_tri = scene.accel.n_triangles
    hit = prim >= 0
    zero3 = jnp.zeros(3, jnp.float32)
    p, n_g, n_s, mat = zero3, zero3 + jnp.array([0, 0, 1.0]), zero3 + jnp.array([0, 0, 1.0]), jnp.int32(0)
    if feats.has_triangles:
        k = jnp.clip(prim, 0, scene.triangles.shape[0] - 1)
        v = scene.triangles[k].reshape(3, 3)
        vn = scene.triangle_normals[k].reshape(3, 3)
        _, b1, b2, n = evaluate_triangle(o, d, v[0], v[1], v[2])
        b0 = 1.0 - b1 - b2
        p = b0 * v[0] + b1 * v[1] + b2 * v[2]
        n_g = normalize(n)
        n_s = normalize(b0 * vn[0] + b1 * vn[1] + b2 * vn[2])
        n_s = jnp.where(jnp.dot(n_s, n_g) < 0, -n_s, n_s)
        mat = scene.triangle_material[k]
    if feats.has_spheres:
        k = jnp.clip(prim - n_tri, 0, scene.spheres.shape[0] - 1)
        sph = scene.spheres[k]
        _, n_sph = evaluate_sphere(o, d, sph[:3], sph[3], t_search)
        p_s = sph[:3] + sph[3] * n_sph  # on the surface exactly, not o + t d
        is_sph = prim >= n_tri
        p = jnp.where(is_sph, p_s, p)
        n_g = jnp.where(is_sph, n_sph, n_g)
        n_s = jnp.where(is_sph, n_sph, n_s)
        mat = jnp.where(is_sph, scene.sphere_material[k], mat)
    entering = jnp.dot(d, n_g) < 0
    flip = jnp.where(entering, 1.0, -1.0)
    return Surface(hit, p, n_g * flip, n_s * flip, entering, mat)


def direct_light(scene: SceneArrays, s: Surface, wo, kd, ks, exponent):
    """Radiance reflected from all point lights, with any-hit shadow rays (first blocker stops them)."""
    needs = s.hit & ((jnp.max(kd) > 0) | (jnp.max(ks) > 0))

    def one_light(acc, light):
        pos, intensity = light
        to_light = pos - s.p
        dist2 = jnp.dot(to_light, to_light)
        dist = jnp.sqrt(dist2)
        wi = to_light / jnp.where(dist > 0, dist, 1.0)
        fcos = brdf_times_cos(kd, ks, exponent, s.n_shade, wo, wi)
        lit = needs & (jnp.dot(s.n_geom, wi) > 0) & (jnp.max(fcos) > 0)
        origin = offset_origin(s.p, s.n_geom, wi)
        # Lanes that need no shadow ray get t_max < 0: their search ends in one trip.
        t_max = jnp.where(lit, dist * (1.0 - SHADOW_SHORTEN), -1.0)
        blocked = scene.accel.any_hit(origin, wi, t_max)
        contrib = jnp.where(lit & ~blocked, fcos * intensity / jnp.where(dist2 > 0, dist2, 1.0), 0.0)
        return acc + contrib, None

    acc, _ = jax.lax.scan(one_light, jnp.zeros(3, jnp.float32), (scene.light_position, scene.light_intensity))
    return acc


def shade(scene: SceneArrays, o, d):
    """Trace one ray: (radiance at this hit, Surface, material id)."""
    h = scene.accel.closest_hit(o, d, jnp.inf)
    s = evaluate_hit(scene, o, d, h.prim, h.t)
    m = scene.materials
    feats = scene.features
    radiance = jnp.where(s.hit, 0.0, scene.background)
    if feats.has_emission:
        radiance = radiance + jnp.where(s.hit & s.entering, m.emission[s.material], 0.0)
    if feats.has_point_lights:
        radiance = radiance + direct_light(scene, s, -d, m.diffuse[s.material], m.specular[s.material], m.exponent[s.material])
    return radiance, s


class _Stack(NamedTuple):
    rays: jnp.ndarray  # (S, 10): origin, direction, throughput, depth
    size: jnp.ndarray
    radiance: jnp.ndarray


def trace(scene: SceneArrays, o, d, *, max_depth: int, min_throughput: float):
    """Radiance along the camera ray (o, d), with Whitted recursion as a loop over a ray stack."""
    feats = scene.features
    if max_depth <= 1 or not (feats.has_mirror or feats.has_dielectric):
        return shade(scene, o, d)[0]
    capacity = max_depth + 1  # depth-first with two children per node never holds more

    def body(st: _Stack):
        top = st.size - 1
        ray = st.rays[top]
        o_, d_, thr, depth = ray[:3], ray[3:6], ray[6:9], ray[9]
        radiance, s = shade(scene, o_, d_)
        m = scene.materials
        d_refl, w_refl, d_refr, w_refr = specular_children(
            d_, s.n_shade, s.entering, m.mirror[s.material], m.transmission[s.material], m.ior[s.material])
        rays, size = st.rays, top
        for dir_, w in ((d_refl, w_refl), (d_refr, w_refr)):
            child_thr = thr * w
            push = s.hit & (depth + 1 < max_depth) & (jnp.max(child_thr) > min_throughput) & (size < capacity)
            row = jnp.concatenate([offset_origin(s.p, s.n_geom, dir_), dir_, child_thr, (depth + 1)[None]])
            rays = jnp.where(push, rays.at[jnp.minimum(size, capacity - 1)].set(row), rays)
            size = size + push.astype(jnp.int32)
        return _Stack(rays, size, st.radiance + thr * radiance)

    first = jnp.concatenate([o, d, jnp.ones(3, jnp.float32), jnp.zeros(1, jnp.float32)])
    init = _Stack(jnp.zeros((capacity, 10), jnp.float32).at[0].set(first), jnp.int32(1), jnp.zeros(3, jnp.float32))
    return jax.lax.while_loop(lambda st: st.size > 0, body, init).radiance
