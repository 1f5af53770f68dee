"""Rectangle lights sampled by solid angle against by area: the noise of the same image, and its cost.

    python experiments/light_sampling.py [--keys 64] [--spp 4] [--replot]

A quad light with ``sampling = "solid_angle"`` (a rectangle) is sampled uniformly in the solid
angle it subtends (Urena, Fajardo & King 2013; `shading.lights._sample_rectangle`) wherever that
is at least `lights.MIN_SPHERICAL_SOLID_ANGLE`, else by area; the default, ``"area"``, samples it
uniformly over its area. This study renders scenes with rectangle lights both ways in one run,
with `--keys` independent keys each, at the scene's own sampler, light samples and
depth (`--spp` camera samples, 96x72). Per scene and method: the per-pixel variance of the image
across keys (averaged over pixels), the image mean (the two must agree: both are unbiased; the
difference is given in standard errors), and the time per sample (best of 3 renders at 256x192,
16 spp, `render_tiles` on every host device, compile apart). The efficiency ratio is (variance x time) by area over by solid angle:
how much less time solid-angle sampling needs for the same noise. Results: results/light_sampling.json, .png.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments.common import HERE, best_of, panels, save_figure, study_main  # noqa: E402

REPO = os.path.dirname(HERE)
SCENES = ("soft_shadows.toml", "cornell_area_light.toml", "near_panel")
METHODS = ("solid angle", "area")


def near_panel_scene():
    """A wide rectangle light 0.25 above a floor and a box: where area sampling's distance and
    cosine terms vary most across the light."""
    import jaxrt

    cam = jaxrt.Camera(position=(0.0, 1.2, 2.6), look_at=(0.0, 0.1, 0.0), fov=45.0, width=96, height=72)
    return jaxrt.Scene(
        camera=cam, render=jaxrt.RenderSettings(spp=4, max_depth=1, light_samples=1, sampler="stratified"),
        materials={"floor": jaxrt.Material(diffuse=0.7), "box": jaxrt.Material(diffuse=(0.6, 0.3, 0.2))},
        lights=(jaxrt.QuadLight(corner=(-0.8, 0.25, -0.6), edge_u=(1.6, 0.0, 0.0), edge_v=(0.0, 0.0, 1.2),
                                radiance=2.0),),
        shapes=(jaxrt.Quad(corner=(-3.0, 0.0, 3.0), edge_u=(6.0, 0.0, 0.0), edge_v=(0.0, 0.0, -6.0), material="floor"),
                jaxrt.Quad(corner=(-0.1, 0.0, 0.1), edge_u=(0.2, 0.0, 0.0), edge_v=(0.0, 0.15, 0.0), material="box")))


def fill(record, args):
    from jaxrt.devices import configure_host

    configure_host(os.cpu_count() or 1)  # as the CLI: one host device per core
    import jax

    import jaxrt
    from jaxrt.shading import lights

    record.update(keys=args.keys, spp=args.spp, width=96, height=72, threshold=lights.MIN_SPHERICAL_SOLID_ANGLE, scenes={})
    for name in SCENES:
        scene = near_panel_scene() if name == "near_panel" else jaxrt.load_scene(os.path.join(REPO, "scenes", name))
        options = dataclasses.replace(jaxrt.options_from_settings(scene.render)[0], spp=args.spp)
        entry = {"sampler": options.sampler, "light_samples": options.light_samples}
        for method in METHODS:
            sampling = method.replace(" ", "_")
            variant = scene.replace(lights=tuple(dataclasses.replace(l, sampling=sampling) if isinstance(l, jaxrt.QuadLight)
                                                 else l for l in scene.lights))
            compiled = jaxrt.compile_scene(variant, width=96, height=72)
            run = lambda k: jaxrt.render_tiles(compiled.arrays, compiled.camera, jax.random.key(k), options, devices="all")
            first = run(0)
            images = np.stack([np.asarray(run(k).image, np.float64) for k in range(args.keys)])
            timed = jaxrt.compile_scene(variant, width=256, height=192)
            timing = dataclasses.replace(options, spp=16)
            timed_run = lambda: jaxrt.render_tiles(timed.arrays, timed.camera, jax.random.key(0), timing, devices="all")
            timed_run()
            seconds = best_of(timed_run, 3)
            entry[method] = {"pixel_variance": float(images.var(axis=0, ddof=1).mean()), "mean": float(images.mean()),
                             "mean_standard_error": float(images.mean(axis=(1, 2, 3)).std(ddof=1) / np.sqrt(args.keys)),
                             "ns_per_sample": 1e9 * seconds / (256 * 192 * 16), "compile_seconds": first.compile_seconds}
            print(f"{name:24s} {method:12s} variance {entry[method]['pixel_variance']:.3e}  mean {entry[method]['mean']:.5f}"
                  f"  {entry[method]['ns_per_sample']:.0f} ns per sample", flush=True)
        a, s = entry["area"], entry["solid angle"]
        entry["variance_ratio"] = a["pixel_variance"] / s["pixel_variance"]
        entry["efficiency_ratio"] = a["pixel_variance"] * a["ns_per_sample"] / (s["pixel_variance"] * s["ns_per_sample"])
        entry["mean_difference_in_standard_errors"] = (s["mean"] - a["mean"]) / np.hypot(a["mean_standard_error"], s["mean_standard_error"])
        print(f"{name:24s} variance {entry['variance_ratio']:.2f}x less, efficiency {entry['efficiency_ratio']:.2f}x, "
              f"means {entry['mean_difference_in_standard_errors']:+.1f} standard errors apart", flush=True)
        record["scenes"][name] = entry


def plot(record, path):
    fig, (ax,) = panels(1, width=7)
    names = list(record["scenes"])
    x = np.arange(len(names))
    for i, key in enumerate(("variance_ratio", "efficiency_ratio")):
        ax.bar(x + (i - 0.5) * 0.38, [record["scenes"][n][key] for n in names], 0.38,
               label={"variance_ratio": "variance, area / solid angle", "efficiency_ratio": "variance x time, area / solid angle"}[key])
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(x, [n.replace(".toml", "") for n in names], rotation=15)
    ax.set_ylabel("ratio (above 1: solid angle better)")
    ax.set_title(f"rectangle lights: {record['spp']} spp, {record['keys']} keys, {record['width']}x{record['height']}")
    ax.legend()
    save_figure(fig, path)


def add_arguments(ap):
    ap.add_argument("--keys", type=int, default=64, help="independent keys (renders) per scene and method")
    ap.add_argument("--spp", type=int, default=4, help="camera samples per pixel")


if __name__ == "__main__":
    study_main("light_sampling", fill, plot, add_arguments)
