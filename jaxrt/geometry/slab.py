"""The NaN-free ray-box slab test (device side, jax)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# Relative widening of the slab test's far distance: 1 + 2*gamma(3) (Ize 2013, pbrt-v4).
_EPS32 = np.finfo(np.float32).eps * 0.5
_GAMMA3 = 3 * _EPS32 / (1 - 3 * _EPS32)
SLAB_FAR_SCALE = float(1 + 2 * _GAMMA3)
# Direction components are clamped away from zero (as Embree does) so 1/d is finite.
MIN_DIRECTION_COMPONENT = 1e-18


def safe_denominator(x):
    """`x` clamped away from zero (|x| >= 1e-18, sign kept), for divisions by a ray's direction."""
    return jnp.where(jnp.abs(x) < MIN_DIRECTION_COMPONENT, jnp.where(x < 0, -1.0, 1.0) * MIN_DIRECTION_COMPONENT, x)


def safe_inverse(d):
    """1/d with components clamped to |d| >= 1e-18, so slab products never make inf*0 = NaN."""
    return 1.0 / safe_denominator(d)


def slab_entry(ox, oy, oz, ix, iy, iz, lo_x, lo_y, lo_z, hi_x, hi_y, hi_z, t_max):
    """Entry distance of a ray into a box, and whether it enters within [0, t_max].

    Components are separate arrays (structure of arrays: faster on XLA:CPU than `[..., 3]`).
    `ix, iy, iz` come from `safe_inverse`, so every product is finite: no NaN can arise, and an
    inverted (empty) box is never hit.
    """
    t0x = (lo_x - ox) * ix
    t1x = (hi_x - ox) * ix
    t0y = (lo_y - oy) * iy
    t1y = (hi_y - oy) * iy
    t0z = (lo_z - oz) * iz
    t1z = (hi_z - oz) * iz
    near = jnp.maximum(jnp.maximum(jnp.minimum(t0x, t1x), jnp.minimum(t0y, t1y)), jnp.minimum(t0z, t1z))
    far = jnp.minimum(jnp.minimum(jnp.maximum(t0x, t1x), jnp.maximum(t0y, t1y)), jnp.maximum(t0z, t1z))
    far = far * SLAB_FAR_SCALE
    near = jnp.maximum(near, 0.0)
    hit = (near <= far) & (near <= t_max)
    return near, hit
