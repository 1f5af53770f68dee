"""Command line: ``jaxrt render [SCENE] -o OUT.exr --spp N --seed S --width W --height H``.

Errors in the input are printed as one line naming the file and key, with exit status 2 and no
output written. Ctrl-C during a render writes the finished batches as an EXR marked partial
(header attribute ``jaxrt_partial = 1``) and exits with status 130.
"""

from __future__ import annotations

import argparse
import os
import sys

EXIT_INPUT_ERROR = 2
EXIT_INTERRUPTED = 130


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxrt", description="A functional ray tracer in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene file (or the built-in default scene) to EXR + PNG")
    r.add_argument("scene", nargs="?", help="scene file (.toml); omitted: the built-in default scene")
    r.add_argument("--manifest", help="re-render exactly what this manifest (written beside every output) records")
    r.add_argument("-o", "--output", default="render.exr", help="output EXR path (default: render.exr); "
                   "a PNG preview is written beside it")
    r.add_argument("--spp", type=int, help="samples per pixel (default: the scene's [render] spp)")
    r.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0); one seed gives one image bit for bit")
    r.add_argument("--width", type=int, help="image width in pixels (default: the scene's camera)")
    r.add_argument("--height", type=int, help="image height in pixels (default: the scene's camera)")
    r.add_argument("--max-depth", type=int, help="surface interactions per path (1 = direct light only)")
    r.add_argument("--min-throughput", type=float, help="adaptive depth control: stop paths below this throughput")
    r.add_argument("--accel", choices=("bvh", "bvh_stack", "grid", "brute"),
                   help="acceleration structure (default: the scene's, else bvh)")
    r.add_argument("--bvh-split", choices=("sah", "midpoint", "median", "hierarchy"),
                   help="BVH build (default: the scene's, else sah); hierarchy follows the scene's groups")
    r.add_argument("--bvh-leaf-size", type=int, help="most primitives per BVH leaf, 1..7 (default 2)")
    r.add_argument("--grid-density", type=float, help="uniform grid: cells per primitive (default 2)")
    r.add_argument("--tile-size", type=int, help="tile edge in pixels (default 32)")
    r.add_argument("--sampler", choices=("independent", "stratified", "sobol"), help="sample generator (default sobol)")
    r.add_argument("--filter", choices=("box", "tent", "gaussian"), help="pixel reconstruction filter (default box)")
    r.add_argument("--light-samples", type=int, help="shadow rays per area light per shading point (default 1)")
    r.add_argument("--glossy-samples", type=int, help="glossy rays per glossy hit (default 1)")
    r.add_argument("--adaptive-error", type=float, help="adaptive sampling: target relative error of a pixel "
                   "(0 = off, the default); pixels get --spp samples first, then more up to --max-spp")
    r.add_argument("--max-spp", type=int, help="adaptive sampling: most samples per pixel (default 64)")
    r.add_argument("--aperture", type=float, help="thin lens radius in world units (0 = pinhole)")
    r.add_argument("--focus-distance", type=float, help="distance of the plane in focus along the view direction")
    r.add_argument("--exposure", type=float, default=0.0, help="PNG preview exposure in stops (default 0)")
    r.add_argument("--no-png", action="store_true", help="write only the EXR")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _positive(name, value):
    from jaxrt.errors import JaxrtError

    if value is not None and value < 1:
        raise JaxrtError(f"--{name}: expected an integer >= 1, got {value}")


def _render(args) -> int:
    import jax
    import numpy as np

    import jaxrt
    from jaxrt.errors import JaxrtError

    for name in ("width", "height"):
        _positive(name, getattr(args, name))
    out = args.output
    if not out.lower().endswith(".exr"):
        raise JaxrtError(f"-o/--output: expected a path ending in .exr, got {out!r}")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise JaxrtError(f"-o/--output: the folder {folder} does not exist")
    png = None if args.no_png else os.path.splitext(out)[0] + ".png"

    if args.manifest:
        from jaxrt.manifest import read_manifest, scene_from_manifest, version_mismatch

        if args.scene:
            raise JaxrtError("--manifest: give either a scene file or a manifest, not both")
        record = read_manifest(args.manifest)
        scene = scene_from_manifest(args.manifest, record)
        args.scene, args.seed, args.width, args.height = record["scene"], record["seed"], record["width"], record["height"]
        mismatch = version_mismatch(record)
        if mismatch:
            print(f"jaxrt: warning: {args.manifest}: versions differ ({mismatch}); the image may differ in the last bits",
                  file=sys.stderr)
    else:
        scene = jaxrt.load_scene(args.scene) if args.scene else jaxrt.default_scene()
    # command-line settings are validated like the scene file's tables, and named "command line"
    overrides = {k: getattr(args, k) for k in ("spp", "max_depth", "min_throughput", "tile_size", "accel", "bvh_split",
                                                "bvh_leaf_size", "grid_density", "sampler", "filter", "light_samples",
                                                "glossy_samples", "adaptive_error", "max_spp") if getattr(args, k) is not None}
    if overrides:
        scene = scene.replace(render=jaxrt.RenderSettings.from_dict(
            {**{k: getattr(scene.render, k) for k in scene.render._SPEC}, **overrides}, "command line"))
    lens = {k: getattr(args, k) for k in ("aperture", "focus_distance") if getattr(args, k) is not None}
    if lens:
        cam_fields = {k: getattr(scene.camera, k) for k in scene.camera._SPEC}
        if "aperture" in lens:
            cam_fields.update(f_number=None, focal_length=None)
        scene = scene.replace(camera=jaxrt.Camera.from_dict({k: v for k, v in {**cam_fields, **lens}.items() if v is not None},
                                                            "command line"))
    compiled = jaxrt.compile_scene(scene, width=args.width, height=args.height)
    options, adaptive = jaxrt.options_from_settings(scene.render)
    cam = compiled.camera
    key = jax.random.key(args.seed)
    result = jaxrt.render_tiles(compiled.arrays, cam, key, options, adaptive=adaptive, progress=not args.no_progress)
    attributes = {
        "jaxrt_version": jaxrt.__version__, "jaxrt_scene": args.scene or "<default>", "jaxrt_seed": args.seed,
        "jaxrt_spp": options.spp, "jaxrt_sampler": options.sampler, "jaxrt_partial": int(not result.complete),
        "jaxrt_tiles_done": f"{result.tiles_done}/{result.tiles_total}", "jaxrt_adaptive_rounds": result.rounds,
    }
    jaxrt.write_exr(out, result.image, extra_channels=result.exr_channels(), attributes=attributes)
    if png:
        jaxrt.write_png(png, result.image, args.exposure)
    from jaxrt.manifest import make_manifest, write_manifest

    manifest_path = os.path.splitext(out)[0] + ".json"
    write_manifest(manifest_path, make_manifest(
        scene, args.scene, seed=args.seed, width=cam.width, height=cam.height,
        outputs={"exr": os.path.abspath(out), "png": png and os.path.abspath(png)},
        times={"build_seconds": compiled.build_seconds, "compile_seconds": result.compile_seconds,
               "render_seconds": result.render_seconds},
        extra={"accel": compiled.arrays.accel.__class__.__name__, "complete": result.complete,
               "batches_done": f"{result.tiles_done}/{result.tiles_total}", "samples": int(result.sample_count.sum())}))
    samples = int(result.sample_count.sum())
    rate = samples / max(result.render_seconds, 1e-9) / 1e6
    written = out + (f", {png}" if png else "") + f" and {manifest_path}"
    if result.interrupted:
        print(f"jaxrt: interrupted after {result.tiles_done}/{result.tiles_total} batches; "
              f"wrote the finished batches to {written} (marked partial)", file=sys.stderr)
        return EXIT_INTERRUPTED
    finite = bool(np.isfinite(result.image).all())
    spp = f"{options.spp} spp" if adaptive is None else f"adaptive {samples / result.done.size:.1f} spp mean"
    print(f"{cam.width}x{cam.height}, {spp}, accel {compiled.arrays.accel.__class__.__name__}: "
          f"build {compiled.build_seconds:.2f} s, compile {result.compile_seconds:.2f} s, "
          f"render {result.render_seconds:.2f} s ({rate:.2f} Msamples/s) -> {written}"
          + ("" if finite else "  WARNING: the image has non-finite pixels"))
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from jaxrt.errors import JaxrtError

    try:
        if args.command == "render":
            return _render(args)
    except JaxrtError as e:
        print(f"jaxrt: error: {e}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        print("jaxrt: interrupted before rendering began; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
