"""jaxrt and Mitsuba 3 reading the same Mitsuba XML files (scenes/mitsuba/*.xml), in one run.

    python experiments/mitsuba_xml.py [--keys 8] [--repeats 4] [--variant scalar_rgb] [--max-spp 256]
    python experiments/mitsuba_xml.py --replot

Per scene, at the size of its committed reference (scenes/reference/NAME_xml_mitsuba.exr: 32768
spp, rendered by Mitsuba from the file itself by experiments/mitsuba_reference.py):

* agreement: jaxrt renders the file with `--keys` keys at the spp of tests/test_mitsuba_xml.py;
  the mean ratio to the reference per channel, the z statistics, and how many renders pass the
  test's criteria (`jaxrt.compare.passes`, the same windows and light samples);
* time at equal RMSE: both renderers at 4-256 spp with the file's sampler (independent), the
  RMSE against the reference (its own noise subtracted; the squared error averaged over
  `--repeats` renders, since a few bright outliers dominate one render's), and the time each needs to reach the
  RMSE Mitsuba has at 64 spp, as a ratio. jaxrt renders as the CLI does (one host device per
  core; its compile time is reported apart); Mitsuba renders each count twice and the second is
  timed (the first compiles its kernels).

Writes experiments/results/mitsuba_xml.json and mitsuba_xml.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import RESULTS, machine_record, panels, save_figure, write_results
from vs_mitsuba import fit_time_at

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# scene -> (spp of the agreement renders, window of the fraction of |z| > 2, light samples there or
# None for the file's), as in tests/test_mitsuba_xml.py
SCENES = {"cornell_box": (2048, (0.03, 0.07), None), "textured_thinlens": (256, (0.045, 0.09), None),
          "sky": (128, (0.03, 0.07), 8), "cornell_box_path": (512, (0.03, 0.07), None),
          "glass_and_mirror": (256, (0.03, 0.07), None), "envmap": (256, (0.02, 0.055), None)}


def reference(name):
    import jaxrt

    image, header = jaxrt.read_exr(os.path.join(REPO, "scenes", "reference", f"{name}_xml_mitsuba.exr"))
    variance = np.stack([header["channels_data"][f"variance.{c}"] for c in "RGB"], axis=-1)
    return image.astype(np.float64), variance.astype(np.float64), int(header["spp"])


def sized(width: int, height: int, spp: int) -> dict:
    """The XML files' parameters."""
    return {"width": str(width), "height": str(height), "spp": str(spp)}


def squared_error(ref, ref_noise: float, image) -> float:
    """The mean squared error against the reference, less the reference's own noise (unbiased)."""
    return float(np.mean((np.asarray(image, np.float64) - ref) ** 2) - ref_noise)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--keys", type=int, default=8, help="jaxrt renders per scene for the agreement")
    p.add_argument("--max-spp", type=int, default=256)
    p.add_argument("--repeats", type=int, default=4, help="renders per renderer and spp (their squared errors averaged)")
    p.add_argument("--variant", default="scalar_rgb", help="Mitsuba variant (llvm_ad_rgb needs libLLVM 19: with LLVM 15 it aborted on these scenes)")
    p.add_argument("--replot", action="store_true")
    p.add_argument("--scenes", help="comma-separated names: render only these and merge them into the results file "
                   "(the others' entries, from an earlier run, stay)")
    args = p.parse_args(argv)
    if args.replot:
        with open(os.path.join(RESULTS, "mitsuba_xml.json")) as f:
            chart(json.load(f))
        return 0

    from jaxrt.devices import configure_host

    configure_host(os.cpu_count() or 1)
    import jax
    import mitsuba as mi

    import jaxrt
    from jaxrt.compare import agreement, floored_variance, passes

    mi.set_variant(args.variant)
    spps = [s for s in (4, 16, 64, 256, 1024) if s <= args.max_spp]
    record = {**machine_record(), "mitsuba": mi.__version__, "mitsuba_variant": args.variant, "spp": spps, "scenes": {}}
    names = list(SCENES)
    if args.scenes:
        names = args.scenes.split(",")
        unknown = [n for n in names if n not in SCENES]
        if unknown:
            p.error(f"--scenes: unknown {unknown}; expected some of {', '.join(SCENES)}")
        with open(os.path.join(RESULTS, "mitsuba_xml.json")) as f:
            earlier = json.load(f)
        record["scenes"] = earlier["scenes"]
        record["merged"] = {"earlier_command": earlier["command"], "earlier_date": earlier["date"], "scenes": names}
    for name in names:
        agree_spp, window, light_samples = SCENES[name]
        path = os.path.join(REPO, "scenes", "mitsuba", f"{name}.xml")
        ref, ref_var, ref_spp = reference(name)
        h, w = ref.shape[:2]
        defines = functools.partial(sized, w, h)
        mse = functools.partial(squared_error, ref, float(np.mean(ref_var)))
        entry = {"width": w, "height": h, "reference_spp": ref_spp, "agreement_spp": agree_spp, "beyond2_window": window,
                 "agreement": [], "runs": {}}
        print(f"== {name}: {w}x{h}", flush=True)
        scene = jaxrt.load_scene(path, defines(agree_spp))
        compiled = jaxrt.compile_scene(scene)
        options, _ = jaxrt.options_from_settings(scene.render, path)
        agree_options = dataclasses.replace(options, light_samples=light_samples or options.light_samples)
        for k in range(args.keys):
            r = jaxrt.render_tiles(compiled.arrays, compiled.camera, jax.random.key(100 + k), agree_options, devices="all")
            a = agreement(r.image, floored_variance(r.variance, ref_var, ref_spp, agree_spp), ref, ref_var)
            a["passes"] = passes(a, window)
            entry["agreement"].append(a)
            print(f"key {100 + k}: mean ratio {np.round(a['mean_ratio'], 4).tolist()}, z_mean {a['z_mean']:.2f}, "
                  f"beyond2 {a['beyond2']:.4f}, beyond4 {a['beyond4']:.4f}: {'pass' if a['passes'] else 'FAIL'}", flush=True)
        for spp in spps:
            ms = mi.load_file(path, **defines(spp))
            mi.render(ms, spp=spp, seed=1)  # compiles Mitsuba's kernels for this count
            mitsuba, ours = [], []
            for seed in range(1000, 1000 + args.repeats):  # seeds the reference's runs (0-7) did not use
                t0 = time.perf_counter()
                image = np.asarray(mi.render(ms, spp=spp, seed=seed), np.float64)[..., :3]
                mitsuba.append((mse(image), time.perf_counter() - t0))
                r = jaxrt.render_tiles(compiled.arrays, compiled.camera, jax.random.key(seed),
                                       dataclasses.replace(options, spp=spp), devices="all")
                ours.append((mse(r.image), r.render_seconds, r.compile_seconds))
            # a few bright outliers dominate one render's squared error: the mean over renders is what converges
            for renderer, runs in (("mitsuba", mitsuba), ("jaxrt", ours)):
                m = np.mean(runs, axis=0)
                entry["runs"][f"{renderer}/{spp}"] = {"rmse": float(np.sqrt(max(m[0], 0.0))), "seconds": float(m[1]),
                                                     **({"compile_seconds": float(m[2])} if len(m) > 2 else {})}
            r = entry["runs"][f"jaxrt/{spp}"]
            print(f"{spp:5d} spp: mitsuba rmse {entry['runs'][f'mitsuba/{spp}']['rmse']:.5f} in "
                  f"{entry['runs'][f'mitsuba/{spp}']['seconds']:.3f} s, jaxrt rmse {r['rmse']:.5f} in "
                  f"{r['seconds']:.3f} s (compile {r['compile_seconds']:.2f} s)", flush=True)
        at = 64 if 64 in spps else spps[-1]
        target = entry["runs"][f"mitsuba/{at}"]["rmse"]
        times = {}
        for renderer in ("mitsuba", "jaxrt"):
            runs = [entry["runs"][f"{renderer}/{n}"] for n in spps]
            times[renderer] = fit_time_at([x["rmse"] for x in runs], [x["seconds"] for x in runs], target)
        entry["equal_rmse"] = {"target_rmse": target, "target": f"mitsuba at {at} spp", "seconds": times,
                               "ratio_jaxrt_to_mitsuba": times["jaxrt"] / times["mitsuba"]}
        print(f"time to rmse {target:.5f}: mitsuba {times['mitsuba']:.3f} s, jaxrt {times['jaxrt']:.3f} s "
              f"({times['jaxrt'] / times['mitsuba']:.1f}x)", flush=True)
        record["scenes"][name] = entry
        write_results("mitsuba_xml", record)
    chart(record)
    print(table(record))
    return 0


def table(record) -> str:
    """The README's table."""
    header = ("| scene | mean ratio jaxrt / Mitsuba (R, G, B; mean of keys) | renders passing the test | "
              "time to Mitsuba's RMSE at 64 spp: Mitsuba / jaxrt (ratio) |")
    lines = [header, "|---|---|---|---|"]
    for name, e in record["scenes"].items():
        ratios = np.mean([a["mean_ratio"] for a in e["agreement"]], axis=0)
        t = e["equal_rmse"]["seconds"]
        lines.append(f"| {name} ({e['width']}x{e['height']}) | {', '.join(f'{r:.4f}' for r in ratios)} | "
                     f"{sum(a['passes'] for a in e['agreement'])} of {len(e['agreement'])} at {e['agreement_spp']} spp | "
                     f"{t['mitsuba']:.3f} s / {t['jaxrt']:.3f} s ({e['equal_rmse']['ratio_jaxrt_to_mitsuba']:.1f}x) |")
    return "\n".join(lines)


def chart(record):
    names = list(record["scenes"])
    fig, axes = panels(len(names))
    for ax, name in zip(axes, names):
        e = record["scenes"][name]
        for renderer, style in (("mitsuba", "--"), ("jaxrt", "-")):
            runs = [e["runs"][f"{renderer}/{n}"] for n in record["spp"]]
            ax.loglog([r["seconds"] for r in runs], [r["rmse"] for r in runs], style, marker="o", label=renderer)
        ax.axhline(e["equal_rmse"]["target_rmse"], color="grey", lw=0.8)
        ax.set_title(f"{name}.xml ({e['width']}x{e['height']}): jaxrt/Mitsuba {e['equal_rmse']['ratio_jaxrt_to_mitsuba']:.1f}x")
        ax.set_xlabel("render seconds")
        ax.set_ylabel("RMSE against the reference")
        ax.legend(fontsize=8)
    fig.suptitle(f"the same XML file, Mitsuba {record['mitsuba']} {record['mitsuba_variant']} and jaxrt ({record['cpu']})", fontsize=9)
    save_figure(fig, os.path.join(RESULTS, "mitsuba_xml.png"))


if __name__ == "__main__":
    sys.exit(main())
