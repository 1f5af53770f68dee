"""Spawning secondary rays without self-intersection."""

from __future__ import annotations

import jax.numpy as jnp

# Offset scale relative to the magnitude of the hit point (Mitsuba uses (1 + max|p|) * ~9e-5;
# float32 spacing at |p| is about 6e-8 |p|, so this clears the rounding of p by ~1000x).
RAY_OFFSET = 1e-4


def offset_origin(p, n_geom, towards):
    """Move hit point `p` off the surface along the geometric normal, to the side of `towards`."""
    scale = (1.0 + jnp.max(jnp.abs(p))) * RAY_OFFSET
    side = jnp.where(jnp.dot(n_geom, towards) >= 0, 1.0, -1.0)
    return p + (side * scale) * n_geom


def safe_sqrt(x):
    """sqrt(x) for x > 0, else 0, with a zero derivative there: `jnp.sqrt(jnp.maximum(x, 0))` has an
    infinite slope at 0, which turns the zero cotangent of a masked-out lane into NaN under reverse mode."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def normalize(v):
    n2 = jnp.dot(v, v)
    return v / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))


def reflect(d, n):
    return d - 2.0 * jnp.dot(d, n) * n
