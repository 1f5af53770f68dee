"""``accel = "auto"``: the structure and its parameters chosen per scene by a cost model.

For each candidate (`CANDIDATES`: BVH leaf sizes and uniform-grid densities) the host builds the
tree or the cell lists and computes the expected work of one random ray from geometric
probability: a random line that meets a convex box R meets a convex box C inside it with
probability SA(C) / SA(R) (Cauchy-Crofton; the argument behind the SAH). So, per ray,

* BVH: B = box tests = 1 + sum over inner nodes of 2 SA(node) / SA(root) (a node's box is tested
  when its parent's box was hit); I = primitive slots = sum over leaves of
  max_leaf_size * SA(leaf) / SA(root) (the traversal unrolls the leaf capacity).
* Grid: B = cells visited = n_cells SA(cell) / SA(grid); I = references tested =
  n_refs SA(cell) / SA(grid).

The predicted time is ``b*B + i*I`` with b, i per structure (`COST_NS`), fitted by
`experiments/choice.py` to measured times of incoherent rays over its scenes (the terms above
count a line's whole length; the fitted constants absorb how early traversal stops at a hit).
The candidate with the least predicted time is built. k-d trees and octrees are not candidates:
their builds take 10-17x the BVH's (structures.json, bunny) and they were never the fastest
there or in choice.json.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrt.accel.bvh_build import make_tree
from jaxrt.accel.grid_build import build_grid
from jaxrt.accel.primitives import PrimitiveRows

# (structure, build parameters) the model chooses among
CANDIDATES = (("bvh", {"max_leaf_size": 1}), ("bvh", {"max_leaf_size": 2}), ("bvh", {"max_leaf_size": 4}),
              ("grid", {"density": 0.5}), ("grid", {"density": 1.0}), ("grid", {"density": 2.0}),
              ("grid", {"density": 4.0}))
# ns per box (cell) test and per primitive test; `python experiments/choice.py` fits and prints them
COST_NS = {"bvh": (56.0, 667.0), "grid": (167.0, 103.0)}


@dataclass(frozen=True)
class AutoChoice:
    name: str  # the structure built
    params: dict  # its build parameters
    predicted_ns: dict  # "name key=value" -> predicted ns per incoherent ray, every candidate
    terms: dict  # "name key=value" -> (B, I) expected tests per ray


def surface_area(lo, hi) -> np.ndarray:
    e = np.maximum(np.asarray(hi, np.float64) - np.asarray(lo, np.float64), 0.0)
    return 2.0 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0])


def bvh_terms(prims: PrimitiveRows, *, max_leaf_size: int = 2, method: str = "sah") -> tuple[float, float]:
    """Expected (box tests, primitive slots) per random line through the BVH's root box."""
    if prims.count == 0:
        return 1.0, 0.0
    tree = make_tree(prims.lo, prims.hi, method=method, max_leaf_size=max_leaf_size)
    sa = surface_area(tree.lo, tree.hi)
    root = max(sa[0], 1e-300)
    inner = tree.left >= 0
    boxes = 1.0 + 2.0 * sa[inner].sum() / root
    slots = tree.max_leaf_size * sa[~inner].sum() / root
    return float(boxes), float(slots)


def grid_terms(prims: PrimitiveRows, *, density: float = 2.0, max_resolution: int = 256) -> tuple[float, float]:
    """Expected (cells visited, references tested) per random line through the grid's box."""
    if prims.count == 0:
        return 1.0, 0.0
    g = build_grid(prims.rows, prims.n_triangles, prims.lo, prims.hi, density=density, max_resolution=max_resolution)
    cell = (g.hi.astype(np.float64) - g.lo) / g.resolution
    ratio = surface_area(np.zeros(3), cell) / max(surface_area(g.lo, g.hi), 1e-300)
    return float(g.n_cells * ratio), float(len(g.cell_prims) * ratio)


TERMS = {"bvh": bvh_terms, "grid": grid_terms}


def label(name: str, params: dict) -> str:
    return " ".join([name] + [f"{k}={v}" for k, v in params.items()])


def choose_accel(prims: PrimitiveRows, candidates=CANDIDATES, cost_ns=None) -> AutoChoice:
    """The candidate with the least predicted time per ray (see the module docstring)."""
    cost_ns = cost_ns or COST_NS
    terms = {label(n, p): TERMS[n](prims, **p) for n, p in candidates}
    predicted = {label(n, p): float(np.dot(cost_ns[n], terms[label(n, p)])) for n, p in candidates}
    name, params = min(candidates, key=lambda c: predicted[label(*c)])
    return AutoChoice(name, dict(params), predicted, terms)
