"""Command line: ``jaxrt render [SCENE] -o OUT.exr --spp N --seed S --width W --height H``.

Errors in the input are printed as one line naming the file and key, with exit status 2 and no
output written. Ctrl-C (SIGINT) or SIGTERM during a render writes the finished batches as an EXR
marked partial (header attribute ``jaxrt_partial = 1``) with its PNG and manifest, and exits with
status 130 or 143; before the first batch it writes nothing and exits at once (`jaxrt.signals`).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from jaxrt.compile_cache import describe_counts
from jaxrt.options import ACCEL_NAMES  # noqa: F401 (the structures' names, tested equal to jaxrt.accel.ACCEL_BUILDERS)

EXIT_INPUT_ERROR = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxrt", description="A functional ray tracer in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene file (or the built-in default scene) to EXR + PNG")
    r.add_argument("scene", nargs="?", help="scene file (.toml, or Mitsuba 3 .xml); omitted: the built-in default scene")
    r.add_argument("--manifest", help="re-render exactly what this manifest (written beside every output) records")
    r.add_argument("-o", "--output", default="render.exr", help="output EXR path (default: render.exr); "
                   "a PNG preview is written beside it")
    _add_scene_options(r)
    _add_group_options(r)
    _add_host_options(r)
    r.add_argument("--exposure", type=float, default=0.0, help="PNG preview exposure in stops (default 0)")
    r.add_argument("--no-png", action="store_true", help="write only the EXR")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--beams", action="store_true", help="primary visibility by beam tracing: one beam per pixel "
                   "with analytic coverage of spheres and planar primitives (pinhole, static scene, box filter; "
                   "--spp does not apply); the EXR gains a beam_unresolved channel")
    r.add_argument("--aov", action="append", default=[], choices=("depth", "normal", "albedo", "prim_id"),  # = jaxrt.AOV_NAMES (tested)
                   help="an auxiliary image of the camera rays' first hits, as EXR channels beside the radiance "
                   "(repeatable): depth, normal (shading, world space), albedo (diffuse, textured), prim_id")
    r.add_argument("--beam-option", action="append", default=[], metavar="NAME=VALUE",
                   help="with --beams: layers, pieces, vertices, sphere_vertices, batch or edge_batch (see README)")
    w = sub.add_parser("sweep", help="render variants of a scene from one compiled program: one EXR per variant "
                       "and a contact sheet")
    w.add_argument("scene", nargs="?", help="scene file (.toml, or Mitsuba 3 .xml); omitted: the built-in default scene")
    w.add_argument("--param", action="append", required=True, metavar="PATH=START:STOP:COUNT",
                   help="a parameter and its values, e.g. camera.focus_distance=2:6:16 or "
                   "lights[0].position=0,4,2:4,4,2:5 (vectors as x,y,z), or PATH=v1,v2,... for a scalar list; "
                   "repeat to zip several (equal counts) or see --grid")
    w.add_argument("--grid", action="store_true", help="cross the parameters instead of zipping them")
    w.add_argument("-o", "--output", required=True, help="output folder (created if missing)")
    w.add_argument("--chunk", type=int, default=4, help="variants per device per call (default 4): device memory "
                   "grows with it, not with the sweep")
    _add_scene_options(w)
    _add_group_options(w)
    _add_host_options(w)
    w.add_argument("--exposure", type=float, default=0.0, help="contact sheet exposure in stops (default 0)")
    w.add_argument("--no-progress", action="store_true", help="no progress bar")
    f = sub.add_parser("fit", help="recover camera focus parameters from a target image (Levenberg-Marquardt, "
                       "forward-mode derivatives)")
    f.add_argument("scene", help="scene file (.toml or Mitsuba 3 .xml) the target shows")
    f.add_argument("target", help="target image: EXR (linear) or PNG (sRGB); the fit renders at its size")
    f.add_argument("--params", default="camera.focus_distance,camera.aperture",
                   help="comma-separated parameters to fit (default: focus distance and aperture; camera.fov too)")
    f.add_argument("--init", action="append", default=[], metavar="PATH=VALUE",
                   help="starting value (default: the scene's); repeat per parameter")
    f.add_argument("--bounds", action="append", default=[], metavar="PATH=LO:HI",
                   help="range of the multi-start grid (default: init / 3 .. init * 3)")
    f.add_argument("--multistart", type=int, default=5, help="starts per parameter, rendered as one sweep (default 5)")
    f.add_argument("--max-steps", type=int, default=40, help="most Levenberg-Marquardt steps (default 40)")
    f.add_argument("--pool", type=int, default=1, help="compare means of POOL x POOL pixel blocks (default 1)")
    f.add_argument("--objective", choices=("cross", "squared"), default="cross",
                   help="cross (default): independent renders' residuals multiplied, unbiased by the fit's own "
                   "noise; squared: one render's squared residual, exact only for a target of the fit's own seed")
    f.add_argument("--mask", metavar="IMAGE", help="compare only the pixels where this image (EXR, PNG or JPEG at "
                   "the target's size) is above 0.5 in any channel")
    f.add_argument("--fit-exposure", action="store_true", help="fit a scale factor of the render too (a photograph "
                   "or another renderer's image is rarely at the same exposure)")
    f.add_argument("-o", "--output", default="fit.exr", help="the render at the fitted values (EXR; a JSON "
                   "of the result goes beside it)")
    _add_scene_options(f)
    _add_host_options(f)
    b = sub.add_parser("bench", help="run the studies of experiments/ (a source checkout's): results/NAME.json "
                       "and NAME.png each")
    b.add_argument("studies", nargs="*", metavar="STUDY", help=f"studies to run (default: all): {', '.join(BENCH_STUDIES)}")
    b.add_argument("--replot", action="store_true", help="redraw the charts from the saved results")
    b.add_argument("--list", action="store_true", help="list the studies and what each measures")
    return p


# experiments/NAME.py -> what it measures (about how long it takes on a 2-core machine)
BENCH_STUDIES = {
    "traversal": "traversal formulations against Embree, and build/per-ray scaling 1k..1M triangles (~15 min)",
    "structures": "every structure and bounding volume against Embree on real meshes (~10 min)",
    "parameters": "cost per ray against each structure's parameters; the cost model b*B + i*I (~5 min)",
    "choice": "the teapot in a stadium, evenly spread and clumped primitives, small scenes; accel='auto' against the best (~13 min)",
    "accuracy": "RMSE against time for every sampler and structure, 8 seeds, 3 scenes; equal-time images (~36 min)",
    "fewer_rays": "adaptive depth control, any-hit shadow rays and adaptive sampling at equal time (~6 min)",
    "distributed": "convergence of the samplers, adaptive sampling, what each feature costs to compile (~5 min)",
    "variance": "each sampler's per-pixel variance estimate against the spread across 256 keys; replicates' cost (~3 min)",
    "stability": "acne and leaks across scales, large coordinates, watertightness over 1e6 rays (~5 min)",
    "sweeps": "vmap sweeps against loops of renders, and their memory (~5 min)",
    "fit": "focus and aperture against targets of other keys: bias against spp, interval coverage, speed (~10 min)",
    "profile": "where a sample's time goes in render: camera, hits, surface, direct light, ray tree, host loop (~4 min)",
    "schedules": "the wavefront against the per-sample schedule on every example scene, images compared (~10 min)",
    "instancing": "herds of 10-900 placements of a mesh, flattened against shared: build memory and time, render (~5 min)",
    "beams": "beam tracing with analytic coverage against supersampling at equal time, three lightings (~10 min)",
    "vs_mitsuba": "jaxrt and Mitsuba 3 side by side: RMSE against time, time to equal RMSE (~9 min; needs mitsuba)",
    "sample_floor": "jaxrt and Mitsuba 3 on the Cornell box and on its floor alone: what a sample costs beside its triangle tests (~2 min; needs mitsuba)",
}


def _flag(key: str) -> str:
    return "--" + {"accel_params": "accel-param"}.get(key, key.replace("_", "-"))


def _add_group_options(p) -> None:
    """Several processes, on one machine or many (`jaxrt.processes`); each flag also reads an environment variable."""
    p.add_argument("--coordinator", metavar="HOST:PORT", help="render in a group of processes: the address process 0 "
                   "listens on (or JAXRT_COORDINATOR); every process takes a share of the calls, process 0 writes")
    p.add_argument("--num-processes", type=int, help="processes in the group (or JAXRT_NUM_PROCESSES, SLURM_NTASKS)")
    p.add_argument("--process-id", type=int, help="this process's index in [0, N) (or JAXRT_PROCESS_ID, SLURM_PROCID)")
    p.add_argument("--join-timeout", type=int, default=60, metavar="SECONDS",
                   help="how long to wait for the whole group to join (default 60)")


def _group(args):
    """The process group the command line or environment names (None: this process runs alone)."""
    from jaxrt.processes import group_from

    if not hasattr(args, "coordinator"):
        return None
    return group_from(args.coordinator, args.num_processes, args.process_id)


def _load_scene(args):
    """The scene file (TOML or Mitsuba XML, with --define's parameters), or the default scene."""
    import re

    import jaxrt
    from jaxrt.errors import JaxrtError

    args.defines = {}
    for item in args.define:
        name, eq, value = item.partition("=")
        if not eq or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise JaxrtError(f"--define: expected NAME=VALUE (NAME a letter or _ then letters, digits, _), got {item!r}")
        args.defines[name] = value
    if not args.scene:
        if args.defines:
            raise JaxrtError("--define: sets parameters of a Mitsuba XML scene; no scene file is given")
        return jaxrt.default_scene()
    return jaxrt.load_scene(args.scene, args.defines)


def _add_scene_options(p) -> None:
    """Settings shared by render and sweep: they override the scene file's tables. The [render]
    ones are made from their definitions (`jaxrt.options.RENDER_TABLE`): same names, defaults, limits."""
    from jaxrt.options import RENDER_TABLE, table_setting

    p.add_argument("--seed", type=int, help="PRNG seed in [0, 2**32) (default 0); one seed gives one image bit for bit")
    p.add_argument("--width", type=int, help="image width in pixels (default: the scene's camera)")
    p.add_argument("--height", type=int, help="image height in pixels (default: the scene's camera)")
    for key in RENDER_TABLE:
        s = table_setting(key)
        if s["kind"] is dict:  # accel_params: NAME=VALUE, repeatable
            p.add_argument(_flag(key), action="append", default=[], metavar="NAME=VALUE",
                           help=f"{s['help']}; NAME=VALUE, repeatable (see README, Acceleration structures)")
            continue
        limits = [f">= {s['minimum']}" if s["minimum"] is not None else "", f"<= {s['maximum']}" if s["maximum"] is not None else ""]
        limits = ", ".join(x for x in limits if x)
        default = s["default"]
        p.add_argument(_flag(key), type=s["kind"], choices=s["choices"],
                       help=f"{s['help']} (default: the scene's [render] {key}, else {default}" + (f"; {limits})" if limits else ")"))
    p.add_argument("--define", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter of a Mitsuba XML scene (its $NAME, over the file's <default>); repeatable")
    p.add_argument("--aperture", type=float, help="thin lens radius in world units (0 = pinhole)")
    p.add_argument("--focus-distance", type=float, help="distance of the plane in focus along the view direction")


def _add_host_options(p) -> None:
    p.add_argument("--devices", type=int, help="host devices to split the work over (default: one per CPU core); "
                   "the image is the same bits on any count")
    p.add_argument("--fma", action="store_true", help="allow FMA contraction (about 2%% faster; a sweep then "
                   "matches single renders only to an ULP or so, see jaxrt.devices)")
    p.add_argument("--compile-cache", metavar="DIR", help="keep compiled programs in DIR so that the next run of "
                   "the same scene and options compiles nothing (default: $JAXRT_COMPILE_CACHE, else "
                   "~/.cache/jaxrt/xla)")
    p.add_argument("--no-compile-cache", action="store_true", help="compile every program afresh, store nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no stage lines (what is being built "
                   "and compiled); errors, warnings and the summary line are still printed")


def _positive(name, value):
    from jaxrt.errors import JaxrtError

    if value is not None and value < 1:
        raise JaxrtError(f"--{name}: expected an integer >= 1, got {value}")


def _built(compiled) -> dict:
    """The structure that was built and its parameters (what accel "auto" chose)."""
    return {"name": compiled.accel_name, "params": compiled.accel_params}


def _accel_param_args(items) -> dict:
    """`NAME=VALUE` strings to a dict; values are read as TOML would (true/false, numbers, else text)."""
    from jaxrt.errors import JaxrtError

    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise JaxrtError(f"--accel-param: expected NAME=VALUE, got {item!r}")
        value = {"true": True, "false": False}.get(text.lower(), text)
        for parse in (int, float):
            if isinstance(value, str):
                try:
                    value = parse(text)
                except ValueError:
                    pass
        out[name] = value
    return out


def _with_overrides(scene, args):
    """Command-line settings, validated like the scene file's tables and named "command line"."""
    import jaxrt

    from jaxrt.errors import JaxrtError
    from jaxrt.options import RENDER_TABLE, implied_accel

    overrides = {k: getattr(args, k) for k in RENDER_TABLE if k != "accel_params" and getattr(args, k) is not None}
    if args.accel is None and scene.render.accel == "auto":  # e.g. --bvh-split asks for the BVH
        try:
            implied = implied_accel(overrides)
        except ValueError as e:
            raise JaxrtError(f"command line: {e}") from None
        if implied:
            overrides["accel"] = implied
    if args.accel_param:
        same = args.accel is None or args.accel == scene.render.accel
        overrides["accel_params"] = {**(scene.render.accel_params if same else {}), **_accel_param_args(args.accel_param)}
    elif args.accel is not None and args.accel != scene.render.accel:
        overrides["accel_params"] = {}  # the scene's are for its own structure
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
    return scene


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
    png = None if args.no_png else os.path.splitext(out)[0] + ".png"
    group = _group(args)
    if group is None or group.is_main:  # process 0 writes (the others may run where its paths are not)
        _check_render_outputs(out, png)

    if args.manifest:
        from jaxrt.manifest import read_manifest, scene_from_manifest, version_mismatch

        if args.scene:
            raise JaxrtError("--manifest: give either a scene file or a manifest, not both")
        record = read_manifest(args.manifest)
        scene = scene_from_manifest(args.manifest, record)
        args.scene, args.seed, args.width, args.height = record["scene"], record["seed"], record["width"], record["height"]
        args.defines = record.get("defines", {})
        args.aov = record.get("aovs", [])
        if record.get("primary") == "beams":
            args.beams, args.beam_option = True, [f"{k}={v}" for k, v in record["beam_options"].items()]
        mismatch = version_mismatch(record)
        if mismatch:
            print(f"jaxrt: warning: {args.manifest}: versions differ ({mismatch}); the image may differ in the last bits",
                  file=sys.stderr)
    else:
        scene = _load_scene(args)
    scene = _with_overrides(scene, args)
    from jaxrt.driver import check_host_memory

    check_host_memory(args.width or scene.camera.width, args.height or scene.camera.height,
                      "--width/--height" if args.width or args.height else f"{args.scene or 'the default scene'}: [camera] width, height")
    options, adaptive = jaxrt.options_from_settings(scene.render, _render_where(args))
    compiled = jaxrt.compile_scene(scene, width=args.width, height=args.height)
    cam = compiled.camera
    key = jax.random.key(args.seed)
    if args.aov and args.beams:
        raise JaxrtError("--aov: not with --beams (its pixels are beams, not camera samples)")
    if args.beams:
        if group is not None:
            raise JaxrtError("--beams: beam tracing renders in one process (its host loop is not shared by a "
                             "group); drop --coordinator")
        return _render_beams(args, scene, compiled, options, adaptive, key, out, png)
    if args.beam_option:
        raise JaxrtError("--beam-option: only with --beams")
    result = jaxrt.render_tiles(compiled.arrays, cam, key, options, adaptive=adaptive, progress=not args.no_progress,
                                devices=args.devices or "all")
    if group is not None and not group.is_main:
        return _group_member_done(group, result.interrupted)
    if result.interrupted and result.tiles_done == 0:
        return _interrupted(0, result.tiles_total, None)
    attributes = {
        "jaxrt_version": jaxrt.__version__, "jaxrt_scene": args.scene or "<default>", "jaxrt_seed": args.seed,
        "jaxrt_spp": options.spp, "jaxrt_sampler": options.sampler, "jaxrt_replicate_size": options.replicate_size,
        "jaxrt_partial": int(not result.complete), "jaxrt_tiles_done": f"{result.tiles_done}/{result.tiles_total}",
        "jaxrt_adaptive_rounds": result.rounds,
    }
    channels, aovs = result.exr_channels(), tuple(dict.fromkeys(args.aov))  # (each once, in the order asked)
    if aovs:  # a pass of its own over the same camera samples (jaxrt.aovs)
        from jaxrt.aovs import render_aovs

        channels.update(render_aovs(compiled.arrays, cam, key, options, aovs))
    written = _write_outputs(args, scene, compiled, out, png, result, channels, attributes, {
        "aovs": list(aovs), "accel": scene.render.accel, "accel_built": _built(compiled), "complete": result.complete,
        "batches_done": f"{result.tiles_done}/{result.tiles_total}", "samples": int(result.sample_count.sum()),
        "processes": 1 if group is None else group.count})
    samples = int(result.sample_count.sum())
    rate = samples / max(result.render_seconds, 1e-9) / 1e6
    if result.interrupted:
        return _interrupted(result.tiles_done, result.tiles_total, written)
    finite = bool(np.isfinite(result.image).all())
    spp = f"{options.spp} spp" if adaptive is None else f"adaptive {samples / result.done.size:.1f} spp mean"
    from jaxrt.accel.auto import label

    built = label(compiled.accel_name, compiled.accel_params) + _instances_note(compiled)
    if group is not None:
        spp += f", {group.count} processes"
    print(f"{cam.width}x{cam.height}, {spp}, accel {built}{' (auto)' if scene.render.accel == 'auto' else ''}: "
          f"build {compiled.build_seconds:.2f} s, compile {result.compile_seconds:.2f} s{describe_counts()}, "
          f"render {result.render_seconds:.2f} s ({rate:.2f} Msamples/s) -> {written}"
          + ("" if finite else "  WARNING: the image has non-finite pixels"))
    return 0


def _instances_note(compiled) -> str:
    accel = compiled.arrays.accel
    if not hasattr(accel, "instance_mesh"):
        return ""
    over = "" if accel.rest is not None else " (nothing else)"
    return f" under {accel.instance_mesh.shape[0]} shared instances of {accel.mesh_first.shape[0]} meshes{over}"


def _scene_flags_given(args) -> list[str]:
    """The scene-changing flags given on the command line (those `_with_overrides` applies)."""
    from jaxrt.options import RENDER_TABLE

    keys = ["seed", "width", "height", "aperture", "focus_distance", *RENDER_TABLE]
    return [_flag(k) for k in keys if getattr(args, k, None) not in (None, [])]


def _render_where(args) -> str:
    """Where a scene's render settings come from, for errors about them."""
    return f"{args.scene or 'the default scene'}: render (with the command line's settings)"


def _check_render_outputs(out: str, png: str | None) -> None:
    """A render's outputs (the EXR, its PNG preview and manifest beside it), each checked writable
    before any work starts (`files.check_output_path`)."""
    from jaxrt.io.files import check_output_path

    paths = {"-o/--output": out, "the PNG preview beside -o (--no-png writes none)": png,
             "the manifest beside -o": os.path.splitext(out)[0] + ".json"}
    for what, path in paths.items():
        if path:
            check_output_path(path, what)


def _write_outputs(args, scene, compiled, out, png, result, channels: dict, attributes: dict, extra: dict) -> str:
    """The EXR (with `channels`), the PNG preview and the manifest of a render, all three or none
    (`files.write_together`); returns what was written, for the summary line."""
    from jaxrt.io.files import write_together
    from jaxrt.io.image import exr_writer, png_writer
    from jaxrt.manifest import make_manifest, manifest_writer

    manifest_path = os.path.splitext(out)[0] + ".json"
    cam = compiled.camera
    manifest = make_manifest(
        scene, args.scene, seed=args.seed, width=cam.width, height=cam.height, defines=args.defines,
        outputs={"exr": os.path.abspath(out), "png": png and os.path.abspath(png)},
        times={"build_seconds": compiled.build_seconds, "compile_seconds": result.compile_seconds,
               "render_seconds": result.render_seconds, **_group_times()}, extra=extra)
    files = [(out, exr_writer(result.image, extra_channels=channels, attributes=attributes, where=out))]
    if png:
        files.append((png, png_writer(result.image, args.exposure)))
    write_together(files + [(manifest_path, manifest_writer(manifest))])
    return out + (f", {png}" if png else "") + f" and {manifest_path}"


def _interrupted(done: int, total: int, written: str | None) -> int:
    from jaxrt import signals

    kept = f"wrote the finished batches to {written} (marked partial)" if written else "nothing written"
    print(f"jaxrt: interrupted after {done}/{total} batches; {kept}", file=sys.stderr)
    return signals.exit_code()


def _render_beams(args, scene, compiled, options, adaptive, key, out, png) -> int:
    import dataclasses

    import numpy as np

    import jaxrt
    from jaxrt.beam import beam_options_from_args, render_beams_host
    from jaxrt.errors import JaxrtError

    if adaptive is not None:
        raise JaxrtError("--beams: adaptive sampling does not apply to one beam per pixel (set adaptive_error to 0)")
    beam = beam_options_from_args(args.beam_option)
    cam = compiled.camera
    result = render_beams_host(compiled.arrays, cam, key, options, beam, progress=not args.no_progress)
    if result.interrupted and result.batches_done == 0:
        return _interrupted(0, result.batches_total, None)
    attributes = {"jaxrt_version": jaxrt.__version__, "jaxrt_scene": args.scene or "<default>", "jaxrt_seed": args.seed,
                  "jaxrt_primary": "beams", "jaxrt_partial": int(not result.complete),
                  "jaxrt_batches_done": f"{result.batches_done}/{result.batches_total}"}
    written = _write_outputs(args, scene, compiled, out, png, result, {"beam_unresolved": result.unresolved},
                             attributes, {"primary": "beams", "beam_options": dataclasses.asdict(beam),
                                          "complete": result.complete,
                                          "batches_done": f"{result.batches_done}/{result.batches_total}",
                                          "unresolved_area": float(result.unresolved.sum())})
    if result.interrupted:
        return _interrupted(result.batches_done, result.batches_total, written)
    finite = bool(np.isfinite(result.image).all())
    unresolved = float(result.unresolved.sum())
    print(f"{cam.width}x{cam.height}, beams: compile {result.compile_seconds:.2f} s{describe_counts()}, render {result.render_seconds:.2f} s, "
          f"unresolved area {unresolved:.3g} px -> {written}" + ("" if finite else "  WARNING: the image has non-finite pixels"))
    return 0


def parse_values(text: str, where: str):
    """``START:STOP:COUNT`` (endpoints included; vectors as ``x,y,z``) or a list ``v1,v2,...`` of scalars."""
    import numpy as np

    from jaxrt.errors import JaxrtError

    try:
        parts = text.split(":")
        if len(parts) == 1:
            return np.array([float(v) for v in parts[0].split(",")])
        if len(parts) == 3:
            start = np.array([float(v) for v in parts[0].split(",")])
            stop = np.array([float(v) for v in parts[1].split(",")])
            count = int(parts[2])
            if start.shape != stop.shape or count < 1:
                raise ValueError
            values = np.linspace(start, stop, count)
            return values[:, 0] if start.shape == (1,) else values
    except ValueError:
        pass
    raise JaxrtError(f"{where}: expected START:STOP:COUNT (START and STOP numbers or x,y,z vectors of one length, "
                     f"COUNT >= 1) or v1,v2,... , got {text!r}")


def contact_sheet(images, labels, exposure: float = 0.0, columns: int | None = None):
    """The variants tonemapped side by side, each with its label underneath (uint8 RGB)."""
    import numpy as np
    from PIL import Image, ImageDraw

    from jaxrt.io.image import tonemap_srgb

    scale = max(1, -(-128 // images.shape[2]))  # small renders are enlarged (nearest) so labels fit
    images = images.repeat(scale, axis=1).repeat(scale, axis=2)
    k, h, w = images.shape[:3]
    columns = columns or int(np.ceil(np.sqrt(k)))
    rows = -(-k // columns)
    label_h = 14
    sheet = Image.new("RGB", (columns * w, rows * (h + label_h)), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    for i in range(k):
        x, y = (i % columns) * w, (i // columns) * (h + label_h)
        sheet.paste(Image.fromarray(tonemap_srgb(images[i], exposure), "RGB"), (x, y))
        draw.text((x + 2, y + h + 1), labels[i], fill=(230, 230, 230))
    return np.asarray(sheet)


def _sweep(args) -> int:
    import jax
    import numpy as np
    from PIL import Image

    import jaxrt
    from jaxrt.errors import JaxrtError
    from jaxrt.io.files import atomic_write, check_output_path
    from jaxrt.manifest import make_manifest, write_manifest

    for name in ("width", "height", "chunk"):
        _positive(name, getattr(args, name))
    if args.adaptive_error:
        raise JaxrtError("--adaptive-error: sweeps render a fixed --spp per variant (adaptive sampling would give "
                         "each variant different samples)")
    params = {}
    for item in args.param:
        path, sep, text = item.partition("=")
        if not sep or not path:
            raise JaxrtError(f"--param: expected PATH=VALUES, got {item!r}")
        params[path.strip()] = parse_values(text, f"--param {path.strip()}")
    out = args.output
    group = _group(args)
    writes = group is None or group.is_main  # process 0 writes
    if writes and os.path.exists(out) and not os.path.isdir(out):
        raise JaxrtError(f"-o/--output: {out} is a file; a sweep writes a folder of variants")
    # before any work: the folder can be written in (or made, in a folder that can be written in)
    if writes:
        check_output_path(os.path.join(out if os.path.isdir(out) else os.path.dirname(os.path.abspath(out)),
                                       "sweep.json"), "-o/--output")
    scene = _with_overrides(_load_scene(args), args)
    options, _ = jaxrt.options_from_settings(scene.render, _render_where(args))
    compiled = jaxrt.compile_scene(scene, width=args.width, height=args.height)
    resolved, values = jaxrt.sweep_values(compiled, params, args.grid)  # errors before any folder is made
    try:
        if writes:
            os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise JaxrtError(f"-o/--output: cannot make the folder {out} ({e.strerror or e})") from None
    k_total = len(values[0])
    digits = max(3, len(str(k_total - 1)))
    name = lambda k: os.path.join(out, f"variant_{k:0{digits}d}.exr")
    label = lambda k: f"{k}: " + " | ".join(_fmt(v[k]) for v in values)  # values in the order of --param

    def write(k, image):  # as each variant finishes: an interrupted sweep keeps the finished ones
        attrs = {"jaxrt_version": jaxrt.__version__, "jaxrt_scene": args.scene or "<default>", "jaxrt_seed": args.seed,
                 "jaxrt_spp": options.spp, "jaxrt_variant": k, "jaxrt_values": label(k)}
        jaxrt.write_exr(name(k), image, attributes=attrs)
        kept[k] = image

    kept = {}
    result = jaxrt.sweep(compiled, params, jax.random.key(args.seed), options, grid=args.grid, chunk=args.chunk,
                         devices=args.devices or "all", progress=not args.no_progress, keep_images=False, on_variant=write)
    if not writes:
        return _group_member_done(group, result.interrupted)
    done = sorted(kept)
    sheet_path = os.path.join(out, "contact_sheet.png")
    if done:
        sheet = contact_sheet(np.stack([kept[k] for k in done]), [label(k) for k in done], args.exposure)
        atomic_write(sheet_path, lambda tmp: Image.fromarray(sheet, "RGB").save(tmp, format="PNG"))
    manifest_path = os.path.join(out, "sweep.json")
    write_manifest(manifest_path, make_manifest(
        scene, args.scene, seed=args.seed, width=compiled.camera.width, height=compiled.camera.height, defines=args.defines,
        outputs={"exr": [os.path.abspath(name(k)) for k in done], "contact_sheet": os.path.abspath(sheet_path)},
        times={"build_seconds": compiled.build_seconds, "compile_seconds": result.compile_seconds,
               "render_seconds": result.render_seconds, **_group_times()},
        extra={"sweep": {"grid": args.grid, "chunk": args.chunk, "params": args.param,
                         "values": {p.path: v.tolist() for p, v in zip(resolved, values)}},
               "accel": scene.render.accel, "accel_built": _built(compiled), "complete": result.complete,
               "variants_done": f"{len(done)}/{k_total}", "devices_used": result.devices,
               "processes": 1 if group is None else group.count}))
    if result.interrupted:
        print(f"jaxrt: interrupted after {len(done)}/{k_total} variants; wrote them, the contact sheet and "
              f"{manifest_path} to {out}", file=sys.stderr)
        from jaxrt import signals

        return signals.exit_code()
    print(f"{k_total} variants {compiled.camera.width}x{compiled.camera.height}, {options.spp} spp on "
          f"{result.devices} device(s){'' if group is None else f' in each of {group.count} processes'}: compile {result.compile_seconds:.2f} s{describe_counts()}, render {result.render_seconds:.2f} s "
          f"-> {out}/variant_*.exr, contact_sheet.png, sweep.json")
    return 0


def _die_with_parent() -> None:
    """In a supervised child, before it runs: end it if its supervisor is killed (Linux's
    PR_SET_PDEATHSIG; elsewhere nothing), so no orphan keeps a group's port or cores."""
    import signal

    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _relay_stderr(stream, fatal: list) -> None:
    """Copy a group member's stderr through (progress bars included) up to an absl FATAL record
    ("F1220 19:44:55.121 ... client.h:80] ..."), whose first status line is kept in `fatal`."""
    import re

    start = re.compile(rb"(^|\n)F\d{4} \d\d:\d\d:\d\d")
    pending, swallowing, tail = b"", False, b""
    while True:
        chunk = os.read(stream.fileno(), 65536)
        if not chunk:
            break
        if swallowing:
            tail += chunk
            continue
        pending += chunk
        m = start.search(pending)
        if m:
            sys.stderr.buffer.write(pending[: m.start() + len(m.group(1))])
            tail, swallowing = pending[m.start():], True
        else:
            cut = max(pending.rfind(b"\n"), pending.rfind(b"\r")) + 1  # whole lines and progress updates
            sys.stderr.buffer.write(pending[:cut])
            pending = pending[cut:]
        sys.stderr.buffer.flush()
    if not swallowing:
        sys.stderr.buffer.write(pending)
        sys.stderr.buffer.flush()
    status = re.search(rb"absl::Status: ([^\n]+)", tail)
    if status:
        fatal.append(status.group(1).decode(errors="replace").strip()[:200])


def _group_times() -> dict:
    """Process 0's collectives, for the manifest (nothing when it ran alone)."""
    from jaxrt import processes

    if processes.current() is None:
        return {}
    return {f"group_{k}": v for k, v in processes.timings.items()}


def _group_member_done(group, interrupted: bool) -> int:
    """A process other than 0 has given its share to process 0, which writes the outputs."""
    from jaxrt import signals

    print(f"jaxrt: process {group.index} of {group.count}: done{' (interrupted)' if interrupted else ''}; "
          "process 0 writes the outputs", file=sys.stderr)
    return signals.exit_code() if interrupted else 0


def _fit(args) -> int:
    import json

    import jax
    import numpy as np

    import jaxrt
    from jaxrt.errors import JaxrtError
    from jaxrt.io.files import check_output_path, text_writer, write_together
    from jaxrt.io.image import exr_writer, read_linear_image

    for name in ("multistart", "max_steps", "pool"):
        _positive(name.replace("_", "-"), getattr(args, name))
    if not args.output.lower().endswith(".exr"):
        raise JaxrtError(f"-o/--output: expected a path ending in .exr, got {args.output!r}")
    record_path = os.path.splitext(args.output)[0] + ".json"
    check_output_path(args.output, "-o/--output")
    check_output_path(record_path, "the fit's record")
    target = read_linear_image(args.target, "target")
    mask = None
    if args.mask:
        mask = read_linear_image(args.mask, "--mask").max(axis=2) > 0.5
        if mask.shape != target.shape[:2]:
            raise JaxrtError(f"--mask {args.mask}: the mask is {mask.shape[1]}x{mask.shape[0]}, the target "
                             f"{target.shape[1]}x{target.shape[0]}; expected the same size")
        if not mask.any():
            raise JaxrtError(f"--mask {args.mask}: no pixel is above 0.5, so nothing would be compared")
    scene = _with_overrides(_load_scene(args), args)
    options, _ = jaxrt.options_from_settings(scene.render, _render_where(args))
    compiled = jaxrt.compile_scene(scene, width=target.shape[1], height=target.shape[0])
    params = [p.strip() for p in args.params.split(",") if p.strip()]

    fitted = params + (["exposure"] if args.fit_exposure else [])

    def pairs(items, flag, parse):
        out = {}
        for item in items:
            path, sep, text = item.partition("=")
            if sep and path.strip() == "exposure" and not args.fit_exposure:
                raise JaxrtError(f"{flag} exposure: the exposure is fitted only with --fit-exposure")
            if not sep or path.strip() not in fitted:
                raise JaxrtError(f"{flag}: expected PATH=VALUE with PATH one of {', '.join(fitted)}, got {item!r}")
            try:
                out[path.strip()] = parse(text)
            except ValueError:
                raise JaxrtError(f"{flag} {path.strip()}: cannot read {text!r}") from None
        return out

    init = pairs(args.init, "--init", float)
    bounds = pairs(args.bounds, "--bounds", lambda t: tuple(float(x) for x in t.split(":")))
    result = jaxrt.fit_focus(compiled, target, key=jax.random.key(args.seed), init=init, params=params, bounds=bounds,
                             options=options, multistart=args.multistart, max_steps=args.max_steps,
                             pool=args.pool, objective=args.objective, mask=mask, fit_exposure=args.fit_exposure)
    record = {"scene": os.path.abspath(args.scene), **({"defines": args.defines} if args.defines else {}),
              "target": os.path.abspath(args.target), "seed": args.seed,
              **({"mask": os.path.abspath(args.mask)} if args.mask else {}), "objective": result.objective,
              "values": result.values, "stderr": result.stderr, "interval_95": result.interval,
              "start": result.start, "rmse": result.rmse,
              "warnings": result.warnings,
              "method": result.method, "steps": result.steps, "seconds": result.seconds,
              "history": [{"step": s, "rmse": r, "values": v} for s, r, v in result.history]}
    write_together([(args.output, exr_writer(result.image, attributes={"jaxrt_fit": json.dumps(result.values)},
                                             where=args.output)),
                    (record_path, text_writer(json.dumps(record, indent=2)))])
    print(f"fit ({result.method}, {result.steps} steps, {result.seconds:.1f} s, rmse {result.rmse:.3g}):")
    for p in result.values:
        se, (lo, hi) = result.stderr[p], result.interval[p]
        print(f"  {p} = {result.values[p]:.6g} +- {se:.2g}  (95%: {lo:.6g} .. {hi:.6g})" if np.isfinite(se) else
              f"  {p} = {result.values[p]:.6g} (not determined by the image)")
    print(f"-> {args.output} and {record_path}")
    return 0


def _fmt(v) -> str:
    import numpy as np

    v = np.atleast_1d(v)
    return ",".join(f"{x:.4g}" for x in v)


def _bench(args) -> int:
    """Each study is a script of the source checkout's experiments/ (they are not installed: they
    need its results/ folder and the bench extras), run one after another in its own process."""
    if args.list:
        for name, what in BENCH_STUDIES.items():
            print(f"{name:12s} {what}")
        return 0
    from jaxrt.errors import JaxrtError

    unknown = [s for s in args.studies if s not in BENCH_STUDIES]
    if unknown:
        raise JaxrtError(f"bench: unknown study {', '.join(unknown)}; expected some of {', '.join(BENCH_STUDIES)}")
    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments")
    if not os.path.isdir(folder):
        raise JaxrtError(f"bench: no experiments/ folder beside the jaxrt package ({folder}); run it from a source "
                         "checkout installed with `pip install -e \".[bench]\"`")
    import subprocess

    failed = []
    for name in args.studies or list(BENCH_STUDIES):
        command = [sys.executable, os.path.join(folder, f"{name}.py")] + (["--replot"] if args.replot else [])
        print(f"jaxrt bench: {name}: {' '.join(command)}", flush=True)
        if subprocess.run(command).returncode != 0:
            failed.append(name)
    if failed:
        print(f"jaxrt bench: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


SEED_LIMIT = 2**32  # a jax.random.key of a larger int keeps only its low 32 bits (2**32 + 5 renders as 5)


def _check_host_arguments(args) -> None:
    """The flags every command shares, checked before JAX starts (one line and exit 2, not a
    traceback from deep inside it)."""
    import math

    from jaxrt.errors import JaxrtError

    _positive("devices", args.devices)
    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        raise JaxrtError(f"--seed: expected an integer in [0, 2**32), got {seed} (larger seeds would repeat "
                         "the images of smaller ones)")
    exposure = getattr(args, "exposure", None)
    if exposure is not None and not math.isfinite(exposure):
        raise JaxrtError(f"--exposure: expected a finite number of stops, got {exposure}")


def _configure_host(args) -> None:
    """Device count and FMA mode must be set before JAX starts; from Python (tests) it may have.
    Then the compile cache (a folder already in use in this process stays)."""
    from jaxrt.compile_cache import default_cache_dir, use_compile_cache
    from jaxrt.devices import configure_host
    from jaxrt.errors import JaxrtError

    _check_host_arguments(args)
    group = _group(args)  # a bad group is refused before anything else is set up
    if group is not None and getattr(args, "beams", False):
        raise JaxrtError("--beams: beam tracing renders in one process (its host loop is not shared by a group); "
                         "drop --coordinator")
    given = _scene_flags_given(args) if getattr(args, "manifest", None) else []
    if given:
        raise JaxrtError(f"--manifest re-renders exactly what it records, so it takes no {', '.join(given)}; "
                         "render the scene file it names with the settings you want instead")
    fma = args.fma
    if getattr(args, "manifest", None):
        from jaxrt.manifest import read_manifest

        fma = read_manifest(args.manifest).get("fma_contraction", fma)  # re-render as it was made
    devices = args.devices if args.devices is not None else (os.cpu_count() or 1)
    try:
        configure_host(devices, bitwise=not fma)
    except RuntimeError:  # only once JAX has started (a call from Python)
        print("jaxrt: warning: JAX has already started in this process; device count and FMA mode unchanged",
              file=sys.stderr)
    if group is not None:
        from jaxrt.devices import backend_started
        from jaxrt.processes import join

        if backend_started():
            raise JaxrtError("--coordinator: a process joins its group before JAX starts; run the command in a "
                             "fresh process")
        _positive("join-timeout", args.join_timeout)
        join(group, args.join_timeout)
        from jaxrt import signals

        signals.reclaim()  # JAX's preemption notifier took SIGTERM
    if not args.no_compile_cache:
        use_compile_cache(args.compile_cache or default_cache_dir())


def main(argv=None) -> int:
    from jaxrt import signals

    argv = sys.argv[1:] if argv is None else list(argv)
    supervised = _needs_supervisor(argv)
    if supervised is not None:
        return supervised(argv)
    with signals.cli_signals():
        return _main(argv)


SUPERVISED = "JAXRT_SUPERVISED"  # set in a group member's child: it does the work, its parent reports its end


def _needs_supervisor(argv):
    """A member of a process group runs its work in a child process (`_supervise`); None otherwise."""
    if os.environ.get(SUPERVISED) == "1":
        return None
    try:
        args = _parser().parse_args(argv)
        group = _group(args)
    except SystemExit:  # argparse's own message and exit code come from the normal path
        return None
    except Exception:  # a bad group is reported by the normal path, with the other input errors
        return None
    if group is None:
        return None
    return lambda argv: _supervise(argv, group)


def _supervise(argv, group) -> int:
    """Run the command in a child and wait. JAX's coordination service ends every process of a group
    whose peer died (after `processes.HEARTBEAT_SECONDS`), or that never assembled, with a C++ abort
    that no Python handler sees; here that end becomes one line (the abort's trace is not shown)
    and exit 1. SIGINT and SIGTERM are passed to the child (its own session, so a terminal's Ctrl-C
    reaches it once), which keeps what it can."""
    import signal
    import subprocess
    import tempfile
    import threading

    from jaxrt.processes import JOINED_FILE

    with tempfile.TemporaryDirectory(prefix="jaxrt-") as folder:
        joined = os.path.join(folder, "joined")
        child = subprocess.Popen([sys.executable, "-m", "jaxrt", *argv], env={**os.environ, SUPERVISED: "1", JOINED_FILE: joined},
                                 stderr=subprocess.PIPE, start_new_session=True, preexec_fn=_die_with_parent)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda number, frame: child.send_signal(number))
        fatal = []
        relay = threading.Thread(target=_relay_stderr, args=(child.stderr, fatal), daemon=True)
        relay.start()
        code = child.wait()
        relay.join(timeout=5)
        assembled = os.path.exists(joined)
    if code < 0 and -code in (signal.SIGABRT, signal.SIGSEGV, signal.SIGKILL):
        where = f"process {group.index} of {group.count} (coordinator {group.coordinator})"
        reason = f" [{fatal[0]}]" if fatal else ""
        if not assembled:
            print(f"jaxrt: error: {where}: the group did not assemble within --join-timeout (is process 0 running "
                  f"and reachable at that address?); nothing written{reason}", file=sys.stderr)
        else:
            print(f"jaxrt: error: {where}: the group failed: a process of it stopped or stopped responding, and "
                  f"this one was ended ({signal.Signals(-code).name}); nothing written{reason}", file=sys.stderr)
        return 1
    return 128 - code if code < 0 else code


@contextlib.contextmanager
def _stage_lines(quiet: bool):
    """The library's log records (`logging.getLogger("jaxrt")`: what is being built and compiled) as
    "jaxrt: ..." lines on stderr for the duration of a command; warnings only with --quiet."""
    import logging

    logger, handler = logging.getLogger("jaxrt"), logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("jaxrt: %(message)s"))
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.WARNING if quiet else logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def _main(argv) -> int:
    args = _parser().parse_args(argv)
    quiet = getattr(args, "quiet", False)
    if quiet and hasattr(args, "no_progress"):
        args.no_progress = True
    with _stage_lines(quiet):
        return _run(args)


def _run(args) -> int:
    from jaxrt import signals
    from jaxrt.errors import JaxrtError

    if getattr(args, "manifest", None) is None and getattr(args, "seed", 0) is None:
        args.seed = 0  # (a manifest brings its own; giving one with it is refused)

    try:
        if args.command != "bench":
            _configure_host(args)
        if args.command == "render":
            return _render(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "fit":
            return _fit(args)
        if args.command == "bench":
            return _bench(args)
    except JaxrtError as e:
        print(f"jaxrt: error: {e}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        print("jaxrt: interrupted before rendering began; nothing written", file=sys.stderr)
        return signals.exit_code()
    return 0


if __name__ == "__main__":
    sys.exit(main())
