"""Property-based checks (hypothesis) of the kernels: for any well-shaped triangle and any point
inside it, a ray aimed at that point from anywhere in front hits it, at the distance and
barycentrics a float64 Moller-Trumbore computes from the same float32 inputs, to within what
float32 rounding allows. This is independent of the shared intersection kernel it checks."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from jaxrt.shapes.triangle import intersect_triangle, watertight_ray

coord = st.floats(-100.0, 100.0, allow_nan=False, width=32)
vec = st.tuples(coord, coord, coord)
EPS32 = 2.0**-24  # float32 unit roundoff

_kernel = jax.jit(lambda o, d, row: intersect_triangle(watertight_ray(o, d), row, jnp.inf))


def float64_reference(o, d, v):
    """(t, b1, b2) of the ray's plane crossing, Moller-Trumbore in float64."""
    e1, e2 = v[1] - v[0], v[2] - v[0]
    p = np.cross(d, e2)
    det = np.dot(e1, p)
    s = o - v[0]
    q = np.cross(s, e1)
    return np.dot(e2, q) / det, np.dot(s, p) / det, np.dot(d, q) / det


@settings(max_examples=300, deadline=None)
@given(v0=vec, v1=vec, v2=vec, bary=st.tuples(st.floats(0.05, 0.9), st.floats(0.05, 0.9)), origin=vec)
def test_ray_aimed_inside_a_triangle_hits_it(v0, v1, v2, bary, origin):
    v = np.array([v0, v1, v2], np.float64)  # exactly float32 values
    e1, e2 = v[1] - v[0], v[2] - v[0]
    n = np.cross(e1, e2)
    area2 = np.linalg.norm(n)
    longest = max(np.linalg.norm(e1), np.linalg.norm(e2), np.linalg.norm(v[2] - v[1]))
    # well-shaped triangles only: no slivers (min height >= 1% of the longest edge) and not tiny
    assume(longest >= 1e-2 and area2 / longest >= 1e-2 * longest)
    b1, b2 = bary
    assume(b1 + b2 <= 0.95)
    target = v[0] + b1 * e1 + b2 * e2
    o = np.asarray(origin, np.float64)
    dist = np.linalg.norm(target - o)
    sin_angle = abs(np.dot(target - o, n)) / (dist * area2) if dist > 0 else 0.0
    # not grazing: the ray meets the plane at least at 5 degrees, from at least 1% of its size away
    assume(dist >= 1e-2 * longest and sin_angle >= np.sin(np.deg2rad(5)))
    d32 = ((target - o) / dist).astype(np.float32)
    hit, t, u, w = _kernel(jnp.asarray(o, jnp.float32), jnp.asarray(d32), jnp.asarray(v.reshape(9), jnp.float32))
    assert bool(hit)
    t_ref, b1_ref, b2_ref = float64_reference(o, d32.astype(np.float64), v)
    # Rounding bounds in units of EPS32 times the coordinates' magnitude: over 91k random rays
    # of this distribution the errors reached 3.8 (t, per 1/sin of the angle) and 1.2
    # (barycentrics, per 1/(sin * min height)); the former tolerances (1e-3 relative, 2e-2 in
    # barycentrics) were 1000x what float32 allows. An error of one float32 ulp in the plane
    # distance at |p| = 100 (t off by ~1e-5) still passes; a ray that misses does not.
    scale = np.abs(o).max() + np.abs(v).max()
    min_height = area2 / longest
    assert abs(float(t) - t_ref) <= 16 * EPS32 * scale / sin_angle
    bary_tol = 4 * EPS32 * (scale + dist) / (sin_angle * min_height)
    assert abs(float(u) - b1_ref) <= bary_tol and abs(float(w) - b2_ref) <= bary_tol
