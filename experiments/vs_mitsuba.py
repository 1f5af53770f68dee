"""jaxrt against Mitsuba 3 on the same scenes, in one run: the RMSE of each renderer's samplers
against a converged Mitsuba reference at 1-256 spp, and the time each needs to reach equal RMSE
(as a ratio; compile times apart).

    python experiments/vs_mitsuba.py [--max-spp 256] [--reference-spp 1024 --reference-runs 2] [--scenes cornell bunny thin_lens]
                                     [--light-samples 1 4]
    python experiments/vs_mitsuba.py --replot

Scenes (direct light only: what both renderers model the same way): the Cornell box under its
area light (scenes/cornell_area_light.toml, 256x256), the Stanford bunny (69k triangles, from
../shared/meshes) on a floor under a quad light, and the Cornell box seen through a thin lens.
jaxrt renders as the CLI does (both cores as host devices, the scene's structure `auto`); Mitsuba
3 runs `llvm_ad_rgb` (needs the Debian package libllvm19; `--variant scalar_rgb` without it)
with its `direct` integrator (by default one light and one BSDF sample per camera sample, MIS)
and a box filter. Each renderer also runs with the other's number of light samples per camera
sample (`--light-samples`: jaxrt's scene setting, 4 on the Cornell box, and 1; Mitsuba's
`emitter_samples` 1 and 4), since fewer, cheaper samples can reach an RMSE sooner; a renderer's
best time is over all its samplers and light-sample counts. Each Mitsuba configuration is rendered twice and the second is timed (the first compiles
its kernels); jaxrt's compile time is reported apart (`render_tiles` compiles ahead of time).
RMSE is against the mean of `--reference-runs` Mitsuba renders, with the reference's own noise
(from the spread of its runs) subtracted from the squared error.

Writes experiments/results/vs_mitsuba.json and vs_mitsuba.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import MESHES, RESULTS, machine_record, panels, write_results  # noqa: E402
from mitsuba_reference import to_mitsuba  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
JAXRT_SAMPLERS = ("independent", "stratified", "sobol")
MITSUBA_SAMPLERS = ("independent", "stratified", "multijitter")


def make_scenes(names):
    import jaxrt

    cornell = jaxrt.load_scene(os.path.join(REPO, "scenes", "cornell_area_light.toml"))
    cornell = dataclasses.replace(cornell, camera=dataclasses.replace(cornell.camera, width=256, height=256))
    out = {}
    if "cornell" in names:
        out["cornell"] = cornell
    if "thin_lens" in names:  # focused on the tall block's front face, the back wall blurred
        out["thin_lens"] = dataclasses.replace(cornell, camera=dataclasses.replace(
            cornell.camera, aperture=0.03, focus_distance=1.05))
    if "bunny" in names:
        bunny = os.path.join(MESHES, "stanford-bunny.obj")
        if not os.path.exists(bunny):
            raise SystemExit(f"{bunny} is missing (../shared/meshes)")
        out["bunny"] = jaxrt.Scene(
            camera=jaxrt.Camera(position=(-0.02, 0.16, 0.32), look_at=(-0.02, 0.1, 0.0), fov=35.0, width=192, height=144),
            materials={"bunny": jaxrt.Material(diffuse=(0.75, 0.72, 0.65)), "floor": jaxrt.Material(diffuse=(0.3, 0.3, 0.35))},
            meshes={"bunny": jaxrt.MeshAsset(file=bunny)},
            lights=(jaxrt.QuadLight(corner=(-0.15, 0.45, -0.1), edge_u=(0.3, 0.0, 0.0), edge_v=(0.0, 0.0, 0.3),
                                    radiance=(6.0, 5.5, 5.0)),),
            shapes=(jaxrt.MeshInstance(mesh="bunny", material="bunny"),
                    jaxrt.Quad(corner=(-1.0, 0.0331, 1.0), edge_u=(2.0, 0.0, 0.0), edge_v=(0.0, 0.0, -2.0), material="floor")),
            render=dataclasses.replace(cornell.render, max_depth=1, light_samples=1),
            source="experiments/vs_mitsuba.py: bunny")
    return out


def configurations(samplers, default_lights: int, light_counts) -> dict:
    """{label: (sampler, light samples per camera sample)}: every sampler at the renderer's default
    count (labelled by the sampler alone), then at each other count of `light_counts`."""
    out = {s: (s, default_lights) for s in samplers}
    for n in sorted(set(light_counts) - {default_lights}):
        out.update({f"{s}, {n} light": (s, n) for s in samplers})
    return out


def mitsuba_dict(scene, spp, seed, sampler, folder, emitter_samples=1):
    """`to_mitsuba` with the sampler, the direct integrator's emitter samples and, for a thin
    lens, Mitsuba's `thinlens` sensor."""
    d = to_mitsuba(dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, aperture=0.0)),
                   scene.camera.width, scene.camera.height, spp, seed, folder)
    d["sensor"]["sampler"] = {"type": sampler, "sample_count": spp, "seed": seed}
    d["integrator"]["emitter_samples"] = emitter_samples
    if scene.camera.lens_radius > 0:
        d["sensor"].update(type="thinlens", aperture_radius=scene.camera.lens_radius, focus_distance=scene.camera.focus)
    return d


def mitsuba_render(mi, scene, spp, seed, sampler, folder, emitter_samples=1):
    """(image (H, W, 3) float64, seconds of the render alone)."""
    ms = mi.load_dict(mitsuba_dict(scene, spp, seed, sampler, folder, emitter_samples))
    t0 = time.perf_counter()
    image = np.asarray(mi.render(ms, spp=spp, seed=seed), np.float64)[..., :3]
    return image, time.perf_counter() - t0


def fit_time_at(rmse, seconds, target):
    """Time at which the log-log line through the measured (RMSE, time) points reaches `target`
    (interpolated between the two points that bracket it; extrapolated from the last two)."""
    r, t = np.log(np.asarray(rmse)), np.log(np.asarray(seconds))
    order = np.argsort(-r)  # decreasing RMSE (increasing spp)
    r, t = r[order], t[order]
    goal = np.log(target)
    k = int(np.clip(np.searchsorted(-r, -goal), 1, len(r) - 1))
    slope = (t[k] - t[k - 1]) / (r[k] - r[k - 1])
    return float(np.exp(t[k - 1] + slope * (goal - r[k - 1])))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["cornell", "bunny", "thin_lens"])
    p.add_argument("--max-spp", type=int, default=256)
    p.add_argument("--reference-spp", type=int, default=1024, help="per reference run (Mitsuba, independent sampler)")
    p.add_argument("--reference-runs", type=int, default=2)
    p.add_argument("--variant", default="llvm_ad_rgb")
    p.add_argument("--light-samples", type=int, nargs="*", default=[1, 4],
                   help="light samples per camera sample to run besides each renderer's default (jaxrt: the "
                        "scene's; Mitsuba: 1 emitter sample); none: the defaults alone")
    p.add_argument("--replot", action="store_true", help="redraw the chart from the results file")
    args = p.parse_args(argv)
    if args.replot:
        import json

        with open(os.path.join(RESULTS, "vs_mitsuba.json")) as f:
            chart(json.load(f))
        return 0

    from jaxrt.devices import configure_host

    configure_host(os.cpu_count() or 1)  # as the CLI: one host device per core
    import jax
    import mitsuba as mi

    import jaxrt

    mi.set_variant(args.variant)
    spps = [s for s in (1, 4, 16, 64, 256, 1024) if s <= args.max_spp]
    record = {**machine_record(), "mitsuba": mi.__version__, "mitsuba_variant": args.variant, "spp": spps, "scenes": {}}
    scenes = make_scenes(args.scenes)
    with tempfile.TemporaryDirectory() as folder:
        for name, scene in scenes.items():
            print(f"== {name}: {scene.camera.width}x{scene.camera.height}", flush=True)
            t0 = time.perf_counter()
            runs = np.stack([mitsuba_render(mi, scene, args.reference_spp, 1000 + k, "independent", folder)[0]
                             for k in range(args.reference_runs)])
            ref, ref_spp = runs.mean(axis=0), args.reference_spp * args.reference_runs
            # the reference's own noise, subtracted from every squared error (unbiased: the renders
            # are independent of it): the variance of its mean, from the spread of its runs
            ref_noise = float(np.mean(runs.var(axis=0, ddof=1) / len(runs)))
            print(f"reference: {ref_spp} spp in {time.perf_counter() - t0:.1f} s, its noise rmse {np.sqrt(ref_noise):.5f}",
                  flush=True)
            entry = {"width": scene.camera.width, "height": scene.camera.height, "reference_spp": ref_spp,
                     "reference_noise_rmse": float(np.sqrt(ref_noise)), "runs": {}}
            rmse = lambda im: float(np.sqrt(max(np.mean((np.asarray(im, np.float64) - ref) ** 2) - ref_noise, 0.0)))
            base, _ = jaxrt.options_from_settings(scene.render)
            configs = {"mitsuba": configurations(MITSUBA_SAMPLERS, 1, args.light_samples),
                       "jaxrt": configurations(JAXRT_SAMPLERS, base.light_samples, args.light_samples)}
            entry["configurations"] = {r: {label: list(c) for label, c in cs.items()} for r, cs in configs.items()}
            for label, (sampler, emitters) in configs["mitsuba"].items():
                for spp in spps:
                    # the first render of a sampler and count compiles Mitsuba's kernels (kept apart)
                    _, first = mitsuba_render(mi, scene, spp, 6, sampler, folder, emitters)
                    image, seconds = mitsuba_render(mi, scene, spp, 7, sampler, folder, emitters)
                    entry["runs"][f"mitsuba/{label}/{spp}"] = {"rmse": rmse(image), "seconds": seconds,
                                                              "first_render_seconds": first}
                    print(f"mitsuba {label:15s} {spp:5d} spp  rmse {rmse(image):.5f}  {seconds:7.3f} s", flush=True)
            compiled = jaxrt.compile_scene(scene)
            entry["jaxrt_accel"] = compiled.accel_name
            for label, (sampler, lights) in configs["jaxrt"].items():
                for spp in spps:
                    options = dataclasses.replace(base, spp=spp, sampler=sampler, light_samples=lights)
                    r = jaxrt.render_tiles(compiled.arrays, compiled.camera, jax.random.key(7), options, devices="all")
                    entry["runs"][f"jaxrt/{label}/{spp}"] = {"rmse": rmse(r.image), "seconds": r.render_seconds,
                                                            "compile_seconds": r.compile_seconds}
                    print(f"jaxrt   {label:15s} {spp:5d} spp  rmse {rmse(r.image):.5f}  {r.render_seconds:7.3f} s "
                          f"(compile {r.compile_seconds:.2f} s)", flush=True)
            # time to equal RMSE: the RMSE Mitsuba's best sampler reaches at 64 spp (or the largest spp run)
            at = 64 if 64 in spps else spps[-1]
            best = min(MITSUBA_SAMPLERS, key=lambda s: entry["runs"][f"mitsuba/{s}/{at}"]["rmse"])
            target = entry["runs"][f"mitsuba/{best}/{at}"]["rmse"]
            times = {}
            for renderer, labels in configs.items():
                for s in labels:
                    runs = [entry["runs"][f"{renderer}/{s}/{n}"] for n in spps]
                    times[f"{renderer}/{s}"] = fit_time_at([x["rmse"] for x in runs], [x["seconds"] for x in runs], target)
            m_best = min(v for k, v in times.items() if k.startswith("mitsuba/"))
            j_best = min(v for k, v in times.items() if k.startswith("jaxrt/"))
            fastest = lambda r, labels: min(labels, key=lambda s: times[f"{r}/{s}"])
            at_default = {r: min(times[f"{r}/{s}"] for s in samplers)
                          for r, samplers in (("mitsuba", MITSUBA_SAMPLERS), ("jaxrt", JAXRT_SAMPLERS))}
            entry["equal_rmse"] = {"target_rmse": target, "target": f"mitsuba/{best} at {at} spp", "seconds": times,
                                   "ratio_best_jaxrt_to_best_mitsuba": j_best / m_best,
                                   "best": {r: fastest(r, labels) for r, labels in configs.items()},
                                   "ratio_at_default_light_samples": at_default["jaxrt"] / at_default["mitsuba"]}
            print(f"time to rmse {target:.5f}: best mitsuba {m_best:.3f} s ({fastest('mitsuba', configs['mitsuba'])}), "
                  f"best jaxrt {j_best:.3f} s ({fastest('jaxrt', configs['jaxrt'])}), ratio {j_best / m_best:.1f}; "
                  f"at the default light samples {at_default['jaxrt'] / at_default['mitsuba']:.1f}", flush=True)
            record["scenes"][name] = entry
            write_results("vs_mitsuba", record)
    chart(record)
    print(f"wrote {os.path.join(RESULTS, 'vs_mitsuba.json')} and vs_mitsuba.png")
    return 0


def chart(record):
    names = list(record["scenes"])
    fig, axes = panels(len(names))
    for ax, name in zip(axes, names):
        entry = record["scenes"][name]
        for renderer, style, palette in (("mitsuba", "--", ("tab:gray", "tab:olive", "tab:green")),
                                         ("jaxrt", "-", ("tab:pink", "tab:blue", "tab:orange"))):
            samplers = MITSUBA_SAMPLERS if renderer == "mitsuba" else JAXRT_SAMPLERS
            configs = entry.get("configurations", {}).get(renderer, {s: (s, None) for s in samplers})
            for s, (sampler, _) in configs.items():  # colour: sampler; filled: the default light samples
                runs = [entry["runs"][f"{renderer}/{s}/{n}"] for n in record["spp"]]
                colour = palette[samplers.index(sampler)]
                ax.loglog([r["seconds"] for r in runs], [r["rmse"] for r in runs], style, color=colour, marker="o",
                          markerfacecolor=colour if s in samplers else "white", label=f"{renderer} {s}")
        ax.axhline(entry["equal_rmse"]["target_rmse"], color="grey", lw=0.8)
        ax.set_title(f"{name} ({entry['width']}x{entry['height']}): jaxrt/Mitsuba "
                     f"{entry['equal_rmse']['ratio_best_jaxrt_to_best_mitsuba']:.1f}x")
        ax.set_xlabel("render seconds (compile apart)")
        ax.set_ylabel("RMSE vs converged Mitsuba")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, "vs_mitsuba.png"), dpi=110)


if __name__ == "__main__":
    sys.exit(main())
