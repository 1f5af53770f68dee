"""Multiple importance sampling against light samples alone and BSDF samples alone (Veach 1997's
scene): four glossy plates, sharp to rough, under four sphere lights, small to large, of equal
power. Direct light only (the path integrator at max_depth 1), so the three strategies estimate
the same image.

    python experiments/mis.py [--spp 16] [--reference-spp 2048] [--size 160x100] [--keys 3]

For each strategy (`RenderOptions.direct_sampling`: light, bsdf, mis): the RMSE against a
reference (mis at --reference-spp, another key) over the whole image, the squared error averaged
over --keys renders (the strategies' means agree: tests/test_path.py; what differs is the
variance), the render time (compile apart), and the first render's image and mean ratio.
Writes experiments/results/mis.json and mis.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import RESULTS, machine_record, panels, save_figure, write_results

EXPONENTS = (8.0, 40.0, 200.0, 2000.0)  # rough to sharp plates (bottom to top in the image)
RADII = (0.03, 0.1, 0.3, 0.9)  # small to large lights (left to right)
STRATEGIES = ("light", "bsdf", "mis")


CAMERA, LOOK_AT = np.array([0.0, 2.0, 4.0]), np.array([0.0, 0.4, 0.0])
LIGHT_ROW = (2.6, -3.0)  # the lights' height and depth (above the frame)


def veach_scene(width: int, height: int):
    """Plates, each turned so that its mirror direction takes the camera's rays to the row of
    lights (the normal halves the angle between the directions to camera and lights)."""
    import jaxrt

    materials, shapes = {}, []
    for i, e in enumerate(EXPONENTS):
        materials[f"plate{i}"] = jaxrt.Material(diffuse=0.0, specular=0.9, exponent=e)
        centre = np.array([0.0, 0.3 * i, 1.0 - 0.75 * i])
        to_camera, to_light = CAMERA - centre, np.array([0.0, *LIGHT_ROW]) - centre
        normal = to_camera / np.linalg.norm(to_camera) + to_light / np.linalg.norm(to_light)
        normal /= np.linalg.norm(normal)
        along = np.cross(normal, [1.0, 0.0, 0.0]) * 0.8  # the plate's depth, perpendicular to its normal and x
        along *= -1.0 if along[2] > 0 else 1.0
        corner = centre - np.array([2.2, 0.0, 0.0]) - along / 2
        edge_u, edge_v = np.array([4.4, 0.0, 0.0]), along
        if np.dot(np.cross(edge_u, edge_v), normal) < 0:  # quads face along edge_u x edge_v
            corner, edge_v = corner + edge_v, -edge_v
        shapes.append(jaxrt.Quad(corner=tuple(corner), edge_u=tuple(edge_u), edge_v=tuple(edge_v), material=f"plate{i}"))
    lights = tuple(jaxrt.SphereLight(center=(-1.5 + 1.0 * k, *LIGHT_ROW), radius=r, radiance=(0.05 / (r * r),) * 3)
                   for k, r in enumerate(RADII))
    camera = jaxrt.Camera(position=tuple(CAMERA), look_at=tuple(LOOK_AT), fov=45.0, width=width, height=height)
    return jaxrt.Scene(camera=camera, materials=materials, shapes=tuple(shapes), lights=lights)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--reference-spp", type=int, default=2048)
    p.add_argument("--size", default="160x100")
    p.add_argument("--keys", type=int, default=3, help="renders per strategy (their squared errors are averaged)")
    args = p.parse_args(argv)
    import jax

    import jaxrt

    width, height = map(int, args.size.split("x"))
    compiled = jaxrt.compile_scene(veach_scene(width, height))
    base = jaxrt.RenderOptions(integrator="path", max_depth=1, sampler="independent", spp=args.spp)
    run = lambda opts, key: jaxrt.render_tiles(compiled.arrays, compiled.camera, jax.random.key(key), opts)
    reference = np.asarray(run(dataclasses.replace(base, direct_sampling="mis", spp=args.reference_spp), 1000).image,
                           np.float64)
    results, images = {}, {}
    for strategy in STRATEGIES:
        opts = dataclasses.replace(base, direct_sampling=strategy)
        squared, seconds, compile_seconds = [], [], None
        for k in range(args.keys):
            r = run(opts, k)
            compile_seconds = r.compile_seconds if compile_seconds is None else compile_seconds
            seconds.append(r.render_seconds)
            image = np.asarray(r.image, np.float64)
            squared.append((image - reference) ** 2)
            images.setdefault(strategy, image)
        mse = np.mean(squared, axis=0)
        results[strategy] = {"rmse": float(np.sqrt(mse.mean())),
                             "first_render_mean_ratio": float(images[strategy].mean() / reference.mean()),
                             "render_seconds": float(np.median(seconds)), "compile_seconds": compile_seconds}
        print(strategy, results[strategy])
    best = min(results[s]["rmse"] for s in ("light", "bsdf"))
    record = {**machine_record(), "spp": args.spp, "reference_spp": args.reference_spp, "size": [width, height],
              "keys": args.keys, "exponents": EXPONENTS, "radii": RADII, "strategies": results,
              "mis_rmse_over_best_single": results["mis"]["rmse"] / best}
    print("written", write_results("mis", record))
    fig, axes = panels(4, 4.2, 3.2)
    for ax, (name, image) in zip(axes, [*images.items(), ("reference", reference)]):
        ax.imshow(np.clip(image, 0, 1) ** (1 / 2.2), interpolation="nearest")
        label = f"{name}, {args.spp} spp" if name != "reference" else f"mis, {args.reference_spp} spp"
        ax.set_title(label + (f"\nRMSE {results[name]['rmse']:.4f}" if name in results else ""))
        ax.axis("off")
    save_figure(fig, os.path.join(RESULTS, "mis.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
