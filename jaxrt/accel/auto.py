"""``accel = "auto"``: the structure and its parameters chosen per scene by a cost model.

For each candidate (`CANDIDATES`: BVH leaf sizes, uniform-grid densities and brute force) the host builds the
tree or the cell lists and computes the expected work of a ray, for the two kinds of rays a
renderer traces, added together:

* **Lines through the scene** (camera rays, rays that cross it): by geometric probability, a
  random line that meets a convex box R meets a convex box C inside it with probability
  SA(C) / SA(R) (Cauchy-Crofton; the argument behind the SAH). BVH: box tests
  B = 1 + sum over inner nodes of 2 SA(node) / SA(root) (a node's box is tested when its
  parent's was hit), primitive slots I = sum over leaves of max_leaf_size SA(leaf) / SA(root)
  (the traversal unrolls the leaf capacity). Grid: cells B = n_cells SA(cell) / SA(grid),
  references I = n_refs SA(cell) / SA(grid).
* **Rays leaving a surface** (every shadow, reflection and bounce ray), which start where the
  primitives are, so where they are dense: the work where such a ray starts, for a start on a
  random primitive. BVH: the boxes down to its leaf (2 per level) and one leaf's slots. Grid: one
  cell, and the references of the cell a random reference lies in (sum n_c^2 / sum n_c). This is
  what the line terms miss for a small dense object in a large sparse scene (the teapot in a
  stadium): its few crowded cells are a small part of the box, but where the rays are.
* Brute force tests every (padded) row for either kind of ray and no boxes: I = its row count
  for each. It has no traversal loop around the tests, so its cost per test is a fraction of a
  tree's, and it wins on small scenes (the Cornell box).

The predicted time is ``b*B + i*I`` with b, i per structure (`COST_NS`), fitted by
`experiments/choice.py` to measured times over its scenes (the terms count a line's whole
length; the fitted constants absorb how early traversal stops at a hit).
The candidate with the least predicted time is built. k-d trees and octrees are not candidates:
their builds take 10-17x the BVH's (structures.json, bunny) and they were never the fastest
there or in choice.json.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxrt.accel.brute import brute_chunks
from jaxrt.accel.bvh_build import make_tree
from jaxrt.accel.grid_build import build_grid
from jaxrt.accel.primitives import PrimitiveRows

# (structure, build parameters) the model chooses among
CANDIDATES = (("bvh", {"max_leaf_size": 1}), ("bvh", {"max_leaf_size": 2}), ("bvh", {"max_leaf_size": 4}),
              ("grid", {"density": 0.5}), ("grid", {"density": 1.0}), ("grid", {"density": 2.0}),
              ("grid", {"density": 4.0}), ("brute", {}))
# ns per box (cell) test and per primitive test, as fitted by `python experiments/choice.py --refit`
# (choice.json: 8 scenes, 36-69k triangles, 16384 rays each; the grid's cell cost comes out 0, absorbed by its
# references; brute force's is per padded row and ray)
COST_NS = {"bvh": (26.8, 180.0), "grid": (0.0, 124.0), "brute": (0.0, 7.3)}


@dataclass(frozen=True)
class AutoChoice:
    name: str  # the structure built
    params: dict  # its build parameters
    predicted_ns: dict  # "name key=value" -> predicted ns per incoherent ray, every candidate
    terms: dict  # "name key=value" -> (B, I) expected tests per ray


def surface_area(lo, hi) -> np.ndarray:
    e = np.maximum(np.asarray(hi, np.float64) - np.asarray(lo, np.float64), 0.0)
    return 2.0 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0])


def bvh_line_terms(tree) -> tuple[float, float]:
    """Expected (box tests, primitive slots) of a random line through the BVH's root box."""
    sa = surface_area(tree.lo, tree.hi)
    root = max(sa[0], 1e-300)
    inner = tree.left >= 0
    return float(1.0 + 2.0 * sa[inner].sum() / root), float(tree.max_leaf_size * sa[~inner].sum() / root)


def bvh_start_terms(tree) -> tuple[float, float]:
    """(box tests, primitive slots) where a ray leaving a random primitive starts: the boxes down
    to its leaf, two per level, and its leaf's slots."""
    leaf = tree.left < 0
    depth = float(np.sum(tree.count[leaf] * tree.level[leaf]) / max(tree.count[leaf].sum(), 1))
    return 1.0 + 2.0 * depth, float(tree.max_leaf_size)


def bvh_terms(prims: PrimitiveRows, *, max_leaf_size: int = 2, method: str = "sah") -> tuple[float, float]:
    """Expected (box tests, primitive slots) per ray: a line through the scene plus a ray leaving
    a surface (see the module docstring)."""
    if prims.count == 0:
        return 1.0, 0.0
    tree = make_tree(prims.lo, prims.hi, method=method, max_leaf_size=max_leaf_size)
    return tuple(float(a + b) for a, b in zip(bvh_line_terms(tree), bvh_start_terms(tree)))


def grid_line_terms(g) -> tuple[float, float]:
    """Expected (cells visited, references tested) of a random line through the grid's box."""
    cell = (g.hi.astype(np.float64) - g.lo) / g.resolution
    ratio = surface_area(np.zeros(3), cell) / max(surface_area(g.lo, g.hi), 1e-300)
    return float(g.n_cells * ratio), float(len(g.cell_prims) * ratio)


def grid_start_terms(g) -> tuple[float, float]:
    """(cells, references) where a ray leaving a random primitive starts: the references of the
    cell a random reference lies in."""
    n = np.diff(g.cell_start).astype(np.float64)
    return 1.0, float(np.sum(n * n) / max(n.sum(), 1.0))


def grid_terms(prims: PrimitiveRows, *, density: float = 2.0, max_resolution: int = 256) -> tuple[float, float]:
    """Expected (cells visited, references tested) per ray, as `bvh_terms`."""
    if prims.count == 0:
        return 1.0, 0.0
    g = build_grid(prims.rows, prims.first_ids, prims.lo, prims.hi, density=density, max_resolution=max_resolution)
    return tuple(float(a + b) for a, b in zip(grid_line_terms(g), grid_start_terms(g)))


def brute_terms(prims: PrimitiveRows) -> tuple[float, float]:
    """(0, primitive tests) per ray, as `bvh_terms`: a closest-hit ray of brute force tests every
    (padded) row, wherever it starts, so a line and a ray leaving a surface cost the same."""
    n_chunks, chunk = brute_chunks(prims.count)
    return 0.0, 2.0 * n_chunks * chunk


TERMS = {"bvh": bvh_terms, "grid": grid_terms, "brute": brute_terms}


def label(name: str, params: dict) -> str:
    return " ".join([name] + [f"{k}={v}" for k, v in params.items()])


def choose_accel(prims: PrimitiveRows, candidates=CANDIDATES, cost_ns=None) -> AutoChoice:
    """The candidate with the least predicted time per ray (see the module docstring)."""
    cost_ns = cost_ns or COST_NS
    terms = {label(n, p): TERMS[n](prims, **p) for n, p in candidates}
    predicted = {label(n, p): float(np.dot(cost_ns[n], terms[label(n, p)])) for n, p in candidates}
    name, params = min(candidates, key=lambda c: predicted[label(*c)])
    return AutoChoice(name, dict(params), predicted, terms)
