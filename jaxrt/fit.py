"""Recover camera parameters (focus distance and aperture by default) from a target image.

``fit_focus(compiled, target, key=key)``:

1. **Multi-start.** A grid of starting points (log-spaced within `bounds`) is rendered as one
   sweep (`jaxrt.sweep`, one compiled program), and the one closest to the target is kept: a far
   initial guess does not trap the local solver.
2. **Levenberg-Marquardt** (optimistix) on the per-pixel residuals, with forward-mode Jacobians
   through the whole renderer (the traversal finds each hit, a loop-free re-evaluation carries
   the derivatives). Positive parameters are fitted as logarithms, so steps are relative and
   they stay positive. The key is fixed during the fit (common random numbers): the objective
   is a smooth function of the parameters, not a new noise draw at every step.
3. **Derivative-free fallback.** Where the Jacobian carries no information about a parameter
   (e.g. the focus distance of a pinhole image) or the solver fails, Nelder-Mead on the same
   objective takes over.

The result has the fitted values, standard errors from the Gauss-Newton covariance
``s^2 (J^T J)^-1`` with ``s^2`` = residual variance (they measure how well the image pins the
parameters down, not the renderer's bias), the steps taken, and the fitted render.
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
NELDER_MEAD_ATOL = 1e-6  # on the simplex's (log) parameters and on the summed squared residual
DEFAULT_PARAMS = ("camera.focus_distance", "camera.aperture")


@dataclass
class FitResult:
    values: dict  # path -> fitted value
    stderr: dict  # path -> standard error (nan where the image does not determine it)
    start: dict  # path -> the start the local solver used (best of the multi-start grid)
    rmse: float  # per-pixel-channel residual at the fit
    method: str  # "levenberg-marquardt" or "nelder-mead"
    steps: int
    seconds: float
    image: np.ndarray  # the render at the fitted values
    history: list  # (step, rmse, {path: value}) per solver step
    warnings: list = dataclasses.field(default_factory=list)  # why the values may not be the truth (see `_diagnose`)


def _check_target(target, camera, where: str) -> np.ndarray:
    t = np.asarray(target, np.float32)
    if t.ndim != 3 or t.shape[2] != 3:
        raise JaxrtError(f"{where}: expected an (H, W, 3) image, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise JaxrtError(f"{where}: the target has non-finite pixels")
    return t


def fit_focus(compiled: CompiledScene, target, *, key, init: dict | None = None, params=DEFAULT_PARAMS,
              bounds: dict | None = None, options: RenderOptions = RenderOptions(spp=4), multistart: int = 5,
              max_steps: int = 40, rtol: float = 1e-4, atol: float = 1e-4, pool: int = 1,
              verbose: bool = True) -> FitResult:
    """Fit `params` (parameter paths, see `jaxrt.params`) so that the render matches `target`
    ((H, W, 3) linear radiance at the camera's resolution; compile the scene at that size).

    `init` {path: value} defaults to the scene's values; `bounds` {path: (lo, hi)} to
    (init / 3, init * 3) (an aperture of 0 uses 0.04 as init for the bounds). `multistart` starting
    values per parameter (their grid is rendered as one sweep; 1 = start at `init`). `pool` > 1
    compares pool x pool block means instead of pixels: against a target rendered with other
    samples, it averages away noise that otherwise biases the fit (toward less blur).

    Levenberg-Marquardt stops when a step changes every (log) parameter by less than
    ``atol + rtol * |y|`` and every residual by less than ``atol + rtol * |r|`` (radiance units).
    Against a target with other noise, the objective ripples at the noise scale near its minimum;
    an `atol` of 1e-4 stops there (measured: after 19-24 steps from starts off by 2x, where 1e-6
    dithered on to 28-31 steps without moving the result by more than 0.01%).

    Progress (the multi-start's best, each step's RMSE and values) is logged at INFO and the
    result's warnings at WARNING on the `jaxrt.fit` logger (the CLI shows them; `verbose=False`
    logs neither); nothing is printed."""
    if not isinstance(pool, int) or pool < 1:
        raise JaxrtError(f"fit pool: expected an integer >= 1, got {pool!r}")
    t0 = time.perf_counter()
    camera = compiled.camera
    target = _check_target(target, camera, "fit target")
    if target.shape[:2] != (camera.height, camera.width):
        raise JaxrtError(f"fit target: the image is {target.shape[1]}x{target.shape[0]} but the camera renders "
                         f"{camera.width}x{camera.height}; compile the scene at the target's size")
    resolved = [parameter(compiled, p) for p in params]
    if any(p.shape for p in resolved):
        raise JaxrtError("fit_focus fits scalar parameters (focus distance, aperture, field of view)")
    init = {p.path: float((init or {}).get(p.path, p.get(compiled.arrays, compiled.camera))) for p in resolved}
    bounds = {p.path: _bounds(p.path, init[p.path], (bounds or {}).get(p.path)) for p in resolved}
    for p in resolved:  # the scene file's rules hold for every value the fit may visit
        p.check(init[p.path], f"fit init {p.path} ({init[p.path]:.6g})")
        for end, value in zip(("lower", "upper"), bounds[p.path]):
            p.check(value, f"fit bounds {p.path}: the {end} bound ({value:.6g})")
    positive = [p.path in POSITIVE for p in resolved]

    # a lens (and whatever else the values need) is compiled whatever value the fit visits
    hi_values = [np.array([bounds[p.path][1]], np.float32) for p in resolved]
    arrays, cam = prepare(compiled, resolved, hi_values)
    compiled_fit = dataclasses.replace(compiled, arrays=arrays, camera=cam)
    options = dataclasses.replace(options, tile_size=min(options.tile_size, max(camera.width, camera.height)))

    target_j = _pool(jnp.asarray(target), pool)
    programs = _fit_programs(resolved, tuple(positive), options, pool, rtol, atol, max_steps)
    problem = _Problem(resolved, positive, bounds, programs, (arrays, cam, key, target_j), pool, verbose)
    start = [init[p.path] for p in resolved]
    if multistart > 1:
        start = _multistart(problem, compiled_fit, options, multistart)
    _STEP_RECORDERS.append(problem.record)
    try:
        y, jac, r, image, steps, converged = _solve(problem, start, max_steps)
        informative = _informative(jac)
        method = "levenberg-marquardt"
        if not informative.all() or not converged:
            why = "the image does not depend on " + ", ".join(p.path for p, ok in zip(resolved, informative) if not ok) \
                if not informative.all() else "Levenberg-Marquardt did not converge"
            y, jac, r, image, steps = _fallback(problem, start, y, r, why)
            method = "nelder-mead"
    finally:
        _STEP_RECORDERS.pop()

    values = problem.to_values(y)
    stderr, corr = _stderr(jac, r, y, positive)
    warnings = _diagnose([p.path for p in resolved], values, stderr, corr, [bounds[p.path] for p in resolved])
    if verbose:
        for w in warnings:
            _log.warning("fit: %s", w)
    return FitResult({p.path: v for p, v in zip(resolved, values)}, {p.path: s for p, s in zip(resolved, stderr)},
                     {p.path: v for p, v in zip(resolved, start)}, float(np.sqrt(np.mean(r**2))), method, steps,
                     time.perf_counter() - t0, image, problem.history, warnings)


@dataclass
class _Problem:
    """One fit: its parameters (fitted as y: logarithms of the positive ones), bounds, compiled
    programs and their arguments, and the history of solver steps."""

    resolved: list
    positive: list
    bounds: dict
    programs: "_FitPrograms"
    args: tuple  # (arrays, camera, key, pooled target)
    pool: int
    verbose: bool
    history: list = dataclasses.field(default_factory=list)

    def to_y(self, values):
        return np.array([np.log(x) if pos else x for x, pos in zip(values, self.positive)], np.float32)

    def to_values(self, y):
        return [float(np.exp(v)) if pos else float(v) for v, pos in zip(np.asarray(y), self.positive)]

    def jacobian(self, y):
        """(J, residuals, image) at y: one program renders and differentiates."""
        jac, (r, image) = self.programs.jacobian(jnp.asarray(y), self.args)
        return np.asarray(jac), np.asarray(r), np.asarray(image)

    def record(self, step, loss, y):
        values = self.to_values(y)
        rmse = float(np.sqrt(2 * loss / self.args[3].size))
        self.history.append((int(step), rmse, {p.path: v for p, v in zip(self.resolved, values)}))
        if self.verbose:
            _log.info("fit step %3d  rmse %.5g  %s", int(step), rmse, _fmt(self.resolved, values))


def _multistart(problem: _Problem, compiled_fit, options, n: int) -> list:
    """The best of a grid of n starts per parameter (log-spaced for positive ones) within the
    bounds, rendered as one sweep (one compiled program)."""
    axes = [np.exp(np.linspace(np.log(lo), np.log(hi), n)) if pos else np.linspace(lo, hi, n)
            for (lo, hi), pos in zip((problem.bounds[p.path] for p in problem.resolved), problem.positive)]
    _, _, key, target = problem.args
    swept = sweep(compiled_fit, {p.path: a for p, a in zip(problem.resolved, axes)}, key, options, grid=True)
    nothing_to_keep()  # under the CLI, a signal now ends the fit at once (jaxrt.signals): it writes only at the end
    errors = np.array([float(jnp.mean((_pool(jnp.asarray(im), problem.pool) - target) ** 2)) for im in swept.images])
    best = int(np.argmin(errors))
    start = [float(swept.values[p.path][best]) for p in problem.resolved]
    if problem.verbose:
        _log.info("fit multi-start: %d starts, best %s (rmse %.4g)", len(errors), _fmt(problem.resolved, start),
                  np.sqrt(errors[best]))
    return start


def _solve(problem: _Problem, start, max_steps: int):
    """Levenberg-Marquardt with forward-mode Jacobians from `start`, where they say something
    there; once more from where it stopped (with fresh damping) if it does not converge. Returns
    (y, J, residuals, image, steps, converged)."""
    y0 = jnp.asarray(problem.to_y(start))
    jac, r, image = problem.jacobian(y0)
    y, steps, converged = np.asarray(y0), 0, False
    if _informative(jac).all():
        y, converged, steps = problem.programs.least_squares(y0, problem.args)
        y, steps = np.asarray(y), int(steps)
        jac, r, image = problem.jacobian(y)
    if _informative(jac).all() and not bool(converged):
        if problem.verbose:
            _log.info("fit: Levenberg-Marquardt did not converge in %d steps: continuing from its last point", max_steps)
        y, converged, more = problem.programs.least_squares(jnp.asarray(y), problem.args)
        y, steps = np.asarray(y), steps + int(more)
        jac, r, image = problem.jacobian(y)
    return y, jac, r, image, steps, bool(converged)


def _fallback(problem: _Problem, start, y_lm, r_lm, why: str):
    """Nelder-Mead on the same objective within the search bounds (unbounded, it was measured to
    run the focus distance off to 2.9e4 with bounds 0.87..7.8 on a noisy objective), from the
    start or where Levenberg-Marquardt stopped, whichever is better. Returns (y, J, residuals,
    image, steps)."""
    if problem.verbose:
        _log.info("fit: derivative-free fallback (Nelder-Mead): %s", why)
    box = tuple(jnp.asarray(problem.to_y([problem.bounds[p.path][k] for p in problem.resolved])) for k in (0, 1))
    inside = lambda y: np.clip(np.asarray(y), *map(np.asarray, box))
    y0 = problem.to_y(start)
    y_nm = inside(y_lm) if np.sum(r_lm**2) < np.sum(problem.jacobian(y0)[1] ** 2) else inside(y0)
    y, _, steps = problem.programs.nelder_mead(jnp.asarray(y_nm), (problem.args, box))
    y = inside(y)
    jac, r, image = problem.jacobian(y)
    problem.record(steps, 0.5 * float(np.sum(r.astype(np.float64) ** 2)), y)
    return y, jac, r, image, int(steps)


# Where the solver's per-step callback reports: the innermost running fit's recorder. The compiled
# solver programs are shared between fits, so the callback cannot close over one fit, and it runs
# on XLA's callback thread, so a context variable would not reach it: a process-wide stack. (A
# solver stepped from the host would need neither.)
_STEP_RECORDERS: list = []


def _record_step(step, loss, y):
    if _STEP_RECORDERS:
        _STEP_RECORDERS[-1](step, loss, y)


def _on_solver_step(**kw):
    jax.debug.callback(_record_step, kw["num_steps"][1], kw["loss_this_step"][1], kw["y"][1])


@dataclass(frozen=True)
class _FitPrograms:
    jacobian: Callable  # (y, args) -> (J, (residuals, image))
    least_squares: Callable  # (y0, args) -> (y, converged, steps)
    nelder_mead: Callable  # (y0, (args, box)) -> (y, converged, steps)


_FIT_PROGRAMS: dict = {}


def _fit_programs(resolved, positive, options, pool, rtol, atol, max_steps) -> _FitPrograms:
    """The fit's jitted programs, shared by every fit of the same parameters, options and solver
    settings: the scene's arrays, camera, key and target are arguments, so a second fit of a scene
    with the same structure and sizes (another target, start or key) compiles nothing."""
    cache_key = (tuple((p.path, p.ident) for p in resolved), positive, options, pool, rtol, atol, max_steps)
    if cache_key in _FIT_PROGRAMS:
        return _FIT_PROGRAMS[cache_key]
    from_y = lambda y: [jnp.exp(y[i]) if pos else y[i] for i, pos in enumerate(positive)]

    def with_image(y, args):
        arrays, cam, key, target = args
        image = render(*apply(resolved, arrays, cam, from_y(y)), key, options)
        r = (_pool(image, pool) - target).ravel()
        return r, (r, image)

    residuals = lambda y, args: with_image(y, args)[0]
    bounded_loss = lambda y, a: 0.5 * jnp.sum(residuals(jnp.clip(y, *a[1]), a[0]) ** 2)
    # (the solver state holds a jaxpr, which jit cannot return: keep what is needed)
    summary = lambda sol: (sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"])
    lm = optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=_on_solver_step)
    nm = optx.NelderMead(rtol=rtol, atol=NELDER_MEAD_ATOL)
    programs = _FitPrograms(
        jax.jit(jax.jacfwd(with_image, has_aux=True)),  # one program: Jacobian, residuals and render
        jax.jit(lambda y, a: summary(optx.least_squares(residuals, lm, y, a, max_steps=max_steps, throw=False))),
        jax.jit(lambda y, a: summary(optx.minimise(bounded_loss, nm, y, a, max_steps=20 * max_steps, throw=False))))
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
    if given is not None:
        lo, hi = float(given[0]), float(given[1])
        if not (lo < hi) or (path in POSITIVE and lo <= 0):
            raise JaxrtError(f"fit bounds for {path}: expected lo < hi{' and lo > 0' if path in POSITIVE else ''}, "
                             f"got {given!r}")
        return lo, hi
    if path in POSITIVE:
        base = value if value > 0 else 0.04
        return base / 3, base * 3  # with 5 starts: x1/3, x0.58, x1, x1.7, x3 (a start off by 2x does not land on the truth)
    return value - 1.0, value + 1.0


def _informative(jac):
    """Per parameter: whether the image depends on it (a Jacobian column not negligibly small)."""
    return np.linalg.norm(jac, axis=0) > 1e-6 * max(1.0, np.linalg.norm(jac))


def _stderr(jac, r, y, positive):
    """Gauss-Newton standard errors (mapped from log space for positive parameters) and the
    correlation matrix of the estimates; nan where the Jacobian does not determine them."""
    n, p = jac.shape
    s2 = float(r @ r) / max(n - p, 1)
    jtj = jac.T.astype(np.float64) @ jac.astype(np.float64)
    informative = _informative(jac)
    try:
        if not informative.all():
            raise np.linalg.LinAlgError
        cov = s2 * np.linalg.inv(jtj)
        se_y = np.sqrt(np.maximum(np.diag(cov), 0.0))
        corr = cov / np.maximum(np.outer(se_y, se_y), 1e-300)
    except np.linalg.LinAlgError:
        se_y, corr = np.full(p, np.nan), np.full((p, p), np.nan)
    return [float(np.exp(v) * s) if pos else float(s) for v, s, pos in zip(y, se_y, positive)], corr


def _fmt(resolved, values) -> str:
    return "  ".join(f"{p.path.split('.')[-1]} {v:.5g}" for p, v in zip(resolved, values))
