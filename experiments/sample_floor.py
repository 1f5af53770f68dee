"""What a Cornell box sample costs without its triangles: jaxrt and Mitsuba 3 on the box under its
area light and on the same scene with only its floor (4 triangles, the floor and the light's own
quad, instead of 36; the same camera,
light, materials and integrator), side by side in one run, three rounds in turn.

The difference between the two scenes is what the box's triangle tests cost a sample (the camera
ray's closest hit and the shadow ray's any hit); what is left on the floor alone is the rest of a
sample: the camera and the sampler, the surface, the light sample, the shadow ray's setup and the
accumulation.

    python experiments/sample_floor.py [--spp 64] [--rounds 3]
    python experiments/sample_floor.py --replot

Writes experiments/results/sample_floor.json and sample_floor.png. Needs `mitsuba` (bench extras)
and, for its llvm_ad_rgb variant, the Debian package libllvm19.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import panels, save_figure, study_main  # noqa: E402
from vs_mitsuba import make_scenes, mitsuba_render  # noqa: E402

NAME = "sample_floor"


def fill(record, args) -> None:
    from jaxrt.devices import configure_host

    configure_host(os.cpu_count() or 1)  # as the CLI and vs_mitsuba.py: one host device per core
    import jax
    import mitsuba as mi
    import numpy as np

    import jaxrt

    mi.set_variant(args.variant)
    box = make_scenes(["cornell"])["cornell"]
    scenes = {"box": box, "floor only": dataclasses.replace(box, shapes=box.shapes[:1])}  # the first shape is the floor
    record.update(mitsuba=mi.__version__, mitsuba_variant=args.variant, spp=args.spp, rounds=args.rounds,
                  jaxrt_sampler="stratified", mitsuba_sampler="multijitter", light_samples=1, scenes={})
    compiled = {name: jaxrt.compile_scene(scene) for name, scene in scenes.items()}
    options = {name: dataclasses.replace(jaxrt.options_from_settings(scene.render)[0], spp=args.spp,
                                         sampler="stratified", light_samples=1) for name, scene in scenes.items()}
    for name, scene in scenes.items():
        c = compiled[name]
        record["scenes"][name] = {"primitives": int(c.arrays.accel.n_primitives), "jaxrt_structure": c.accel_name,
                                  "jaxrt_ns": [], "mitsuba_ns": []}
    samples = box.camera.width * box.camera.height * args.spp
    with tempfile.TemporaryDirectory() as folder:
        for r in range(args.rounds):
            for name, scene in scenes.items():
                entry, c = record["scenes"][name], compiled[name]
                for _ in range(2):  # the first call compiles; the second is timed
                    result = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(r), options[name], devices="all")
                entry["jaxrt_ns"].append(1e9 * result.render_seconds / samples)
                for _ in range(2):  # the first render of a configuration compiles its kernels
                    image, seconds = mitsuba_render(mi, scene, args.spp, r, "multijitter", folder, emitter_samples=1)
                entry["mitsuba_ns"].append(1e9 * seconds / samples)
                entry["jaxrt_mean"], entry["mitsuba_mean"] = float(np.mean(result.image)), float(np.mean(image))
                print(f"round {r} {name:10s} jaxrt {entry['jaxrt_ns'][-1]:7.1f} ns/sample  "
                      f"mitsuba {entry['mitsuba_ns'][-1]:7.1f}  (image means {entry['jaxrt_mean']:.5f} / "
                      f"{entry['mitsuba_mean']:.5f})", flush=True)
    box_e, floor_e = record["scenes"]["box"], record["scenes"]["floor only"]
    record["summary"] = {
        renderer: {"box": min(box_e[f"{renderer}_ns"]), "floor only": min(floor_e[f"{renderer}_ns"]),
                   "triangle tests": min(box_e[f"{renderer}_ns"]) - min(floor_e[f"{renderer}_ns"])}
        for renderer in ("jaxrt", "mitsuba")}
    print(record["summary"])


def plot(record, path) -> None:
    import numpy as np

    fig, (ax,) = panels(1, 6, 4)
    names = list(record["scenes"])
    x = np.arange(len(names))
    for k, (renderer, color) in enumerate((("jaxrt", "tab:blue"), ("mitsuba", "tab:orange"))):
        ns = [record["scenes"][n][f"{renderer}_ns"] for n in names]
        best = [min(v) for v in ns]
        ax.bar(x + (k - 0.5) * 0.38, best, 0.38, color=color,
               label=f"{renderer} ({record['jaxrt_sampler'] if renderer == 'jaxrt' else record['mitsuba_sampler']})",
               yerr=[[0] * len(ns), [max(v) - min(v) for v in ns]], capsize=3)
    ax.set_xticks(x, [f"{n}" for n in names])
    ax.set_ylabel("ns per sample (best of rounds; bar: range)")
    ax.set_title(f"Cornell box, 256x256, {record['spp']} spp, 1 light sample")
    ax.legend()
    save_figure(fig, path)


def arguments(ap) -> None:
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variant", default="llvm_ad_rgb")


if __name__ == "__main__":
    study_main(NAME, fill, plot, arguments)
