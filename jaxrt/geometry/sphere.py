"""Ray-sphere intersection with the numerically robust quadratic (Haines et al., Ray Tracing Gems ch. 7).

Sphere rows are ``[cx, cy, cz, r]``. Directions are unit length.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxrt.geometry.ray import safe_sqrt


def _roots(o, d, c, r):
    fx, fy, fz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    b = fx * d[0] + fy * d[1] + fz * d[2]
    cc = fx * fx + fy * fy + fz * fz - r * r
    # Discriminant from the distance of the center to the ray line (no cancellation in b^2 - c).
    lx, ly, lz = fx - b * d[0], fy - b * d[1], fz - b * d[2]
    disc = r * r - (lx * lx + ly * ly + lz * lz)
    ok = disc >= 0
    q = -b - jnp.where(b >= 0, 1.0, -1.0) * safe_sqrt(disc)
    q_safe = jnp.where(q == 0, 1.0, q)
    t0 = jnp.where(q == 0, 0.0, cc / q_safe)
    t1 = q
    return ok, jnp.minimum(t0, t1), jnp.maximum(t0, t1)


def intersect_sphere(o, d, row, t_max):
    """Nearest root in (0, t_max) of the sphere `row` (4,). Returns (hit, t)."""
    ok, t_near, t_far = _roots(o, d, (row[0], row[1], row[2]), row[3])
    use_near = t_near > 0
    t = jnp.where(use_near, t_near, t_far)
    hit = ok & (t > 0) & (t < t_max)
    return hit, t


def evaluate_sphere(o, d, center, radius, t_search):
    """Differentiable re-evaluation of a known hit: (t, outward normal). Picks the root nearest `t_search`."""
    ok, t_near, t_far = _roots(o, d, center, radius)
    t = jnp.where(jnp.abs(t_near - t_search) <= jnp.abs(t_far - t_search), t_near, t_far)
    p = o + t * d
    n = (p - center) / radius
    return t, n
