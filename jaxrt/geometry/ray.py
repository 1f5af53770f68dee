"""Spawning secondary rays without self-intersection, and the numerical helpers whose derivatives
stay finite on every lane (masked lanes included) under forward and reverse mode."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Offset relative to the magnitude of the coordinates a hit point is computed from (the larger of
# the hit point's and its primitive's vertices, or its sphere's |center| + radius). The rounding
# error of p is a few float32 ulps (6e-8) of that magnitude (pbrt-v4 bounds it by gamma(7) sum
# |b_i p_i|); RAY_OFFSET clears it by ~16x. There is no absolute floor: Mitsuba's
# (1 + max|p|) * 1e-4, used here before, is 1e-4 in absolute terms, which leaked light through a
# scene 1e-3 across (8% of pixels wrong), and 1000 ulps, which leaked through contact shadows at
# coordinates 1e3 to 1e5 away from the origin (8-29% wrong): experiments/stability.py.
RAY_OFFSET = 1e-6


def offset_origin(p, n_geom, towards, extent=0.0):
    """Move hit point `p` off the surface along the geometric normal, to the side of `towards`.
    `extent` is the magnitude of the coordinates p was computed from (see RAY_OFFSET)."""
    scale = jnp.maximum(max_component(jnp.abs(p)), extent) * RAY_OFFSET
    side = jnp.where(jnp.dot(n_geom, towards) >= 0, 1.0, -1.0)
    return p + (side * scale) * n_geom


@jax.custom_jvp
def max_component(v):
    """The largest entry along the last axis (`jnp.max`), whose derivative is the tangent of the
    first largest entry. JAX's rule for `jnp.max` divides by how many entries equal the maximum,
    and XLA may compute the entries for that comparison in another kernel than the maximum, rounded
    otherwise (multiply-adds contracted differently): then none equals it, the count is 0, and 0 / 0
    is NaN on every lane, masked ones too. Found: reverse-mode gradients NaN on AVX-512 machines
    (tests/test_reverse.py), finite on AVX2, from `offset_origin`'s max |p|."""
    return jnp.max(v, axis=-1)


@max_component.defjvp
def _max_component_jvp(primals, tangents):
    (v,), (t,) = primals, tangents
    first = jnp.argmax(v, axis=-1)[..., None]
    return jnp.max(v, axis=-1), jnp.take_along_axis(t, first, axis=-1)[..., 0]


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
