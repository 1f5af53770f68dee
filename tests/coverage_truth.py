"""Independent truth for beam tracing's pixel coverage (tests/test_beam.py): box-filtered images of
emissive spheres and convex polygons, exact along each film column (the set of film y whose pinhole
ray meets a sphere, or a polygon, at film column x is an interval with a closed form, in float64),
integrated across the column by the midpoint rule. Derived from the pinhole's definition only, not
from jaxrt.beam's edge functions or ellipses."""

import numpy as np

def film_rays(camera):
    """float64 pinhole: the ray through film point (x, y) has direction o + x du + y dv."""
    pos = np.asarray(camera.position, float); look = np.asarray(camera.look_at, float); up0 = np.asarray(camera.up, float)
    f = look - pos; f /= np.linalg.norm(f)
    r = np.cross(f, up0); r /= np.linalg.norm(r); u = np.cross(r, f)
    ty = np.tan(np.deg2rad(float(camera.fov)) / 2); tx = ty * camera.width / camera.height
    return pos, f, f - tx * r + ty * u, 2 * tx / camera.width * r, -2 * ty / camera.height * u

def sphere_columns(camera, center, radius, xs):
    """Film-y interval (lo, hi) at each film column x whose rays meet the sphere (lo > hi: none)."""
    pos, _, o, du, dv = film_rays(camera)
    c = np.asarray(center, float) - pos; k = c @ c - radius**2
    a0 = o[None] + xs[:, None] * du[None]
    p, q = a0 @ c, dv @ c
    A = q * q - k * (dv @ dv); B = 2 * (p * q - k * (a0 @ dv)); C = p * p - k * np.sum(a0 * a0, 1)
    disc = B * B - 4 * A * C
    s = np.sqrt(np.maximum(disc, 0))
    r1, r2 = (-B - s) / (2 * A), (-B + s) / (2 * A)
    lo, hi = np.minimum(r1, r2), np.maximum(r1, r2)
    return np.where(disc > 0, lo, 1.0), np.where(disc > 0, hi, 0.0)

def polygon_columns(camera, verts, xs):
    """Film-y interval at each film column of a convex polygon wholly in front of the camera."""
    pos, f, o, du, dv = film_rays(camera)
    q = np.asarray(verts, float) - pos
    d = q / (q @ f)[:, None]
    X = (d - o) @ du / (du @ du); Y = (d - o) @ dv / (dv @ dv)
    lo = np.full(len(xs), np.inf); hi = np.full(len(xs), -np.inf)
    for i in range(len(X)):
        x0, y0, x1, y1 = X[i], Y[i], X[(i + 1) % len(X)], Y[(i + 1) % len(X)]
        if x0 == x1: continue
        t = (xs - x0) / (x1 - x0)
        on = (t >= 0) & (t <= 1)
        y = y0 + t * (y1 - y0)
        lo = np.where(on, np.minimum(lo, y), lo); hi = np.where(on, np.maximum(hi, y), hi)
    return lo, hi

def _overlap(a, b):
    return np.maximum(0.0, np.minimum(a[1], b[1]) - np.maximum(a[0], b[0])), (np.maximum(a[0], b[0]), np.minimum(a[1], b[1]))

def coverage_image(camera, layers, background=(0, 0, 0), n=4000):
    """Box-filtered emission image of `layers` = [(columns(xs) -> (lo, hi), emission)], nearest first,
    each wholly in front of the ones after it (at most 3): exact along film columns, the midpoint
    rule with n columns per pixel across them."""
    H, W = camera.height, camera.width
    img = np.zeros((H, W, 3))
    for i in range(W):
        xs = i + (np.arange(n) + 0.5) / n
        ivs = [fn(xs) for fn, _ in layers]
        for j in range(H):
            row = (np.full(n, float(j)), np.full(n, float(j + 1)))
            segs = [_overlap(iv, row)[1] for iv in ivs]
            total = np.zeros(n)
            for m, ((_, em), seg) in enumerate(zip(layers, segs)):
                length = np.maximum(0.0, seg[1] - seg[0])
                near = segs[:m]
                hidden = sum(_overlap(seg, a)[0] for a in near)
                if len(near) == 2:
                    hidden = hidden - _overlap(_overlap(seg, near[0])[1], near[1])[0]
                vis = np.maximum(length - hidden, 0.0)
                img[j, i] += vis.mean() * np.asarray(em, float)
                total += vis
            img[j, i] += (1.0 - total.mean()) * np.asarray(background, float)
    return img
