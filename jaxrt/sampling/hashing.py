"""32-bit integer hashing, permutations and Owen scrambling as jnp uint32 arithmetic (wraps mod 2^32).

These are the building blocks of the stratified and low-discrepancy samplers. All are pure
functions of their integer inputs; seeds come from `keys.dimension_seed`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_u32 = lambda x: jnp.asarray(x, jnp.uint32)
_C = lambda c: jnp.uint32(c)


def mix(x):
    """A strong 32-bit finalizer (the "lowbias32" hash of C. Wellons)."""
    x = _u32(x)
    x = x ^ (x >> 16)
    x = x * _C(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * _C(0x846CA68B)
    return x ^ (x >> 16)


def combine(seed, value):
    """Hash of the pair (seed, value)."""
    return mix(_u32(seed) ^ (mix(value) + _C(0x9E3779B9) + (_u32(seed) << 6) + (_u32(seed) >> 2)))


def reverse_bits(x):
    x = _u32(x)
    x = ((x >> 1) & _C(0x55555555)) | ((x & _C(0x55555555)) << 1)
    x = ((x >> 2) & _C(0x33333333)) | ((x & _C(0x33333333)) << 2)
    x = ((x >> 4) & _C(0x0F0F0F0F)) | ((x & _C(0x0F0F0F0F)) << 4)
    x = ((x >> 8) & _C(0x00FF00FF)) | ((x & _C(0x00FF00FF)) << 8)
    return (x >> 16) | (x << 16)


def to_unit(bits):
    """uint32 -> float32 in [0, 1): the top 24 bits, exactly representable."""
    return (_u32(bits) >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)


def permute(i, n, seed):
    """Element `i` of a pseudo-random permutation of ``0 .. n-1`` (Kensler 2013, cycle walking).

    A bijection of [0, n) for every `seed`; `n` may be traced. Expected trips < 2.
    """
    i, n, p = _u32(i), _u32(n), _u32(seed)
    w = n - 1
    for s in (1, 2, 4, 8, 16):
        w = w | (w >> s)

    def hash_once(i):
        i = i ^ p
        i = i * _C(0xE170893D)
        i = i ^ (p >> 16)
        i = i ^ ((i & w) >> 4)
        i = i ^ (p >> 8)
        i = i * _C(0x0929EB3F)
        i = i ^ (p >> 23)
        i = i ^ ((i & w) >> 1)
        i = i * (_C(1) | (p >> 27))
        i = i * _C(0x6935FA69)
        i = i ^ ((i & w) >> 11)
        i = i * _C(0x74DCB303)
        i = i ^ ((i & w) >> 2)
        i = i * _C(0x9E501CC3)
        i = i ^ ((i & w) >> 2)
        i = i * _C(0xC860A3DF)
        i = i & w
        return i ^ (i >> 5)

    i = jax.lax.while_loop(lambda j: j >= n, hash_once, hash_once(i))
    return (i + p) % jnp.maximum(n, _C(1))


def laine_karras(x, seed):
    """A bit permutation in which each bit is flipped depending only on lower bits: the
    Laine-Karras construction with N. Vegdahl's improved constants (2021). Burley's (2020)
    original constants were measured here to leave 16 x 16 cell counts of pooled Owen-scrambled
    Sobol points over-dispersed (chi-square 391 on 255 dof where ~190 is expected) for some seeds."""
    x, seed = _u32(x), _u32(seed)
    x = x ^ (x * _C(0x3D20ADEA))
    x = x + seed
    x = x * ((seed >> 16) | _C(1))
    x = x ^ (x * _C(0x05526C56))
    return x ^ (x * _C(0x53A22864))


def owen_scramble(x, seed):
    """Nested uniform (Owen) scrambling of a 32-bit fixed-point value in [0, 1) (Burley 2020)."""
    return owen_scramble_reversed(reverse_bits(x), seed)


def owen_scramble_reversed(x_reversed, seed):
    """`owen_scramble` of the value whose bit reversal is `x_reversed` (one reversal fewer)."""
    return reverse_bits(laine_karras(x_reversed, seed))


def sobol_2d(index):
    """The first two Sobol dimensions of `index` as 32-bit fixed-point values.

    The second dimension's generator matrix is Pascal's triangle mod 2: column b (the direction
    number v_b = v_(b-1) ^ (v_(b-1) >> 1), v_0 = 2^31) has bit 31 - j set iff C(b, j) is odd, that
    is iff the bits of j are a subset of the bits of b (Lucas). So with x = reverse_bits(index),
    bit p of y is the XOR of the bits q of x with q a subset of p: a subset-sum transform over the
    five bits of a bit position, five shift-and-XOR steps instead of a select per bit of the index.
    The same bits as XORing the columns (tests/test_sampling.py checks all 32 bits against the
    matrix built from binomials); the program is smaller (the reverse test scene's optimized render
    held 950 instructions of the per-bit form)."""
    index = _u32(index)
    x = reverse_bits(index)
    y = x
    for k, mask in enumerate((0xAAAAAAAA, 0xCCCCCCCC, 0xF0F0F0F0, 0xFF00FF00, 0xFFFF0000)):
        y = y ^ ((y << (1 << k)) & _C(mask))
    return x, y


def sobol_2d_reversed(index):
    """`sobol_2d` of `index` with both outputs bit-reversed, without a reversal: the first
    dimension reversed is `index` itself, the second is the subset-sum transform conjugated by
    the reversal (shifts right, masks reversed). Owen scrambling starts by reversing its input,
    so a scrambled Sobol point starts here (`samplers.shuffled_sobol`)."""
    y = _u32(index)
    for k, mask in enumerate((0x55555555, 0x33333333, 0x0F0F0F0F, 0x00FF00FF, 0x0000FFFF)):
        y = y ^ ((y >> (1 << k)) & _C(mask))
    return _u32(index), y
