"""Success rate of `jaxrt.fit_focus` over a grid of initial guesses, against a target rendered with
another key and 4x the samples (the noise a real target has relative to the fit's own renders).

    python experiments/fit.py             # ~12 minutes on 2 cores
    python experiments/fit.py --replot

Scene scenes/textured_focus.toml at 48x36; truth focus 2.6, aperture 0.15; target key 11 at 32
spp, fit key 3 at 8 spp, pool 2. Initial guesses: focus and aperture each x0.5, x1, x2 of the
truth (9 pairs), with and without the multi-start sweep. Success = focus within 1% and aperture
within 5%. Writes experiments/results/fit.json and fit.png.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from experiments.common import RESULTS, record_or_replot, save_figure  # noqa: E402

SCENE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "textured_focus.toml")
TRUTH = {"camera.focus_distance": 2.6, "camera.aperture": 0.15}
FACTORS = (0.5, 1.0, 2.0)


def run(record):
    import jax
    import jax.numpy as jnp

    import jaxrt

    c = jaxrt.compile_scene(jaxrt.load_scene(SCENE), width=48, height=36)
    pf, pa = jaxrt.parameter(c, "camera.focus_distance"), jaxrt.parameter(c, "camera.aperture")
    a, cam = pa.set(*pf.set(c.arrays, c.camera, jnp.float32(2.6)), jnp.float32(0.15))
    target = np.asarray(jax.jit(jaxrt.render, static_argnums=3)(
        a, cam, jax.random.key(11), jaxrt.RenderOptions(spp=32, tile_size=8, batch=64)))
    opts = jaxrt.RenderOptions(spp=8, tile_size=8, batch=64)
    rows = []
    for multistart in (1, 5):
        for ff in FACTORS:
            for fa in FACTORS:
                init = {"camera.focus_distance": 2.6 * ff, "camera.aperture": 0.15 * fa}
                t0 = time.perf_counter()
                r = jaxrt.fit_focus(c, target, key=jax.random.key(3), init=init, options=opts, multistart=multistart,
                                    pool=2, verbose=False)
                err_f = r.values["camera.focus_distance"] / 2.6 - 1
                err_a = r.values["camera.aperture"] / 0.15 - 1
                row = {"multistart": multistart, "focus_factor": ff, "aperture_factor": fa, "focus_error": err_f,
                       "aperture_error": err_a, "steps": r.steps, "method": r.method, "seconds": time.perf_counter() - t0,
                       "success": bool(abs(err_f) <= 0.01 and abs(err_a) <= 0.05 and r.steps <= 30)}
                rows.append(row)
                print(row, flush=True)
    record["fits"] = rows
    for m in (1, 5):
        sel = [r for r in rows if r["multistart"] == m]
        record[f"success_rate_multistart_{m}"] = sum(r["success"] for r in sel) / len(sel)


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, m in zip(axes, (1, 5)):
        rows = [r for r in record["fits"] if r["multistart"] == m]
        grid = np.zeros((len(FACTORS), len(FACTORS)))
        for r in rows:
            i, j = FACTORS.index(r["aperture_factor"]), FACTORS.index(r["focus_factor"])
            grid[i, j] = abs(r["focus_error"]) * 100
            ax.text(j, i, f"f {r['focus_error'] * 100:+.1f}%\na {r['aperture_error'] * 100:+.1f}%\n{r['steps']} st",
                    ha="center", va="center", fontsize=8, color="white" if not r["success"] else "black")
        colors = np.array([[r["success"] for r in sorted([r for r in rows if r["aperture_factor"] == fa],
                                                          key=lambda r: r["focus_factor"])] for fa in FACTORS])
        ax.imshow(colors, cmap="RdYlGn", vmin=0, vmax=1)
        ax.set_xticks(range(3), [f"x{f:g}" for f in FACTORS])
        ax.set_yticks(range(3), [f"x{f:g}" for f in FACTORS])
        ax.set_xlabel("initial focus distance / truth")
        ax.set_ylabel("initial aperture / truth")
        ax.set_title(f"multistart={m}: success {record[f'success_rate_multistart_{m}'] * 100:.0f}%")
    fig.suptitle("fit_focus from a different key (target 32 spp, fit 8 spp); green = focus <1%, aperture <5%, <=30 steps")
    save_figure(fig, path)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--replot", action="store_true")
    args = ap.parse_args()

    def fill(record):
        record.update(scene="scenes/textured_focus.toml", truth=TRUTH, size=[48, 36], target_spp=32, fit_spp=8, pool=2)
        run(record)

    record = record_or_replot("fit", args.replot, fill)
    plot(record, os.path.join(RESULTS, "fit.png"))


if __name__ == "__main__":
    main()
