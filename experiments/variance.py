"""The per-pixel variance of the mean against the truth it estimates, for every sampler.

    python experiments/variance.py [--keys 256] [--side 12] [--replot]

On the Cornell box under its area light (`scenes/cornell_area_light.toml`, direct light), each
sampler renders the same pixels with `--keys` independent keys. The truth is the spread of a
pixel's mean across keys. Two estimates from one render are compared with it (geometric mean over
pixel channels of estimate / truth):

* ``iid``: the textbook sample variance of one point set's spp samples over spp (what jaxrt
  reported before replicates), correct for the independent sampler only;
* ``replicates``: the spread of the means of 4 independently randomized replicates
  (`RenderOptions.replicates=4`, what scene files and the CLI use with adaptive sampling), the
  estimate behind the EXR's ``variance.*`` channels and adaptive sampling.

It also records what the replicates cost in error: the across-key RMSE of the pixel means with
one point set of spp against 4 replicates of spp / 4. Results: results/variance.json and .png.
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments.common import HERE, save_figure, study_main  # noqa: E402

SAMPLERS = ("independent", "stratified", "sobol")
SPPS = (16, 64)


def fill(record, args):
    import jax
    import jax.numpy as jnp

    import jaxrt
    from jaxrt.render import camera_sample, pixel_moments, replicate_variance
    from jaxrt.sampling.keys import pixel_seed

    scene = jaxrt.load_scene(os.path.join(os.path.dirname(HERE), "scenes", "cornell_area_light.toml"))
    c = jaxrt.compile_scene(scene, width=args.side, height=args.side)
    n_pix = args.side * args.side
    ids = jnp.arange(n_pix, dtype=jnp.int32)
    keys = jax.random.split(jax.random.key(11), args.keys)
    rows = []
    for sampler in SAMPLERS:
        for spp in SPPS:
            one_set = jaxrt.RenderOptions(spp=spp, max_depth=1, sampler=sampler, replicates=1)
            four = jaxrt.RenderOptions(spp=spp, max_depth=1, sampler=sampler, replicates=4)

            def samples(key):  # every sample of one point set of spp: (P, spp, 3)
                def pixel(pid):
                    seed = pixel_seed(key, pid)
                    return jax.vmap(lambda s: camera_sample(c.arrays, c.camera, seed, pid, s, one_set))(
                        jnp.arange(spp, dtype=jnp.uint32))
                return jax.vmap(pixel)(ids)

            values = np.asarray(jax.jit(jax.vmap(samples))(keys), np.float64)  # (K, P, spp, 3)
            means_one = values.mean(axis=2)
            iid = values.var(axis=2, ddof=1) / spp
            total, total_sq = (np.asarray(x, np.float64) for x in jax.jit(jax.vmap(
                lambda k: pixel_moments(c.arrays, c.camera, k, ids, 0, spp, four)))(keys))
            count = np.full(n_pix, spp)
            est = np.array([replicate_variance(t, t2, count, four.replicate_size)[1] for t, t2 in zip(total, total_sq)])
            means_four = total / spp
            row = {"sampler": sampler, "spp": spp, "replicate_size": four.replicate_size}
            for name, means, estimate in (("one_set", means_one, iid), ("replicates", means_four, est)):
                truth = means.var(axis=0, ddof=1)
                varying = truth > 1e-12
                ratio = estimate.mean(axis=0)[varying] / truth[varying]
                row[name] = {"geo_mean_ratio": float(np.exp(np.mean(np.log(ratio)))),
                             "ratio_p10_p90": [float(np.quantile(ratio, 0.1)), float(np.quantile(ratio, 0.9))],
                             "rmse_of_mean": float(np.sqrt(truth.mean()))}
            row["rmse_cost_of_replicates"] = row["replicates"]["rmse_of_mean"] / row["one_set"]["rmse_of_mean"]
            rows.append(row)
            print(f"{sampler:12s} {spp:3d} spp: iid/truth {row['one_set']['geo_mean_ratio']:8.2f}  "
                  f"replicates/truth {row['replicates']['geo_mean_ratio']:.3f}  "
                  f"RMSE 4 replicates / one set {row['rmse_cost_of_replicates']:.3f}", flush=True)
    record.update(keys=args.keys, side=args.side, scene="scenes/cornell_area_light.toml", rows=rows)


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    labels = [f"{r['sampler']}\n{r['spp']} spp" for r in record["rows"]]
    x = np.arange(len(labels))
    a.bar(x - 0.2, [r["one_set"]["geo_mean_ratio"] for r in record["rows"]], 0.4, label="i.i.d. formula, one point set")
    a.bar(x + 0.2, [r["replicates"]["geo_mean_ratio"] for r in record["rows"]], 0.4, label="4 replicates (jaxrt)")
    a.axhline(1.0, color="k", lw=0.8)
    a.set_yscale("log")
    a.set_xticks(x, labels, fontsize=8)
    a.set_ylabel("estimated / across-key variance of the mean")
    a.legend(fontsize=8)
    a.set_title(f"variance estimates, {record['keys']} keys")
    b.bar(x, [r["rmse_cost_of_replicates"] for r in record["rows"]], 0.5)
    b.axhline(1.0, color="k", lw=0.8)
    b.set_xticks(x, labels, fontsize=8)
    b.set_ylabel("RMSE with 4 replicates / one point set")
    b.set_title("what the honest variance costs in error")
    save_figure(fig, path)


def add_arguments(ap):
    ap.add_argument("--keys", type=int, default=256, help="independent keys (renders) per sampler and spp")
    ap.add_argument("--side", type=int, default=12, help="image side in pixels")


if __name__ == "__main__":
    study_main("variance", fill, plot, add_arguments)
