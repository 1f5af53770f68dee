"""Warps from uniforms in [0, 1)^k to distributions, each with its pdf (tested by chi-square)."""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.special import ndtr, ndtri

from jaxrt.geometry.ray import normalize, safe_sqrt


def concentric_disk(u):
    """Shirley-Chiu concentric map of the square to the unit disk (area-preserving up to pi/4); pdf 1/pi."""
    a, b = 2.0 * u[0] - 1.0, 2.0 * u[1] - 1.0
    use_a = jnp.abs(a) > jnp.abs(b)
    r = jnp.where(use_a, a, b)
    safe = lambda x: jnp.where(x == 0, 1.0, x)
    phi = jnp.where(use_a, (jnp.pi / 4) * (b / safe(a)), jnp.pi / 2 - (jnp.pi / 4) * (a / safe(b)))
    return jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi)])


def tent(u):
    """1D tent on [-1, 1], pdf 1 - |x|, by inverting its CDF."""
    return jnp.where(u < 0.5, jnp.sqrt(2.0 * u) - 1.0, 1.0 - jnp.sqrt(jnp.maximum(2.0 - 2.0 * u, 0.0)))


def truncated_gaussian(u, sigma, radius):
    """1D Gaussian of std `sigma` truncated to [-radius, radius], by inverting its CDF."""
    lo = ndtr(-radius / sigma)
    x = sigma * ndtri(lo + u * (1.0 - 2.0 * lo))
    return jnp.clip(x, -radius, radius)


def truncated_gaussian_pdf(x, sigma, radius):
    z = 1.0 - 2.0 * ndtr(-radius / sigma)
    return jnp.where(jnp.abs(x) <= radius, jnp.exp(-0.5 * (x / sigma) ** 2) / (sigma * jnp.sqrt(2 * jnp.pi) * z), 0.0)


def frame(n):
    """Orthonormal tangents (t, b) with t x b = n, branchless (Duff et al. 2017)."""
    sign = jnp.where(n[2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[2])
    bb = n[0] * n[1] * a
    t = jnp.stack([1.0 + sign * n[0] * n[0] * a, sign * bb, -sign * n[0]])
    b = jnp.stack([bb, sign + n[1] * n[1] * a, -n[1]])
    return t, b


def to_world(local, n):
    t, b = frame(n)
    return local[0] * t + local[1] * b + local[2] * n


def uniform_cone(u, one_minus_cos_max):
    """Direction uniform in solid angle within the cone about +z with 1 - cos(half angle) =
    `one_minus_cos_max` (given directly: it is tiny for small, far lights); pdf 1 / (2 pi (1 - cos_max))."""
    cos_t = 1.0 - u[0] * one_minus_cos_max
    sin_t = safe_sqrt(1.0 - cos_t * cos_t)
    phi = 2.0 * jnp.pi * u[1]
    return jnp.stack([sin_t * jnp.cos(phi), sin_t * jnp.sin(phi), cos_t])


def phong_lobe(u, exponent):
    """Direction about +z with pdf (e + 1) / (2 pi) cos^e(theta) over the hemisphere."""
    cos_t = jnp.power(jnp.maximum(u[0], 1e-30), 1.0 / (exponent + 1.0))
    sin_t = safe_sqrt(1.0 - cos_t * cos_t)
    phi = 2.0 * jnp.pi * u[1]
    return jnp.stack([sin_t * jnp.cos(phi), sin_t * jnp.sin(phi), cos_t])


def phong_lobe_pdf(cos_t, exponent):
    return jnp.where(cos_t > 0, (exponent + 1.0) / (2.0 * jnp.pi) * jnp.power(jnp.maximum(cos_t, 0.0), exponent), 0.0)


def sample_phong_direction(u, axis, exponent):
    """World direction about unit `axis` drawn from the Phong lobe."""
    return normalize(to_world(phong_lobe(u, exponent), axis))
