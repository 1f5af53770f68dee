"""Scaling past one process: the same render and the same sweep by 1 process with 1 and with 2
host devices, and by 2 processes with 1 device each (`jaxrt.processes`, gloo over the loopback
address), each as `jaxrt` commands in fresh processes, one configuration after another; the
outputs compared byte for byte with the one-process ones. Wall time includes each process's start,
build, compile and the group's gather; render time is what process 0's summary line reports.

    python experiments/processes.py

Writes experiments/results/processes.json and processes.png (`--replot` redraws the chart).
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import save_figure, study_main  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(REPO, "scenes", "cornell_area_light.toml")
WORK = {
    "render 256x256, 64 spp": ["render", SCENE, "--width", "256", "--height", "256", "--spp", "64"],
    "sweep of 16 fov values, 96x72, 16 spp": ["sweep", SCENE, "--width", "96", "--height", "72", "--spp", "16",
                                              "--param", "camera.fov=30:60:16"],
}
CONFIGS = (("1 process, 1 device", 1, 1), ("1 process, 2 devices", 1, 2), ("2 processes, 1 device each", 2, 1))
ROUNDS = 2


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(argv, out, processes, devices):
    """Wall seconds, and process 0's stdout, of `jaxrt ARGV -o OUT` in `processes` fresh processes."""
    flag = ["-o", out]
    base = [sys.executable, "-m", "jaxrt", *argv, *flag, "--devices", str(devices), "--no-progress", "--quiet",
            "--no-compile-cache"]
    port = _port()
    group = lambda i: [] if processes == 1 else ["--coordinator", f"127.0.0.1:{port}", "--num-processes",
                                                 str(processes), "--process-id", str(i)]
    start = time.perf_counter()
    procs = [subprocess.Popen([*base, *group(i)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(processes)]
    outs = [p.communicate(timeout=900) for p in procs]
    wall = time.perf_counter() - start
    for p, (o, e) in zip(procs, outs):
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} ({processes} processes) failed: {e[-2000:]}")
    return wall, outs[0][0]


def _files(out):
    """Every EXR's channels (pixels, not bytes: the header counts calls, which depend on the devices)."""
    import OpenEXR

    paths = [os.path.join(out, f) for f in sorted(os.listdir(out)) if f.endswith(".exr")] if os.path.isdir(out) else [out]
    channels = lambda path: {k: v.pixels.tobytes() for k, v in OpenEXR.File(path).channels().items()}
    return {os.path.basename(p) if os.path.isdir(out) else "image": channels(p) for p in paths}


def fill(record, args):
    record.update(rounds=ROUNDS, work={})
    folder = tempfile.mkdtemp()
    for name, argv in WORK.items():
        entry, reference = {}, None
        for label, processes, devices in CONFIGS:
            walls, renders, group_times = [], [], []
            for r in range(ROUNDS):
                out = os.path.join(folder, f"{len(record['work'])}_{processes}_{devices}_{r}" + (".exr" if argv[0] == "render" else ""))
                wall, stdout = run(argv, out, processes, devices)
                walls.append(wall)
                renders.append(float(re.search(r"render ([0-9.]+) s", stdout).group(1)))
                manifest = os.path.join(out, "sweep.json") if argv[0] == "sweep" else os.path.splitext(out)[0] + ".json"
                times = json.load(open(manifest))["times"]
                group_times.append({k: v for k, v in times.items() if k.startswith("group_")})
                files = _files(out)
                reference = reference or files
                same = files == reference
            entry[label] = {"processes": processes, "devices": devices, "wall_s": min(walls), "render_s": min(renders),
                            "same_pixels_as_one_process": same,
                            # process 0's collectives in its fastest round: waiting for the group, gathering
                            "group_times": group_times[renders.index(min(renders))]}
            print(name, label, entry[label], flush=True)
        record["work"][name] = entry


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(record["work"]), figsize=(6 * len(record["work"]), 3.6))
    for ax, (name, entry) in zip(np.atleast_1d(axes), record["work"].items()):
        labels = list(entry)
        y = np.arange(len(labels))
        ax.barh(y - 0.2, [entry[k]["wall_s"] for k in labels], 0.4, label="wall (start, build, compile, render, gather)")
        ax.barh(y + 0.2, [entry[k]["render_s"] for k in labels], 0.4, label="render (process 0's report)")
        ax.set_yticks(y, labels)
        ax.invert_yaxis()
        ax.set_xlabel("seconds")
        ax.set_title(name)
    np.atleast_1d(axes)[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"one and two processes on this 2-core machine ({record['date'][:10]})")
    save_figure(fig, path)


if __name__ == "__main__":
    study_main("processes", fill, plot)
