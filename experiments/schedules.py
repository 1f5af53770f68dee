"""The two schedules of a call's rays side by side: the wavefront (`jaxrt.wavefront`: all rays of a
call through one queue, waves of `WAVE_RAYS`) against the per-sample stack path (each sample's ray
tree on its own stack, pixels in lockstep under `vmap`), on the default scene and every example
scene, with its own structure and options (spp set to 4), at 160x120, through `render_tiles` on
both host devices (as the CLI). Best of 3 rounds, the two schedules timed in turn in each round;
compile time apart; the images compared (the same rays, summed in another order).

    python experiments/schedules.py

Writes experiments/results/schedules.json and schedules.png (`--replot` redraws the chart). `RenderOptions.schedule = "auto"`
takes the wavefront where the structure is searched by the work queue: the choice this measures.
"""

from __future__ import annotations

import dataclasses
import glob
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import save_figure, study_main  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WIDTH, HEIGHT, SPP, ROUNDS = 160, 120, 4, 3
SCHEDULES = ("per_sample", "wavefront")


def fill(record, args):
    from jaxrt.devices import configure_host

    configure_host(os.cpu_count() or 1)
    import jax
    import numpy as np

    import jaxrt
    from jaxrt.wavefront import uses_wavefront

    record.update(width=WIDTH, height=HEIGHT, spp=SPP, rounds=ROUNDS, scenes={})
    scenes = [("default scene", jaxrt.default_scene())]
    scenes += [(os.path.basename(p), jaxrt.load_scene(p)) for p in sorted(glob.glob(os.path.join(REPO, "scenes", "*.toml")))]
    for name, scene in scenes:
        c = jaxrt.compile_scene(scene, width=WIDTH, height=HEIGHT)
        base = dataclasses.replace(jaxrt.options_from_settings(scene.render)[0], spp=SPP)
        options = {s: dataclasses.replace(base, schedule=s) for s in SCHEDULES}
        compile_s, seconds, images = {}, {s: [] for s in SCHEDULES}, {}
        run = lambda s: jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(0), options[s], devices="all")
        for s in SCHEDULES:
            first = run(s)
            compile_s[s], images[s] = first.compile_seconds, first.image
        for _ in range(ROUNDS):
            for s in SCHEDULES:
                seconds[s].append(run(s).render_seconds)
        n = WIDTH * HEIGHT * SPP
        best = {s: min(seconds[s]) for s in SCHEDULES}
        diff = np.abs(images["wavefront"] - images["per_sample"]).max(axis=-1)
        entry = {"accel": c.accel_name, "queued": uses_wavefront(c.arrays, dataclasses.replace(base, schedule="auto")),
                 "ns_per_sample": {s: 1e9 * best[s] / n for s in SCHEDULES},
                 "compile_s": compile_s, "speedup": best["per_sample"] / best["wavefront"],
                 "max_abs_difference": float(diff.max()), "pixels_off_by_1e-4": int((diff > 1e-4).sum()),
                 "relative_mean_difference": float(abs(images["wavefront"].mean() / images["per_sample"].mean() - 1))}
        record["scenes"][name] = entry
        print(f"{name} ({c.accel_name}): per-sample {entry['ns_per_sample']['per_sample']:.0f} ns/sample, wavefront "
              f"{entry['ns_per_sample']['wavefront']:.0f}: {entry['speedup']:.2f}x; compile "
              f"{compile_s['per_sample']:.1f} s / {compile_s['wavefront']:.1f} s; {entry['pixels_off_by_1e-4']} px off "
              f"by > 1e-4, mean {entry['relative_mean_difference']:.1e}", flush=True)


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(record["scenes"])
    speed = [record["scenes"][n]["speedup"] for n in names]
    colors = ["tab:blue" if record["scenes"][n]["queued"] else "tab:gray" for n in names]
    fig, ax = plt.subplots(figsize=(8, 0.4 * len(names) + 1.2))
    y = np.arange(len(names))
    ax.barh(y, speed, color=colors)
    ax.axvline(1.0, color="k", lw=0.8)
    ax.set_yticks(y, [f"{n} ({record['scenes'][n]['accel']})" for n in names])
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("wavefront speed-up over the per-sample schedule (blue: auto takes the wavefront)")
    ax.set_title(f"{record['width']}x{record['height']}, {record['spp']} spp, both host devices ({record['date'][:10]})")
    save_figure(fig, path)


if __name__ == "__main__":
    study_main("schedules", fill, plot)
