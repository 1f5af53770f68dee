"""Acceleration structures behind one interface (`AbstractAccel`), chosen by name from a registry."""

from __future__ import annotations

import inspect

from jaxrt.accel.brute import BruteForce, build_brute
from jaxrt.accel.bvh import BVH, build_bvh_accel
from jaxrt.accel.bvh_stack import StackBVH, build_stack_bvh
from jaxrt.accel.grid import UniformGrid, build_grid_accel
from jaxrt.accel.primitives import AbstractAccel, Counters, Hit, PrimitiveRows, pack_primitives, pack_shapes
from jaxrt.accel.spatial import (SpatialTree, build_bsp_accel, build_kdtree_accel, build_nested_grid_accel,
                                 build_octree_accel)

# name -> host build function (PrimitiveRows, **params) -> AbstractAccel
ACCEL_BUILDERS = {
    "brute": build_brute,
    "bvh": build_bvh_accel,
    "bvh_stack": build_stack_bvh,
    "grid": build_grid_accel,
    "kdtree": build_kdtree_accel,
    "octree": build_octree_accel,
    "nested_grid": build_nested_grid_accel,
    "bsp": build_bsp_accel,
    "auto": None,  # chosen per scene by the cost model of `jaxrt.accel.auto` (see `build_accel`)
}


def accel_parameters(name: str) -> dict:
    """The keyword parameters of structure `name`'s build, with their defaults (None: computed)."""
    build = ACCEL_BUILDERS[name]
    params = {}
    if build is None:  # auto: no parameters of its own
        return params
    for fn in (getattr(build, "parameters", None), build):  # spatial trees: the tree build's, then the queue's
        if fn is not None:
            params.update({p.name: p.default for p in inspect.signature(fn).parameters.values()
                           if p.kind is inspect.Parameter.KEYWORD_ONLY})
    return params


def build_accel(name: str, prims: PrimitiveRows, **params) -> AbstractAccel:
    """Build the structure `name` (a key of `ACCEL_BUILDERS`) over `prims` with its parameters."""
    if name not in ACCEL_BUILDERS:
        raise ValueError(f"unknown acceleration structure {name!r}; expected one of {sorted(ACCEL_BUILDERS)}")
    name, params = resolve_auto(name, prims, params)
    return ACCEL_BUILDERS[name](prims, **params)


def resolve_auto(name: str, prims: PrimitiveRows, params: dict) -> tuple[str, dict]:
    """(name, params) as given, or for "auto" the structure and parameters its cost model chooses."""
    if name != "auto":
        return name, params
    if params:
        raise ValueError(f"accel 'auto' chooses its own parameters, got {sorted(params)}")
    from jaxrt.accel.auto import choose_accel

    choice = choose_accel(prims)
    return choice.name, dict(choice.params)


__all__ = ["ACCEL_BUILDERS", "AbstractAccel", "BVH", "BruteForce", "StackBVH", "UniformGrid", "Counters", "Hit", "PrimitiveRows", "SpatialTree", "accel_parameters", "build_accel", "pack_primitives", "pack_shapes", "resolve_auto"]
