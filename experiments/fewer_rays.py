"""Shoot fewer rays: what adaptive depth control, any-hit shadow rays and adaptive sampling save,
and the error they add, at equal time.

    python experiments/fewer_rays.py            # ~6 minutes
    python experiments/fewer_rays.py --replot
    python experiments/fewer_rays.py --parts hall_of_mirrors   # one part again, the rest kept

1. Adaptive depth control (`min_throughput`: a child ray is traced only above it).
   * scenes/hall_of_mirrors.toml (two facing mirrors of reflectance 0.8 glowing 0.1, up to 64
     bounces): a pixel whose path stays on the mirrors is 0.1 / (1 - 0.8) = 0.5 at infinite
     depth, and a path cut after n surfaces leaves 0.5 * 0.8^n out, so the bias is known in
     closed form (measured on the central pixels); time per image against the threshold.
   * scenes/materials.toml (mirror, glass, Phong, Lambert): RMSE against a 1024-spp reference
     without depth control, at equal time (each threshold gets the samples that fit in the time
     of 16 spp without it).
2. Any-hit shadow rays: the shadow rays of a camera's primary hits on spot and the bunny,
   traced with `any_hit_batch` (stops at the first blocker) and with `closest_hit_batch`
   (t_max at the light), BVH and grid: time and box / primitive tests per ray.
3. Adaptive sampling against uniform sampling at equal time: `distributed.adaptive_study`
   (soft_shadows.toml, 48 x 48), rerun here.

Writes experiments/results/fewer_rays.json and fewer_rays.png.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import jaxrt  # noqa: E402
from experiments.accuracy import PassRenderer, errors  # noqa: E402
from experiments.common import MESHES, RESULTS, best_of, camera_rays, save_figure, study_main  # noqa: E402
from experiments.distributed import adaptive_study  # noqa: E402
from experiments.traversal import compiled  # noqa: E402
from jaxrt.accel import build_accel, pack_primitives  # noqa: E402
from jaxrt.io.mesh import load_mesh  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
THRESHOLDS = (0.0, 1e-3, 1e-2, 0.05, 0.2)


def hall_of_mirrors(record):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "hall_of_mirrors.toml"))
    c = jaxrt.compile_scene(scene, width=32, height=32)
    rows = []
    for m in THRESHOLDS:
        r = PassRenderer(c, jaxrt.RenderOptions(spp=1, max_depth=64, min_throughput=m, sampler="independent",
                                                tile_size=8, batch=1024))  # one call per pass
        r.render(jax.random.key(0), 1)
        image, _ = r.render(jax.random.key(0), 4)
        seconds = best_of(lambda: r.render(jax.random.key(0), 4), 2)
        # surfaces per path: the first bounce whose throughput 0.8^k falls to m or below stops
        n = 64 if m == 0 else min(64, int(np.floor(np.log(m) / np.log(0.8))) + 1)
        # the closed form holds where paths stay on the mirrors (+-10) for all 64 bounces: the
        # central 8 x 8 pixels (within 4 degrees of the axis, 8.4 units of drift); further out,
        # paths leave the mirrors' edges after 25 or more bounces whatever the threshold
        centre = float(image[12:20, 12:20].mean())
        rows.append({"min_throughput": m, "seconds": seconds, "mean": float(image.mean()), "centre_mean": centre,
                     "bias": float(0.5 - centre), "predicted_bias": 0.5 * 0.8 ** n, "surfaces": n})
        print(f"hall of mirrors, min_throughput {m:g}: {seconds:.3f} s, bias {rows[-1]['bias']:.2e} "
              f"(0.5 * 0.8^{n} = {0.5 * 0.8 ** n:.2e})", flush=True)
    record["hall_of_mirrors"] = rows


def depth_control(record):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "materials.toml"))
    c = jaxrt.compile_scene(scene, width=48, height=36)
    base, _ = jaxrt.options_from_settings(scene.render)
    base = dataclasses.replace(base, tile_size=8, batch=48 * 36)  # one call per pass
    ref, _ = PassRenderer(c, dataclasses.replace(base, min_throughput=0.0)).render(jax.random.key(99), 1024)
    renderers = {m: PassRenderer(c, dataclasses.replace(base, min_throughput=m)) for m in THRESHOLDS}
    per_sample = {}
    for m, r in renderers.items():
        r.render(jax.random.key(0), 1)
        per_sample[m] = best_of(lambda: r.render(jax.random.key(0), 8), 2) / 8
    budget = 16 * per_sample[0.0]
    rows = []
    for m, r in renderers.items():
        n = max(1, int(budget / per_sample[m]))
        image, seconds = r.render(jax.random.key(1), n)
        rmse, _ = errors(image, ref)
        fixed, _ = r.render(jax.random.key(1), 16)
        rows.append({"min_throughput": m, "seconds_per_sample": per_sample[m], "equal_time_spp": n, "seconds": seconds,
                     "rmse": rmse, "rmse_at_16_spp": errors(fixed, ref)[0], "bias": float((fixed - ref).mean())})
        print(f"materials, min_throughput {m:g}: {per_sample[m] * 1e3:.1f} ms/sample, {n} spp in {seconds:.2f} s, "
              f"rmse {rmse:.4f}", flush=True)
    record["materials"] = {"budget_seconds": budget, "rows": rows}


def shadow_rays(record):
    out = []
    for name in ("spot.obj", "stanford-bunny.obj"):
        path = os.path.join(REPO, "jaxrt", "data", name) if name == "spot.obj" else os.path.join(MESHES, name)
        if not os.path.exists(path):
            print(f"skipping {name}: not found")
            continue
        v, f = load_mesh(path, name)
        prims = pack_primitives(v[f], np.zeros((0, 4)))
        lo, hi = v.min(axis=0), v.max(axis=0)
        o, d = camera_rays(lo, hi, 128, 128, block=8)
        n = len(o)
        inf = np.full(n, np.inf, np.float32)
        for structure in ("bvh", "grid"):
            accel = build_accel(structure, prims)
            hit = jax.tree.map(np.asarray, jax.jit(lambda a, o, d, t: a.closest_hit_batch(o, d, t))(accel, o, d, inf))
            p = o + d * np.where(hit.prim >= 0, hit.t, 0.0)[:, None] * 0.9999
            light = (0.5 * (lo + hi) + np.array([0.0, 2.0, 1.0]) * np.max(hi - lo)).astype(np.float32)
            sd = light - p
            dist = np.linalg.norm(sd, axis=1)
            so, sdir, t = p.astype(np.float32), (sd / dist[:, None]).astype(np.float32), (dist * 0.999).astype(np.float32)
            row = {"mesh": name, "structure": structure, "rays": n}
            for kind, any_hit in (("any_hit", True), ("closest_hit", False)):
                fn = compiled(lambda a, _: (lambda o, d, t: a.any_hit_batch(o, d, t)) if any_hit else
                              (lambda o, d, t: a.closest_hit_batch(o, d, t).prim), accel, any_hit, 1)
                blocked = np.asarray(fn(so, sdir, t))
                row[f"{kind}_ns"] = best_of(lambda: jax.block_until_ready(fn(so, sdir, t))) / n * 1e9
                row[f"{kind}_blocked"] = float(np.mean(blocked if any_hit else blocked >= 0))
                counted = jax.jit(lambda a, o, d, t: (a.any_hit_batch_counted(o, d, t) if any_hit
                                                      else a.closest_hit_batch_counted(o, d, t))[1])
                c = jax.tree.map(np.asarray, counted(accel, so, sdir, t))
                row[f"{kind}_B"], row[f"{kind}_I"] = float(c.box_tests.mean()), float(c.prim_tests.mean())
            assert row["any_hit_blocked"] == row["closest_hit_blocked"], row
            out.append(row)
            print(f"{name} {structure}: any-hit {row['any_hit_ns']:.0f} ns (B {row['any_hit_B']:.1f}, I {row['any_hit_I']:.1f}),"
                  f" closest-hit {row['closest_hit_ns']:.0f} ns (B {row['closest_hit_B']:.1f}, I {row['closest_hit_I']:.1f}),"
                  f" {100 * row['any_hit_blocked']:.0f}% blocked", flush=True)
    record["shadow_rays"] = out


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2))
    h = record["hall_of_mirrors"]
    ax = axes[0]
    x = np.arange(len(h))
    ax.bar(x, [r["seconds"] for r in h], color="tab:blue")
    ax.set_xticks(x, [f"{r['min_throughput']:g}" for r in h])
    ax.set_xlabel("min_throughput")
    ax.set_ylabel("seconds (32x32, 4 spp)")
    ax2 = ax.twinx()
    ax2.semilogy(x, [max(r["bias"], 1e-9) for r in h], "ko-", label="bias measured")
    ax2.semilogy(x, [r["predicted_bias"] for r in h], "r+--", ms=10, label="0.5 * 0.8^n")
    ax2.set_ylabel("bias")
    ax2.legend(fontsize=7)
    ax.set_title("hall_of_mirrors: time and bias against the threshold", fontsize=9)
    m = record["materials"]
    ax = axes[1]
    x = np.arange(len(m["rows"]))
    ax.bar(x, [r["rmse"] for r in m["rows"]], color="tab:green")
    for i, r in enumerate(m["rows"]):
        ax.text(i, r["rmse"], f"{r['equal_time_spp']} spp", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [f"{r['min_throughput']:g}" for r in m["rows"]])
    ax.set_xlabel("min_throughput")
    ax.set_ylabel("RMSE at equal time")
    ax.set_title(f"materials.toml, {m['budget_seconds']:.2f} s each", fontsize=9)
    ax = axes[2]
    s = record["shadow_rays"]
    x = np.arange(len(s))
    ax.bar(x - 0.2, [r["any_hit_ns"] for r in s], 0.4, label="any-hit")
    ax.bar(x + 0.2, [r["closest_hit_ns"] for r in s], 0.4, label="closest-hit")
    ax.set_xticks(x, [f"{r['mesh'].split('.')[0]}\n{r['structure']}" for r in s], fontsize=8)
    ax.set_ylabel("ns per shadow ray")
    ax.legend(fontsize=7)
    ax.set_title("shadow rays of primary hits", fontsize=9)
    a = record["adaptive"]
    ax = axes[3]
    ax.loglog([r["seconds"] for r in a["uniform"]], [r["rmse"] for r in a["uniform"]], "o-", label="uniform spp")
    ax.loglog([r["seconds"] for r in a["adaptive"]], [r["rmse"] for r in a["adaptive"]], "s-", label="adaptive")
    ax.set_xlabel("render seconds")
    ax.set_ylabel("RMSE")
    ax.legend(fontsize=7)
    ax.set_title(f"soft_shadows {a['image']}: adaptive sampling", fontsize=9)
    save_figure(fig, path)


PARTS = {"hall_of_mirrors": hall_of_mirrors, "materials": depth_control, "shadow_rays": shadow_rays,
         "adaptive": lambda record: record.update(adaptive=adaptive_study(jaxrt, jax, quick=True))}


def fill(record, args):
    """Every part, or (--parts) the ones named, the others kept from the saved results."""
    if args.parts:
        with open(os.path.join(RESULTS, "fewer_rays.json")) as f:
            saved = json.load(f)
        record.update({k: v for k, v in saved.items() if k in PARTS and k not in args.parts})
    for name in args.parts or PARTS:
        PARTS[name](record)


def add_arguments(ap):
    ap.add_argument("--parts", nargs="*", choices=list(PARTS), help="run only these parts (default: all)")


if __name__ == "__main__":
    study_main("fewer_rays", fill, plot, add_arguments)
