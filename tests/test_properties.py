"""Property-based checks (hypothesis) of the kernels: for any well-shaped triangle and any point
inside it, a ray aimed at that point from anywhere in front hits it, at the right distance."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxrt.geometry.triangle import intersect_triangle, watertight_ray

coord = st.floats(-100.0, 100.0, allow_nan=False, width=32)
vec = st.tuples(coord, coord, coord)

_kernel = jax.jit(lambda o, d, row: intersect_triangle(watertight_ray(o, d), row, jnp.inf))


@settings(max_examples=300, deadline=None)
@given(v0=vec, v1=vec, v2=vec, bary=st.tuples(st.floats(0.05, 0.9), st.floats(0.05, 0.9)), origin=vec)
def test_ray_aimed_inside_a_triangle_hits_it(v0, v1, v2, bary, origin):
    v = np.array([v0, v1, v2], np.float64)
    e1, e2 = v[1] - v[0], v[2] - v[0]
    n = np.cross(e1, e2)
    area2 = np.linalg.norm(n)
    # well-shaped triangles only: no slivers (min height >= 1% of the longest edge) and not tiny
    longest = max(np.linalg.norm(e1), np.linalg.norm(e2), np.linalg.norm(v[2] - v[1]))
    if longest < 1e-2 or area2 / longest < 1e-2 * longest:
        return
    b1, b2 = bary
    if b1 + b2 > 0.95:
        return
    target = v[0] + b1 * e1 + b2 * e2
    o = np.asarray(origin, np.float64)
    dist = np.linalg.norm(target - o)
    # not grazing: the ray meets the plane at least at 5 degrees, from at least 1% of its size away
    if dist < 1e-2 * longest or abs(np.dot(target - o, n)) / (dist * area2) < np.sin(np.deg2rad(5)):
        return
    d = (target - o) / dist
    hit, t, u, w = _kernel(jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), jnp.asarray(v.reshape(9), jnp.float32))
    assert bool(hit)
    assert abs(float(t) - dist) <= 1e-3 * (dist + longest)
    assert abs(float(u) - b1) < 2e-2 and abs(float(w) - b2) < 2e-2
