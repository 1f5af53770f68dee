"""The per-pixel variance of the mean (EXR `variance.*`, adaptive sampling, the Mitsuba z-test)
against the truth it estimates: the spread of the pixel's mean across independent keys."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt.render import pixel_moments, replicate_variance

from conftest import REPO

N_KEYS, SIDE, SPP = 128, 12, 16


@pytest.fixture(scope="module")
def cornell():
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "cornell_area_light.toml"))
    return jaxrt.compile_scene(scene, width=SIDE, height=SIDE)


def moments_over_keys(c, options, seed=7):
    """Per key, per pixel (N_KEYS, P, 3): the mean and the variance estimate of one render."""
    ids = jnp.arange(SIDE * SIDE, dtype=jnp.int32)
    moments = jax.jit(jax.vmap(lambda k: pixel_moments(c.arrays, c.camera, k, ids, 0, options.spp, options)))
    total, total_sq = (np.asarray(x, np.float64) for x in moments(jax.random.split(jax.random.key(seed), N_KEYS)))
    count = np.full(SIDE * SIDE, options.spp)
    est = np.array([replicate_variance(t, t2, count, options.replicate_size)[1] for t, t2 in zip(total, total_sq)])
    return total / options.spp, est


@pytest.mark.parametrize("sampler", ["independent", "stratified", "sobol"])
def test_variance_estimate_matches_the_spread_across_keys(cornell, sampler):
    options = jaxrt.RenderOptions(spp=SPP, max_depth=1, sampler=sampler, replicates=4)  # 4 of 4 for stratified / sobol
    means, est = moments_over_keys(cornell, options)
    across = means.var(axis=0, ddof=1)  # the truth, 127 degrees of freedom per pixel
    varying = across > 1e-10
    ratio = est.mean(axis=0)[varying] / across[varying]
    geo_mean = float(np.exp(np.mean(np.log(ratio))))
    # Over 4 disjoint sets of 128 keys the geometric mean of the per-pixel ratios (372 pixel
    # channels) was 0.985..1.033 for every sampler (sd ~0.017), so [0.9, 1.1] fails by chance
    # less than once in 10^8. It rejects the former i.i.d. formula on correlated samples (9-15x
    # on this scene, experiments/variance.py), a variance divided by k instead of k - 1 (0.75x)
    # and one of the sum instead of the mean (16x).
    assert 0.9 < geo_mean < 1.1, (sampler, geo_mean)
    # and pixel by pixel, not just on the whole: the per-pixel ratio has sd ~0.13 (127 dof for
    # the truth, heavy-tailed light samples); 10th-90th percentiles measured 0.81..1.25
    assert 0.65 < np.quantile(ratio, 0.1) and np.quantile(ratio, 0.9) < 1.5, np.quantile(ratio, [0.1, 0.9])


def test_one_replicate_reports_no_variance(cornell):
    """With a single randomization (the default) there is no honest estimate: inf, not a number
    that looks like one, and no variance channels in the EXR; adaptive sampling refuses it."""
    options = jaxrt.RenderOptions(spp=4, max_depth=1, sampler="sobol")
    assert options.replicates == 1 and options.replicate_size == 4
    result = jaxrt.render_tiles(cornell.arrays, cornell.camera, jax.random.key(0), options)
    assert np.all(np.isinf(result.variance)) and np.all(np.isfinite(result.image))
    assert set(result.exr_channels()) == {"spp"}
    with pytest.raises(ValueError, match="replicates >= 2"):
        jaxrt.render_tiles(cornell.arrays, cornell.camera, jax.random.key(0), options, adaptive=jaxrt.AdaptiveOptions())
    with pytest.raises(jaxrt.SceneError, match="render.replicates"):
        jaxrt.RenderSettings.from_dict({"adaptive_error": 0.1, "replicates": 1}, "render")
    auto, _ = jaxrt.options_from_settings(jaxrt.RenderSettings.from_dict({"adaptive_error": 0.1, "spp": 8}, "render"))
    assert auto.replicates == 4 and auto.replicate_size == 2


def test_replicate_size_is_spp_over_the_largest_divisor_not_above_replicates():
    size = lambda spp, r, sampler="sobol": jaxrt.RenderOptions(spp=spp, replicates=r, sampler=sampler).replicate_size
    assert size(16, 4) == 4 and size(12, 5) == 3 and size(7, 4) == 7 and size(2, 4) == 1 and size(16, 1) == 16
    assert size(16, 4, "independent") == 1  # i.i.d. samples: each is its own replicate
