"""Every acceleration structure side by side with Embree in one run: Mrays/s, build time, memory
and the cost-model counters (trips, box / plane tests, primitive tests per ray), and the stack
BVH with each bounding volume (AABB, sphere, OBB, 14-DOP) as its node volume.

    python experiments/structures.py                          # spot and the bunny (~10 minutes)
    python experiments/structures.py --meshes teapot.obj --rays 16384

Writes experiments/results/structures.json and structures.png. Ray sets as in traversal.py
(primary rays in 8x8 blocks, incoherent rays, shadow rays from the primary hits, any-hit), all
through each structure's work queue (`closest_hit_batch` / `any_hit_batch`), one device. The
counters come from `closest_hit_batch_counted` on the incoherent rays; `agreement_with_embree` is
the fraction of rays with Embree's primitive (closest hit) or Embree's occlusion (shadow rays).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from experiments.common import MESHES, RESULTS, best_of, machine_record, record_or_replot, save_figure, write_results  # noqa: E402
from experiments.traversal import compiled, embree, queue, ray_sets  # noqa: E402
from jaxrt.accel import build_accel, pack_primitives  # noqa: E402
from jaxrt.io.mesh import load_mesh  # noqa: E402

STRUCTURES = {  # label -> (registry name, build parameters): the defaults, plus the variants worth a bar
    "bvh": ("bvh", {}),
    "grid": ("grid", {}),
    "kdtree": ("kdtree", {}),
    "octree": ("octree", {}),
    "octree/intermediate": ("octree", dict(keep_at_intermediate=True)),
    "nested_grid": ("nested_grid", {}),
    "bsp": ("bsp", {}),
    "bvh_stack/aabb": ("bvh_stack", dict(volume="aabb")),
    "bvh_stack/sphere": ("bvh_stack", dict(volume="sphere")),
    "bvh_stack/obb": ("bvh_stack", dict(volume="obb")),
    "bvh_stack/kdop": ("bvh_stack", dict(volume="kdop")),
}
RAY_SETS = ("primary", "incoherent", "shadow")


def device_bytes(accel) -> int:
    return int(sum(x.nbytes for x in jax.tree.leaves(accel) if hasattr(x, "nbytes")))


def run_mesh(name, args, record):
    v, f = load_mesh(os.path.join(MESHES, name), name)
    tri = v[f]
    prims = pack_primitives(tri, np.zeros((0, 4)))
    t0 = time.perf_counter()
    es = embree(tri)
    es.run(np.zeros((1, 3), np.float32), np.full((1, 3), 3 ** -0.5, np.float32), output=1)  # Embree builds lazily
    row = {"mesh": name, "triangles": len(f), "embree_build_s": time.perf_counter() - t0, "structures": {}}
    rays = ray_sets(v, args.rays, es)
    refs = {}
    for label, (o, d, t, any_hit) in rays.items():
        if any_hit:
            s = best_of(lambda: es.run(o, d, dists=t, query="OCCLUDED"))
            refs[label] = np.asarray(es.run(o, d, dists=t, query="OCCLUDED")) >= 0
        else:
            s = best_of(lambda: es.run(o, d, output=1))
            refs[label] = np.asarray(es.run(o, d, output=1)["primID"])
        row[f"{label}/embree_mrays_s"] = len(o) / s / 1e6
    counted = jax.jit(lambda a, o, d, t: a.closest_hit_batch_counted(o, d, t)[1])
    for label in args.structures:
        accel_name, params = STRUCTURES[label]
        t0 = time.perf_counter()
        accel = build_accel(accel_name, prims, **params)
        out = {"build_s": time.perf_counter() - t0, "device_bytes": device_bytes(accel), "params": params}
        for ray_label, (o, d, t, any_hit) in rays.items():
            fn = compiled(queue, accel, any_hit, 1)
            t0 = time.perf_counter()
            got = np.asarray(fn(o, d, t))
            first = time.perf_counter() - t0
            s = best_of(lambda: jax.block_until_ready(fn(o, d, t)))
            out[f"{ray_label}_mrays_s"] = len(o) / s / 1e6
            out[f"{ray_label}_compile_s"] = max(first - s, 0.0)
            out[f"{ray_label}_agreement_with_embree"] = float(np.mean((got != 0) == refs[ray_label] if any_hit
                                                                      else got == refs[ray_label]))
        o, d, t, _ = rays["incoherent"]
        c = jax.tree.map(np.asarray, counted(accel, o, d, t))
        out.update(steps_per_ray=float(c.steps.mean()), box_tests_per_ray=float(c.box_tests.mean()),
                   prim_tests_per_ray=float(c.prim_tests.mean()))
        if c.false_positives is not None:  # bounding-volume BVHs: leaves entered that gave no closer hit
            out["false_positive_leaves_per_ray"] = float(c.false_positives.mean())
        row["structures"][label] = out
        print(f"{name} {label}: build {out['build_s']:.2f} s, {out['device_bytes'] / 2**20:.1f} MiB, "
              + ", ".join(f"{r} {out[f'{r}_mrays_s']:.3f} Mrays/s (Embree {row[f'{r}/embree_mrays_s']:.2f})" for r in RAY_SETS)
              + f"; per incoherent ray {out['steps_per_ray']:.1f} trips, {out['box_tests_per_ray']:.1f} box/plane tests, "
              f"{out['prim_tests_per_ray']:.1f} primitive tests", flush=True)
    record["results"].append(row)


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    res = record["results"]
    fig, axes = plt.subplots(2, len(res), figsize=(6.5 * len(res) + 2, 8), squeeze=False)
    colors = plt.get_cmap("tab20").colors
    for col, row in enumerate(res):
        labels = list(row["structures"])
        x = np.arange(len(RAY_SETS))
        w = 0.8 / (len(labels) + 1)
        ax = axes[0, col]
        for k, label in enumerate(labels):
            ax.bar(x + k * w, [row["structures"][label][f"{r}_mrays_s"] for r in RAY_SETS], w, label=label, color=colors[k])
        ax.bar(x + len(labels) * w, [row[f"{r}/embree_mrays_s"] for r in RAY_SETS], w, label="embree (1 thread)", color="k")
        ax.set_xticks(x + 0.4 - w / 2, RAY_SETS)
        ax.set_yscale("log")
        ax.set_ylabel("Mrays/s")
        ax.set_title(f"{row['mesh']} ({row['triangles']} triangles)")
        if col == len(res) - 1:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        ax = axes[1, col]
        y = np.arange(len(labels))
        s = [row["structures"][label] for label in labels]
        ax.barh(y - 0.2, [r["box_tests_per_ray"] for r in s], 0.4, label="box / plane tests per ray")
        ax.barh(y + 0.2, [r["prim_tests_per_ray"] for r in s], 0.4, label="primitive tests per ray")
        ax.set_yticks(y, [f"{label} (build {r['build_s']:.1f} s, {r['device_bytes'] / 2**20:.1f} MiB)" for label, r in zip(labels, s)],
                      fontsize=7)
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.legend(fontsize=7)
        ax.set_title("cost-model counters, incoherent rays")
    fig.suptitle(f"jax {record['jax']} on {record['cpu']}", fontsize=8)
    save_figure(fig, path)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--meshes", nargs="+", default=["spot.obj", "stanford-bunny.obj"])
    p.add_argument("--structures", nargs="+", default=list(STRUCTURES), choices=list(STRUCTURES))
    p.add_argument("--rays", type=int, default=65536)
    p.add_argument("--replot", action="store_true", help="redraw the chart from the results file, measure nothing")
    args = p.parse_args()
    if args.replot:
        plot(record_or_replot("structures", True, None), os.path.join(RESULTS, "structures.png"))
        return
    record = machine_record()
    record.update(rays=args.rays, results=[])
    for name in args.meshes:
        if not os.path.isfile(os.path.join(MESHES, name)):
            print(f"skip {name}: not in {MESHES}")
            continue
        run_mesh(name, args, record)
        path = write_results("structures", record)  # after every mesh: an interrupted run keeps what it measured
        plot(record, path.replace(".json", ".png"))
    print("wrote", os.path.join("experiments", "results", "structures.json"))


if __name__ == "__main__":
    main()
