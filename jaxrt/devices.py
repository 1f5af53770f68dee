"""Devices and the XLA settings that reproducibility depends on.

Two settings must be made before JAX starts its CPU backend (the first computation), so they are
process-wide and `configure_host` refuses once it is too late:

* ``devices``: how many host devices the CPU is split into
  (``--xla_force_host_platform_device_count``); renders and sweeps shard across them.
* ``bitwise``: no FMA instructions (``--xla_cpu_max_isa=AVX``). XLA:CPU contracts ``a*b + c`` into
  an FMA where a fusion allows it, and fusions differ between programs: measured here, a vmapped
  sweep rounded 3-9% of its pixels 1 ULP away from the single renders of the same values. Without
  FMAs every program rounds alike, so a sweep equals its single renders bit for bit; measured cost:
  2% render time. The CLI turns it on (``--fma`` turns it off).

Within one setting, renders are bit-for-bit identical however they are tiled or sharded, since
every device runs the same one-batch program on its own batches.
"""

from __future__ import annotations

import os

import jax

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
BITWISE_FLAG = "--xla_cpu_max_isa=AVX"


def backend_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def configure_host(devices: int | None = None, bitwise: bool = False) -> None:
    """Split the CPU into `devices` host devices and/or turn FMA contraction off, through XLA_FLAGS.
    Call before the first JAX computation; raises RuntimeError after it (the flags would be ignored)."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    wanted = []
    if devices is not None:
        if devices < 1:
            raise ValueError(f"devices: expected an integer >= 1, got {devices}")
        flags = [f for f in flags if not f.startswith(DEVICE_COUNT_FLAG)]
        wanted.append(f"{DEVICE_COUNT_FLAG}={devices}")
    if bitwise and BITWISE_FLAG not in flags:
        wanted.append(BITWISE_FLAG)
    if not wanted:
        return
    if backend_started():
        if all(w in os.environ.get("XLA_FLAGS", "").split() for w in wanted):
            return  # already in effect
        raise RuntimeError(f"configure_host({devices=}, {bitwise=}) must be called before the first JAX computation "
                           f"(XLA reads {' '.join(wanted)} when its backend starts)")
    os.environ["XLA_FLAGS"] = " ".join(flags + wanted)


def bitwise_mode() -> bool:
    """Whether FMA contraction is off in this process (see the module docstring)."""
    return BITWISE_FLAG in os.environ.get("XLA_FLAGS", "").split()


def resolve_devices(devices) -> list:
    """None -> [the default device]; "all" -> every local device; an int n -> the first n; or a list."""
    local = jax.local_devices()
    if devices is None:
        return local[:1]
    if devices == "all":
        return local
    if isinstance(devices, int):
        if not 1 <= devices <= len(local):
            raise ValueError(f"devices: expected 1..{len(local)} (this process has {len(local)} device(s)), got {devices}")
        return local[:devices]
    devices = list(devices)
    if not devices:
        raise ValueError("devices: expected at least one device")
    return devices
