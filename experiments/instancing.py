"""Instancing: a herd of N placements of spot (5,856 triangles each) on a ground quad, with the
placements flattened into world space against shared (`[render] instancing`: one BVH for the
mesh under a top-level BVH over the placements, `jaxrt.accel.instances`), side by side in one
process: build time, the build's peak host memory (tracemalloc: numpy's allocations), device
memory of the scene's arrays, compile time, and render time through `render_tiles` on both host
devices (best of 3 rounds, the two modes timed in turn), with the images compared. The largest
herd (900 placements, 5.3 M triangles) is rendered shared only: flattened it would need about
18 GB to build.

    python experiments/instancing.py

Writes experiments/results/instancing.json and instancing.png (`--replot` redraws the chart).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import save_figure, study_main  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HERDS = (10, 40, 160, 900)
FLATTEN_UP_TO = 160
WIDTH, HEIGHT, SPP, ROUNDS = 128, 96, 4, 3


def herd_toml(n: int, instancing: str) -> str:
    spot = os.path.join(REPO, "jaxrt", "data", "spot.obj")
    head = f"""
[camera]
position = [0.0, 6.0, 12.0]
look_at = [0.0, 0.0, -10.0]
fov = 60.0
[render]
spp = {SPP}
instancing = "{instancing}"
[meshes.spot]
file = "{spot}"
smooth = true
[materials.cow]
diffuse = [0.8, 0.75, 0.7]
[materials.ground]
diffuse = [0.4, 0.45, 0.3]
[[lights]]
position = [3.0, 6.0, 5.0]
intensity = 60.0
[[shapes]]
type = "quad"
corner = [-30.0, 0.0, 5.0]
edge_u = [60.0, 0.0, 0.0]
edge_v = [0.0, 0.0, -60.0]
material = "ground"
"""
    cows = "".join(
        f'[[shapes]]\ntype = "mesh"\nmesh = "spot"\nmaterial = "cow"\ntransform = [{{ rotate = {{ axis = [0.0, 1.0, 0.0], '
        f'degrees = {i * 37 % 360}.0 }} }}, {{ translate = [{(i % 30) * 1.6 - 24}, 0.737, {-(i // 30) * 1.6}] }}]\n'
        for i in range(n))
    return head + cows


def fill(record, args):
    from jaxrt.devices import configure_host

    configure_host(os.cpu_count() or 1)
    import tracemalloc

    import jax
    import numpy as np

    import jaxrt

    record.update(width=WIDTH, height=HEIGHT, spp=SPP, rounds=ROUNDS, herds={})
    folder = tempfile.mkdtemp()
    for n in HERDS:
        modes = ("flatten", "share") if n <= FLATTEN_UP_TO else ("share",)
        compiled, entry = {}, {"placements": n, "placed_triangles": 5856 * n}
        for mode in modes:
            path = os.path.join(folder, f"herd_{n}_{mode}.toml")
            with open(path, "w") as f:
                f.write(herd_toml(n, mode))
            scene = jaxrt.load_scene(path)
            tracemalloc.start()
            t0 = time.perf_counter()
            c = jaxrt.compile_scene(scene, width=WIDTH, height=HEIGHT)
            build = time.perf_counter() - t0
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            device = sum(x.nbytes for x in jax.tree.leaves(c.arrays) if hasattr(x, "nbytes"))
            compiled[mode] = c
            entry[mode] = {"accel": c.accel_name, "build_s": build, "build_peak_host_mb": peak / 1e6,
                           "device_mb": device / 1e6}
        options = jaxrt.options_from_settings(compiled[modes[0]].scene.render)[0]
        run = lambda mode: jaxrt.render_tiles(compiled[mode].arrays, compiled[mode].camera, jax.random.key(0), options,
                                              devices="all")
        images, seconds = {}, {m: [] for m in modes}
        for mode in modes:
            first = run(mode)
            entry[mode]["compile_s"], images[mode] = first.compile_seconds, first.image
        for _ in range(ROUNDS):
            for mode in modes:
                seconds[mode].append(run(mode).render_seconds)
        for mode in modes:
            entry[mode]["ns_per_sample"] = 1e9 * min(seconds[mode]) / (WIDTH * HEIGHT * SPP)
        if len(modes) == 2:
            diff = np.abs(images["share"] - images["flatten"])
            entry["max_abs_difference"] = float(diff.max())
            entry["slowdown"] = entry["share"]["ns_per_sample"] / entry["flatten"]["ns_per_sample"]
        record["herds"][str(n)] = entry
        print(n, {m: {k: round(v, 3) if isinstance(v, float) else v for k, v in entry[m].items()} for m in modes},
              {k: entry[k] for k in ("max_abs_difference", "slowdown") if k in entry}, flush=True)


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    herds = record["herds"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for mode, color in (("flatten", "tab:gray"), ("share", "tab:blue")):
        pts = [(h["placed_triangles"], h[mode]) for h in herds.values() if mode in h]
        x = [p[0] for p in pts]
        for ax, key, label in zip(axes, ("build_peak_host_mb", "build_s", "ns_per_sample"),
                                  ("peak host memory of the build (MB)", "build time (s)", "render ns per sample")):
            ax.plot(x, [p[1][key] for p in pts], "o-", color=color, label=mode)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("placed triangles")
            ax.set_ylabel(label)
    axes[0].legend()
    fig.suptitle(f"herds of spot, {record['width']}x{record['height']}, {record['spp']} spp, both host devices "
                 f"({record['date'][:10]})")
    save_figure(fig, path)


if __name__ == "__main__":
    study_main("instancing", fill, plot)
