"""Samples per second now against the render path issue 20 was filed on (commit ec2726b), same
machine, same run: issue 20 asks for 10x on the default scene and on
scenes/cornell_area_light.toml.

The old path is kept as a git worktree of that commit (made here with `git worktree add` unless
`--old-tree` names one), not as code in this tree. Each (tree, work) pair runs in its own process
with `PYTHONPATH` on that tree, as the CLI renders (both cores as host devices, FMA off,
`render_tiles`, each tree's default structure: bvh then, auto now), the trees in turn, round
after round. A process compiles, renders once to warm up, then renders again; the second
render's time is the one compared. Compile time is reported apart, with the compile cache off in
both trees (the old one had none), so it is a first run's.

    python experiments/speedup.py [--rounds 2] [--old-tree DIR]

Writes experiments/results/speedup.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import machine_record, write_results  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILED = "ec2726b"  # the last commit before issue 20's first change (the tree its table was measured on)
# (name, scene file or "default", width, height, spp, sampler); None: the scene's own setting
WORK = (("default scene", "default", None, None, None, None),
        ("cornell_area_light.toml", "scenes/cornell_area_light.toml", None, None, None, None),
        ("cornell_area_light.toml, issue 20's table", "scenes/cornell_area_light.toml", 256, 256, 64, "independent"))

CHILD = r"""
import dataclasses, hashlib, json, os, sys
from jaxrt.devices import configure_host
configure_host(2, bitwise=True)  # as the CLI
import jax, jaxrt
tree, scene_file, width, height, spp, sampler = sys.argv[1:7]
scene = jaxrt.default_scene() if scene_file == "default" else jaxrt.load_scene(os.path.join(tree, scene_file))
num = lambda s: None if s == "None" else int(s)
compiled = jaxrt.compile_scene(scene, width=num(width), height=num(height))
options = jaxrt.options_from_settings(scene.render)[0]
changes = {k: v for k, v in (("spp", num(spp)), ("sampler", None if sampler == "None" else sampler)) if v is not None}
options = dataclasses.replace(options, **changes)
first = jaxrt.render_tiles(compiled.arrays, compiled.camera, jax.random.key(0), options, devices="all")
second = jaxrt.render_tiles(compiled.arrays, compiled.camera, jax.random.key(0), options, devices="all")
samples = compiled.camera.width * compiled.camera.height * options.spp
print(json.dumps({"accel": compiled.accel_name, "width": compiled.camera.width, "height": compiled.camera.height,
                  "spp": options.spp, "sampler": options.sampler, "samples": samples,
                  "compile_s": first.compile_seconds, "first_render_s": first.render_seconds,
                  "render_s": second.render_seconds, "mean": float(second.image.mean()),
                  "md5": hashlib.md5(second.image.tobytes()).hexdigest()}))
"""


def run(tree: str, work) -> dict:
    _, scene_file, width, height, spp, sampler = work
    env = {**os.environ, "PYTHONPATH": tree, "JAXRT_COMPILE_CACHE": "off"}
    out = subprocess.run([sys.executable, "-c", CHILD, tree, scene_file, str(width), str(height), str(spp), str(sampler)],
                         capture_output=True, text=True, cwd=tree, env=env)
    if out.returncode:
        raise SystemExit(f"{tree}: {out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--old-tree", help=f"a checkout of {FILED} (default: a worktree made in a temporary folder)")
    args = p.parse_args()
    old = args.old_tree
    if old is None:
        old = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"jaxrt-{FILED}")
        if not os.path.isdir(old):
            subprocess.run(["git", "worktree", "add", "-f", old, FILED], cwd=REPO, check=True, capture_output=True)
    trees = {"filed": old, "now": REPO}
    runs = {work[0]: {"filed": [], "now": []} for work in WORK}
    for r in range(args.rounds):
        for work in WORK:
            for name, tree in trees.items():
                row = run(tree, work)
                runs[work[0]][name].append(row)
                print(f"round {r} {work[0]:45s} {name:6s} {row['accel']:6s} render {row['render_s']:7.3f} s "
                      f"compile {row['compile_s']:5.2f} s  {1e9 * row['render_s'] / row['samples']:7.0f} ns/sample", flush=True)
    summary = {}
    for work, by_tree in runs.items():
        best = {name: min(x["render_s"] for x in rows) for name, rows in by_tree.items()}
        ns = {name: [round(1e9 * x["render_s"] / x["samples"]) for x in rows] for name, rows in by_tree.items()}
        first = by_tree["now"][0]
        summary[work] = {"size": f"{first['width']}x{first['height']}, {first['spp']} spp, {first['sampler']}",
                         "accel": {name: rows[0]["accel"] for name, rows in by_tree.items()},
                         "ns_per_sample": ns,
                         "compile_s": {name: [round(x["compile_s"], 2) for x in rows] for name, rows in by_tree.items()},
                         "speedup_best_of_rounds": best["filed"] / best["now"],
                         "mean_radiance": {name: rows[0]["mean"] for name, rows in by_tree.items()}}
    record = {**machine_record(), "filed_commit": FILED, "rounds": args.rounds, "summary": summary, "runs": runs}
    print(json.dumps(summary, indent=1))
    print(write_results("speedup", record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
