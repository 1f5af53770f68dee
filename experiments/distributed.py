"""Distributed ray tracing: how fast the error falls, what adaptive sampling buys, what each feature costs.

    python experiments/distributed.py [--quick]

1. Convergence: RMSE against the closed-form image (a floor under a quad light, Lambert's polygon
   formula) for spp 1..256 and each sampler, 8 seeds; the log-log slopes.
2. Adaptive against uniform sampling on scenes/soft_shadows.toml: RMSE against a 1024-spp
   reference vs render time (compile excluded), at several error targets / spp.
3. Compile time (ahead of time) and render rate of the same scene with features switched on one
   at a time: the program contains only what the scene uses.

Writes experiments/results/distributed.json and distributed.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import RESULTS, machine_record, write_results  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def convergence(jaxrt, jax, quick: bool):
    H, LE, ALBEDO = 1.5, 3.0, 0.5
    cam = jaxrt.Camera(position=(0.0, 1.0, 3.0), look_at=(0.0, 0.0, 0.0), fov=30.0, width=24, height=24)
    corners = [(-0.4, H, -0.3), (0.4, H, -0.3), (0.4, H, 0.3), (-0.4, H, 0.3)]
    scene = jaxrt.Scene(camera=cam, materials={"floor": jaxrt.Material(diffuse=ALBEDO)},
                        lights=(jaxrt.QuadLight(corner=corners[0], edge_u=(0.8, 0, 0), edge_v=(0, 0, 0.6), radiance=LE),),
                        shapes=(jaxrt.Quad(corner=(-20, 0, 20), edge_u=(40, 0, 0), edge_v=(0, 0, -40), material="floor"),))

    # closed form, pixel-integrated on a 16 x 16 grid per pixel
    g = (np.arange(16) + 0.5) / 16
    xs = np.arange(24)[None, :, None, None] + g[None, None, None, :]
    ys = np.arange(24)[:, None, None, None] + g[None, None, :, None]
    xs, ys = np.broadcast_arrays(xs, ys)
    pos, at = np.array(cam.position), np.array(cam.look_at)
    f = (at - pos) / np.linalg.norm(at - pos)
    r = np.cross(f, cam.up); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = np.tan(np.deg2rad(cam.fov) / 2)
    d = f + ((2 * xs / 24 - 1) * t)[..., None] * r + ((1 - 2 * ys / 24) * t)[..., None] * u
    p = pos + (-pos[1] / d[..., 1])[..., None] * d
    w = [(np.array(v) - p) / np.linalg.norm(np.array(v) - p, axis=-1, keepdims=True) for v in corners]
    phi = sum(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)) * np.cross(a, b)[..., 1] / np.linalg.norm(np.cross(a, b), axis=-1)
              for a, b in zip(w, w[1:] + w[:1]))
    exact = (ALBEDO / np.pi * LE / 2 * np.abs(phi)).mean(axis=(2, 3))

    c = jaxrt.compile_scene(scene)
    counts = [1, 4, 16, 64] if quick else [1, 4, 16, 64, 256]
    seeds = 4 if quick else 8
    out = {}
    for sampler in ("independent", "stratified", "sobol"):
        rmse = []
        for spp in counts:
            opts = jaxrt.RenderOptions(spp=spp, max_depth=1, sampler=sampler)
            fn = jax.jit(jaxrt.render, static_argnums=3)
            errs = [np.sqrt(np.mean((np.asarray(fn(c.arrays, c.camera, jax.random.key(s), opts))[..., 0] - exact) ** 2))
                    for s in range(seeds)]
            rmse.append(float(np.mean(errs)))
        slope = float(np.polyfit(np.log(counts), np.log(rmse), 1)[0])
        out[sampler] = {"spp": counts, "rmse": rmse, "slope": slope}
        print(f"convergence {sampler:12s} slope {slope:+.2f}  rmse {['%.2e' % e for e in rmse]}")
    return out


def adaptive_study(jaxrt, jax, quick: bool):
    scene = jaxrt.load_scene(os.path.join(REPO, "scenes", "soft_shadows.toml"))
    size = 48 if quick else 96
    c = jaxrt.compile_scene(scene, width=size, height=size)
    base = jaxrt.RenderOptions(spp=4, max_depth=1, sampler="independent")
    ref = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(99), dataclasses.replace(base, spp=256 if quick else 1024)).image
    rmse = lambda img: float(np.sqrt(np.mean((img - ref) ** 2)))
    uniform, adaptive = [], []
    for spp in ([4, 8, 16, 32] if quick else [4, 8, 16, 32, 64]):
        r = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(1), dataclasses.replace(base, spp=spp))
        uniform.append({"spp": spp, "seconds": r.render_seconds, "rmse": rmse(r.image)})
        print(f"uniform  spp {spp:3d}: {r.render_seconds:6.2f} s, rmse {uniform[-1]['rmse']:.2e}")
    for error in ([0.2, 0.1, 0.05] if quick else [0.2, 0.1, 0.05, 0.03, 0.02]):
        r = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(1), base, adaptive=jaxrt.AdaptiveOptions(error=error, max_spp=64))
        adaptive.append({"error": error, "mean_spp": float(r.sample_count.mean()), "rounds": r.rounds,
                         "seconds": r.render_seconds, "rmse": rmse(r.image)})
        print(f"adaptive err {error:4.2f}: {r.render_seconds:6.2f} s, mean spp {adaptive[-1]['mean_spp']:5.1f}, "
              f"rmse {adaptive[-1]['rmse']:.2e}")
    return {"image": f"{size}x{size}", "reference_spp": 256 if quick else 1024, "uniform": uniform, "adaptive": adaptive}


def feature_costs(jaxrt, jax, quick: bool):
    """One scene, features switched on one at a time."""
    cam = jaxrt.Camera(position=(0, 1.5, 3.0), look_at=(0, 0.4, 0), fov=40.0, width=32, height=32)
    mats = {"floor": jaxrt.Material(diffuse=0.6), "ball": jaxrt.Material(diffuse=0.5)}
    shapes = (jaxrt.Quad(corner=(-3, 0, 3), edge_u=(6, 0, 0), edge_v=(0, 0, -6), material="floor"),
              jaxrt.Sphere(center=(0, 0.5, 0), radius=0.5, material="ball"))
    point = (jaxrt.PointLight(position=(1, 3, 2), intensity=10.0),)
    area = (jaxrt.QuadLight(corner=(0.5, 2.5, 0.5), edge_u=(0.5, 0, 0), edge_v=(0, 0, 0.5), radiance=20.0),)
    base = jaxrt.Scene(camera=cam, materials=mats, shapes=shapes, lights=point)
    variants = {
        "point light (base)": base,
        "+ area light": base.replace(lights=point + area),
        "+ glossy floor": base.replace(materials={**mats, "floor": jaxrt.Material(diffuse=0.3, glossy=0.5, exponent=50.0)}),
        "+ thin lens": base.replace(camera=dataclasses.replace(cam, aperture=0.05)),
        "+ motion": base.replace(shapes=(shapes[0], dataclasses.replace(shapes[1], transform_end=({"translate": (0.3, 0, 0)},)))),
    }
    variants["all of them"] = variants["+ glossy floor"].replace(
        lights=point + area, camera=variants["+ thin lens"].camera, shapes=variants["+ motion"].shapes)
    out = {}
    opts = jaxrt.RenderOptions(spp=4, max_depth=3, batch=256)
    for name, scene in variants.items():
        c = jaxrt.compile_scene(scene)
        r = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(0), opts)
        samples = 32 * 32 * opts.spp
        out[name] = {"compile_seconds": r.compile_seconds, "render_seconds": r.render_seconds,
                     "msamples_per_second": samples / r.render_seconds / 1e6, "features": str(c.arrays.features)}
        print(f"{name:20s} compile {r.compile_seconds:5.2f} s, render {r.render_seconds:5.2f} s")
    return out


def time_to_rmse(record):
    """Render time at which uniform and adaptive sampling reach given RMSEs (log-log interpolation)."""
    a = record["adaptive"]
    out = []

    def at(points, target):
        t = np.log([p["seconds"] for p in points])
        e = np.log([p["rmse"] for p in points])
        order = np.argsort(e)
        if not e.min() <= np.log(target) <= e.max():
            return None
        return float(np.exp(np.interp(np.log(target), e[order], t[order])))

    for target in (3.5e-3, 3e-3, 2.5e-3, 2.1e-3):
        u, v = at(a["uniform"], target), at(a["adaptive"], target)
        if u and v:
            out.append({"rmse": target, "uniform_seconds": u, "adaptive_seconds": v, "speedup": u / v})
    return out


def chart(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for s, v in record["convergence"].items():
        ax[0].loglog(v["spp"], v["rmse"], "o-", label=f"{s} (slope {v['slope']:+.2f})")
    ax[0].set(xlabel="samples per pixel", ylabel="RMSE vs closed form", title="Convergence: floor under a quad light")
    ax[0].legend()
    a = record["adaptive"]
    ax[1].loglog([u["seconds"] for u in a["uniform"]], [u["rmse"] for u in a["uniform"]], "o-", label="uniform spp")
    ax[1].loglog([u["seconds"] for u in a["adaptive"]], [u["rmse"] for u in a["adaptive"]], "s-", label="adaptive (error targets)")
    ax[1].set(xlabel="render time (s, compile excluded)", ylabel="RMSE vs reference", title=f"soft_shadows.toml {a['image']}")
    ax[1].legend()
    f = record["features"]
    names = list(f)
    ax[2].barh(names, [f[n]["compile_seconds"] for n in names], label="compile")
    ax[2].barh(names, [f[n]["render_seconds"] for n in names], left=[f[n]["compile_seconds"] for n in names], label="render 32x32x4")
    ax[2].set(xlabel="seconds", title="Cost of each feature (compile only what is used)")
    ax[2].invert_yaxis()
    ax[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller images and fewer samples")
    p.add_argument("--replot", action="store_true", help="recompute the derived numbers and the chart from the JSON")
    args = p.parse_args(argv)
    if args.replot:
        import json

        path = os.path.join(RESULTS, "distributed.json")
        record = json.load(open(path))
        record["time_to_rmse"] = time_to_rmse(record)
        write_results("distributed", record)
        chart(record, os.path.join(RESULTS, "distributed.png"))
        print(json.dumps(record["time_to_rmse"], indent=1))
        return
    import jax

    import jaxrt

    t0 = time.perf_counter()
    record = machine_record()
    record["convergence"] = convergence(jaxrt, jax, args.quick)
    record["adaptive"] = adaptive_study(jaxrt, jax, args.quick)
    record["features"] = feature_costs(jaxrt, jax, args.quick)
    record["time_to_rmse"] = time_to_rmse(record)
    record["total_seconds"] = time.perf_counter() - t0
    path = write_results("distributed", record)
    chart(record, os.path.join(RESULTS, "distributed.png"))
    print(f"wrote {path} and distributed.png in {record['total_seconds']:.0f} s")


if __name__ == "__main__":
    main()
