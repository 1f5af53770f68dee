"""The fit's estimator on a model whose answer is known in closed form: the "cross" objective is
unbiased where the squared residual is not, and the sandwich standard errors match the spread of
the estimates over independent draws (so the 95% interval covers the truth 95% of the time).

The model has the mechanism that biases a focus fit: the render's noise grows with the parameter
(a larger aperture spreads a pixel's samples over more texture), and its Jacobian carries the same
noise. Pixel p of render k at parameter t is ``c_p t (1 + S z_kp)`` (z fixed per draw: common
random numbers), the target ``c_p T (1 + S_T w_p)``. The squared residual's minimum is
``T E[1 + S z] / E[(1 + S z)^2] = T / (1 + S^2)`` (half the truth at S = 1, a noise as large as
the signal, as an aperture derivative's is at a few samples); the cross objective's is T.
The fit's own solver (`jaxrt.fit._levenberg_marquardt`) runs on it, from a start 50% off.
"""

import numpy as np
import pytest

from jaxrt.fit import CROSS_RENDERS, Z95, _levenberg_marquardt, _Point

TRUTH, S, S_TARGET = 2.0, 1.0, 0.1
H, W = 32, 32  # 1,024 pixels, 3 channels each: 64 sandwich blocks of 4 x 4


class _Model:
    """What `_levenberg_marquardt` asks of a fit problem, for the linear model above."""

    def __init__(self, rng, renders: int):
        n = H * W * 3
        self.c = rng.uniform(0.2, 1.0, n)
        self.z = rng.normal(size=(renders, n))
        self.target = self.c * TRUTH * (1 + S_TARGET * rng.normal(size=n))
        self.steps = 0

    def evaluate(self, y):
        jac = (self.c * (1 + S * self.z))[..., None]  # (k, n, 1)
        r = jac[..., 0] * y[0] - self.target
        return _Point(np.asarray(y, np.float64), r, jac, None, (H, W))

    def record(self, point):
        pass


def _fit(seed: int, renders: int):
    model = _Model(np.random.default_rng(seed), renders)
    point, converged = _levenberg_marquardt(model, model.evaluate(np.array([1.5 * TRUTH])), 30, 0.01, 1e-9,
                                            (np.array([0.1]), np.array([10.0])))
    assert converged
    return point.y[0], point.covariance()[0][0]


@pytest.fixture(scope="module")
def draws():
    """200 independent draws of each objective: the estimates and their standard errors."""
    return {name: np.array([_fit(seed, renders) for seed in range(200)])
            for name, renders in (("squared", 1), ("cross", CROSS_RENDERS))}


def test_the_cross_objective_is_unbiased_where_the_squared_residual_is_not(draws):
    """Squared: the mean estimate is T / (1 + S^2) within 3 of its standard errors; cross: T
    within 3 standard errors of the mean (over 200 draws; a false failure about 1 in 370 each:
    the draws are seeded, so the outcome is fixed). The cross fit's mean is measured 2.007 (1.9
    standard errors of 0.19% from T); a 1% bias would be 5 of them and fail."""
    for name, want in (("squared", TRUTH / (1 + S**2)), ("cross", TRUTH)):
        est = draws[name][:, 0]
        sem = est.std(ddof=1) / np.sqrt(len(est))
        assert abs(est.mean() - want) < 3 * sem, (name, est.mean(), want, sem)
    assert abs(draws["squared"][:, 0].mean() / TRUTH - 1) > 0.05


def test_sandwich_standard_errors_match_the_spread_and_the_interval_covers_the_truth(draws):
    """The mean reported standard error is within 15% of the estimates' standard deviation over
    200 draws (that sd is itself uncertain by 5%: 3 sigma), and the 95% interval covers the truth
    in 90-99% of draws (binomial sd 1.5%: beyond 3 sd either way). Rejected, as measured on
    this model: the Gauss-Newton error s^2 (J^T J)^-1 the fit reported before, which leaves out
    the Jacobian's noise (its mean was 0.57x the spread; coverage 73%). Measured: 1.03x, 95.5%."""
    est, se = draws["cross"][:, 0], draws["cross"][:, 1]
    assert 0.85 < se.mean() / est.std(ddof=1) < 1.15, (se.mean(), est.std(ddof=1))
    covered = np.mean(np.abs(est - TRUTH) <= Z95 * se)
    assert 0.90 <= covered <= 0.99, covered
