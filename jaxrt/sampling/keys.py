"""The one place PRNG keys are derived.

A sample's key is ``fold_in(fold_in(key, pixel_index), sample_index)``, so every number a pixel
uses depends only on (key, pixel, sample): the image is identical bit for bit whatever the tile
size, tile order or batch size. Keys are traced, so a new seed never recompiles.
"""

from __future__ import annotations

import jax


def sample_key(key, pixel_index, sample_index):
    return jax.random.fold_in(jax.random.fold_in(key, pixel_index), sample_index)


def sample_uniforms(key, pixel_index, sample_index, count: int):
    """`count` uniforms in [0, 1) for one (pixel, sample)."""
    return jax.random.uniform(sample_key(key, pixel_index, sample_index), (count,))
