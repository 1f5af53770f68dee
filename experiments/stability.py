"""Stability where methods fail: each study gives the failing input, what goes wrong, and the fix
(the tests that pin the fixed behaviour are in tests/test_stability.py).

    python experiments/stability.py          # ~5 minutes on 2 cores
    python experiments/stability.py --replot

1. **Self-intersection and light leaking across scene scale and position.** The default scene is
   scaled by 1e-3 .. 1e5 about the origin, and moved 1e2 .. 1e5 away from it (point-light
   intensities scaled with the square of the scale, so the image should not change). For each
   rule of offsetting secondary-ray origins, the fraction of pixels more than 5% off the image at
   scale 1: the former rule (1 + max|p|) * 1e-4 (Mitsuba's form), and offsets of RAY_OFFSET times
   the magnitude of the coordinates a hit point is computed from, RAY_OFFSET = 1e-5, 1e-6
   (the default), 1e-7.
2. **Watertightness.** 10^6 rays per structure aimed exactly at the vertices and edge midpoints of
   a closed icosphere (half from inside, half entering from outside): how many find no hit; also
   rays that only touch a silhouette vertex (which may legitimately miss), for contrast.

Writes experiments/results/stability.json and stability.png.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from experiments.common import save_figure, study_main  # noqa: E402

SCALES = (1e-3, 1e-2, 1e-1, 1.0, 1e1, 1e2, 1e3, 1e4, 1e5)
SHIFTS = (0.0, 1e1, 1e2, 1e3, 1e4, 1e5)
RULES = ("(1 + max|p|) * 1e-4 (former)", "1e-5 x extent", "1e-6 x extent (default)", "1e-7 x extent")
STRUCTURES = ("bvh", "grid", "kdtree", "octree", "brute")
SIZE = (64, 48)


def wrong_fraction(image, reference, threshold=0.05):
    rel = np.abs(image - reference).max(axis=2) / (reference.max(axis=2) + 0.02)
    return float((rel > threshold).mean())


def offset_study(record):
    import jax
    import jax.numpy as jnp

    import jaxrt
    import jaxrt.geometry.ray as ray
    import jaxrt.integrator as integrator
    from jaxrt.scene.default import transformed_default_scene

    default_rule, default_offset = integrator.offset_origin, ray.RAY_OFFSET

    def former(p, n, towards, extent=0.0):
        side = jnp.where(jnp.dot(n, towards) >= 0, 1.0, -1.0)
        return p + (side * (1.0 + jnp.max(jnp.abs(p))) * 1e-4) * n

    options = jaxrt.RenderOptions(spp=4, tile_size=8, batch=256, max_depth=4)
    render = jax.jit(jaxrt.render, static_argnums=3)

    def image(scale, shift):
        c = jaxrt.compile_scene(transformed_default_scene(scale, (shift, 0.5 * shift, -shift)), width=SIZE[0], height=SIZE[1])
        return np.asarray(render(c.arrays, c.camera, jax.random.key(0), options))

    rows = []
    try:
        for rule, (fn, offset) in zip(RULES, ((former, 1e-4), (default_rule, 1e-5), (default_rule, 1e-6), (default_rule, 1e-7))):
            integrator.offset_origin, ray.RAY_OFFSET = fn, offset
            jax.clear_caches()  # the offset is a constant of the compiled program
            reference = image(1.0, 0.0)
            if rule == RULES[0]:
                former_reference = reference
            row = {"rule": rule, "vs_former_at_scale_1": wrong_fraction(reference, former_reference),
                   "scale": {f"{s:g}": wrong_fraction(image(s, 0.0), reference) for s in SCALES},
                   "shift": {f"{t:g}": wrong_fraction(image(1.0, t), reference) for t in SHIFTS}}
            rows.append(row)
            print(row, flush=True)
    finally:
        integrator.offset_origin, ray.RAY_OFFSET = default_rule, default_offset
    record["offsets"] = rows


def watertight_study(record):
    from jaxrt.accel import build_accel, pack_primitives
    from tests.accel_oracle import closed_mesh_rays, closest

    rng = np.random.default_rng(0)
    n = 1_000_000
    mesh, o, d_all, target, normal = closed_mesh_rays(rng, n)
    prims = pack_primitives(mesh.vertices[mesh.faces], np.zeros((0, 4)))
    # touching: from far away, at the silhouette (perpendicular to the normal)
    tangent = np.cross(normal, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    rows = {}
    for name in STRUCTURES:
        accel = build_accel(name, prims)
        if name == "brute":  # brute force: a tenth of the rays (it tests every triangle)
            sel = slice(None, None, 10)
        else:
            sel = slice(None)
        d = d_all[sel]
        hit = closest(accel, o[sel].astype(np.float32), d.astype(np.float32), cross_check=False)
        touch_o = (target - 3.0 * tangent)[sel]
        touch = closest(accel, touch_o.astype(np.float32), tangent[sel].astype(np.float32), cross_check=False)
        rows[name] = {"rays": int(len(d)), "leaked": int((hit.prim < 0).sum()),
                      "touching_rays": int(len(d)), "touching_missed": int((touch.prim < 0).sum())}
        print(name, rows[name], flush=True)
    record["watertight"] = rows


def plot(record, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for row in record["offsets"]:
        for ax, key, values in ((axes[0], "scale", SCALES), (axes[1], "shift", SHIFTS[1:])):
            y = [max(row[key][f"{v:g}"], 1e-4) for v in values]
            ax.plot(values, y, "o-", label=row["rule"])
    for ax, label in zip(axes, ("scene scale (about the origin)", "distance of the scene from the origin")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(5e-5, 1)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of pixels > 5% off (floor 1e-4 = none)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, title="secondary-ray offset")
    leaks = ", ".join(f"{k} {v['leaked']}/{v['rays']}" for k, v in record["watertight"].items())
    fig.suptitle(f"default scene {SIZE[0]}x{SIZE[1]}, same key: image change against scale and position\n"
                 f"watertightness (rays at icosphere vertices and edges that found nothing): {leaks}", fontsize=9)
    save_figure(fig, path)


def fill(record, args):
    record.update(size=list(SIZE), scales=list(SCALES), shifts=list(SHIFTS))
    watertight_study(record)
    offset_study(record)


if __name__ == "__main__":
    study_main("stability", fill, plot)
