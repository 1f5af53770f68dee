"""Speed against accuracy: RMSE against render time for every sampler and structure, 8 seeds, on
three scenes, with equal-time images.

    python experiments/accuracy.py            # ~36 minutes (most of it the distributed scene's reference)
    python experiments/accuracy.py --replot

Scenes (scenes/): cornell_area_light (area light, interreflection to depth 3), soft_shadows
(one quad light, direct light only), distributed (three area-light kinds, glossy floor, motion
blur, depth of field), rendered at SIZE. Each has a reference of REFERENCE_SPP (sobol, another key)
from jaxrt itself (jaxrt against the independent Mitsuba 3 reference of cornell_area_light is
tests/test_reference.py's and mitsuba_reference.py's business).

One compiled program per (scene, sampler, structure) draws one sample per pixel per call; an
N-sample image is N such passes with the sampler told N (so stratified and sobol points are those
of an N-sample render). Compile time is recorded apart. The samplers' errors are measured with
the BVH over SEEDS keys at each N; the other structures find the same hits (checked: the same
image to 1e-5 at one N), so they change only the time, measured for each at each N. The
equal-time panel renders, for the distributed scene, what each sampler and structure reaches in
the time the BVH takes for EQUAL_TIME_SPP sobol samples. Relative MSE is mean((x - ref)^2 /
(ref^2 + 0.01)). Writes experiments/results/accuracy.json, accuracy.png, accuracy_images.png.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxrt  # noqa: E402
from experiments.common import RESULTS, save_figure, study_main  # noqa: E402
from jaxrt.devices import resolve_devices  # noqa: E402
from jaxrt.render import _compiled_batch_program, tile_layout  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES = ("cornell_area_light", "soft_shadows", "distributed")
SIZE = (48, 36)
SAMPLERS = ("independent", "stratified", "sobol")
STRUCTURES = ("bvh", "grid", "kdtree", "octree")
COUNTS = (1, 4, 16, 64)
SEEDS = 8
REFERENCE_SPP = 2048
EQUAL_TIME_SPP = 16


class PassRenderer:
    """One compiled program per options; `render(key, n)` = n one-sample passes over all pixels."""

    def __init__(self, compiled, options):
        self.c, self.options = compiled, dataclasses.replace(options, spp=1)
        key = jax.random.key(0)
        t0 = time.perf_counter()
        self.program = _compiled_batch_program(compiled.arrays, compiled.camera, key, self.options, resolve_devices(None))
        self.compile_seconds = time.perf_counter() - t0
        cam = compiled.camera
        self.tiles = [jnp.asarray(t) for t in tile_layout(cam.width, cam.height, options.tile_size, options.batch)]
        self.keep = [np.asarray(t) >= 0 for t in self.tiles]

    def render(self, key, n: int):
        cam = self.c.camera
        total = np.zeros((cam.width * cam.height, 3), np.float64)
        t0 = time.perf_counter()
        for k in range(n):
            outs = [self.program(self.c.arrays, cam, key, ids, jnp.full(ids.shape, k, jnp.uint32), jnp.uint32(n))[0]
                    for ids in self.tiles]
            for ids, keep, s in zip(self.tiles, self.keep, outs):
                total[np.asarray(ids)[keep]] += np.asarray(s)[keep]
        seconds = time.perf_counter() - t0
        return (total / n).reshape(cam.height, cam.width, 3).astype(np.float32), seconds


def errors(image, ref):
    d = image.astype(np.float64) - ref
    return float(np.sqrt(np.mean(d * d))), float(np.mean(d * d / (ref * ref + 0.01)))


def run_scene(name, record):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", f"{name}.toml"))
    base, _ = jaxrt.options_from_settings(scene.render)
    base = dataclasses.replace(base, tile_size=8, batch=SIZE[0] * SIZE[1])  # one call per pass
    out = {"scene": name, "size": SIZE, "options": str(base), "samplers": {}, "structures": {}}
    compiled = {s: jaxrt.compile_scene(scene, accel=s, width=SIZE[0], height=SIZE[1]) for s in STRUCTURES}
    t0 = time.perf_counter()
    ref_renderer = PassRenderer(compiled["bvh"], dataclasses.replace(base, sampler="sobol"))
    ref, _ = ref_renderer.render(jax.random.key(10_000), REFERENCE_SPP)
    ref = ref.astype(np.float64)
    out["reference_seconds"] = time.perf_counter() - t0
    for sampler in SAMPLERS:
        r = PassRenderer(compiled["bvh"], dataclasses.replace(base, sampler=sampler))
        rows = []
        for n in COUNTS:
            e = [errors(*(r.render(jax.random.key(seed), n)[0], ref)) for seed in range(SEEDS)]
            rows.append({"spp": n, "rmse": [x for x, _ in e], "relmse": [y for _, y in e]})
        out["samplers"][sampler] = {"compile_seconds": r.compile_seconds, "counts": rows}
        print(f"{name} {sampler}: rmse at {COUNTS}: " + ", ".join(f"{np.mean(x['rmse']):.3g}" for x in rows), flush=True)
    for structure in STRUCTURES:
        for sampler in SAMPLERS:
            r = PassRenderer(compiled[structure], dataclasses.replace(base, sampler=sampler))
            times = []
            for n in COUNTS:
                r.render(jax.random.key(0), 1)  # warm
                image, seconds = r.render(jax.random.key(0), n)
                times.append(min(seconds, r.render(jax.random.key(0), n)[1]))
                if n == COUNTS[1] and sampler == "sobol":
                    same = PassRenderer(compiled["bvh"], dataclasses.replace(base, sampler=sampler)).render(jax.random.key(0), n)[0]
                    out.setdefault("same_image_as_bvh", {})[structure] = float(np.abs(image - same).max())
            out["structures"].setdefault(structure, {})[sampler] = {"compile_seconds": r.compile_seconds, "seconds": times}
        print(f"{name} {structure}: sobol seconds at {COUNTS}: "
              + ", ".join(f"{s:.3f}" for s in out["structures"][structure]["sobol"]["seconds"]), flush=True)
    if name == "distributed":
        out["equal_time"] = equal_time(compiled, base, ref, out)
    record["scenes"].append(out)


def equal_time(compiled, base, ref, out):
    """What each sampler (BVH) and each structure (sobol) reaches in the BVH's time for
    EQUAL_TIME_SPP sobol samples: N = that time / its own time per sample."""
    per_sample = lambda s, smp: out["structures"][s][smp]["seconds"][-1] / COUNTS[-1]
    budget = EQUAL_TIME_SPP * per_sample("bvh", "sobol")
    panels = [("bvh", smp) for smp in SAMPLERS] + [(s, "sobol") for s in STRUCTURES if s != "bvh"]
    rows, images = [], {"reference": ref.astype(np.float32)}
    for structure, sampler in panels:
        n = max(1, int(budget / per_sample(structure, sampler)))
        r = PassRenderer(compiled[structure], dataclasses.replace(base, sampler=sampler))
        image, seconds = r.render(jax.random.key(1), n)
        rmse, rel = errors(image, ref)
        rows.append({"structure": structure, "sampler": sampler, "spp": n, "seconds": seconds, "rmse": rmse,
                     "relmse": rel})
        images[f"{structure} {sampler}"] = image
    np.savez_compressed(os.path.join(RESULTS, "accuracy_images.npz"), **images)
    return {"budget_seconds": budget, "panels": rows}


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(record["scenes"])
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.2), squeeze=False)
    for ax, s in zip(axes[0], record["scenes"]):
        for sampler, marker in zip(SAMPLERS, "os^"):
            rm = np.array([c["rmse"] for c in s["samplers"][sampler]["counts"]])
            for structure, color in zip(STRUCTURES, ("tab:blue", "tab:orange", "tab:green", "tab:red")):
                t = s["structures"][structure][sampler]["seconds"]
                ax.errorbar(t, rm.mean(1), yerr=rm.std(1), marker=marker, color=color, ms=4, lw=1,
                            alpha=1.0 if structure == "bvh" else 0.55,
                            label=f"{sampler}" if structure == "bvh" else (structure if sampler == "sobol" else None))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("render seconds (compile apart)")
        ax.set_ylabel(f"RMSE vs {REFERENCE_SPP}-spp reference ({SEEDS} seeds)")
        # a program already compiled for the same options is reused (compile 0): the largest over
        # the samplers is the structure's compile (the BVH's also ran the sampler study first)
        compile_s = {k: max(x["compile_seconds"] for x in v.values()) for k, v in s["structures"].items()}
        compile_s["bvh"] = max([compile_s["bvh"]] + [v["compile_seconds"] for v in s["samplers"].values()])
        comp = ", ".join(f"{k} {v:.1f}" for k, v in compile_s.items())
        ax.set_title(f"{s['scene']} {s['size'][0]}x{s['size'][1]}, spp {list(COUNTS)}\ncompile s: {comp}", fontsize=8)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    save_figure(fig, path)
    images_path = os.path.join(RESULTS, "accuracy_images.npz")
    eq = next((s["equal_time"] for s in record["scenes"] if "equal_time" in s), None)
    if eq is None or not os.path.exists(images_path):
        return
    images = np.load(images_path)
    keys = ["reference"] + [f"{p['structure']} {p['sampler']}" for p in eq["panels"]]
    fig, axes = plt.subplots(1, len(keys), figsize=(2.6 * len(keys), 2.6))
    for ax, k in zip(axes, keys):
        ax.imshow(np.clip(images[k], 0, 1) ** (1 / 2.2))
        ax.axis("off")
        p = next((p for p in eq["panels"] if f"{p['structure']} {p['sampler']}" == k), None)
        ax.set_title(k if p is None else f"{k}\n{p['spp']} spp, RMSE {p['rmse']:.3f}", fontsize=8)
    fig.suptitle(f"distributed.toml at equal time ({eq['budget_seconds']:.2f} s of render)", fontsize=9)
    save_figure(fig, os.path.join(RESULTS, "accuracy_images.png"))


def fill(record, args):
    record["scenes"] = []
    for name in args.scenes:
        run_scene(name, record)


def add_arguments(ap):
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))


if __name__ == "__main__":
    study_main("accuracy", fill, plot, add_arguments)
