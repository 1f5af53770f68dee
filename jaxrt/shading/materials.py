"""Materials: what a hit reflects. The lobes direct light evaluates (`reflectance`: Lambert with its
texture, and the Phong highlight; `brdf_times_cos`), the deterministic children (mirror
reflection, Fresnel-weighted dielectric reflection and refraction: `specular_children`) and the
glossy lobe's sampled children (`glossy_child`); and, for the path integrator, the same lobes
as one BSDF that is sampled and evaluated (`scatter`, `sample_scatter`, `evaluate_scatter`).

All functions are loop-free and differentiable in the material parameters and directions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxrt.arrays import SceneArrays
from jaxrt.geometry.ray import max_component, normalize, reflect, safe_sqrt
from jaxrt.sampling.warps import phong_lobe_pdf, sample_phong_direction
from jaxrt.shading.textures import texture_color


class Reflectance(NamedTuple):
    """The lobes lights are evaluated against at a hit."""

    diffuse: jnp.ndarray  # (3,) Lambert albedo, texture applied
    specular: jnp.ndarray  # (3,) Phong highlight
    exponent: jnp.ndarray

    @property
    def reflects(self):
        return (jnp.max(self.diffuse) > 0) | (jnp.max(self.specular) > 0)


def reflectance(scene: SceneArrays, material, uv) -> Reflectance:
    """Material `material`'s lobes at texture coordinates `uv` (a texture scales the diffuse albedo)."""
    feats, m = scene.features, scene.materials
    kd = m.diffuse[material]
    if feats.texture_kinds:
        tex = m.texture[material]
        color = texture_color(feats.texture_kinds, scene.texture_rows, scene.images, scene.image_size, tex, uv)
        kd = jnp.where(tex >= 0, kd * color, kd)
    return Reflectance(kd, m.specular[material], m.exponent[material])


def glossy_child(scene: SceneArrays, material, d, n_shade, n_geom, u, count: int):
    """One of `count` glossy rays of a hit, drawn from the Phong lobe about the mirror direction
    with `u`: (direction, weight); directions below the surface weigh nothing."""
    m = scene.materials
    wi = sample_phong_direction(u, reflect(d, n_shade), m.exponent[material])
    return wi, jnp.where(jnp.dot(wi, n_geom) > 0, m.glossy[material] / count, 0.0)


def brdf_times_cos(kd, ks, exponent, n, wo, wi):
    """f(wo, wi) * cos(theta_i) for Lambert + the normalized (modified) Phong lobe; zero below the surface.

    Phong lobe ``ks * (e + 2) / (2 pi) * cos^e(alpha)``, alpha between `wi` and the mirror direction
    of `wo` (Lafortune & Willems 1994). Its directional albedo is exactly ks at normal incidence
    and below ks elsewhere, so the material never creates energy; (e + 8)/(8 pi) Blinn-Phong was
    measured here to reflect up to 1.076 ks.
    """
    cos_i = jnp.dot(n, wi)
    mirror_dir = 2.0 * jnp.dot(n, wo) * n - wo
    cos_a = jnp.maximum(jnp.dot(mirror_dir, wi), 0.0)
    # cos_a ** e via exp/log, guarded so that neither cos_a = 0 nor e = 0 makes NaN.
    safe = jnp.where(cos_a > 0, cos_a, 1.0)
    lobe = jnp.where(cos_a > 0, jnp.exp(exponent * jnp.log(safe)), jnp.where(exponent == 0, 1.0, 0.0))
    f = kd / jnp.pi + ks * ((exponent + 2.0) / (2.0 * jnp.pi)) * lobe
    return jnp.where(cos_i > 0, f * cos_i, 0.0)


def fresnel_dielectric(cos_i, eta):
    """Unpolarized Fresnel reflectance; `eta` = n_transmitted / n_incident. Returns (F, cos_t)."""
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    tir = sin2_t >= 1.0
    cos_t = safe_sqrt(jnp.where(tir, 0.0, 1.0 - sin2_t))
    # at grazing incidence with cos_t = 0 both denominators vanish (F -> 1); guarded, so that
    # the masked 0 / 0 does not make NaN derivatives under reverse mode
    grazing = tir | (cos_i + eta * cos_t <= 0)
    rs = (cos_i - eta * cos_t) / jnp.where(grazing, 1.0, cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / jnp.where(grazing, 1.0, eta * cos_i + cos_t)
    f = jnp.where(grazing, 1.0, 0.5 * (rs * rs + rp * rp))
    return f, cos_t


def specular_children(d, n, entering, mirror, transmission, ior):
    """Directions and weights of the reflected and refracted rays at a hit.

    `n` faces the incoming ray (dot(d, n) <= 0). A dielectric reflects F * max(transmission) and
    transmits (1 - F) * transmission / eta^2 (radiance is compressed entering a denser medium,
    as in pbrt-v4 and Mitsuba 3).
    """
    cos_i = jnp.clip(-jnp.dot(d, n), 0.0, 1.0)
    eta = jnp.where(entering, ior, 1.0 / ior)
    f, cos_t = fresnel_dielectric(cos_i, eta)
    glass = max_component(transmission)
    w_reflect = mirror + f * glass
    w_refract = jnp.where(glass > 0, (1.0 - f) * transmission / (eta * eta), 0.0)
    d_reflect = normalize(reflect(d, n))  # unit: a longer one moves the next hit point off the surface
    d_refract = normalize(d / eta + (cos_i / eta - cos_t) * n)
    return d_reflect, w_reflect, d_refract, w_refract


class Scatter(NamedTuple):
    """A hit's lobes as one BSDF for the path integrator: the continuous lobes (Lambert, the Phong
    highlight, the glossy lobe: ``f cos = glossy * phong pdf`` about the mirror direction, as the
    cook integrator's glossy rays carry it) and the delta lobes (mirror / Fresnel reflection,
    refraction), with the probabilities a sample picks each: proportional to its weight (max
    channel). The continuous density is the mixture's (one-sample MIS over lobes, as pbrt does)."""

    diffuse: jnp.ndarray
    specular: jnp.ndarray
    exponent: jnp.ndarray
    glossy: jnp.ndarray
    reflect_weight: jnp.ndarray
    refract_weight: jnp.ndarray
    refract_direction: jnp.ndarray
    p_diffuse: jnp.ndarray  # picks a cosine-weighted direction
    p_lobe: jnp.ndarray  # picks a direction from the Phong lobe (the highlight and the glossy lobe share it)
    p_reflect: jnp.ndarray
    p_refract: jnp.ndarray


def scatter(scene: SceneArrays, s, d) -> Scatter:
    """The BSDF of hit `s` (an `integrator.Surface`) for the ray direction `d`; lobes a scene's
    `Features` lack are zeros (compiled out)."""
    feats, m = scene.features, scene.materials
    kd, ks, exponent = reflectance(scene, s.material, s.uv)
    zero = jnp.zeros(3, jnp.float32)
    glossy = m.glossy[s.material] if feats.has_glossy else zero
    w_reflect, w_refract, d_refract = zero, zero, d
    if feats.has_mirror or feats.has_dielectric:
        _, w_reflect, d_refract, w_refract = specular_children(
            d, s.n_shade, s.entering, m.mirror[s.material], m.transmission[s.material], m.ior[s.material])
    weights = jnp.stack([max_component(kd), max_component(ks) + max_component(glossy), max_component(w_reflect),
                         max_component(w_refract)])
    total = jnp.sum(weights)
    p = jnp.where(s.hit & (total > 0), weights / jnp.where(total > 0, total, 1.0), 0.0)
    return Scatter(kd, ks, exponent, glossy, w_reflect, w_refract, d_refract, *p)


def _mirror_direction(s, wo):
    """`wo` mirrored about the shading normal, of unit length (a longer one, used as a ray's
    direction, moves the next hit point off the surface: `specular_children`)."""
    return normalize(2.0 * jnp.dot(s.n_shade, wo) * s.n_shade - wo)


def evaluate_scatter(b: Scatter, s, wo, wi):
    """(f cos_i (3,), the density of `sample_scatter` picking `wi` through a continuous lobe) at
    hit `s` (shading and geometric normals) from `wo`; nothing below the geometric surface."""
    mirror_dir = _mirror_direction(s, wo)
    lobe_pdf = phong_lobe_pdf(jnp.dot(mirror_dir, wi), b.exponent)
    above = jnp.dot(wi, s.n_geom) > 0
    fcos = brdf_times_cos(b.diffuse, b.specular, b.exponent, s.n_shade, wo, wi) + b.glossy * lobe_pdf
    pdf = b.p_diffuse * jnp.maximum(jnp.dot(s.n_shade, wi), 0.0) / jnp.pi + b.p_lobe * lobe_pdf
    return jnp.where(above, fcos, 0.0), pdf


def sample_scatter(b: Scatter, s, wo, u_lobe, u_direction):
    """A direction from the BSDF: (wi, weight f cos / pdf (3,), continuous density; 0 for a delta
    lobe). `u_lobe` picks the lobe, `u_direction` (2,) the direction within it."""
    mirror_dir = _mirror_direction(s, wo)
    edges = jnp.cumsum(jnp.stack([b.p_diffuse, b.p_lobe, b.p_reflect]))
    lobe = jnp.sum((u_lobe >= edges).astype(jnp.int32))  # 0 diffuse, 1 Phong lobe, 2 reflect, 3 refract
    wi = jnp.where(lobe == 0, sample_phong_direction(u_direction, s.n_shade, 1.0),
                   sample_phong_direction(u_direction, mirror_dir, b.exponent))
    wi = jnp.where(lobe == 2, mirror_dir, jnp.where(lobe == 3, b.refract_direction, wi))
    fcos, pdf = evaluate_scatter(b, s, wo, wi)
    continuous = lobe <= 1
    p_delta = jnp.where(lobe == 2, b.p_reflect, b.p_refract)
    delta_weight = jnp.where(lobe == 2, b.reflect_weight, b.refract_weight) / jnp.where(p_delta > 0, p_delta, 1.0)
    weight = jnp.where(continuous, jnp.where(pdf > 0, fcos / jnp.where(pdf > 0, pdf, 1.0), 0.0),
                       jnp.where(p_delta > 0, delta_weight, 0.0))
    return wi, weight, jnp.where(continuous, pdf, 0.0)
