"""Recover camera parameters (focus distance and aperture by default) from a target image.

``fit_focus(compiled, target, key=key)``:

1. **Multi-start.** A grid of starting points (log-spaced within `bounds`) is rendered as one
   sweep (`jaxrt.sweep`, one compiled program), and the one closest to the target is kept: a far
   initial guess does not trap the local solver.
2. **Levenberg-Marquardt**, stepped from the host, on per-pixel residuals with forward-mode
   Jacobians through the whole renderer (the traversal finds each hit, a loop-free re-evaluation
   carries the derivatives). Positive parameters are fitted as logarithms, so steps are relative
   and they stay positive. The keys are fixed during the fit (common random numbers): the
   objective is a smooth function of the parameters, not a new noise draw at every step.
3. **Derivative-free fallback.** Where the Jacobian carries no information about a parameter
   (e.g. the focus distance of a pinhole image) or the solver does not converge, Nelder-Mead
   (optimistix) on the same objective takes over.

**The objective** (``objective=``):

* ``"cross"`` (the default): the fit renders its samples as `CROSS_RENDERS` images with
  independent keys, and minimises the mean over pairs of them of the sum of the products of their
  residuals, ``sum (I_i - T) (I_j - T)``, i != j. Its expectation is ``sum (E[I] - T)^2`` plus a
  constant: the squared error of the noise-free image. The squared residual of one render also
  pays for that render's own variance, which depends on the parameters (a larger aperture
  spreads each pixel's samples over more texture), so its minimum moves with the fit's noise.
  Likewise the gradient pairs each render's Jacobian with the other renders' residuals, so the
  Jacobian's noise does not correlate with the residual it multiplies.
* ``"squared"``: one render with `key`, ``sum (I - T)^2``. Exact for a target that the fit's
  own key rendered (its noise is then common to both), biased by the fit's noise otherwise.

**Error bars** are the sandwich (robust) covariance of the estimating equation g(y) = 0,
``H^-1 M H^-1``: H the Gauss-Newton matrix, M the sum over blocks of pixels of the outer products
of each block's share of g. Each block's share carries the fit's own noise (both renders and
their Jacobians) and the target's, so the interval covers the truth at its stated rate where the
scene is right (measured over 20 keys in experiments/fit.py) instead of measuring only how well
a noise-free image would pin the parameters down.

**Stopping.** Levenberg-Marquardt stops when a step moves every parameter by less than `stop`
times its standard error: further steps only dither at the noise scale.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxrt.errors import JaxrtError
from jaxrt.options import RenderOptions
from jaxrt.params import apply, parameter, prepare
from jaxrt.render import render
from jaxrt.scene.compile import CompiledScene
from jaxrt.signals import nothing_to_keep
from jaxrt.sweep import sweep

_log = logging.getLogger(__name__)

POSITIVE = ("camera.focus_distance", "camera.aperture", "camera.fov")
DEFAULT_PARAMS = ("camera.focus_distance", "camera.aperture")
EXPOSURE = "exposure"  # the image scale fitted with `fit_exposure=True` (a name in the result, not a scene path)
OBJECTIVES = ("cross", "squared")
NELDER_MEAD_ATOL = 1e-6  # on the simplex's (log) parameters and on the objective
Z95 = 1.959964  # the two-sided 95% normal quantile: `FitResult.interval`
CROSS_RENDERS = 2  # the "cross" objective's independent renders (spp // 2 samples each; measured: 4 and 8 were no better)
# The multi-start only ranks a coarse grid (starts 1.7x apart), by an objective that noise does not
# bias: it renders 1/MULTISTART_THINNING of the fit's samples (measured at 192x128, 16 spp, a
# 69k-triangle mesh: 25 starts took 15.9 s of a 29 s fit at full samples, 6.5 s of 21 s at 1/4,
# and picked the same start).
MULTISTART_THINNING = 4
BLOCK = 4  # the sandwich's blocks are BLOCK x BLOCK compared pixels: a tent or gaussian filter correlates neighbours


@dataclass
class FitResult:
    values: dict  # path -> fitted value (and "exposure" with fit_exposure=True)
    stderr: dict  # path -> standard error (nan where the image does not determine it)
    start: dict  # path -> the start the local solver used (best of the multi-start grid)
    rmse: float  # per-pixel-channel residual at the fit (the first render's)
    method: str  # "levenberg-marquardt" or "nelder-mead"
    steps: int  # renders with derivatives the local solver asked for (each costs one)
    seconds: float
    image: np.ndarray  # the render at the fitted values (the mean of the fit's renders, times the exposure)
    history: list  # (step, rmse, {path: value}) per accepted solver step
    warnings: list = dataclasses.field(default_factory=list)  # why the values may not be the truth (see `_diagnose`)
    interval: dict = dataclasses.field(default_factory=dict)  # path -> (lo, hi): 95% (log scale for positive ones)
    objective: str = "cross"


def _check_image(image, size, where: str, channels: int | None = 3) -> np.ndarray:
    """An (H, W, 3) image (channels=None: (H, W)) at the camera's size (H, W), finite."""
    t = np.asarray(image, np.float32)
    form = "(H, W, 3) image" if channels else "(H, W) array"
    if t.ndim != (3 if channels else 2) or (channels and t.shape[2] != channels):
        raise JaxrtError(f"{where}: expected an {form}, got shape {t.shape}")
    if t.shape[:2] != size:
        raise JaxrtError(f"{where}: the image is {t.shape[1]}x{t.shape[0]} but the camera renders {size[1]}x{size[0]}; "
                         "compile the scene at the target's size")
    if not np.all(np.isfinite(t)):
        raise JaxrtError(f"{where}: the image has non-finite pixels")
    return t


def fit_focus(compiled: CompiledScene, target, *, key, init: dict | None = None, params=DEFAULT_PARAMS,
              bounds: dict | None = None, options: RenderOptions = RenderOptions(spp=4), multistart: int = 5,
              max_steps: int = 30, objective: str = "cross", mask=None, fit_exposure: bool = False,
              stop: float = 0.1, rtol: float = 1e-5, pool: int = 1, verbose: bool = True) -> FitResult:
    """Fit `params` (parameter paths, see `jaxrt.params`) so that the render matches `target`
    ((H, W, 3) linear radiance at the camera's resolution; compile the scene at that size).

    `init` {path: value} defaults to the scene's values; `bounds` {path: (lo, hi)} to
    (init / 3, init * 3) (an aperture of 0 uses 0.04 as init for the bounds). `multistart` starting
    values per parameter (their grid is rendered as one sweep; 1 = start at `init`).

    `objective` "cross" renders `options.spp` as `CROSS_RENDERS` independent renders of
    spp // CROSS_RENDERS samples (at least 1) and is unbiased by the fit's own noise; "squared"
    renders once with `key` (see the module docstring). `mask`: (H, W) weights in [0, 1] (0: the
    pixel is not compared). `fit_exposure` fits a scale factor of the render too (result path "exposure"; a photograph
    or another renderer's image is rarely at jaxrt's exposure), started at its least-squares
    value. `pool` > 1 compares pool x pool block means instead of pixels.

    Levenberg-Marquardt stops when a step moves every (log) parameter by less than `stop` times
    its standard error or `rtol` (relative), or after `max_steps` renders with derivatives.

    Progress (the multi-start's best, each step's RMSE and values) is logged at INFO and the
    result's warnings at WARNING on the `jaxrt.fit` logger (the CLI shows them; `verbose=False`
    logs neither); nothing is printed."""
    if not isinstance(pool, int) or pool < 1:
        raise JaxrtError(f"fit pool: expected an integer >= 1, got {pool!r}")
    if objective not in OBJECTIVES:
        raise JaxrtError(f"fit objective: expected one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if not isinstance(max_steps, int) or max_steps < 1:
        raise JaxrtError(f"fit max_steps: expected an integer >= 1, got {max_steps!r}")
    if not (stop >= 0 and rtol >= 0):
        raise JaxrtError(f"fit stop and rtol: expected values >= 0, got {stop!r} and {rtol!r}")
    t0 = time.perf_counter()
    camera = compiled.camera
    size = (camera.height, camera.width)
    target = _check_image(target, size, "fit target")
    weight = np.ones(size, np.float32) if mask is None else _check_image(mask, size, "fit mask", channels=None)
    if not (np.all((weight >= 0) & (weight <= 1)) and weight.any()):
        raise JaxrtError("fit mask: expected weights in [0, 1], not all 0")
    resolved = [parameter(compiled, p) for p in params]
    if any(p.shape for p in resolved):
        raise JaxrtError("fit_focus fits scalar parameters (focus distance, aperture, field of view)")
    init = dict(init or {})
    if EXPOSURE in init and not fit_exposure:
        raise JaxrtError("fit init: 'exposure' is fitted only with fit_exposure=True")
    given_bounds = dict(bounds or {})
    init_values = {p.path: float(init.get(p.path, p.get(compiled.arrays, compiled.camera))) for p in resolved}
    bounds = {p.path: _bounds(p.path, init_values[p.path], given_bounds.get(p.path)) for p in resolved}
    for p in resolved:  # the scene file's rules hold for every value the fit may visit
        p.check(init_values[p.path], f"fit init {p.path} ({init_values[p.path]:.6g})")
        for end, value in zip(("lower", "upper"), bounds[p.path]):
            p.check(value, f"fit bounds {p.path}: the {end} bound ({value:.6g})")

    # a lens (and whatever else the values need) is compiled whatever value the fit visits
    hi_values = [np.array([bounds[p.path][1]], np.float32) for p in resolved]
    arrays, cam = prepare(compiled, resolved, hi_values)
    compiled_fit = dataclasses.replace(compiled, arrays=arrays, camera=cam)
    renders = CROSS_RENDERS if objective == "cross" else 1
    each = dataclasses.replace(options, spp=max(1, options.spp // renders),
                               tile_size=min(options.tile_size, max(camera.width, camera.height)))
    keys = jax.random.split(key, renders) if renders > 1 else key[None]
    programs = _fit_programs(resolved, each, pool, renders)
    problem = _Problem(resolved, [p.path in POSITIVE for p in resolved], fit_exposure, programs,
                       (arrays, cam, keys, jnp.asarray(weight)), _pool(target * weight[..., None], pool).astype(np.float64),
                       verbose)

    start = [init_values[p.path] for p in resolved]
    if multistart > 1:
        coarse = dataclasses.replace(each, spp=max(1, each.spp // MULTISTART_THINNING))
        start = _multistart(problem, compiled_fit, coarse, keys, [bounds[p.path] for p in resolved], multistart)
    rendered = None  # the start's renders, where the exposure's start needs them first
    if fit_exposure:
        if EXPOSURE not in init:
            rendered = problem.renders(problem.to_y(start + [1.0]))
        exposure = float(init[EXPOSURE]) if EXPOSURE in init else problem.best_exposure(rendered[0])
        if not exposure > 0:
            raise JaxrtError(f"fit init exposure: expected a value > 0, got {exposure!r}" if EXPOSURE in init else
                             f"fit exposure: the least-squares start is {exposure:.4g}, not > 0 (is the render "
                             "black where the target is not, or the mask empty of both?)")
        start.append(exposure)
        bounds[EXPOSURE] = _bounds(EXPOSURE, exposure, given_bounds.get(EXPOSURE))
    paths = problem.paths
    box = tuple(problem.to_y([bounds[p][k] for p in paths]) for k in (0, 1))
    first = problem.evaluate(problem.to_y(start), rendered)
    point, converged = _levenberg_marquardt(problem, first, max_steps, stop, rtol, box)
    method, steps = "levenberg-marquardt", problem.steps
    informative = _informative(point.mean_jacobian)
    if not informative.all() or not converged:
        why = ("the image does not depend on " + ", ".join(p for p, ok in zip(paths, informative) if not ok)
               if not informative.all() else f"Levenberg-Marquardt did not converge in {max_steps} steps")
        point, nm_steps = _fallback(problem, first, point, box, why)
        method, steps = "nelder-mead", steps + nm_steps

    values = problem.to_values(point.y)
    se_y, corr = point.covariance()
    stderr = [float(np.exp(v) * s) if pos else float(s) for v, s, pos in zip(point.y, se_y, problem.positive)]
    with np.errstate(over="ignore"):  # an undetermined parameter's interval is (0, inf)
        interval = [tuple(float(np.exp(v + z * s)) if pos else float(v + z * s) for z in (-Z95, Z95))
                    for v, s, pos in zip(point.y, se_y, problem.positive)]
    warnings = _diagnose(paths, values, stderr, corr, [bounds[p] for p in paths])
    if verbose:
        for w in warnings:
            _log.warning("fit: %s", w)
    named = lambda xs: dict(zip(paths, xs))
    return FitResult(named(values), named(stderr), named(start), point.rmse, method, steps, time.perf_counter() - t0,
                     point.image, problem.history, warnings, named(interval), objective)


@dataclass
class _Point:
    """The fit's renders at y: residuals r (k, n) and Jacobians J (k, n, p) of its k renders (1 or
    2, with independent keys) over the n compared pixel channels, (h, w) compared pixels."""

    y: np.ndarray
    r: np.ndarray
    jac: np.ndarray
    image: np.ndarray
    shape: tuple

    @property
    def loss(self) -> float:  # the mean over pairs of renders of r_i . r_j ("cross"), r . r ("squared")
        return float(_pairs(self.r[..., None], self.r[..., None])[0, 0])

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.r[0] ** 2)))

    @property
    def mean_jacobian(self):
        return self.jac.mean(axis=0)

    @property
    def gradient(self):  # half the loss's gradient: each Jacobian meets the other renders' residuals
        return _pairs(self.jac, self.r[..., None])[:, 0]

    @property
    def hessian(self):
        """The Gauss-Newton matrix, from the renders' Jacobians crossed (its expectation is the
        noise-free one); the mean Jacobian's where that is not positive definite."""
        h = _pairs(self.jac, self.jac)
        if np.linalg.eigvalsh(h)[0] > 1e-12 * max(np.trace(h), 1e-300):
            return h
        j = self.mean_jacobian
        return j.T @ j

    def covariance(self):
        """Standard errors of y and the estimates' correlations: the sandwich H^-1 M H^-1, M from
        BLOCK x BLOCK blocks of compared pixels (nan where the image does not determine y)."""
        p = self.y.size
        if not _informative(self.mean_jacobian).all():
            return np.full(p, np.nan), np.full((p, p), np.nan)
        h, w = self.shape
        share = _pairs(self.jac, self.r[..., None], per_row=True)[..., 0]  # each pixel channel's share of g: (n, p)
        share = share.reshape(h, w, 3, p).sum(axis=2)
        b = BLOCK if (h // BLOCK) * (w // BLOCK) >= 10 * p else 1
        hb, wb = -(-h // b) * b, -(-w // b) * b
        padded = np.zeros((hb, wb, p))
        padded[:h, :w] = share
        blocks = padded.reshape(hb // b, b, wb // b, b, p).sum(axis=(1, 3)).reshape(-1, p)
        m = blocks.T @ blocks * len(blocks) / max(len(blocks) - p, 1)
        try:
            h_inv = np.linalg.inv(self.hessian)
        except np.linalg.LinAlgError:
            return np.full(p, np.nan), np.full((p, p), np.nan)
        cov = h_inv @ m @ h_inv
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return se, cov / np.maximum(np.outer(se, se), 1e-300)


def _pairs(a, b, per_row: bool = False):
    """The mean over ordered pairs i != j of the k renders of a_i^T b_j ((k, n, p) and (k, n, q)
    -> (p, q)), or with `per_row` of the rows' products ((n, p, q)); a_0^T b_0 for one render.
    Each factor then comes from a render independent of the other's."""
    k = a.shape[0]
    if per_row:
        both, same = np.einsum("np,nq->npq", a.sum(0), b.sum(0)), np.einsum("knp,knq->npq", a, b)
    else:
        both, same = a.sum(0).T @ b.sum(0), np.einsum("knp,knq->pq", a, b)
    return same if k == 1 else (both - same) / (k * (k - 1))


@dataclass
class _Problem:
    """One fit: its parameters (fitted as y: logarithms of the positive ones, then the exposure's),
    compiled programs and their arguments, the target, and the history of solver steps."""

    resolved: list
    scene_positive: list
    exposure: bool
    programs: "_FitPrograms"
    args: tuple  # (arrays, camera, keys (k,), mask)
    target: np.ndarray  # (h, w, 3) compared target (masked, pooled), float64
    verbose: bool
    history: list = dataclasses.field(default_factory=list)
    steps: int = 0

    @property
    def paths(self) -> list:
        return [p.path for p in self.resolved] + ([EXPOSURE] if self.exposure else [])

    @property
    def positive(self) -> list:
        return self.scene_positive + ([True] if self.exposure else [])

    def to_y(self, values):
        return np.array([np.log(x) if pos else x for x, pos in zip(values, self.positive)], np.float64)

    def to_values(self, y):
        return [float(np.exp(v)) if pos else float(v) for v, pos in zip(np.asarray(y), self.positive)]

    def renders(self, y):
        """(compared renders (k, n), their Jacobians (k, n, p_scene), mean full image) at y."""
        n = len(self.resolved)
        jac, (compared, image) = self.programs.jacobian(jnp.asarray(y[:n], jnp.float32), self.args)
        k = compared.shape[0]
        return (np.asarray(compared, np.float64).reshape(k, -1), np.asarray(jac, np.float64).reshape(k, -1, n),
                np.asarray(image))

    def evaluate(self, y, rendered=None) -> _Point:
        """The point at y, from `rendered` (what `renders` returned for y's scene values) if given."""
        y = np.asarray(y, np.float64)
        compared, jac, image = self.renders(y) if rendered is None else rendered
        scale = float(np.exp(y[-1])) if self.exposure else 1.0
        r = scale * compared - self.target.ravel()
        jac = scale * jac
        if self.exposure:  # d(s I) / d(log s) = s I
            jac = np.concatenate([jac, scale * compared[..., None]], axis=-1)
        return _Point(y, r, jac, image * scale, self.target.shape[:2])

    def best_exposure(self, compared) -> float:
        """The least-squares scale of the mean of compared renders (k, n) against the target."""
        mean = compared.mean(axis=0)
        return float(mean @ self.target.ravel() / max(mean @ mean, 1e-300))

    def record(self, point: _Point):
        values = self.to_values(point.y)
        self.history.append((self.steps, point.rmse, dict(zip(self.paths, values))))
        if self.verbose:
            _log.info("fit step %3d  rmse %.5g  %s", self.steps, point.rmse, _fmt(self.paths, values))


def _multistart(problem: _Problem, compiled_fit, options, keys, bounds, n: int) -> list:
    """The best of a grid of n starts per parameter (log-spaced for positive ones) within the
    bounds, by the fit's own objective: each of its renders is one sweep (one compiled program)
    with that render's key and samples; with `fit_exposure`, each start at its best scale."""
    axes = [np.exp(np.linspace(np.log(lo), np.log(hi), n)) if pos else np.linspace(lo, hi, n)
            for (lo, hi), pos in zip(bounds, problem.scene_positive)]
    grid = {p.path: a for p, a in zip(problem.resolved, axes)}
    sweeps = [sweep(compiled_fit, grid, key, options, grid=True) for key in keys]
    nothing_to_keep()  # under the CLI, a signal now ends the fit at once (jaxrt.signals): it writes only at the end
    target = problem.target.ravel()
    weight = np.asarray(problem.args[3])[..., None]
    errors = []
    for images in zip(*(s.images for s in sweeps)):
        compared = np.stack([_pool(np.asarray(im, np.float64) * weight, problem.programs.pool).ravel() for im in images])
        scale = problem.best_exposure(compared) if problem.exposure else 1.0
        r = (scale * compared - target)[..., None]
        errors.append(float(_pairs(r, r)[0, 0]) / target.size)
    best = int(np.argmin(errors))
    start = [float(sweeps[0].values[p.path][best]) for p in problem.resolved]
    if problem.verbose:
        _log.info("fit multi-start: %d starts, best %s (loss %.4g per compared value)", len(errors),
                  _fmt(problem.paths, start), errors[best])
    return start


def _levenberg_marquardt(problem: _Problem, point: _Point, max_steps: int, stop: float, rtol: float, box):
    """Damped Gauss-Newton steps (Marquardt's diagonal scaling, Nielsen's damping update) on the
    loss, from the host: each trial is one render with derivatives; a trial that lowers the loss
    is taken. Converged when a step, taken or proposed, moves every parameter by less than the
    noise (`_step_limit`: near the minimum the loss is rough at that scale, as the derivatives
    leave out visibility, and the Gauss-Newton model's own minimum need not exist); not when the
    damping runs away or `max_steps` is spent. Steps
    are clipped to `box` ((lo, hi) in y: the search bounds), so that a far start cannot run a
    focus distance off toward infinity (measured: from 2x the truth, it did). Returns (the last
    point taken, converged)."""
    problem.record(point)
    if not _informative(point.mean_jacobian).all():  # no Gauss-Newton step exists: the fallback's case
        return point, False
    damping, growth = 1e-3, 2.0
    limit = _step_limit(point, stop, rtol)
    while problem.steps < max_steps and damping <= 1e8:
        g, h = point.gradient, point.hessian
        step = np.clip(point.y - np.linalg.solve(h + damping * np.diag(np.diag(h)), g), *box) - point.y
        if np.all(np.abs(step) <= limit):  # a step below the noise, taken or not, would only dither
            return point, True
        predicted = -(2 * g @ step + step @ h @ step)  # the loss's decrease that the quadratic model predicts
        trial = problem.evaluate(point.y + step)
        problem.steps += 1
        decrease = point.loss - trial.loss
        if decrease > 0 and predicted > 0:
            damping *= max(1 / 3, 1 - (2 * decrease / predicted - 1) ** 3)
            growth = 2.0
            point = trial
            problem.record(point)
            limit = _step_limit(point, stop, rtol)
            if np.all(np.abs(step) <= limit):
                return point, True
        else:
            damping *= growth
            growth *= 2
    return point, False


def _step_limit(point: _Point, stop: float, rtol: float):
    """Per (log) parameter: the step below which Levenberg-Marquardt stops."""
    return np.maximum(stop * np.nan_to_num(point.covariance()[0]), rtol * (1 + np.abs(point.y)))


def _fallback(problem: _Problem, start: _Point, lm: _Point, box, why: str):
    """Nelder-Mead on the same objective within the search bounds (unbounded, it was measured to
    run the focus distance off to 2.9e4 with bounds 0.87..7.8 on a noisy objective), from the
    start or where Levenberg-Marquardt stopped, whichever is better. Returns (point, steps)."""
    if problem.verbose:
        _log.info("fit: derivative-free fallback (Nelder-Mead): %s", why)
    inside = lambda y: np.clip(np.asarray(y, np.float64), *box)
    y0 = inside(lm.y if lm.loss < start.loss else start.y)
    args = (problem.args, jnp.asarray(problem.target, jnp.float32), tuple(jnp.asarray(b, jnp.float32) for b in box))
    y, _, steps = problem.programs.nelder_mead(jnp.asarray(y0, jnp.float32), args, problem.exposure)
    point = problem.evaluate(inside(y))
    problem.steps += int(steps)
    problem.record(point)
    return point, int(steps)


@dataclass(frozen=True)
class _FitPrograms:
    jacobian: Callable  # (y_scene, args) -> (J, (compared renders, mean image))
    nelder_mead: Callable  # (y0, (args, target, box), exposure) -> (y, converged, steps)
    pool: int


_FIT_PROGRAMS: dict = {}


def _fit_programs(resolved, options, pool, renders) -> _FitPrograms:
    """The fit's jitted programs, shared by every fit of the same parameters, options, pooling and
    number of renders: the scene's arrays, camera, keys, mask and target are arguments, so every
    step and start, and a second fit of a scene with the same structure and sizes (another
    target, start or key), compiles nothing."""
    cache_key = (tuple((p.path, p.ident) for p in resolved), options, pool, renders)
    if cache_key in _FIT_PROGRAMS:
        return _FIT_PROGRAMS[cache_key]
    positive = [p.path in POSITIVE for p in resolved]
    from_y = lambda y: [jnp.exp(y[i]) if pos else y[i] for i, pos in enumerate(positive)]

    def compared(y, args):
        arrays, cam, keys, weight = args
        scene = apply(resolved, arrays, cam, from_y(y))
        images = jax.lax.map(lambda k: render(*scene, k, options), keys)  # one traced render for both keys
        pooled = jax.vmap(lambda im: _pool(im * weight[..., None], pool))(images)
        return pooled, (pooled, images.mean(axis=0))

    def loss(y, a, exposure):
        (args, target, (lo, hi)) = a
        y = jnp.clip(y, lo, hi)
        n = len(resolved)
        pooled = compared(y[:n], args)[0]
        r = ((jnp.exp(y[n]) if exposure else 1.0) * pooled - target[None]).reshape(pooled.shape[0], -1)
        if r.shape[0] == 1:
            return jnp.sum(r * r)
        total = jnp.sum(r, axis=0)
        return (jnp.sum(total * total) - jnp.sum(r * r)) / (r.shape[0] * (r.shape[0] - 1))

    # (the solver state holds a jaxpr, which jit cannot return: keep what is needed)
    summary = lambda sol: (sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"])
    nm = optx.NelderMead(rtol=1e-4, atol=NELDER_MEAD_ATOL)
    programs = _FitPrograms(
        jax.jit(jax.jacfwd(compared, has_aux=True)),  # one program: Jacobians, compared renders and the image
        jax.jit(lambda y, a, exposure: summary(optx.minimise(lambda y, a: loss(y, a, exposure), nm, y, a,
                                                             max_steps=600, throw=False)), static_argnums=2),
        pool)
    _FIT_PROGRAMS[cache_key] = programs
    while len(_FIT_PROGRAMS) > 4:
        _FIT_PROGRAMS.pop(next(iter(_FIT_PROGRAMS)))
    return programs


# A value whose standard error exceeds this fraction of it is reported as poorly determined, and
# two parameters whose estimates correlate beyond CONFOUNDED as confounded.
POORLY_DETERMINED = 0.02
CONFOUNDED = 0.98


def _diagnose(paths, values, stderr, corr, bounds=None) -> list:
    """Plain-language warnings where the image does not pin the parameters down: the fit then
    returns *a* minimum, which need not be the truth (textureless scenes, whose blur shows only at
    silhouettes that these derivatives do not see; an aperture near zero, where focus has no
    effect; every object on one side of the focus plane, where aperture and focus trade off)."""
    out = []
    for path, v, (lo, hi) in zip(paths, values, bounds or [(-np.inf, np.inf)] * len(paths)):
        # "far": beyond 3x the bounds (positive parameters), or a bounds' width beyond them
        far_lo, far_hi = (lo / 3, hi * 3) if lo > 0 else (lo - (hi - lo), hi + (hi - lo))
        if not far_lo <= v <= far_hi:
            out.append(f"{path} = {v:.4g} is far outside the search bounds ({lo:.4g}, {hi:.4g}): the fit diverged; "
                       f"try multistart > 1 or a closer init")
        elif min(abs(v - lo), abs(v - hi)) <= 1e-5 * max(abs(lo), abs(hi)):
            out.append(f"{path} = {v:.4g} stopped at a search bound ({lo:.4g}, {hi:.4g}): the optimum may lie beyond "
                       f"it; widen `bounds` or try multistart > 1")
    for path, v, se in zip(paths, values, stderr):
        if not np.isfinite(se):
            out.append(f"{path} is not determined by the image (its derivative is zero: a pinhole or near-pinhole "
                       f"aperture has no depth of field); the value returned is arbitrary")
        elif abs(se) > POORLY_DETERMINED * max(abs(v), 1e-12):
            out.append(f"{path} is poorly determined by the image: {v:.4g} +- {se:.2g} ({100 * se / max(abs(v), 1e-12):.0f}%);"
                       f" the blur shows it too little (a textureless scene, whose blur is only at silhouettes, or "
                       f"little depth range), or the target's noise differs from the fit's (more spp, or pool > 1)")
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) > CONFOUNDED:
                out.append(f"{paths[i]} and {paths[j]} are confounded (correlation {corr[i, j]:+.3f}): other pairs give "
                           f"nearly the same image, e.g. when every object lies on one side of the focus plane")
    return out


def _pool(image, k: int):
    """Means of k x k blocks (the image cropped to a multiple of k)."""
    if k == 1:
        return image
    h, w = image.shape[0] // k * k, image.shape[1] // k * k
    return image[:h, :w].reshape(h // k, k, w // k, k, 3).mean(axis=(1, 3))


def _bounds(path, value, given):
    positive = path in POSITIVE or path == EXPOSURE
    if given is not None:
        lo, hi = float(given[0]), float(given[1])
        if not (lo < hi) or (positive and lo <= 0):
            raise JaxrtError(f"fit bounds for {path}: expected lo < hi{' and lo > 0' if positive else ''}, "
                             f"got {given!r}")
        return lo, hi
    if positive:
        base = value if value > 0 else 0.04
        return base / 3, base * 3  # with 5 starts: x1/3, x0.58, x1, x1.7, x3 (a start off by 2x does not land on the truth)
    return value - 1.0, value + 1.0


def _informative(jac):
    """Per parameter: whether the image depends on it (a Jacobian column not negligibly small)."""
    return np.linalg.norm(jac, axis=0) > 1e-6 * max(1.0, np.linalg.norm(jac))


def _fmt(paths, values) -> str:
    return "  ".join(f"{p.split('.')[-1]} {v:.5g}" for p, v in zip(paths, values))
