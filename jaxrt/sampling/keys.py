"""The one place PRNG keys and sampler seeds are derived.

Every random number of a render is a function of (base key, pixel index, point index, dimension):
the point index says which sample of the pixel (and, for rays spawned along a path, which child
of which sample) and the dimension which decision (film position, lens, time, a light sample at
some bounce, ...). Nothing depends on tiles, batches or the order of work, so an image is identical
bit for bit whatever the tile size, tile order or device count. Keys are traced arrays: a new seed
never recompiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def pixel_key(key, pixel_index):
    return jax.random.fold_in(key, pixel_index)


def point_key(key, pixel_index, point_index, dimension):
    """Key of one (pixel, point, dimension): the independent sampler's source."""
    k = jax.random.fold_in(pixel_key(key, pixel_index), point_index)
    return jax.random.fold_in(k, dimension)


def dimension_seed(key, pixel_index, dimension):
    """A 32-bit seed shared by all points of one pixel in one dimension (randomizes a point set)."""
    k = jax.random.fold_in(jax.random.fold_in(pixel_key(key, pixel_index), jnp.uint32(0xFFFFFFFF)), dimension)
    return jax.random.bits(k, (), jnp.uint32)
