"""Traversal formulations on XLA:CPU against Embree, side by side in one run, and scaling to 1M triangles.

    python experiments/traversal.py                  # the study (bunny and igea, ~12 minutes)
    python experiments/traversal.py --devices 2 --scaling-triangles   # the same, rays split over two host devices
    python experiments/traversal.py --scaling-only   # just build time and per-ray cost against size

Writes experiments/results/traversal[_2dev].json and .png, and traversal_scaling.json/.png.
Then primary rays of the bunny at 256^2 .. 1024^2 pixels (``resolution`` in the results): packets
gain with rays per triangle, so one image size does not tell their speed.
Ray sets (65536 each): primary rays of a camera framing the mesh (4x4 pixel blocks), incoherent
rays (random origin in the box, random direction) and shadow rays (any-hit, from the primary hits
to a light). Formulations:

* ``stack/vmap``: binary BVH (leaves of 4), vmap of a per-ray while_loop with a fixed stack, over
  tiles of 4096 rays (the first formulation).
* ``stackless/vmap``: per-octant layouts with skip links (leaves of 2), vmap over tiles of 4096.
* ``stackless/queue``: the same with the persistent work queue (1024 lanes, refill every 4 trips).
* ``packets``: 4x4 packets sharing one stack, through the work queue (512 packets in flight);
  primary and shadow rays only (they are coherent). ``packets 8x8``: 64-ray packets, 128 in flight.
* ``grid/queue``: the uniform grid (2 cells per triangle), 3D-DDA through the work queue.
* ``embree``: Embree 4 (pip embreex), one thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

if "--devices" in sys.argv:  # must be set before jax is imported
    n_dev = sys.argv[sys.argv.index("--devices") + 1]
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_dev}"

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from experiments.common import MESHES, RESULTS, best_of, camera_rays, incoherent_rays, machine_record, record_or_replot, write_results  # noqa: E402
from jaxrt.accel import build_accel, pack_primitives  # noqa: E402
from jaxrt.io.mesh import load_mesh  # noqa: E402

TILE = 4096


def per_ray_vmap(accel, any_hit):
    def run(o, d, t):
        def tile(x):
            if any_hit:
                return jax.vmap(accel.any_hit)(*x).astype(jnp.int32)
            return jax.vmap(lambda a, b, c: accel.closest_hit(a, b, c).prim)(*x)
        return jax.lax.map(tile, (o.reshape(-1, TILE, 3), d.reshape(-1, TILE, 3), t.reshape(-1, TILE))).reshape(-1)
    return run


def queue(accel, any_hit):
    if any_hit:
        return lambda o, d, t: accel.any_hit_batch(o, d, t).astype(jnp.int32)
    return lambda o, d, t: accel.closest_hit_batch(o, d, t).prim


def packets(accel, any_hit, **sizes):
    if any_hit:
        return lambda o, d, t: accel.any_hit_packets(o, d, t, **sizes).astype(jnp.int32)
    return lambda o, d, t: accel.closest_hit_packets(o, d, t, **sizes).prim


def packets_8x8(accel, any_hit):
    return packets(accel, any_hit, packet=64, lanes=128)


def compiled(make, accel, any_hit, n_dev):
    """jit (or pmap over n_dev contiguous shards of the rays) with the structure as an *argument*:
    scene data baked in as constants would make compile time grow with the triangle count."""
    fn = lambda a, o, d, t: make(a, any_hit)(o, d, t)
    if n_dev == 1:
        f = jax.jit(fn)
        return lambda o, d, t: f(accel, o, d, t)
    p = jax.pmap(fn, in_axes=(None, 0, 0, 0))

    def run(o, d, t):
        shape = lambda x: x.reshape(n_dev, -1, *x.shape[1:])
        return p(accel, shape(o), shape(d), shape(t)).reshape(-1)
    return run


def embree(tri):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, tri.astype(np.float32))
    return scene


def ray_sets(v, n, embree_scene):
    lo, hi = v.min(axis=0), v.max(axis=0)
    side = int(np.sqrt(n))
    primary = camera_rays(lo, hi, side, n // side, block=4)
    incoherent = incoherent_rays(lo, hi, n)
    r = embree_scene.run(primary[0], primary[1], output=1)
    t_hit = np.where(r["primID"] >= 0, r["tfar"], 0.0)
    p = primary[0] + primary[1] * t_hit[:, None] * 0.9999
    light = (0.5 * (lo + hi) + np.array([0.0, 2.0, 1.0]) * np.max(hi - lo)).astype(np.float32)
    sd = light - p
    dist = np.linalg.norm(sd, axis=1)
    inf = np.full(n, np.inf, np.float32)
    return {"primary": (*primary, inf, False), "incoherent": (*incoherent, inf, False),
            "shadow": (p.astype(np.float32), (sd / dist[:, None]).astype(np.float32), (dist * 0.999).astype(np.float32), True)}


def shared_mesh(name):
    """(vertices, triangles) of ../shared/meshes/NAME, or None (said) where it is absent."""
    path = os.path.join(MESHES, name)
    if not os.path.isfile(path):
        print(f"skip {name}: {path} not found")
        return None
    v, f = load_mesh(path, name)
    return v, v[f]


def study(args, record):
    n_dev = jax.local_device_count()
    for name in args.meshes:
        mesh = shared_mesh(name)
        if mesh is None:
            continue
        v, tri = mesh
        prims = pack_primitives(tri, np.zeros((0, 4)))
        t0 = time.perf_counter()
        es = embree(tri)
        es.run(np.zeros((1, 3), np.float32), np.full((1, 3), 3 ** -0.5, np.float32), output=1)  # Embree builds lazily
        row = {"mesh": name, "triangles": len(tri), "embree_build_s": time.perf_counter() - t0}
        rays = ray_sets(v, args.rays, es)
        builds = {}
        for label, accel_name, params in (("stack", "bvh_stack", dict(max_leaf_size=4)), ("stackless", "bvh", dict(max_leaf_size=2)),
                                          ("grid", "grid", dict(density=2.0))):
            t0 = time.perf_counter()
            builds[label] = build_accel(accel_name, prims, **params)
            row[f"build_{label}_s"] = time.perf_counter() - t0
        variants = [("stack/vmap", builds["stack"], per_ray_vmap), ("stackless/vmap", builds["stackless"], per_ray_vmap),
                    ("stackless/queue", builds["stackless"], queue), ("packets", builds["stackless"], packets),
                    ("packets 8x8", builds["stackless"], packets_8x8), ("grid/queue", builds["grid"], queue)]
        for ray_label, (o, d, t, any_hit) in rays.items():
            if any_hit:
                es_s = best_of(lambda: es.run(o, d, dists=t, query="OCCLUDED"))
                ref = np.asarray(es.run(o, d, dists=t, query="OCCLUDED")) >= 0  # embreex: blocker's geometry id, -1 if free
            else:
                es_s = best_of(lambda: es.run(o, d, output=1))
                ref = np.asarray(es.run(o, d, output=1)["primID"])
            row[f"{ray_label}/embree_mrays_s"] = len(o) / es_s / 1e6
            for vlabel, accel, make in variants:
                if vlabel == "packets 8x8" and ray_label == "shadow":
                    continue
                if vlabel.startswith("packets") and ray_label == "incoherent":
                    continue
                fn = compiled(make, accel, any_hit, n_dev)
                t0 = time.perf_counter()
                out = np.asarray(fn(o, d, t))
                first = time.perf_counter() - t0
                s = best_of(lambda: jax.block_until_ready(fn(o, d, t)))
                agree = float(np.mean((out != 0) == ref if any_hit else out == ref))
                key = f"{ray_label}/{vlabel}"
                row[f"{key}_mrays_s"] = len(o) / s / 1e6
                row[f"{key}_compile_s"] = max(first - s, 0.0)
                row[f"{key}_agreement_with_embree"] = agree
                print(f"{name} {key}: {row[f'{key}_mrays_s']:.3f} Mrays/s (Embree {row[f'{ray_label}/embree_mrays_s']:.2f}), "
                      f"compile {row[f'{key}_compile_s']:.1f} s, agreement {agree:.5f}", flush=True)
        record["results"].append(row)


def resolutions(args, record):
    """Primary rays of the bunny at several image sizes: packets, single rays and Embree side by side."""
    mesh = shared_mesh("stanford-bunny.obj")
    if mesh is None:
        return
    v, tri = mesh
    es = embree(tri)
    accel = build_accel("bvh", pack_primitives(tri, np.zeros((0, 4))), max_leaf_size=2)
    n_dev = jax.local_device_count()
    rows = []
    for side in args.resolutions:
        o, d = camera_rays(v.min(axis=0), v.max(axis=0), side, side, block=4)
        t = np.full(len(o), np.inf, np.float32)
        ref = np.asarray(es.run(o, d, output=1)["primID"])
        row = {"pixels": side * side, "side": side,
               "embree_mrays_s": len(o) / best_of(lambda: es.run(o, d, output=1)) / 1e6, "hit_fraction": float(np.mean(ref >= 0))}
        for label, make in (("packets", packets), ("packets 8x8", packets_8x8), ("stackless/queue", queue)):
            fn = compiled(make, accel, False, n_dev)
            out = np.asarray(fn(o, d, t))
            row[f"{label}_mrays_s"] = len(o) / best_of(lambda: jax.block_until_ready(fn(o, d, t))) / 1e6
            row[f"{label}_agreement_with_embree"] = float(np.mean(out == ref))
        print("resolution", row, flush=True)
        rows.append(row)
    record["resolution"] = rows


def scaling(args, record):
    """Build time and per-ray cost from 1k to 1M triangles (subdivided spheres with noise)."""
    import trimesh

    rows = []
    rng = np.random.default_rng(0)
    for count in args.scaling_triangles:
        sub = int(np.ceil(np.log(count / 20) / np.log(4) - 1e-9))  # icosphere levels have 20 * 4^sub faces
        m = trimesh.creation.icosphere(subdivisions=sub)
        faces = m.faces if len(m.faces) == count else m.faces[np.sort(rng.choice(len(m.faces), count, replace=False))]
        tri = m.vertices[faces] * (1 + 0.02 * rng.standard_normal((len(faces), 1, 1)))
        prims = pack_primitives(tri, np.zeros((0, 4)))
        out = {"triangles": len(tri)}
        for method in ("sah", "median"):
            t0 = time.perf_counter()
            accel = build_accel("bvh", prims, method=method)
            out[f"build_{method}_s"] = time.perf_counter() - t0
        o, d = incoherent_rays(tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0), args.rays)
        t = np.full(len(o), np.inf, np.float32)
        fn = compiled(queue, accel, False, 1)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(o, d, t))
        first = time.perf_counter() - t0
        s = best_of(lambda: jax.block_until_ready(fn(o, d, t)))
        out.update(incoherent_mrays_s=len(o) / s / 1e6, compile_s=max(first - s, 0.0), us_per_ray=s / len(o) * 1e6)
        print("scaling", out, flush=True)
        rows.append(out)
    record["scaling"] = rows


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = record["results"]
    labels = ["primary", "incoherent", "shadow"]
    variants = ["stack/vmap", "stackless/vmap", "stackless/queue", "packets", "packets 8x8", "grid/queue", "embree"]
    sweep = record.get("resolution", [])
    fig, axes = plt.subplots(1, len(res) + bool(sweep), figsize=(6.5 * (len(res) + bool(sweep)), 4), squeeze=False)
    for ax, row in zip(axes[0], res):
        x = np.arange(len(labels))
        w = 0.8 / len(variants)
        for k, vname in enumerate(variants):
            vals = [row.get(f"{l}/{vname}_mrays_s", np.nan) for l in labels]
            ax.bar(x + (k - (len(variants) - 1) / 2) * w, vals, w, label=vname + (" (1 thread)" if vname == "embree" else ""))
        ax.set_xticks(x, labels)
        ax.set_yscale("log")
        ax.set_ylabel("Mrays/s")
        ax.axhline(2.0, color="k", lw=0.6, ls="--")
        ax.set_title(f"{row['mesh']} ({row['triangles']} triangles), {record['devices']} device(s)")
        ax.legend(fontsize=7)
    if sweep:
        ax = axes[0][-1]
        px = [r["pixels"] for r in sweep]
        for vname, style in (("packets", "o-"), ("packets 8x8", "^-"), ("stackless/queue", "s-"), ("embree", "k*-")):
            key = "embree_mrays_s" if vname == "embree" else f"{vname}_mrays_s"
            ax.loglog(px, [r[key] for r in sweep], style, label=vname + (" (1 thread)" if vname == "embree" else ""))
        ax.axhline(2.0, color="k", lw=0.6, ls="--")
        ax.set_xlabel("camera rays (pixels) of the bunny")
        ax.set_ylabel("Mrays/s")
        ax.set_title("primary rays against image size")
        ax.legend(fontsize=7)
    fig.suptitle(f"jax {record['jax']} on {record['cpu']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_scaling(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = record["scaling"]
    n = [r["triangles"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    a.loglog(n, [r["build_sah_s"] for r in rows], "o-", label="SAH")
    a.loglog(n, [r["build_median_s"] for r in rows], "s-", label="median")
    a.axhline(10, color="k", lw=0.6, ls="--")
    a.set_xlabel("triangles")
    a.set_ylabel("BVH build (s)")
    a.legend()
    b.semilogx(n, [r["us_per_ray"] for r in rows], "o-", label="incoherent ray (us)")
    b.semilogx(n, [r["compile_s"] for r in rows], "s-", label="compile (s)")
    b.set_xlabel("triangles")
    b.legend()
    fig.suptitle(f"scaling: jax {record['jax']} on {record['cpu']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--meshes", nargs="+", default=["stanford-bunny.obj", "igea.obj"])
    p.add_argument("--rays", type=int, default=65536)
    p.add_argument("--devices", type=int, default=1)
    p.add_argument("--scaling-triangles", type=int, nargs="*", default=[5120, 20480, 81920, 327680, 1000000, 1310720],
                   help="triangle counts of the scaling study (noisy icospheres, a random subset of faces where the "
                        "count is not 20 * 4^k); none to skip")
    p.add_argument("--resolutions", type=int, nargs="*", default=[256, 512, 1024],
                   help="image sides of the bunny's primary-ray sweep; none to skip")
    p.add_argument("--scaling-only", action="store_true", help="run only the scaling study (traversal_scaling.json)")
    p.add_argument("--replot", action="store_true", help="redraw the charts from the results files, measure nothing")
    args = p.parse_args()
    suffix = "" if args.devices == 1 else f"_{args.devices}dev"
    if args.replot:
        plot(record_or_replot(f"traversal{suffix}", True, None), os.path.join(RESULTS, f"traversal{suffix}.png"))
        if args.devices == 1:
            plot_scaling(record_or_replot("traversal_scaling", True, None), os.path.join(RESULTS, "traversal_scaling.png"))
        return
    args.rays = args.rays // TILE * TILE
    if not args.scaling_only:
        record = machine_record()
        record.update(rays=args.rays, devices=jax.local_device_count(), results=[])
        study(args, record)
        resolutions(args, record)
        path = write_results(f"traversal{suffix}", record)
        plot(record, path.replace(".json", ".png"))
        print("wrote", path)
    if args.devices == 1 and args.scaling_triangles:
        scale = machine_record()
        scale["rays"] = args.rays
        scaling(args, scale)
        path = write_results("traversal_scaling", scale)
        plot_scaling(scale, path.replace(".json", ".png"))
        print("wrote", path)


if __name__ == "__main__":
    main()
