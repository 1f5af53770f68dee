"""The environment map: an equirectangular image of the radiance arriving from every direction,
importance-sampled by its luminance.

Directions map to the image as Mitsuba 3's `envmap` does (checked pixel by pixel against
Mitsuba's own renders): in the map's frame (`to_local` of a world direction) y is up,
``u = atan2(x, -z) / (2 pi)`` (wrapped into [0, 1)), ``v = acos(y) / pi``; the radiance is the
bilinear interpolation of texels centred at ``u = (j + 0.5) / W`` (wrapping around in u) and at
``v = i / (H - 1)`` (row 0 is straight up, the last row straight down).

Sampling: the (u, v) square is cut into W x (H - 1) cells, cell (i, j) between texel rows i and
i + 1 and from u = j / W to (j + 1) / W. Its probability is proportional to the largest
luminance of the texels its bilinear radiance reads (rows i, i + 1; columns j - 1 .. j + 1) times
the largest sin(theta) in it, so every direction with radiance has a density (the estimate is
unbiased) and bright regions get the samples; a point is uniform in (u, v) within its cell.
The density in solid angle is ``p_uv / (2 pi^2 sin(theta))``.

`build` runs on the host (numpy); the rest is device code.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.geometry.ray import safe_sqrt

LUMINANCE = (0.2126, 0.7152, 0.0722)


class EnvironmentMap(eqx.Module):
    image: jax.Array  # (H, W, 3) radiance (the file times the light's radiance)
    row_cdf: jax.Array  # (H - 1,) cumulative probability of the cell rows
    column_cdf: jax.Array  # (H - 1, W) cumulative probability of the cells within each row
    cell_probability: jax.Array  # (H - 1, W)
    to_local: jax.Array  # (3, 3) world direction -> the map's frame


def build(image: np.ndarray, radiance, to_world: np.ndarray) -> EnvironmentMap:
    """The device arrays of a map `image` (H, W, 3) scaled by `radiance` (3,), whose frame is
    rotated into the world by `to_world` (3, 3)."""
    img = np.asarray(image, np.float64) * np.asarray(radiance, np.float64)
    h, w = img.shape[:2]
    lum = np.maximum(img @ np.asarray(LUMINANCE), 0.0)
    rows = np.maximum(lum[:-1], lum[1:])  # (H - 1, W): the two texel rows a cell reads
    cells = np.maximum(rows, np.maximum(np.roll(rows, 1, axis=1), np.roll(rows, -1, axis=1)))  # and columns j +- 1
    theta_lo, theta_hi = np.arange(h - 1) / (h - 1) * np.pi, np.arange(1, h) / (h - 1) * np.pi
    sin_max = np.where((theta_lo <= np.pi / 2) & (theta_hi >= np.pi / 2), 1.0,
                       np.maximum(np.sin(theta_lo), np.sin(theta_hi)))
    weight = cells * sin_max[:, None]
    if weight.sum() <= 0:  # a black map: sample uniformly (nothing is added anyway)
        weight = np.ones_like(weight) * sin_max[:, None]
    prob = weight / weight.sum()
    row_p = prob.sum(axis=1)
    row_cdf, column_cdf = np.cumsum(row_p), np.cumsum(prob / np.where(row_p > 0, row_p, 1.0)[:, None], axis=1)
    # the last entries exactly 1: a uniform past a cdf rounded below 1 would pick no cell (measured:
    # 47 in 1e6 samples landed on the pole, where the density is 0)
    row_cdf[-1], column_cdf[:, -1] = 1.0, 1.0
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return EnvironmentMap(f32(img), f32(row_cdf), f32(column_cdf), f32(prob),
                          f32(np.asarray(to_world, np.float64).T))


def _uv(env: EnvironmentMap, wi):
    local = env.to_local @ wi
    u = jnp.arctan2(local[0], -local[2]) / (2 * jnp.pi)
    u = jnp.where(u < 0, u + 1.0, u)
    v = jnp.arctan2(safe_sqrt(local[0] ** 2 + local[2] ** 2), local[1]) / jnp.pi  # acos(y), exact near the poles
    return u, v


def radiance(env: EnvironmentMap, wi):
    """The radiance arriving from direction `wi` (unit, world space), (3,)."""
    h, w = env.image.shape[:2]
    u, v = _uv(env, wi)
    x, y = u * w - 0.5, v * (h - 1)
    x0, y0 = jnp.floor(x), jnp.clip(jnp.floor(y), 0, h - 2)
    fx, fy = x - x0, y - y0
    c0, c1 = x0.astype(jnp.int32) % w, (x0.astype(jnp.int32) + 1) % w
    r0 = y0.astype(jnp.int32)
    texel = lambda r, c: env.image[r, c]
    top = (1 - fx) * texel(r0, c0) + fx * texel(r0, c1)
    bottom = (1 - fx) * texel(r0 + 1, c0) + fx * texel(r0 + 1, c1)
    return (1 - fy) * top + fy * bottom


def _cell(env: EnvironmentMap, u, v):
    h, w = env.image.shape[:2]
    i = jnp.clip(jnp.floor(v * (h - 1)).astype(jnp.int32), 0, h - 2)
    j = jnp.clip(jnp.floor(u * w).astype(jnp.int32), 0, w - 1)
    return i, j


def pdf(env: EnvironmentMap, wi):
    """The solid-angle density with which `sample` picks `wi`."""
    h, w = env.image.shape[:2]
    u, v = _uv(env, wi)
    i, j = _cell(env, u, v)
    sin_t = jnp.sin(v * jnp.pi)
    p_uv = env.cell_probability[i, j] * (w * (h - 1))
    return jnp.where(sin_t > 0, p_uv / (2 * jnp.pi**2 * jnp.where(sin_t > 0, sin_t, 1.0)), 0.0)


def sample(env: EnvironmentMap, u2):
    """A direction drawn with the uniforms `u2` (2,): (wi, its solid-angle density)."""
    h, w = env.image.shape[:2]
    i = jnp.minimum(jnp.searchsorted(env.row_cdf, u2[0], side="right"), h - 2)
    lo = jnp.where(i > 0, env.row_cdf[jnp.maximum(i - 1, 0)], 0.0)
    fv = jnp.clip((u2[0] - lo) / jnp.maximum(env.row_cdf[i] - lo, 1e-30), 0.0, 1.0)
    cdf = env.column_cdf[i]
    j = jnp.minimum(jnp.searchsorted(cdf, u2[1], side="right"), w - 1)
    lo_c = jnp.where(j > 0, cdf[jnp.maximum(j - 1, 0)], 0.0)
    fu = jnp.clip((u2[1] - lo_c) / jnp.maximum(cdf[j] - lo_c, 1e-30), 0.0, 1.0)
    u, v = (j + fu) / w, (i + fv) / (h - 1)
    phi, theta = 2 * jnp.pi * u, jnp.pi * v
    sin_t = jnp.sin(theta)
    local = jnp.stack([sin_t * jnp.sin(phi), jnp.cos(theta), -sin_t * jnp.cos(phi)])
    wi = env.to_local.T @ local
    return wi / safe_sqrt(jnp.dot(wi, wi)), pdf(env, wi)
