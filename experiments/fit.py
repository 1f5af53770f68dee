"""Success rate of `jaxrt.fit_focus` over a grid of initial guesses, against a target rendered with
another key and 4x the samples (the noise a real target has relative to the fit's own renders).

    python experiments/fit.py             # ~15 minutes on 2 cores
    python experiments/fit.py --replot

Scene scenes/textured_focus.toml at 48x36; truth focus 2.6, aperture 0.15; target at 128 spp,
fit at 32 spp, pool 2, each with its own key. Initial guesses: focus and aperture each x0.5, x1,
x2 of the truth (9 pairs): from single starts and with the multi-start sweep for one pair of
keys, from single starts for a second pair. Success = focus within 1%, aperture within 5%, at
most 30 steps. Writes experiments/results/fit.json and fit.png.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from experiments.common import save_figure, study_main  # noqa: E402

SCENE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "textured_focus.toml")
TRUTH = {"camera.focus_distance": 2.6, "camera.aperture": 0.15}
FACTORS = (0.5, 1.0, 2.0)
TARGET_SPP, FIT_SPP, POOL = 128, 32, 2
RUNS = ((11, 3, 1), (11, 3, 5), (12, 4, 1))  # (target key, fit key, multistart)


def run_label(run) -> str:
    return f"target key {run[0]}, fit key {run[1]}, multistart {run[2]}"


def run(record):
    import jax
    import jax.numpy as jnp

    import jaxrt

    c = jaxrt.compile_scene(jaxrt.load_scene(SCENE), width=48, height=36)
    pf, pa = jaxrt.parameter(c, "camera.focus_distance"), jaxrt.parameter(c, "camera.aperture")
    a, cam = pa.set(*pf.set(c.arrays, c.camera, jnp.float32(2.6)), jnp.float32(0.15))
    render = jax.jit(jaxrt.render, static_argnums=3)
    targets = {k: np.asarray(render(a, cam, jax.random.key(k), jaxrt.RenderOptions(spp=TARGET_SPP, tile_size=8, batch=64)))
               for k in sorted({r[0] for r in RUNS})}
    opts = jaxrt.RenderOptions(spp=FIT_SPP, tile_size=8, batch=64)
    rows = []
    for target_key, fit_key, multistart in RUNS:
        for ff in FACTORS:
            for fa in FACTORS:
                init = {"camera.focus_distance": 2.6 * ff, "camera.aperture": 0.15 * fa}
                t0 = time.perf_counter()
                r = jaxrt.fit_focus(c, targets[target_key], key=jax.random.key(fit_key), init=init, options=opts,
                                    multistart=multistart, pool=POOL, verbose=False)
                err_f = r.values["camera.focus_distance"] / 2.6 - 1
                err_a = r.values["camera.aperture"] / 0.15 - 1
                row = {"target_key": target_key, "fit_key": fit_key, "multistart": multistart, "focus_factor": ff,
                       "aperture_factor": fa, "focus_error": err_f, "aperture_error": err_a,
                       "focus_stderr": r.stderr["camera.focus_distance"] / 2.6,
                       "aperture_stderr": r.stderr["camera.aperture"] / 0.15, "steps": r.steps, "method": r.method,
                       "warnings": r.warnings, "seconds": time.perf_counter() - t0,
                       "success": bool(abs(err_f) <= 0.01 and abs(err_a) <= 0.05 and r.steps <= 30)}
                rows.append(row)
                print(row, flush=True)
    record["fits"] = rows
    record["success_rate"] = {run_label(run): sum(r["success"] for r in _rows(rows, run)) / len(FACTORS) ** 2
                              for run in RUNS}


def _rows(rows, run):
    return [r for r in rows if (r["target_key"], r["fit_key"], r["multistart"]) == tuple(run)]


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(RUNS), figsize=(5 * len(RUNS), 4.4))
    for ax, run in zip(axes, RUNS):
        rows = _rows(record["fits"], run)
        success = np.zeros((len(FACTORS), len(FACTORS)))
        for r in rows:
            i, j = FACTORS.index(r["aperture_factor"]), FACTORS.index(r["focus_factor"])
            success[i, j] = r["success"]
            ax.text(j, i, f"f {r['focus_error'] * 100:+.2f}%\na {r['aperture_error'] * 100:+.1f}%\n{r['steps']} st",
                    ha="center", va="center", fontsize=8, color="black" if r["success"] else "white")
        ax.imshow(success, cmap="RdYlGn", vmin=0, vmax=1)
        ax.set_xticks(range(3), [f"x{f:g}" for f in FACTORS])
        ax.set_yticks(range(3), [f"x{f:g}" for f in FACTORS])
        ax.set_xlabel("initial focus distance / truth")
        ax.set_ylabel("initial aperture / truth")
        ax.set_title(f"{run_label(run)}\nsuccess {record['success_rate'][run_label(run)] * 100:.0f}%", fontsize=9)
    fig.suptitle(f"fit_focus against a target with another key ({record['target_spp']} spp; fit {record['fit_spp']} spp, "
                 f"pool {record['pool']}); green = focus within 1%, aperture within 5%, at most 30 steps", fontsize=9)
    save_figure(fig, path)


def fill(record, args):
    record.update(scene="scenes/textured_focus.toml", truth=TRUTH, size=[48, 36], target_spp=TARGET_SPP,
                  fit_spp=FIT_SPP, pool=POOL)
    run(record)


if __name__ == "__main__":
    study_main("fit", fill, plot)
