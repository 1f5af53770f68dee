"""Parameter values are critical: cost per ray against each structure's build parameters, with
the cost model ``b*B + i*I`` fitted to the measurements.

    python experiments/parameters.py                              # spot (5.8k triangles), ~5 minutes
    python experiments/parameters.py --meshes stanford-bunny.obj  # a ../shared mesh
    python experiments/parameters.py --replot

For each structure and each value of one parameter (the others at their defaults): build time,
time per incoherent ray through the work queue (best of 3), and the counters per ray: B = box,
cell or plane tests (the traversal's bounding-volume work) and I = primitive tests. Then, per
structure, b and i (seconds per test) are fitted by non-negative least squares over all of its
configurations, and the model's prediction is compared with the measured time (relative error
per configuration, and R^2). Writes experiments/results/parameters.json and parameters.png.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from experiments.common import MESHES, best_of, incoherent_rays, save_figure, study_main  # noqa: E402
from experiments.traversal import compiled, queue  # noqa: E402
from jaxrt.accel import build_accel, pack_primitives  # noqa: E402
from jaxrt.io.mesh import load_mesh  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "jaxrt", "data")
SWEEPS = {  # structure -> [(parameter, values)]
    "bvh": [("max_leaf_size", (1, 2, 4, 7)), ("method", ("sah", "median", "midpoint"))],  # leaves hold at most 7
    "grid": [("density", (0.25, 0.5, 1.0, 2.0, 4.0, 8.0))],
    "octree": [("max_depth", (3, 5, 7, 10)), ("max_leaf_size", (2, 8, 32))],
    "kdtree": [("intersection_cost", (5.0, 20.0, 80.0, 320.0)), ("max_leaf_size", (1, 4, 16))],
}


def mesh_path(name):
    return os.path.join(DATA, name) if name == "spot.obj" else os.path.join(MESHES, name)


def run_mesh(name, n_rays, record):
    v, f = load_mesh(mesh_path(name), name)
    prims = pack_primitives(v[f], np.zeros((0, 4)))
    o, d = incoherent_rays(v.min(axis=0), v.max(axis=0), n_rays)
    t = np.full(n_rays, np.inf, np.float32)
    counted = jax.jit(lambda a, o, d, t: a.closest_hit_batch_counted(o, d, t)[1])
    rows = []
    for structure, sweeps in SWEEPS.items():
        for param, values in sweeps:
            for value in values:
                t0 = time.perf_counter()
                accel = build_accel(structure, prims, **{param: value})
                build = time.perf_counter() - t0
                fn = compiled(queue, accel, False, 1)
                jax.block_until_ready(fn(o, d, t))
                seconds = best_of(lambda: jax.block_until_ready(fn(o, d, t)))
                c = jax.tree.map(np.asarray, counted(accel, o, d, t))
                row = {"structure": structure, "parameter": param, "value": value, "build_s": build,
                       "ns_per_ray": seconds / n_rays * 1e9, "B": float(c.box_tests.mean()),
                       "I": float(c.prim_tests.mean()), "trips": float(c.steps.mean())}
                rows.append(row)
                print(f"{name} {structure} {param}={value}: {row['ns_per_ray']:.0f} ns/ray, B {row['B']:.1f}, "
                      f"I {row['I']:.1f}, build {build:.2f} s", flush=True)
    record["results"].append({"mesh": name, "triangles": len(f), "rays": n_rays, "configs": rows,
                              "cost_model": fit_cost_model(rows)})


def fit_cost_model(rows) -> dict:
    """Per structure: b, i (ns per box / primitive test) by non-negative least squares of
    ns_per_ray = b*B + i*I over its configurations; predictions, relative errors and R^2."""
    from scipy.optimize import nnls

    out = {}
    for structure in SWEEPS:
        sel = [r for r in rows if r["structure"] == structure]
        a = np.array([[r["B"], r["I"]] for r in sel])
        y = np.array([r["ns_per_ray"] for r in sel])
        (b, i), _ = nnls(a, y)
        pred = a @ np.array([b, i])
        r2 = 1 - np.sum((y - pred) ** 2) / max(np.sum((y - y.mean()) ** 2), 1e-30)
        out[structure] = {"b_ns": float(b), "i_ns": float(i), "r2": float(r2),
                          "relative_errors": [float(e) for e in (pred - y) / y],
                          "max_relative_error": float(np.max(np.abs((pred - y) / y)))}
    return out


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = record["results"][0]
    panels = [(s, p, v) for s, sweeps in SWEEPS.items() for p, v in sweeps]
    fig, axes = plt.subplots(2, (len(panels) + 1) // 2, figsize=(4 * ((len(panels) + 1) // 2), 7.5))
    for ax, (structure, param, values) in zip(axes.ravel(), panels):
        model = res["cost_model"][structure]
        rows = [r for r in res["configs"] if r["structure"] == structure and r["parameter"] == param]
        x = np.arange(len(rows))
        measured = [r["ns_per_ray"] for r in rows]
        predicted = [model["b_ns"] * r["B"] + model["i_ns"] * r["I"] for r in rows]
        ax.plot(x, measured, "o-", label="measured")
        ax.plot(x, predicted, "s--", label=f"b*B + i*I (b {model['b_ns']:.0f} ns, i {model['i_ns']:.0f} ns)")
        ax.set_xticks(x, [str(r["value"]) for r in rows])
        ax.set_xlabel(param)
        ax.set_ylabel("ns per incoherent ray")
        ax.set_title(f"{structure}: R^2 {model['r2']:.2f}", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"{res['mesh']} ({res['triangles']} triangles), {res['rays']} incoherent rays, one core's work queue")
    save_figure(fig, path)


def fill(record, args):
    record["results"] = []
    for name in args.meshes:
        run_mesh(name, args.rays, record)


def add_arguments(ap):
    ap.add_argument("--meshes", nargs="+", default=["spot.obj"])
    ap.add_argument("--rays", type=int, default=16384)


if __name__ == "__main__":
    study_main("parameters", fill, plot, add_arguments)
