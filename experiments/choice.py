"""The teapot in a stadium, and choosing the structure automatically.

    python experiments/choice.py            # ~12 minutes
    python experiments/choice.py --replot
    python experiments/choice.py --refit     # the model's terms again, on the saved times

Scenes: spot and the bunny (closed meshes), the teapot in a stadium (the 6k-triangle teapot, one
unit across, at the centre of a 400-unit floor inside a ring of 192 large stand triangles),
evenly spread triangles (as many as the stadium's, uniform in a box), clumps (the same count
in eight dense clusters far apart), and three small scenes where brute force is in the running:
the Cornell box (36 triangles) and 128 and 512 spread triangles. Rays: primary rays of a camera framing the object of
interest (the teapot in the stadium, else the whole scene) and incoherent rays from random
points of that object's box in random directions.

For every candidate of `jaxrt.accel.auto` plus the default k-d tree and octree: build time,
time per ray (one core's work queue, best of 3), the counted tests per ray (B, I), and the cost
model's geometric terms. Then the model's constants b, i (ns) are fitted per structure to the
incoherent times of all scenes (non-negative least squares); the choice on each scene is made
with constants fitted on the *other* scenes (leave one scene out), and compared with the best
fixed choice measured. Writes experiments/results/choice.json and choice.png.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from experiments.common import MESHES, RESULTS, best_of, camera_rays, incoherent_rays, save_figure, study_main, write_results  # noqa: E402
from experiments.traversal import compiled, queue  # noqa: E402
from jaxrt.accel import build_accel, pack_primitives  # noqa: E402
from jaxrt.accel.auto import CANDIDATES, TERMS, choose_accel, label  # noqa: E402
from jaxrt.io.mesh import load_mesh  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "jaxrt", "data")
SCENES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes")
OTHERS = (("kdtree", {}), ("octree", {}))  # measured as fixed choices, not candidates of the model


def _mesh(name):
    path = os.path.join(DATA, name) if name == "spot.obj" else os.path.join(MESHES, name)
    v, f = load_mesh(path, name)
    return v[f].astype(np.float64)


def _random_triangles(rng, centers, size):
    """A small random triangle around each center."""
    return centers[:, None, :] + rng.uniform(-size, size, (len(centers), 3, 3))


def stadium(teapot):
    """The teapot scaled to one unit across at the origin, on a 400-unit floor, ringed by 96
    stand panels (two triangles each) 150-190 units out and rising 40 units."""
    lo, hi = teapot.reshape(-1, 3).min(0), teapot.reshape(-1, 3).max(0)
    pot = (teapot - 0.5 * (lo + hi)) / np.max(hi - lo)
    floor = np.array([[[-200, -0.5, -200], [200, -0.5, -200], [200, -0.5, 200]],
                      [[-200, -0.5, -200], [200, -0.5, 200], [-200, -0.5, 200]]], np.float64)
    a = np.linspace(0, 2 * np.pi, 97)
    ring = lambda r, y, k: np.array([r * np.cos(a[k]), y, r * np.sin(a[k])])
    stands = []
    for k in range(96):
        p00, p01, p10, p11 = ring(150, -0.5, k), ring(150, -0.5, k + 1), ring(190, 40, k), ring(190, 40, k + 1)
        stands += [[p00, p01, p11], [p00, p11, p10]]
    return np.concatenate([pot, floor, np.array(stands)]), (pot.reshape(-1, 3).min(0), pot.reshape(-1, 3).max(0))


def scenes(rng):
    """name -> (triangles (N, 3, 3), (lo, hi) of the object the rays look at)."""
    out = {}
    for name in ("spot.obj", "stanford-bunny.obj"):
        try:
            tri = _mesh(name)
        except Exception as e:  # ../shared absent: the study runs on what it has
            print(f"skipping {name}: {e}")
            continue
        out[name.split(".")[0]] = (tri, None)
    try:
        out["teapot in a stadium"] = stadium(_mesh("teapot.obj"))
    except Exception as e:
        print(f"skipping the stadium: {e}")
    n = len(out["teapot in a stadium"][0]) if "teapot in a stadium" in out else 6514
    out["evenly spread"] = (_random_triangles(rng, rng.uniform(-10, 10, (n, 3)), 0.3), None)
    clumps = rng.uniform(-40, 40, (8, 3))
    centers = clumps[rng.integers(0, 8, n)] + rng.normal(scale=0.3, size=(n, 3))
    out["clumps"] = (_random_triangles(rng, centers, 0.05), None)
    # small scenes, where brute force is a candidate that can win
    from jaxrt.scene import load_scene
    from jaxrt.scene.flatten import flatten

    out["cornell box"] = (flatten(load_scene(os.path.join(SCENES, "cornell_box.toml"))).geometry("triangle").astype(np.float64), None)
    for count in (128, 512):
        out[f"{count} spread"] = (_random_triangles(rng, rng.uniform(-10, 10, (count, 3)), 1.5), None)
    return out


def run_scene(name, tri, focus, n_rays, record):
    prims = pack_primitives(tri.astype(np.float32), np.zeros((0, 4)))
    lo, hi = focus if focus is not None else (tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0))
    side = int(np.sqrt(n_rays))
    rays = {"primary": camera_rays(lo, hi, side, n_rays // side, block=8), "incoherent": incoherent_rays(lo, hi, n_rays)}
    t = np.full(n_rays, np.inf, np.float32)
    counted = jax.jit(lambda a, o, d, t: a.closest_hit_batch_counted(o, d, t)[1])
    rows = []
    for structure, params in CANDIDATES + OTHERS:
        t0 = time.perf_counter()
        accel = build_accel(structure, prims, **params)
        build = time.perf_counter() - t0
        fn = compiled(queue, accel, False, 1)
        row = {"structure": structure, "params": params, "label": label(structure, params), "build_s": build,
               "candidate": (structure, params) in CANDIDATES}
        for ray_label, (o, d) in rays.items():
            jax.block_until_ready(fn(o, d, t))
            row[f"{ray_label}_ns"] = best_of(lambda: jax.block_until_ready(fn(o, d, t))) / n_rays * 1e9
        c = jax.tree.map(np.asarray, counted(accel, *rays["incoherent"], t))
        row["B"], row["I"] = float(c.box_tests.mean()), float(c.prim_tests.mean())
        if row["candidate"]:
            row["terms"] = TERMS[structure](prims, **params)
        rows.append(row)
        print(f"{name}: {row['label']}: primary {row['primary_ns']:.0f} ns, incoherent {row['incoherent_ns']:.0f} ns "
              f"per ray, B {row['B']:.1f}, I {row['I']:.1f}, build {build:.2f} s", flush=True)
    t0 = time.perf_counter()
    choose_accel(prims)
    record["scenes"].append({"scene": name, "triangles": int(len(tri)), "rays": n_rays, "configs": rows,
                             "auto_seconds": time.perf_counter() - t0})


def fit_constants(scenes_rows) -> dict:
    """Per structure: (b, i) in ns by non-negative least squares of incoherent ns/ray on the terms."""
    from scipy.optimize import nnls

    out = {}
    for structure in {n for n, _ in CANDIDATES}:
        sel = [r for rows in scenes_rows for r in rows if r["candidate"] and r["structure"] == structure]
        (b, i), _ = nnls(np.array([r["terms"] for r in sel]), np.array([r["incoherent_ns"] for r in sel]))
        out[structure] = (float(b), float(i))
    return out


def evaluate(record):
    """The model's constants over all scenes, and per scene the leave-one-out choice against the
    best fixed choice (and what the model predicted for every candidate)."""
    all_rows = [s["configs"] for s in record["scenes"]]
    record["cost_ns"] = fit_constants(all_rows)
    for k, s in enumerate(record["scenes"]):
        others = all_rows[:k] + all_rows[k + 1:]
        cost = fit_constants(others) if others else record["cost_ns"]
        cands = [r for r in s["configs"] if r["candidate"]]
        predicted = {r["label"]: float(np.dot(cost[r["structure"]], r["terms"])) for r in cands}
        pick = min(cands, key=lambda r: predicted[r["label"]])
        best = min(s["configs"], key=lambda r: r["incoherent_ns"])
        best_primary = min(s["configs"], key=lambda r: r["primary_ns"])
        s["model"] = {"cost_ns": cost, "predicted_ns": predicted, "choice": pick["label"], "best": best["label"],
                      "regret": pick["incoherent_ns"] / best["incoherent_ns"], "best_primary": best_primary["label"],
                      "regret_primary": pick["primary_ns"] / best_primary["primary_ns"],
                      "default_bvh_ratio": next(r for r in cands if r["label"] == "bvh max_leaf_size=2")["incoherent_ns"]
                      / best["incoherent_ns"]}
        print(f"{s['scene']}: auto picks {pick['label']} ({s['model']['regret']:.2f}x the best, {best['label']}; "
              f"primary {s['model']['regret_primary']:.2f}x {best_primary['label']})")


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(record["scenes"])
    fig, axes = plt.subplots(2, n, figsize=(3.3 * n, 7.5), squeeze=False)
    for k, s in enumerate(record["scenes"]):
        labels = [r["label"].replace("max_leaf_size", "leaf").replace("density", "d") for r in s["configs"]]
        for row, rays in enumerate(("incoherent", "primary")):
            ax = axes[row, k]
            y = np.array([r[f"{rays}_ns"] for r in s["configs"]])
            colors = ["tab:green" if r["label"] == s["model"]["choice"] else "tab:gray" for r in s["configs"]]
            ax.barh(np.arange(len(y)), y, color=colors)
            ax.axvline(y.min(), color="k", lw=0.8, ls="--")
            ax.set_yticks(np.arange(len(y)), labels, fontsize=7)
            ax.set_xscale("log")
            ax.set_xlabel(f"ns per {rays} ray")
            regret = s["model"]["regret" if rays == "incoherent" else "regret_primary"]
            ax.set_title(f"{s['scene']} ({s['triangles']} tri)\nauto (green): {regret:.2f}x the best", fontsize=8)
            ax.invert_yaxis()
    fig.suptitle("Each structure per scene; green: accel='auto' (constants fitted on the other scenes), dashed: best")
    save_figure(fig, path)


def fill(record, args):
    record["scenes"] = []
    for name, (tri, focus) in scenes(np.random.default_rng(0)).items():
        run_scene(name, tri, focus, args.rays, record)
    evaluate(record)
    print("COST_NS for jaxrt/accel/auto.py:", {k: tuple(round(x, 1) for x in v) for k, v in record["cost_ns"].items()})


def refit():
    """The model's terms recomputed from the same scenes (rebuilt: the scenes are seeded) and the
    choices re-evaluated against the saved times: a change to the model, without remeasuring."""
    path = os.path.join(RESULTS, "choice.json")
    with open(path) as f:
        record = json.load(f)
    built = scenes(np.random.default_rng(0))
    for s in record["scenes"]:
        prims = pack_primitives(built[s["scene"]][0].astype(np.float32), np.zeros((0, 4)))
        for row in s["configs"]:
            if row["candidate"]:
                row["terms"] = TERMS[row["structure"]](prims, **row["params"])
    evaluate(record)
    record["refit"] = {"command": " ".join(sys.argv), "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_results("choice", record)
    print("COST_NS for jaxrt/accel/auto.py:", {k: tuple(round(x, 1) for x in v) for k, v in record["cost_ns"].items()})
    plot(record, path.replace(".json", ".png"))


def add_arguments(ap):
    ap.add_argument("--rays", type=int, default=16384)


if __name__ == "__main__":
    if "--refit" in sys.argv:
        refit()
    else:
        study_main("choice", fill, plot, add_arguments)
