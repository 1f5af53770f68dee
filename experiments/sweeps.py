"""A 16-variant focus sweep three ways, on 1 and 2 host devices, and peak memory as the sweep grows.

    python experiments/sweeps.py            # ~6 minutes on 2 cores
    python experiments/sweeps.py --replot   # redraw the chart from the results file

Writes experiments/results/sweeps.json and sweeps.png. The three ways, all rendering the same 16
images (focus distance 2..6 on scenes/distributed.toml with a lens):

* ``vmapped``: `jaxrt.sweep`, one program with the variants vmapped (4 per device per call);
* ``sequential``: 16 `render_tiles` calls; the focus distance is a traced value, so the program
  compiled for the first is reused by the others;
* ``recompiled``: the same 16 calls with every compiled program dropped before each (what a
  focus distance baked into the program as a constant or static argument costs).

Memory: `jaxrt.sweep` of 4, 16 and 64 variants in fresh processes (keeping no images on the
host, as the CLI does), peak resident set size of each.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from experiments.common import RESULTS, record_or_replot, save_figure  # noqa: E402

SCENE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "distributed.toml")
SIZE, SPP, K = 64, 4, 16


def _setup():
    import jax

    import jaxrt

    c = jaxrt.compile_scene(jaxrt.load_scene(SCENE), width=SIZE, height=SIZE)
    return jax, jaxrt, c, jaxrt.RenderOptions(spp=SPP), np.linspace(2.0, 6.0, K).astype(np.float32)


def ways(record):
    jax, jaxrt, c, opts, focus = _setup()
    import importlib

    render_module = importlib.import_module("jaxrt.render")  # (jaxrt.render is also the function)

    key = jax.random.key(0)
    p = jaxrt.parameter(c, "camera.focus_distance")
    rows = {}
    reference = None
    for devices in (1, 2):
        t0 = time.perf_counter()
        r = jaxrt.sweep(c, {"camera.focus_distance": focus}, key, opts, devices=devices)
        rows[f"vmapped/{devices}dev"] = {"total_s": time.perf_counter() - t0, "compile_s": r.compile_seconds,
                                         "render_s": r.render_seconds}
        reference = r.images if reference is None else reference
        assert np.array_equal(r.images, reference), "a sweep must give the same bits on 1 and 2 devices"
        for label, drop in (("sequential", False), ("recompiled", True)):
            render_module._PROGRAMS.clear()
            jax.clear_caches()
            t0 = time.perf_counter()
            compile_s = render_s = 0.0
            worst = 0.0
            for k, v in enumerate(focus):
                if drop:
                    render_module._PROGRAMS.clear()
                    jax.clear_caches()
                out = jaxrt.render_tiles(*p.set(c.arrays, c.camera, jax.numpy.float32(v)), key, opts, devices=devices)
                compile_s += out.compile_seconds
                render_s += out.render_seconds
                worst = max(worst, float(np.abs(out.image - reference[k]).max()))
            rows[f"{label}/{devices}dev"] = {"total_s": time.perf_counter() - t0, "compile_s": compile_s,
                                            "render_s": render_s, "max_abs_diff_to_sweep": worst}
        print({k: round(v["total_s"], 2) for k, v in rows.items()}, flush=True)
    base = rows["vmapped/1dev"]["total_s"]
    for row in rows.values():
        row["ratio_to_vmapped_1dev"] = row["total_s"] / base
    record["ways"] = rows


def _peak_rss_child(k: int) -> None:
    jax, jaxrt, c, opts, _ = _setup()
    t0 = time.perf_counter()
    r = jaxrt.sweep(c, {"camera.focus_distance": np.linspace(2.0, 6.0, k)}, jax.random.key(0), opts, devices=2,
                    keep_images=False, on_variant=lambda i, image: None)
    print(json.dumps({"variants": k, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "seconds": time.perf_counter() - t0, "render_s": r.render_seconds}))


def memory(record):
    rows = []
    for k in (4, 16, 64):
        out = subprocess.run([sys.executable, __file__, "--rss-child", str(k)], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    record["memory"] = rows


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    rows = record["ways"]
    labels = list(rows)
    comp = [rows[k]["compile_s"] for k in labels]
    rend = [rows[k]["render_s"] for k in labels]
    x = np.arange(len(labels))
    ax.bar(x, comp, label="compile")
    ax.bar(x, rend, bottom=comp, label="render")
    for i, k in enumerate(labels):
        ax.text(i, comp[i] + rend[i], f"{rows[k]['ratio_to_vmapped_1dev']:.2f}x", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, labels, rotation=20, fontsize=8)
    ax.set_ylabel("seconds (16 variants)")
    ax.set_title(f"16-variant focus sweep, {SIZE}x{SIZE}, {SPP} spp (ratio to vmapped, 1 device)")
    ax.legend()
    mem = record["memory"]
    ax2.plot([m["variants"] for m in mem], [m["peak_rss_mb"] for m in mem], "o-")
    ax2.set_xscale("log", base=2)
    ax2.set_ylim(0, max(m["peak_rss_mb"] for m in mem) * 1.3)
    ax2.set_xlabel("variants in the sweep")
    ax2.set_ylabel("peak RSS (MB)")
    ax2.set_title("memory as the sweep grows (2 devices)")
    save_figure(fig, path)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--replot", action="store_true")
    ap.add_argument("--rss-child", type=int)
    args = ap.parse_args()
    if args.rss_child:
        return _peak_rss_child(args.rss_child)

    def fill(record):
        record.update(scene="scenes/distributed.toml", size=SIZE, spp=SPP, variants=K)
        ways(record)
        memory(record)

    record = record_or_replot("sweeps", args.replot, fill)
    plot(record, os.path.join(RESULTS, "sweeps.png"))


if __name__ == "__main__":
    main()
