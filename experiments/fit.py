"""`jaxrt.fit_focus` against targets rendered with other keys at 4x the fit's samples: the bias of
the two objectives against spp, and issue 21's targets over 20 keys (accuracy, interval coverage,
steps, time); then the time of one fit at 192x128 with a 69k-triangle mesh in the scene.

    python experiments/fit.py             # ~25 minutes on 2 cores
    python experiments/fit.py --replot

Scene scenes/textured_focus.toml at 96x72, truth focus 2.6, aperture 0.15, each target and fit
with its own key.

1. Bias: fits at 4, 8, 16 and 32 spp with the "squared" and the "cross" objective from the
   scene's start (focus 3.5, aperture 0.08; multistart 1), 10 target keys each: the mean error with its
   standard error, the mean reported standard error against the spread, and how often the 95%
   interval covers the truth.
2. Targets: 20 keys at 16 spp (the defaults: objective "cross", multistart 5), each from one
   of the 9 starts (focus, aperture) x (0.5, 1, 2) of the truth in turn. Success = focus within 0.5%, aperture
   within 2%, at most 20 steps; and the 95% intervals' coverage.
3. Time: the same scene at 192x128 with the Stanford bunny (69,451 triangles, ../shared/meshes)
   on the floor, 16 spp, the default multi-start: the first fit (with compiling) and a second one
   with another key (compiled programs reused).
Writes experiments/results/fit.json and fit.png.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from experiments.common import MESHES, panels, save_figure, study_main  # noqa: E402

SCENE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "textured_focus.toml")
TRUTH = {"camera.focus_distance": 2.6, "camera.aperture": 0.15}
SIZE = (96, 72)
BIAS_SPP, BIAS_KEYS = (4, 8, 16, 32), 10
TARGET_KEYS, FIT_SPP = 20, 16
FACTORS = (0.5, 1.0, 2.0)
MULTISTART = 5  # the default: from one start 2x the truth, the focus ran off to a local minimum beyond the objects
FOCUS_LIMIT, APERTURE_LIMIT, STEP_LIMIT = 0.005, 0.02, 20
BUNNY = os.path.join(MESHES, "stanford-bunny.obj")


def _truth_renderer(jaxrt, compiled):
    """(key, options) -> the scene's image at the true focus and aperture."""
    import jax
    import jax.numpy as jnp

    pf, pa = (jaxrt.parameter(compiled, p) for p in TRUTH)
    arrays, camera = pa.set(*pf.set(compiled.arrays, compiled.camera, jnp.float32(2.6)), jnp.float32(0.15))
    render = jax.jit(jaxrt.render, static_argnums=3)
    return lambda key, options: np.asarray(render(arrays, camera, jax.random.key(key), options))


def _fits(jaxrt, compiled, spp: int, objective: str, keys, starts, multistart: int = 1):
    """One fit per (target key, start): errors, standard errors and coverage (relative units)."""
    import jax

    options, _ = jaxrt.options_from_settings(dataclasses.replace(compiled.scene.render, spp=spp))
    truth = _truth_renderer(jaxrt, compiled)
    rows = []
    for key, start in zip(keys, starts):
        target = truth(1000 + key, dataclasses.replace(options, spp=4 * spp))
        t0 = time.perf_counter()
        r = jaxrt.fit_focus(compiled, target, key=jax.random.key(key), init=start, options=options,
                            multistart=multistart, objective=objective, verbose=False)
        row = {"spp": spp, "objective": objective, "key": key, "start": start, "steps": r.steps, "method": r.method,
               "seconds": time.perf_counter() - t0, "warnings": r.warnings}
        for path, truth in TRUTH.items():
            name = path.split(".")[1]
            lo, hi = r.interval[path]
            row.update({f"{name}_error": r.values[path] / truth - 1, f"{name}_stderr": r.stderr[path] / truth,
                        f"{name}_covered": bool(lo <= truth <= hi)})
        rows.append(row)
        print({k: v for k, v in row.items() if k != "warnings"}, flush=True)
    return rows


def summary(rows) -> dict:
    out = {"fits": len(rows), "max_steps": max(r["steps"] for r in rows),
           "mean_seconds": float(np.mean([r["seconds"] for r in rows[1:] or rows]))}  # the first fit compiles
    for name in ("focus_distance", "aperture"):
        err = np.array([r[f"{name}_error"] for r in rows])
        out[name] = {"mean_error": float(err.mean()), "sem": float(err.std(ddof=1) / np.sqrt(len(err))),
                     "spread": float(err.std(ddof=1)), "mean_stderr": float(np.mean([r[f"{name}_stderr"] for r in rows])),
                     "coverage": float(np.mean([r[f"{name}_covered"] for r in rows]))}
    return out


def run(record):
    import jax

    import jaxrt

    scene = jaxrt.load_scene(SCENE)
    compiled = jaxrt.compile_scene(scene, width=SIZE[0], height=SIZE[1])
    far = {"camera.focus_distance": scene.camera.focus_distance, "camera.aperture": scene.camera.aperture}
    record["bias"] = []
    for spp in BIAS_SPP:
        for objective in ("squared", "cross"):
            rows = _fits(jaxrt, compiled, spp, objective, range(BIAS_KEYS), [far] * BIAS_KEYS)
            record["bias"].append({"spp": spp, "objective": objective, **summary(rows), "rows": rows})
    starts = [{"camera.focus_distance": 2.6 * ff, "camera.aperture": 0.15 * fa} for ff in FACTORS for fa in FACTORS]
    rows = _fits(jaxrt, compiled, FIT_SPP, "cross", range(100, 100 + TARGET_KEYS),
                 [starts[i % len(starts)] for i in range(TARGET_KEYS)], multistart=MULTISTART)
    for r in rows:
        r["success"] = bool(abs(r["focus_distance_error"]) <= FOCUS_LIMIT and abs(r["aperture_error"]) <= APERTURE_LIMIT
                            and r["steps"] <= STEP_LIMIT)
    record["targets"] = {**summary(rows), "success_rate": float(np.mean([r["success"] for r in rows])), "rows": rows}
    if os.path.exists(BUNNY):
        record["time"] = _time_with_a_mesh(jax, jaxrt, scene)


def _time_with_a_mesh(jax, jaxrt, scene):
    """Seconds of a fit at 192x128, 16 spp, with the bunny on the floor: compile apart."""
    bunny = jaxrt.MeshInstance(mesh="bunny", material="bunny", transform=({"scale": 6.0}, {"translate": [-0.7, -0.2, -0.4]}))
    scene = scene.replace(materials={**scene.materials, "bunny": jaxrt.Material(diffuse=[0.75, 0.72, 0.65])},
                          meshes={"bunny": jaxrt.MeshAsset(file=BUNNY, smooth=True)}, shapes=list(scene.shapes) + [bunny])
    compiled = jaxrt.compile_scene(scene, width=192, height=128)
    options, _ = jaxrt.options_from_settings(dataclasses.replace(scene.render, spp=16))
    target = _truth_renderer(jaxrt, compiled)(2000, dataclasses.replace(options, spp=64))
    out = {"size": [192, 128], "spp": 16, "triangles": int(compiled.arrays.shapes["triangle"].vertices.shape[0]), "fits": []}
    for key in (1, 2):
        t0 = time.perf_counter()
        r = jaxrt.fit_focus(compiled, target, key=jax.random.key(key), options=options, verbose=False)
        out["fits"].append({"key": key, "seconds": time.perf_counter() - t0, "steps": r.steps,
                            "focus_error": r.values["camera.focus_distance"] / 2.6 - 1,
                            "aperture_error": r.values["camera.aperture"] / 0.15 - 1,
                            "focus_stderr": r.stderr["camera.focus_distance"] / 2.6,
                            "aperture_stderr": r.stderr["camera.aperture"] / 0.15})
        print(out["fits"][-1], flush=True)
    return out
def plot(record, path):
    fig, axes = panels(3, 5, 4)
    for ax, name in zip(axes[:2], ("focus_distance", "aperture")):
        for objective, color in (("squared", "tab:red"), ("cross", "tab:blue")):
            rows = [b for b in record["bias"] if b["objective"] == objective]
            spp = [b["spp"] for b in rows]
            mean = np.array([b[name]["mean_error"] for b in rows]) * 100
            sem = np.array([b[name]["sem"] for b in rows]) * 100
            ax.errorbar(spp, mean, yerr=2 * sem, color=color, marker="o", capsize=3, label=f"{objective} (mean, 2 s.e.)")
            ax.plot(spp, np.array([b[name]["spread"] for b in rows]) * 100, color=color, ls=":", label=f"{objective}: spread")
        ax.axhline(0, color="gray", lw=0.8)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("fit spp (target 4x)")
        ax.set_ylabel(f"{name.replace('_', ' ')} error (%)")
        ax.set_title(f"{name.replace('_', ' ')}: bias over {BIAS_KEYS} keys", fontsize=9)
        ax.legend(fontsize=7)
    t = record["targets"]
    ax = axes[2]
    for k, name in enumerate(("focus_distance", "aperture")):
        err = np.array([r[f"{name}_error"] for r in t["rows"]]) * 100
        se = np.array([r[f"{name}_stderr"] for r in t["rows"]]) * 100
        ax.errorbar(np.arange(len(err)) + 0.2 * k, err, yerr=1.96 * se, fmt="o", capsize=2,
                    label=f"{name.replace('_', ' ')} (95% interval), covered {t[name]['coverage'] * 100:.0f}%")
    for lim in (FOCUS_LIMIT, APERTURE_LIMIT):
        ax.axhspan(-lim * 100, lim * 100, color="green", alpha=0.08)
    ax.axhline(0, color="gray", lw=0.8)
    ax.set_xlabel("target key (starts 0.5x-2x in turn)")
    ax.set_ylabel("error (%)")
    ax.set_title(f"{len(t['rows'])} targets at {FIT_SPP} spp: success {t['success_rate'] * 100:.0f}%, "
                 f"at most {t['max_steps']} steps", fontsize=9)
    ax.legend(fontsize=7)
    save_figure(fig, path)
def fill(record, args):
    record.update(scene="scenes/textured_focus.toml", truth=TRUTH, size=list(SIZE), fit_spp=FIT_SPP,
                  limits={"focus": FOCUS_LIMIT, "aperture": APERTURE_LIMIT, "steps": STEP_LIMIT})
    run(record)
if __name__ == "__main__":
    study_main("fit", fill, plot)
