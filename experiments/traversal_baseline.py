"""Traversal speed of jaxrt's acceleration structures against Embree, in the same run.

    python experiments/traversal_baseline.py [--meshes stanford-bunny.obj igea.obj] [--rays 65536]

Writes experiments/results/traversal_baseline.json and .png. Ray sets: primary rays of a camera
framing the mesh (32x32 pixel-block order), incoherent rays (random origin in the box, random
direction), and shadow rays (any-hit, from the primary hit points towards a point light). jaxrt
runs all rays as one jitted program: `lax.map` over tiles of `--tile` rays, each tile a vmap of
the per-ray `while_loop`. Embree (pip embreex) runs on one thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from experiments.common import MESHES, best_of, camera_rays, incoherent_rays, machine_record, write_results  # noqa: E402
from jaxrt.accel import build_accel, pack_primitives  # noqa: E402
from jaxrt.io.mesh import load_mesh  # noqa: E402


def jaxrt_tracer(accel, tile: int, any_hit: bool):
    def run(o, d, t_max):
        n = o.shape[0]
        tiles = n // tile

        def one_tile(args):
            to, td, tt = args
            if any_hit:
                return jax.vmap(accel.any_hit)(to, td, tt).astype(jnp.int32)
            return jax.vmap(lambda a, b, c: accel.closest_hit(a, b, c).prim)(to, td, tt)

        out = jax.lax.map(one_tile, (o.reshape(tiles, tile, 3), d.reshape(tiles, tile, 3), t_max.reshape(tiles, tile)))
        return out.reshape(n)

    return jax.jit(run)


def embree_scene(tri):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, tri.astype(np.float32))
    return scene


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--meshes", nargs="+", default=["stanford-bunny.obj", "igea.obj"])
    p.add_argument("--rays", type=int, default=65536)
    p.add_argument("--tile", type=int, default=4096)
    p.add_argument("--leaf", type=int, default=4)
    args = p.parse_args()
    args.rays = args.rays // args.tile * args.tile
    record = machine_record()
    record.update(rays=args.rays, tile=args.tile, leaf=args.leaf, results=[])
    try:
        import embreex  # noqa: F401
        have_embree = True
    except ImportError:
        have_embree = False
        print("embreex not installed: pip install -e '.[bench]' to compare against Embree")

    for name in args.meshes:
        path = os.path.join(MESHES, name)
        if not os.path.isfile(path):
            print(f"skip {name}: {path} not found")
            continue
        v, f = load_mesh(path, name)
        tri = v[f]
        prims = pack_primitives(tri, np.zeros((0, 4)))
        lo, hi = v.min(axis=0), v.max(axis=0)
        t0 = time.perf_counter()
        bvh = build_accel("bvh", prims, max_leaf_size=args.leaf)
        build_s = time.perf_counter() - t0
        side = int(np.sqrt(args.rays))
        primary = camera_rays(lo, hi, side, args.rays // side)
        incoherent = incoherent_rays(lo, hi, args.rays)
        row = {"mesh": name, "triangles": len(f), "jaxrt_bvh_build_s": build_s, "stack": bvh.stack_size}
        inf = np.full(args.rays, np.inf, np.float32)

        closest = jaxrt_tracer(bvh, args.tile, any_hit=False)
        occluded = jaxrt_tracer(bvh, args.tile, any_hit=True)
        t0 = time.perf_counter()
        closest_c = closest.lower(primary[0], primary[1], inf).compile()
        row["jaxrt_compile_closest_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        occluded_c = occluded.lower(primary[0], primary[1], inf).compile()
        row["jaxrt_compile_any_s"] = time.perf_counter() - t0

        # shadow rays from the primary hits towards a light above the mesh
        prim_hit = np.asarray(closest_c(primary[0], primary[1], inf))
        ef = embree_scene(tri) if have_embree else None
        if ef is not None:
            r = ef.run(primary[0], primary[1], output=1)
            t_hit = np.where(r["primID"] >= 0, r["tfar"], 0.0)
        else:
            t_hit = np.zeros(args.rays)
        hit_p = primary[0] + primary[1] * t_hit[:, None] * 0.9999
        light = (0.5 * (lo + hi) + np.array([0.0, 2.0, 1.0]) * np.max(hi - lo)).astype(np.float32)
        sd = light - hit_p
        dist = np.linalg.norm(sd, axis=1)
        shadow = (hit_p.astype(np.float32), (sd / dist[:, None]).astype(np.float32), (dist * 0.999).astype(np.float32))

        for label, rays, tmax, any_hit in (("primary", primary, inf, False), ("incoherent", incoherent, inf, False),
                                          ("shadow", shadow[:2], shadow[2], True)):
            fn = occluded_c if any_hit else closest_c
            out = fn(rays[0], rays[1], tmax)
            jax.block_until_ready(out)
            s = best_of(lambda: jax.block_until_ready(fn(rays[0], rays[1], tmax)))
            row[f"jaxrt_{label}_mrays_s"] = args.rays / s / 1e6
            if ef is not None:
                if any_hit:
                    es = best_of(lambda: ef.run(rays[0], rays[1], dists=tmax, query="OCCLUDED"))
                    ref = ef.run(rays[0], rays[1], dists=tmax, query="OCCLUDED")
                    # embreex returns the blocker's geometry id, -1 when unoccluded
                    agree = np.mean((np.asarray(ref) >= 0) == (np.asarray(out) != 0))
                else:
                    es = best_of(lambda: ef.run(rays[0], rays[1], output=1))
                    ref = ef.run(rays[0], rays[1], output=1)["primID"]
                    agree = np.mean(np.asarray(ref) == np.asarray(out))
                row[f"embree_{label}_mrays_s"] = args.rays / es / 1e6
                row[f"{label}_agreement_with_embree"] = float(agree)
                row[f"{label}_embree_over_jaxrt"] = row[f"embree_{label}_mrays_s"] / row[f"jaxrt_{label}_mrays_s"]
        del prim_hit
        print({k: (round(x, 4) if isinstance(x, float) else x) for k, x in row.items()})
        record["results"].append(row)

    path = write_results("traversal_baseline", record)
    plot(record, path.replace(".json", ".png"))
    print("wrote", path)


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = ["primary", "incoherent", "shadow"]
    fig, axes = plt.subplots(1, len(record["results"]), figsize=(5 * max(1, len(record["results"])), 3.6), squeeze=False)
    for ax, row in zip(axes[0], record["results"]):
        x = np.arange(len(labels))
        ax.bar(x - 0.2, [row[f"jaxrt_{l}_mrays_s"] for l in labels], 0.4, label="jaxrt BVH (2 cores)")
        if f"embree_primary_mrays_s" in row:
            ax.bar(x + 0.2, [row[f"embree_{l}_mrays_s"] for l in labels], 0.4, label="Embree (1 thread)")
        ax.set_xticks(x, labels)
        ax.set_yscale("log")
        ax.set_ylabel("Mrays/s")
        ax.set_title(f"{row['mesh']} ({row['triangles']} triangles)")
        ax.legend(fontsize=8)
    fig.suptitle(f"traversal: jax {record['jax']}, {record['cpu']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
