"""Shared helpers for the benchmark scripts: machine/version records, ray sets, timing."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
MESHES = os.path.join(os.path.dirname(os.path.dirname(HERE)), "shared", "meshes")


def machine_record(devices: bool = True) -> dict:
    """The command, date, commit, versions and machine; `devices=False` leaves out the JAX devices
    (listing them starts JAX's backend, after which a study cannot set its host device count)."""
    import jax
    import jaxlib

    cpu = platform.processor()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    return {
        "command": " ".join([os.path.relpath(sys.argv[0], os.path.dirname(HERE))] + sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "git_commit": commit,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "python": platform.python_version(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        **({"jax_devices": [str(d) for d in jax.devices()]} if devices else {}),
    }


def write_results(name: str, record: dict) -> str:
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"{name}.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(record, f, indent=2)
    os.replace(tmp, path)
    return path


def camera_rays(lo, hi, width: int, height: int, block: int = 32):
    """Primary rays of a camera framing the box [lo, hi] from +z, in block x block pixel order."""
    center = 0.5 * (lo + hi)
    extent = np.max(hi - lo)
    eye = center + np.array([0.0, 0.0, 2.0 * extent])
    ys, xs = np.mgrid[0:height, 0:width]
    order = np.lexsort(((xs % block).ravel(), (ys % block).ravel(), (xs // block).ravel(), (ys // block).ravel()))
    t = np.tan(np.deg2rad(30.0) / 2)
    sx = (2 * (xs.ravel()[order] + 0.5) / width - 1) * t * width / height
    sy = (1 - 2 * (ys.ravel()[order] + 0.5) / height) * t
    d = np.stack([sx, sy, -np.ones_like(sx)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(eye, d.shape)
    return o.astype(np.float32), d.astype(np.float32)


def incoherent_rays(lo, hi, n: int, seed: int = 0):
    """Random origins in the box, random directions: the bounce rays of a path tracer, roughly."""
    rng = np.random.default_rng(seed)
    o = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def best_of(fn, repeats: int = 3) -> float:
    """Best wall time of `repeats` calls (the machine is shared and noisy: the minimum is the signal)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def record_or_replot(name: str, replot: bool, fill) -> dict:
    """The results record: read back from results/NAME.json with `replot`, else a fresh machine
    record that `fill(record)` completes, written atomically."""
    if replot:
        with open(os.path.join(RESULTS, f"{name}.json")) as f:
            return json.load(f)
    import jax

    record = machine_record(devices=False)
    fill(record)  # (it may configure the host devices first)
    record["jax_devices"] = [str(d) for d in jax.devices()]
    write_results(name, record)
    return record


def study_main(name: str, fill, plot, add_arguments=None) -> None:
    """A study's command line: run it (`fill(record, args)`) and write results/NAME.json, or
    re-read that with --replot; then draw results/NAME.png with `plot(record, path)`."""
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--replot", action="store_true", help="redraw the chart from the saved results")
    if add_arguments is not None:
        add_arguments(ap)
    args = ap.parse_args()
    record = record_or_replot(name, args.replot, lambda record: fill(record, args))
    plot(record, os.path.join(RESULTS, f"{name}.png"))


def panels(n: int, width: float = 5, height: float = 4):
    """A row of `n` chart panels, drawn headless: (figure, axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(width * n, height), squeeze=False)
    return fig, axes[0]


def save_figure(fig, path: str) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
