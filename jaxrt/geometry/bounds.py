"""Axis-aligned bounding boxes (host side, numpy only: the builds use these)."""

from __future__ import annotations

import numpy as np


def group_bounds(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Union of boxes `(N, 3)`; an empty group gives an inverted (empty) box that no ray enters."""
    if len(lo) == 0:
        return np.full(3, np.inf), np.full(3, -np.inf)
    return lo.min(axis=0), hi.max(axis=0)


def round_outward(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 boxes that contain the float64 ones: one float32 step outward, so no primitive
    lies exactly on its box's face (where a ray in the face plane could miss the box)."""
    return (np.nextafter(np.asarray(lo, np.float32), np.float32(-np.inf)),
            np.nextafter(np.asarray(hi, np.float32), np.float32(np.inf)))
