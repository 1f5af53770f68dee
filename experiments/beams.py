"""Generalized rays: beam tracing with analytic pixel coverage against supersampling at equal time.

    python experiments/beams.py            # ~10 minutes (most of it the references)
    python experiments/beams.py --replot

Scene: scenes/beams.toml (spheres 1 to 30 pixels across, quads, a floor reaching behind the
camera, a shared floor-wall edge) at its 128 x 96, direct light only (max_depth 1), in three
lightings that separate what beams resolve from what they point-sample:

* flat: every surface emits its diffuse color, no lights; the image is coverage alone;
* headlight: Lambert surfaces lit by a point light at the pinhole, so no shadow is visible and
  the radiance is smooth across each surface;
* full: the scene as written, with a Phong highlight and a point light beside the camera that
  casts hard shadows; a beam shades each visible part at one point, so shadow edges and the
  highlight inside a pixel are point-sampled.

Methods: supersampling (one compiled one-sample pass program per sampler, N passes with the
sampler told N; stratified and sobol at N = 1 .. 256, SEEDS keys each) and beams (jaxrt.beam,
default BeamOptions and a finer one), one compiled program each; compile time is recorded
apart, render times are the best of REPEATS. The reference of each lighting is the mean of two
REFERENCE_SPP stratified renders with other keys; half the RMSE between the two estimates the
reference's own error (the floor under which a method's error cannot be measured). Writes
experiments/results/beams.json, beams.png and beams_images.png.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import jaxrt  # noqa: E402
from experiments.accuracy import PassRenderer, errors  # noqa: E402
from experiments.common import RESULTS, best_of, save_figure, study_main  # noqa: E402
from jaxrt.beam import BeamOptions, render_beams  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(REPO, "scenes", "beams.toml")
LIGHTINGS = ("flat", "headlight", "full")
SAMPLERS = ("stratified", "sobol")
COUNTS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
SEEDS = 4
REPEATS = 2
REFERENCE_SPP = 2048
BEAMS = {"beam": BeamOptions(), "beam fine": BeamOptions(sphere_vertices=8, pieces=8, vertices=16)}


def lit(scene, lighting: str):
    """The scene in one of LIGHTINGS."""
    if lighting == "full":
        return scene
    if lighting == "flat":
        mats = {k: dataclasses.replace(m, emission=m.diffuse, diffuse=0.0, specular=0.0) for k, m in scene.materials.items()}
        return scene.replace(materials=mats, lights=())
    mats = {k: dataclasses.replace(m, specular=0.0) for k, m in scene.materials.items()}
    light = jaxrt.PointLight(position=scene.camera.position, intensity=(10.0, 10.0, 10.0))
    return scene.replace(materials=mats, lights=(light,))


def run_lighting(lighting: str, record: dict, images: dict):
    c = jaxrt.compile_scene(lit(jaxrt.load_scene(SCENE), lighting))
    options = dataclasses.replace(jaxrt.options_from_settings(c.scene.render)[0], max_depth=1, tile_size=8,
                                  batch=c.camera.width * c.camera.height)
    out = {"size": [c.camera.width, c.camera.height], "rays": {}, "beams": {}}
    t0 = time.perf_counter()
    ref_renderer = PassRenderer(c, dataclasses.replace(options, sampler="stratified"))
    refs = [ref_renderer.render(jax.random.key(10_000 + i), REFERENCE_SPP)[0].astype(np.float64) for i in range(2)]
    ref = 0.5 * (refs[0] + refs[1])
    out["reference_seconds"] = time.perf_counter() - t0
    # the stratified program is compiled here (the runs below reuse it and record 0)
    out["reference_compile_seconds"] = ref_renderer.compile_seconds
    out["reference_error"] = errors(refs[0], refs[1])[0] / 2  # the RMSE of the mean of two
    print(f"{lighting}: reference {out['reference_seconds']:.0f} s, its error ~{out['reference_error']:.2e}", flush=True)
    for sampler in SAMPLERS:
        renderer = PassRenderer(c, dataclasses.replace(options, sampler=sampler))
        rows = []
        for n in COUNTS:
            rmse = []
            for seed in range(SEEDS):
                image, _ = renderer.render(jax.random.key(seed), n)
                rmse.append(errors(image, ref)[0])
                if seed == 0 and sampler == "stratified":
                    images[(lighting, "rays", n)] = image
            seconds = best_of(lambda: renderer.render(jax.random.key(0), n), REPEATS)
            rows.append({"spp": n, "seconds": seconds, "rmse": float(np.mean(rmse)), "rmse_seeds": rmse})
        out["rays"][sampler] = {"compile_seconds": renderer.compile_seconds, "counts": rows}
        print(f"  {sampler}: " + ", ".join(f"{r['spp']} spp {r['rmse']:.2e} in {r['seconds']:.3f} s" for r in rows), flush=True)
    for name, beam in BEAMS.items():
        program = jax.jit(lambda a, cam, k, b=beam: render_beams(a, cam, k, options, b))
        t0 = time.perf_counter()
        result = jax.block_until_ready(program(c.arrays, c.camera, jax.random.key(0)))
        compile_seconds = time.perf_counter() - t0
        seconds = best_of(lambda: jax.block_until_ready(program(c.arrays, c.camera, jax.random.key(0))), REPEATS)
        image = np.asarray(result.image)
        images[(lighting, name)] = image
        rmse = errors(image, ref)[0]
        out["beams"][name] = {"options": str(beam), "compile_seconds": compile_seconds, "seconds": seconds, "rmse": rmse,
                              "unresolved_area": float(np.asarray(result.unresolved).sum()),
                              "edge_pixels": int(np.sum(np.asarray(result.layers_used) >= 2))}
        # supersampling in the same time: interpolate log RMSE against log time over the measured counts
        for sampler in SAMPLERS:
            rows = out["rays"][sampler]["counts"]
            t = np.log([r["seconds"] for r in rows])
            e = np.log([r["rmse"] for r in rows])
            out["beams"][name][f"{sampler}_rmse_at_equal_time"] = float(np.exp(np.interp(np.log(seconds), t, e)))
        print(f"  {name}: {rmse:.2e} in {seconds:.3f} s (compile {compile_seconds:.1f} s); stratified at equal time "
              f"{out['beams'][name]['stratified_rmse_at_equal_time']:.2e}", flush=True)
    images[(lighting, "reference")] = ref
    record["lightings"][lighting] = out


def fill(record, args):
    record.update(scene="scenes/beams.toml", reference_spp=REFERENCE_SPP, seeds=SEEDS, lightings={})
    images = {}
    for lighting in LIGHTINGS:
        run_lighting(lighting, record, images)
    _image_panel(record, images)


def _image_panel(record, images):
    """Crops of the full and flat lightings: reference, beam, supersampling at the beam's time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrt.io.image import tonemap_srgb

    fig, axes = plt.subplots(2, 3, figsize=(10, 5.2))
    for row, lighting in enumerate(("flat", "full")):
        out = record["lightings"][lighting]
        t_beam = out["beams"]["beam"]["seconds"]
        rows = out["rays"]["stratified"]["counts"]
        n = min(rows, key=lambda r: abs(np.log(r["seconds"] / t_beam)))["spp"]
        panels = [("reference", images[(lighting, "reference")]),
                  (f"beam ({t_beam:.2f} s)", images[(lighting, "beam")]),
                  (f"{n} spp stratified ({next(r['seconds'] for r in rows if r['spp'] == n):.2f} s)",
                   images[(lighting, "rays", n)])]
        for ax, (title, image) in zip(axes[row], panels):
            ax.imshow(tonemap_srgb(np.asarray(image, np.float32)[20:68, 8:72]), interpolation="nearest")
            ax.set_title(f"{lighting}: {title}", fontsize=9)
            ax.axis("off")
    save_figure(fig, os.path.join(RESULTS, "beams_images.png"))


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(LIGHTINGS), figsize=(13, 4.2))
    for ax, lighting in zip(axes, LIGHTINGS):
        out = record["lightings"][lighting]
        for sampler, marker in zip(SAMPLERS, "os"):
            rows = out["rays"][sampler]["counts"]
            ax.loglog([r["seconds"] for r in rows], [r["rmse"] for r in rows], marker + "-", label=f"rays, {sampler}")
            for r in rows[::2]:
                ax.annotate(str(r["spp"]), (r["seconds"], r["rmse"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        for (name, b), marker in zip(out["beams"].items(), "*D"):
            ax.loglog([b["seconds"]], [b["rmse"]], marker, markersize=11, label=name)
        ax.axhline(out["reference_error"], color="grey", ls=":", label="reference's own error")
        ax.set_title(lighting)
        ax.set_xlabel("render time, s (compile apart)")
        ax.set_ylabel("RMSE")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    save_figure(fig, path)


if __name__ == "__main__":
    study_main("beams", fill, plot)
