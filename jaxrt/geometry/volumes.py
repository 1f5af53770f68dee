"""Bounding volumes: fitting (host, numpy) and ray tests (device, jax).

Kinds, each packed as one float32 row:

* ``aabb``: min and max corner (6 floats).
* ``sphere``: centre and radius (4). Fitted as the smaller of the spheres about the box centre and
  about the centroid that contain every point.
* ``obb``: centre, three orthonormal axes, half extents (15). Axes by principal components of
  the points (the covariance's eigenvectors), extents by projection.
* ``kdop``: a 14-DOP, the slab [min, max] along 7 fixed directions (the 3 axes and the 4
  diagonals; 14 floats).

Every fit takes points with a radius each (0 for triangle vertices, r for sphere centres), so a
volume contains the primitives whose vertices (or spheres) those are; every test is conservative
(relative slack of 1e-6 plus the slab test's float32 widening), so a volume never loses a hit.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrt.geometry.slab import SLAB_FAR_SCALE, safe_denominator, safe_inverse, slab_entry

VOLUME_KINDS = ("aabb", "sphere", "obb", "kdop")
VOLUME_WIDTH = {"aabb": 6, "sphere": 4, "obb": 15, "kdop": 14}
KDOP_DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], np.float64)
_SLACK = 1e-6


# ---------------------------------------------------------------------------------------- fitting


def fit_volume(kind: str, points: np.ndarray, radius: np.ndarray | None = None) -> np.ndarray:
    """The `kind` volume of `points` (M, 3), each grown by `radius` (M,), as a float32 row."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    r = np.zeros(len(p)) if radius is None else np.asarray(radius, np.float64).reshape(-1)
    if len(p) == 0:
        raise ValueError("fit_volume needs at least one point")
    if kind == "aabb":
        row = np.r_[(p - r[:, None]).min(axis=0), (p + r[:, None]).max(axis=0)]
    elif kind == "sphere":
        best = None
        for c in (0.5 * ((p - r[:, None]).min(axis=0) + (p + r[:, None]).max(axis=0)), p.mean(axis=0)):
            rad = float(np.max(np.linalg.norm(p - c, axis=1) + r))
            if best is None or rad < best[1]:
                best = (c, rad)
        row = np.r_[best[0], best[1] * (1 + _SLACK)]
    elif kind == "obb":
        centred = p - p.mean(axis=0)
        cov = centred.T @ centred if len(p) > 1 else np.eye(3)
        _, vec = np.linalg.eigh(cov)
        axes = vec.T.astype(np.float32).astype(np.float64)  # rows: the axes as traced (float32)
        proj = p @ axes.T
        lo, hi = (proj - r[:, None]).min(axis=0), (proj + r[:, None]).max(axis=0)
        centre = 0.5 * (lo + hi) @ axes
        half = 0.5 * (hi - lo) * (1 + _SLACK) + _SLACK * np.abs(proj).max()
        row = np.r_[centre, axes.reshape(-1), half]
    elif kind == "kdop":
        proj = p @ KDOP_DIRECTIONS.T
        grow = r[:, None] * np.linalg.norm(KDOP_DIRECTIONS, axis=1)[None]
        row = np.r_[(proj - grow).min(axis=0), (proj + grow).max(axis=0)]
    else:
        raise ValueError(f"unknown bounding volume {kind!r}; expected one of {', '.join(VOLUME_KINDS)}")
    return _round_outward(kind, row)


def _round_outward(kind, row):
    """float32 rows that still contain the float64 volume: bounds one float32 step outward."""
    out = row.astype(np.float32)
    down = np.nextafter(out, np.float32(-np.inf))
    up = np.nextafter(out, np.float32(np.inf))
    if kind in ("aabb", "kdop"):
        half = len(out) // 2
        out[:half], out[half:] = down[:half], up[half:]
    elif kind == "sphere":
        out[3] = up[3]
    else:  # obb half extents
        out[12:] = up[12:]
    return out


def empty_volume(kind: str) -> np.ndarray:
    """A row that no ray enters (for padding)."""
    if kind == "aabb":
        return np.array([np.inf] * 3 + [-np.inf] * 3, np.float32)
    if kind == "sphere":
        return np.array([0, 0, 0, -1], np.float32)
    if kind == "obb":
        return np.r_[np.zeros(3), np.eye(3).reshape(-1), -np.ones(3)].astype(np.float32)
    return np.array([np.inf] * 7 + [-np.inf] * 7, np.float32)


# ------------------------------------------------------------------------------------- ray tests


def volume_entry(kind: str, v, o, d, inv, t_max):
    """Entry distance of the ray into volume row `v` (a sequence of scalars or arrays) and whether
    it enters within [0, t_max]. `o`, `d`, `inv` are 3-tuples of components (inv = safe 1/d)."""
    if kind == "aabb":
        return slab_entry(*o, *inv, *[v[k] for k in range(6)], t_max)
    if kind == "sphere":
        oc = [o[k] - v[k] for k in range(3)]
        b = oc[0] * d[0] + oc[1] * d[1] + oc[2] * d[2]
        c = oc[0] * oc[0] + oc[1] * oc[1] + oc[2] * oc[2] - v[3] * v[3]
        disc = b * b - c
        root = jnp.sqrt(jnp.maximum(disc, 0.0))
        near, far = -b - root, -b + root
        near = jnp.maximum(near, 0.0)
        far = far * SLAB_FAR_SCALE + _SLACK * (jnp.abs(b) + v[3])
        return near, (disc >= 0) & (v[3] >= 0) & (near <= far) & (near <= t_max)
    if kind == "obb":
        rel = [o[k] - v[k] for k in range(3)]
        axes = [[v[3 + 3 * a + k] for k in range(3)] for a in range(3)]
        lo_ = [rel[0] * ax[0] + rel[1] * ax[1] + rel[2] * ax[2] for ax in axes]
        dl = [d[0] * ax[0] + d[1] * ax[1] + d[2] * ax[2] for ax in axes]
        il = [1.0 / safe_denominator(x) for x in dl]
        h = [v[12 + a] for a in range(3)]
        return slab_entry(*lo_, *il, -h[0], -h[1], -h[2], h[0], h[1], h[2], t_max)
    # kdop: 7 slabs
    near, far = jnp.float32(0.0), jnp.float32(jnp.inf)
    for k, n in enumerate(KDOP_DIRECTIONS):
        po = sum(float(n[j]) * o[j] for j in range(3) if n[j] != 0)
        pd = sum(float(n[j]) * d[j] for j in range(3) if n[j] != 0)
        ip = 1.0 / safe_denominator(pd)
        t0, t1 = (v[k] - po) * ip, (v[7 + k] - po) * ip
        near = jnp.maximum(near, jnp.minimum(t0, t1))
        far = jnp.minimum(far, jnp.maximum(t0, t1))
    far = far * SLAB_FAR_SCALE + _SLACK * jnp.abs(near)
    return near, (near <= far) & (near <= t_max)


def ray_hits_volume(kind: str, row, o, d, t_max=jnp.inf):
    """Batched convenience: whether rays `o`, `d` (N, 3) enter the volume `row` within [0, t_max]."""
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    inv = safe_inverse(d)
    comp = lambda x: tuple(x[:, k] for k in range(3))
    return volume_entry(kind, [row[k] for k in range(len(row))], comp(o), comp(d), comp(inv), t_max)[1]
