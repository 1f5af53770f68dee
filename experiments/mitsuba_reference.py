"""An independent reference: render a jaxrt scene with Mitsuba 3 (pip `mitsuba`, the `direct`
integrator, box filter) and store the image with the variance of each pixel's mean.

    python experiments/mitsuba_reference.py [SCENE.toml | SCENE.xml] [--spp 1024] [--runs 8] [--width 64 --height 64] [-o OUT.exr]

A Mitsuba XML scene (scenes/mitsuba/) is read by Mitsuba itself, with its `<default>`s width,
height and spp set from the flags; a TOML scene is exported as follows.

The scene's flattened world-space triangles are exported per material as OBJ meshes (diffuse BSDFs,
two-sided like jaxrt's); area lights become area emitters on their triangles, point lights Mitsuba
point emitters. Only what both renderers model is allowed: diffuse materials, area/point lights,
the pinhole camera and direct lighting (jaxrt max_depth = 1). The variance comes from `runs`
independent seeds. Output: experiments/results/<scene>_mitsuba.exr (R, G, B, variance.R/G/B) and
a JSON record (command, versions, CPU, time) beside it. The committed reference the tests use
(scenes/reference/cornell_area_light_mitsuba.exr, 32768 spp) is replaced only when `-o` names it,
so a quick run never overwrites it with a noisier image.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import machine_record  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def to_mitsuba(scene, width: int, height: int, spp: int, seed: int, folder: str) -> dict:
    import mitsuba as mi

    from jaxrt.scene.description import PointLight, SphereLight
    from jaxrt.scene.flatten import flatten

    flat = flatten(scene)
    if len(flat.shapes["sphere"]) and any(isinstance(l, SphereLight) for l in scene.lights):
        raise SystemExit("sphere lights are not exported")
    if flat.moving or scene.camera.lens_radius > 0:
        raise SystemExit("motion and thin lenses are not exported")
    for m in flat.materials:
        if max(m.specular) > 0 or max(m.mirror) > 0 or max(m.glossy) > 0 or max(m.transmission) > 0:
            raise SystemExit("only diffuse (and emitting) materials are exported")
    c = scene.camera
    out = {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": {
            "type": "perspective", "fov": c.fov, "fov_axis": c.fov_axis,
            "to_world": mi.ScalarTransform4f().look_at(origin=c.position, target=c.look_at, up=c.up),
            "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
        },
    }
    for k, light in enumerate(scene.lights):
        if isinstance(light, PointLight):
            out[f"point{k}"] = {"type": "point", "position": light.position,
                                "intensity": {"type": "rgb", "value": light.intensity}}
    if len(flat.shapes["sphere"]):
        raise SystemExit("spheres are not exported")
    for mat_id, m in enumerate(flat.materials):
        tris = flat.geometry("triangle")[flat.shapes["triangle"].material == mat_id]
        if not len(tris):
            continue
        path = os.path.join(folder, f"m{mat_id}.obj")
        with open(path, "w") as f:
            for v in tris.reshape(-1, 3):
                f.write(f"v {v[0]:.9g} {v[1]:.9g} {v[2]:.9g}\n")
            for i in range(len(tris)):
                f.write(f"f {3 * i + 1} {3 * i + 2} {3 * i + 3}\n")
        shape = {"type": "obj", "filename": path, "face_normals": True,
                 "bsdf": {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": m.diffuse}}}}
        if max(m.emission) > 0:
            shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": m.emission}}
        out[f"shape{mat_id}"] = shape
    return out


def _film_filter(mitsuba_scene) -> str:
    text = str(mitsuba_scene.sensors()[0].film().rfilter())
    return text.split("Filter")[0].lower() or text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", default=os.path.join(REPO, "scenes", "cornell_area_light.toml"))
    p.add_argument("--spp", type=int, default=1024, help="samples per pixel per run")
    p.add_argument("--runs", type=int, default=8, help="independent runs (seeds), for the variance")
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--height", type=int, default=64)
    p.add_argument("-o", "--output", help="EXR to write (default: experiments/results/<scene>_mitsuba.exr; the "
                   "tests' reference in scenes/reference/ only when named here)")
    args = p.parse_args(argv)

    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    import jaxrt

    xml = args.scene.lower().endswith(".xml")
    scene = None if xml else jaxrt.load_scene(args.scene)
    images = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        for seed in range(args.runs):
            if xml:  # Mitsuba reads the file itself: its <default>s width, height and spp are set here
                ms = mi.load_file(args.scene, width=str(args.width), height=str(args.height), spp=str(args.spp))
            else:
                ms = mi.load_dict(to_mitsuba(scene, args.width, args.height, args.spp, seed, folder))
            images.append(np.asarray(mi.render(ms, spp=args.spp, seed=seed), np.float64)[..., :3])
    seconds = time.perf_counter() - t0
    stack = np.stack(images)
    mean = stack.mean(axis=0)
    variance = stack.var(axis=0, ddof=1) / args.runs  # of the mean over runs
    name = os.path.splitext(os.path.basename(args.scene))[0]
    out = args.output or os.path.join(REPO, "experiments", "results", f"{name}_mitsuba.exr")
    record = {**machine_record(), "mitsuba": mi.__version__, "scene": os.path.relpath(args.scene, REPO),
              "spp_total": args.spp * args.runs, "runs": args.runs, "width": args.width, "height": args.height,
              "seconds": seconds}
    jaxrt.write_exr(out, mean.astype(np.float32), extra_channels={f"variance.{ch}": variance[..., i] for i, ch in enumerate("RGB")},
                    attributes={"mitsuba_version": mi.__version__, "spp": args.spp * args.runs, "integrator": "direct",
                                "filter": _film_filter(ms)})
    import json

    with open(os.path.splitext(out)[0] + ".json", "w") as f:
        json.dump(record, f, indent=2)
    print(f"{out}: {args.width}x{args.height}, {args.spp * args.runs} spp in {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
