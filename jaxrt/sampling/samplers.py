"""Samplers: 2D points in [0, 1)^2 for (pixel, point index, dimension), from the render key.

* ``independent``: every number hashed from its own (pixel, point, dimension) (`keys.point_bits`). Error ~ N^-1/2.
* ``stratified``: multi-jittered sampling (Chiu, Shirley & Wang 1994) of the ``n_points`` points of
  a dimension: an m x n grid of strata (m the largest divisor of N not above sqrt(N), n = N / m,
  so every cell holds one point; a prime N is 1 x N, still one point per 1/N of each axis) that is also
  stratified in each 1D projection, with per-pixel, per-dimension random permutations of the point
  index (Kensler's hashed permutations). Each column and row is shuffled independently: Kensler's
  correlated variant (one shuffle for all) was measured here to converge as N^-0.75 on a smooth
  integrand, this one as N^-1.1.
* ``sobol``: Owen-scrambled, index-shuffled 2D Sobol points, one independent randomization per
  dimension ("padded" as in pbrt-v4; hash-based scrambling after Burley 2020). Best for powers of
  two; it is progressive, so it needs no point count.

Sampling functions elsewhere take these uniforms, never keys. ``n_points`` is the size of one
*replicate*'s point set in that dimension (`RenderOptions.replicate_size` for camera decisions;
that times the branching for children). Point ``p`` is point ``p % n_points`` of replicate
``p // n_points``, and every replicate is an independent randomization (its own scrambling
seed), so the means of a pixel's replicates are i.i.d. and their spread is an unbiased
estimate of the variance of the pixel's mean: the randomized-QMC estimate (Owen 1997, L'Ecuyer
2018). The samples of one replicate are correlated (that is the point of stratification), so
their own spread says nothing about the mean's variance (measured 9-15x too large on the Cornell
box at 16-64 spp, experiments/variance.py). The
independent sampler ignores ``n_points``: its points are i.i.d. already.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxrt.options import SAMPLER_NAMES as SAMPLERS  # the names are defined once, with the options
from jaxrt.sampling import hashing as h
from jaxrt.sampling.keys import dimension_seed, pixel_seed, point_bits


def sample_2d(sampler: str, key, pixel, point, n_points, dimension):
    """Two uniforms in [0, 1) for point `point` (of replicates of `n_points`) in `dimension` of pixel `pixel`."""
    return sample_2d_seeded(sampler, pixel_seed(key, pixel), point, n_points, dimension)


def sample_2d_seeded(sampler: str, seed, point, n_points, dimension):
    """`sample_2d` from the pixel's seed (`keys.pixel_seed`), computed once per pixel."""
    return jax.lax.optimization_barrier(_sample_2d_seeded(sampler, seed, point, n_points, dimension))


def _sample_2d_seeded(sampler: str, seed, point, n_points, dimension):
    if sampler == "independent":
        bits = point_bits(seed, point, dimension)
        return jnp.stack([h.to_unit(h.mix(bits)), h.to_unit(h.mix(bits ^ jnp.uint32(0x9E3779B9)))])
    point = jnp.asarray(point, jnp.uint32)
    size = jnp.maximum(jnp.asarray(n_points, jnp.uint32), jnp.uint32(1))
    replicate = point // size
    dim_seed = h.combine(dimension_seed(seed, dimension), replicate)  # each replicate its own randomization
    if sampler == "stratified":
        return multi_jittered(point - replicate * size, size, dim_seed)
    if sampler == "sobol":
        return shuffled_sobol(point - replicate * size, dim_seed)
    raise ValueError(f"unknown sampler {sampler!r}; expected one of {', '.join(SAMPLERS)}")


def multi_jittered(s, count, seed):
    """Point `s` of `count` multi-jittered points."""
    count = jnp.maximum(jnp.asarray(count, jnp.uint32), jnp.uint32(1))
    m = jnp.maximum(jnp.floor(jnp.sqrt(count.astype(jnp.float32))).astype(jnp.uint32), jnp.uint32(1))
    m = jnp.where(m * m > count, m - 1, m)  # guard sqrt rounding
    # m x n must be exactly count: with m * n > count the last row's cells would stay empty for
    # every key and the rest carry their weight (measured: 32 and 2048 points biased)
    m = jax.lax.while_loop(lambda m: count % m != 0, lambda m: m - 1, m)
    n = count // m
    s = h.permute(s, count, h.combine(seed, 1))
    sx = h.permute(s % m, m, h.combine(h.combine(seed, 2), s // m))  # a shuffle per row
    sy = h.permute(s // m, n, h.combine(h.combine(seed, 3), s % m))  # and per column
    jx = h.to_unit(h.combine(h.combine(seed, 4), s))
    jy = h.to_unit(h.combine(h.combine(seed, 5), s))
    mf, nf = m.astype(jnp.float32), n.astype(jnp.float32)
    x = ((s % m).astype(jnp.float32) + (sy.astype(jnp.float32) + jx) / nf) / mf
    y = ((s // m).astype(jnp.float32) + (sx.astype(jnp.float32) + jy) / mf) / nf
    one_minus = jnp.float32(1.0 - 2.0**-24)
    return jnp.minimum(jnp.stack([x, y]), one_minus)


def shuffled_sobol(index, seed):
    """Owen-scrambled 2D Sobol point of a shuffled index (Burley 2020, "shuffled scrambled Sobol"):
    ``owen_scramble(d, seed 2, 3)`` of the dimensions d of ``sobol_2d(owen_scramble(index, seed 1))``.
    Written with the bit reversals that cancel left out (`owen_scramble` is reverse, Laine-Karras,
    reverse; `owen_scramble_reversed`, `sobol_2d_reversed`): four reversals instead of seven, the same bits
    (tests/test_sampling.py compares it with the composition)."""
    index = h.owen_scramble(index, h.combine(seed, 1))
    x_reversed, y_reversed = h.sobol_2d_reversed(index)
    return jnp.stack([h.to_unit(h.owen_scramble_reversed(x_reversed, h.combine(seed, 2))),
                      h.to_unit(h.owen_scramble_reversed(y_reversed, h.combine(seed, 3)))])
