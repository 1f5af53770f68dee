"""Acceleration structures behind one interface (`AbstractAccel`), chosen by name from a registry."""

from __future__ import annotations

from jaxrt.accel.brute import BruteForce, build_brute
from jaxrt.accel.bvh import BVH, build_bvh_accel
from jaxrt.accel.bvh_stack import StackBVH, build_stack_bvh
from jaxrt.accel.grid import UniformGrid, build_grid_accel
from jaxrt.accel.primitives import AbstractAccel, Counters, Hit, PrimitiveRows, pack_primitives

# name -> host build function (PrimitiveRows, **params) -> AbstractAccel
ACCEL_BUILDERS = {
    "brute": build_brute,
    "bvh": build_bvh_accel,
    "bvh_stack": build_stack_bvh,
    "grid": build_grid_accel,
}


def build_accel(name: str, prims: PrimitiveRows, **params) -> AbstractAccel:
    """Build the structure `name` (a key of `ACCEL_BUILDERS`) over `prims` with its parameters."""
    if name not in ACCEL_BUILDERS:
        raise ValueError(f"unknown acceleration structure {name!r}; expected one of {sorted(ACCEL_BUILDERS)}")
    return ACCEL_BUILDERS[name](prims, **params)


__all__ = ["ACCEL_BUILDERS", "AbstractAccel", "BVH", "BruteForce", "StackBVH", "UniformGrid", "Counters", "Hit", "PrimitiveRows", "build_accel", "pack_primitives"]
