"""Samplers and warps: chi-square tests against their pdfs, stratification, convergence rates,
and the key derivation's independence from how work is split."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.special import ndtr

from jaxrt.sampling import hashing, warps
from jaxrt.sampling.samplers import SAMPLERS, sample_2d

N_WARP = 200_000
ALPHA = 1e-3  # a correct warp fails a test with this probability; a wrong one fails with near certainty


def chi_square_p(observed, expected, min_expected=5.0):
    """p-value of Pearson's chi-square, pooling cells with small expectation (as Mitsuba's tests do)."""
    observed, expected = np.ravel(observed).astype(float), np.ravel(expected).astype(float)
    order = np.argsort(expected)
    observed, expected = observed[order], expected[order]
    small = np.cumsum(expected) < min_expected
    pooled_o = [observed[small].sum()] if small.any() else []
    pooled_e = [expected[small].sum()] if small.any() else []
    o = np.r_[pooled_o, observed[~small]]
    e = np.r_[pooled_e, expected[~small]]
    keep = e > 0
    assert np.all(o[~keep] == 0), "samples where the pdf is zero"
    chi2 = np.sum((o[keep] - e[keep]) ** 2 / e[keep])
    return stats.chi2.sf(chi2, keep.sum() - 1)


def uniforms(key, n=N_WARP):
    return jax.random.uniform(key, (n, 2))


def _bins_1d(x, edges, cdf):
    observed, _ = np.histogram(x, edges)
    return chi_square_p(observed, len(x) * np.diff(cdf(edges)))


def test_concentric_disk_is_uniform_on_the_disk(key):
    p = np.asarray(jax.jit(jax.vmap(warps.concentric_disk))(uniforms(key)))
    r2 = np.sum(p**2, axis=1)
    assert r2.max() <= 1 + 1e-6
    phi = np.arctan2(p[:, 1], p[:, 0])
    observed, _, _ = np.histogram2d(r2, phi, bins=[16, 32], range=[[0, 1], [-np.pi, np.pi]])
    assert chi_square_p(observed, np.full(observed.shape, len(p) / observed.size)) > ALPHA


def test_tent_matches_its_pdf(key):
    x = np.asarray(jax.jit(jax.vmap(warps.tent))(uniforms(key)[:, 0]))
    tent_cdf = lambda t: np.where(t < 0, 0.5 * (1 + t) ** 2, 1 - 0.5 * (1 - t) ** 2)
    assert np.abs(x).max() <= 1
    assert _bins_1d(x, np.linspace(-1, 1, 41), tent_cdf) > ALPHA


def test_truncated_gaussian_matches_its_pdf(key):
    sigma, radius = 0.5, 1.5
    x = np.asarray(jax.jit(jax.vmap(lambda u: warps.truncated_gaussian(u, sigma, radius)))(uniforms(key)[:, 0]))
    assert np.abs(x).max() <= radius
    z = 1 - 2 * ndtr(-radius / sigma)
    cdf = lambda t: (ndtr(np.clip(t, -radius, radius) / sigma) - ndtr(-radius / sigma)) / z
    assert _bins_1d(x, np.linspace(-radius, radius, 41), cdf) > ALPHA
    # the pdf integrates to one
    t = np.linspace(-radius, radius, 20001)
    assert np.trapezoid(np.asarray(warps.truncated_gaussian_pdf(t, sigma, radius)), t) == pytest.approx(1, rel=1e-6)


def _polar_about(axis, w):
    t, b = (np.asarray(v) for v in warps.frame(jnp.asarray(axis)))
    cos_t = w @ np.asarray(axis)
    return cos_t, np.arctan2(w @ b, w @ t)


@pytest.mark.parametrize("one_minus_cos_max", [1e-4, 0.3, 1.0, 2.0])
def test_uniform_cone_is_uniform_in_solid_angle(key, one_minus_cos_max):
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    w = np.asarray(jax.jit(jax.vmap(lambda u: warps.to_world(warps.uniform_cone(u, one_minus_cos_max), jnp.asarray(axis, jnp.float32))))(uniforms(key)))
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1, atol=1e-5)
    cos_t, phi = _polar_about(axis, w)
    cos_max = 1 - one_minus_cos_max
    assert cos_t.min() >= cos_max - 1e-5
    # uniform in solid angle = uniform in (cos theta, phi)
    observed, _, _ = np.histogram2d(1 - cos_t, phi, bins=[10, 24], range=[[0, one_minus_cos_max], [-np.pi, np.pi]])
    assert chi_square_p(observed, np.full(observed.shape, len(w) / observed.size)) > ALPHA


@pytest.mark.parametrize("exponent", [0.0, 1.0, 20.0, 500.0])
def test_phong_lobe_matches_its_pdf(key, exponent):
    axis = np.array([-0.6, 0.64, 0.48])
    axis /= np.linalg.norm(axis)
    w = np.asarray(jax.jit(jax.vmap(lambda u: warps.sample_phong_direction(u, jnp.asarray(axis, jnp.float32), exponent)))(uniforms(key)))
    cos_t, phi = _polar_about(axis, w)
    assert cos_t.min() >= -1e-6
    # marginal of cos theta: (e + 1) c^e on [0, 1], CDF c^(e+1); phi uniform and independent
    c_edges = np.linspace(0, 1, 21) ** (1 / (exponent + 1))  # equal-probability cells
    observed, _, _ = np.histogram2d(np.clip(cos_t, 0, 1), phi, bins=[c_edges, np.linspace(-np.pi, np.pi, 13)])
    assert chi_square_p(observed, np.full(observed.shape, len(w) / observed.size)) > ALPHA
    # the pdf integrates to one over the hemisphere (2 pi int_0^1 pdf(c) dc)
    c = np.linspace(0, 1, 200001)
    assert 2 * np.pi * np.trapezoid(np.asarray(warps.phong_lobe_pdf(jnp.asarray(c), exponent)), c) == pytest.approx(1, rel=1e-3)


# ---------------------------------------------------------------- samplers


@partial(jax.jit, static_argnums=(0, 2, 3))
def _points_jit(sampler, key, size, pixels, n, dim):
    f = lambda p, i: sample_2d(sampler, key, p, jnp.minimum(i, n - 1), n, dim)  # indices past n are cut off below
    return jax.vmap(lambda p: jax.vmap(lambda i: f(p, i))(jnp.arange(size, dtype=jnp.uint32)))(jnp.arange(pixels))


def _points(sampler, key, n, pixels=64, dim=7):
    """Points 0..n-1 of the n-point set of each pixel (one compile per sampler: n is traced)."""
    size = max(256, n)
    return np.asarray(_points_jit(sampler, key, size, pixels, jnp.uint32(n), jnp.uint32(dim)))[:, :n]


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_samplers_are_uniform_in_the_square(key, sampler):
    pts = _points(sampler, key, 64, pixels=512).reshape(-1, 2)
    assert pts.min() >= 0 and pts.max() < 1
    observed, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=16, range=[[0, 1], [0, 1]])
    assert chi_square_p(observed, np.full(observed.shape, len(pts) / observed.size)) > ALPHA


@pytest.mark.parametrize("sampler", ["stratified", "sobol"])
def test_stratified_and_sobol_put_one_point_in_each_stratum(key, sampler):
    n = 64
    pts = _points(sampler, key, n, pixels=16)
    for p in pts:
        assert len(set(map(tuple, (p * 8).astype(int)))) == n  # 8 x 8 cells
        assert len(set((p[:, 0] * n).astype(int))) == n  # 1D projections: one per 1/64
        assert len(set((p[:, 1] * n).astype(int))) == n
    if sampler == "sobol":  # a (0, 2)-sequence: also 4 x 16 and 16 x 4 elementary intervals
        for p in pts:
            assert len(set(map(tuple, (p * [4, 16]).astype(int)))) == n


def test_dimensions_and_pixels_are_decorrelated(key):
    a = _points("sobol", key, 256, pixels=1, dim=7)[0]
    b = _points("sobol", key, 256, pixels=1, dim=8)[0]
    c = _points("sobol", jax.random.key(99), 256, pixels=1, dim=7)[0]
    for other in (b, c):
        assert abs(np.corrcoef(a[:, 0], other[:, 0])[0, 1]) < 0.2
        assert not np.allclose(a, other)


def test_permutation_is_a_bijection_for_any_size():
    seeds = jnp.array([0, 1, 0xDEADBEEF], jnp.uint32)
    for n in (1, 2, 3, 7, 16, 100, 1000):
        perms = jax.jit(jax.vmap(lambda s: jax.vmap(lambda i: hashing.permute(i, jnp.uint32(n), s))(jnp.arange(n, dtype=jnp.uint32))))
        for p in np.asarray(perms(seeds)):
            assert sorted(p.tolist()) == list(range(n))


def test_sobol_matches_its_generator_matrices():
    """Independent construction: dimension 0 is the van der Corput sequence, dimension 1's generator
    matrix is Pascal's triangle mod 2 (binomial(j, i) mod 2), points in index (not Gray-code) order."""
    from math import comb

    bits = 12
    gx, gy = (np.asarray(v, np.float64) / 2**32 for v in jax.jit(jax.vmap(hashing.sobol_2d))(jnp.arange(2**bits, dtype=jnp.uint32)))
    for i in range(2**bits):
        digits = [(i >> j) & 1 for j in range(bits)]
        x = sum(d / 2 ** (j + 1) for j, d in enumerate(digits))
        y = sum((sum(comb(j, r) * digits[j] for j in range(bits)) % 2) / 2 ** (r + 1) for r in range(bits))
        assert (gx[i], gy[i]) == (x, y), i
    # every bit of the index: random 32-bit indices against the whole 32 x 32 matrix (column b has
    # bit 31 - r set where binomial(b, r) is odd), XORed column by column
    columns = [sum((comb(b, r) % 2) << (31 - r) for r in range(32)) for b in range(32)]
    index = np.random.default_rng(1).integers(0, 2**32, 4096, dtype=np.uint64)
    expect = np.zeros(len(index), np.uint64)
    for b in range(32):
        expect ^= np.where((index >> np.uint64(b)) & np.uint64(1), np.uint64(columns[b]), np.uint64(0))
    got = jax.jit(jax.vmap(hashing.sobol_2d))(jnp.asarray(index.astype(np.uint32)))[1]
    np.testing.assert_array_equal(np.asarray(got), expect.astype(np.uint32))


def test_scrambled_sobol_without_the_cancelling_reversals_is_the_written_out_composition():
    """`shuffled_sobol` leaves out bit reversals that cancel; it must be, bit for bit, the
    composition it stands for: Owen-scramble the index, take `sobol_2d` (checked above against
    the generator matrices), Owen-scramble each dimension. Random indices and seeds cover every
    bit; a wrong mask or shift direction changes about half the bits of most points."""
    from jaxrt.sampling.samplers import shuffled_sobol

    def composed(index, seed):
        x, y = hashing.sobol_2d(hashing.owen_scramble(index, hashing.combine(seed, 1)))
        return jnp.stack([hashing.to_unit(hashing.owen_scramble(x, hashing.combine(seed, 2))),
                          hashing.to_unit(hashing.owen_scramble(y, hashing.combine(seed, 3)))])

    rng = np.random.default_rng(3)
    index, seed = (jnp.asarray(rng.integers(0, 2**32, 8192, dtype=np.uint64).astype(np.uint32)) for _ in range(2))
    got = jax.jit(jax.vmap(shuffled_sobol))(index, seed)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jax.jit(jax.vmap(composed))(index, seed)))
    x_reversed, y_reversed = jax.jit(jax.vmap(hashing.sobol_2d_reversed))(index)
    x, y = jax.jit(jax.vmap(hashing.sobol_2d))(index)
    np.testing.assert_array_equal(np.asarray(x_reversed), np.asarray(jax.vmap(hashing.reverse_bits)(x)))
    np.testing.assert_array_equal(np.asarray(y_reversed), np.asarray(jax.vmap(hashing.reverse_bits)(y)))


def _rmse_slope(sampler, key, f, exact, counts=(16, 64, 256), pixels=64):
    errors = []
    for n in counts:
        pts = _points(sampler, key, n, pixels=pixels)
        estimates = f(pts[..., 0], pts[..., 1]).mean(axis=1)
        errors.append(np.sqrt(np.mean((estimates - exact) ** 2)))
    return np.polyfit(np.log(counts), np.log(errors), 1)[0]


def test_error_falls_as_n_to_the_minus_half_for_independent_and_faster_for_the_others(key):
    # a smooth integrand with a known integral over the unit square
    f = lambda x, y: np.exp(x) * np.cos(y)
    exact = (np.e - 1) * np.sin(1.0)
    slopes = {s: _rmse_slope(s, key, f, exact) for s in SAMPLERS}
    assert -0.6 < slopes["independent"] < -0.4, slopes
    assert slopes["stratified"] < -1.0, slopes
    assert slopes["sobol"] < -1.2, slopes


@pytest.mark.parametrize("n", [2, 3, 7, 12, 32, 45, 128, 2048])
def test_stratified_is_unbiased_for_any_point_count(key, n):
    # A corner of the square: an m x n grid with m * n > N would leave its last row's cells empty
    # for every key (32 points on 5 x 7 cells never reached x > 0.4, y > 6/7), a bias no seed averages out.
    pts = _points("stratified", key, n, pixels=max(64, 16384 // n))
    estimates = np.mean((pts[..., 0] >= 0.5) & (pts[..., 1] >= 0.9), axis=1)
    assert abs(estimates.mean() - 0.05) < 4 * estimates.std() / np.sqrt(len(estimates)) + 1e-3, estimates.mean()
    for p in pts[:4]:  # and one point in each 1/N of both axes
        assert len(set((p[:, 0] * n).astype(int))) == n and len(set((p[:, 1] * n).astype(int))) == n


@pytest.mark.parametrize("sampler", ["stratified", "sobol"])
def test_each_replicate_is_its_own_stratified_point_set(key, sampler):
    """Points n..2n-1 (replicate 1 of n-point replicates) are a complete stratified set of their
    own, randomized independently of replicate 0 (the variance estimate needs i.i.d. replicates)."""
    n = 16
    f = jax.jit(jax.vmap(lambda p: jax.vmap(lambda i: sample_2d(sampler, key, p, i, jnp.uint32(n), jnp.uint32(7)))(
        jnp.arange(4 * n, dtype=jnp.uint32))))
    pts = np.asarray(f(jnp.arange(64)))
    for p in pts:
        for r in range(4):
            rep = p[r * n:(r + 1) * n]
            assert len(set(map(tuple, (rep * 4).astype(int)))) == n  # 4 x 4 cells, one point each
    # independent randomizations: replicate 0's and 1's first coordinates are uncorrelated over pixels
    a, b = pts[:, :n, 0].ravel(), pts[:, n:2 * n, 0].ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < 4 / np.sqrt(len(a))  # |r| < 4 sigma of a null correlation
    assert not np.array_equal(pts[:, :n], pts[:, n:2 * n])
