"""What grouping batches into host calls saves: `render_tiles` with one batch per call against
the default grouping (`render.default_batches_per_call`), side by side in one process, best of
3 rounds each, both host devices (as the CLI), with the images compared bit for bit.

    python experiments/host_calls.py

Writes experiments/results/host_calls.json.
"""

from __future__ import annotations

import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import machine_record, write_results  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES = (("cornell_area_light.toml", 256, 256), ("materials.toml", 160, 120))
SPP = 4


def main() -> int:
    from jaxrt.devices import configure_host

    configure_host(os.cpu_count() or 1)
    import jax
    import numpy as np

    import jaxrt

    record = {**machine_record(), "spp": SPP, "scenes": {}}
    for name, width, height in SCENES:
        scene = jaxrt.load_scene(os.path.join(REPO, "scenes", name))
        c = jaxrt.compile_scene(scene, width=width, height=height)
        options = dataclasses.replace(jaxrt.options_from_settings(scene.render)[0], spp=SPP)
        seconds, calls, images = {1: [], None: []}, {}, {}
        for _ in range(3):
            for group in (1, None):
                r = jaxrt.render_tiles(c.arrays, c.camera, jax.random.key(0), options, devices="all",
                                       batches_per_call=group)
                seconds[group].append(r.render_seconds)
                calls[group], images[group] = r.tiles_total, r.image
        n = width * height * SPP
        one, grouped = min(seconds[1]), min(seconds[None])
        entry = {"accel": c.accel_name, "width": width, "height": height,
                 "one_per_call_ns_per_sample": 1e9 * one / n, "one_per_call_calls": calls[1],
                 "grouped_ns_per_sample": 1e9 * grouped / n, "grouped_calls": calls[None],
                 "speedup": one / grouped, "same_bits": bool(np.array_equal(images[1], images[None]))}
        record["scenes"][name] = entry
        print(f"{name} {width}x{height} {SPP} spp ({c.accel_name}): one batch per call "
              f"{entry['one_per_call_ns_per_sample']:.0f} ns/sample ({calls[1]} calls), grouped "
              f"{entry['grouped_ns_per_sample']:.0f} ns/sample ({calls[None]} calls): {entry['speedup']:.2f}x, "
              f"same bits {entry['same_bits']}")
    print(f"wrote {write_results('host_calls', record)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
