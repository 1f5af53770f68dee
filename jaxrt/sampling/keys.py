"""The one place PRNG keys and sampler seeds are derived.

Every random number of a render is a function of (base key, pixel index, point index, dimension):
the point index says which sample of the pixel (and, for rays spawned along a path, which child
of which sample) and the dimension which decision (film position, lens, time, a light sample at
some bounce, ...). The key is turned into two 32-bit words per pixel by one threefry call
(`pixel_seed`); everything after that is counter-based integer hashing of (seed, point,
dimension), which is cheap to run and to compile. Nothing depends on tiles, batches or the order
of work, so an image is identical whatever the tile size, tile order or device count. Keys are
traced arrays: a new seed never recompiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxrt.sampling.hashing import combine


def pixel_seed(key, pixel_index):
    """Two uint32 words for one pixel, from the render key."""
    return jax.random.bits(jax.random.fold_in(key, pixel_index), (2,), jnp.uint32)


def dimension_seed(seed, dimension):
    """A 32-bit seed shared by all points of one pixel in one dimension (randomizes a point set)."""
    return combine(combine(seed[0], dimension), seed[1])


def point_bits(seed, point, dimension):
    """32 hashed bits for one (pixel, point, dimension): the independent sampler's source."""
    return combine(combine(dimension_seed(seed, dimension), point), jnp.uint32(0x68E31DA4))
