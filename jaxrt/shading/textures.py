"""Textures on the device: a color at surface coordinates (u, v), differentiable in (u, v).

A texture is one packed row (`texture_rows`): kind, the two colors, frequency, smoothness, the
(u, v) scale and the image index. Images are stacked into one array padded to the largest
(`images`, with each one's size in `image_size`). Only the kinds a scene uses are compiled
(`Features.texture_kinds`). The host packs them (`jaxrt.scene.compile.pack_textures`).
"""

from __future__ import annotations

import jax.numpy as jnp

TEXTURE_KINDS = ("checker", "sine", "image")
ROW = 12  # kind, color_a (3), color_b (3), frequency, smoothness, scale u, scale v, image index


def _square(x, smoothness):
    """A +-1 square wave of period 1 whose edges ramp linearly over `smoothness` of a half period."""
    tri = 2.0 * jnp.abs(2.0 * (x - jnp.floor(x)) - 1.0) - 1.0  # triangle wave, zero at the edges
    soft = jnp.clip(tri / jnp.where(smoothness > 0, smoothness, 1.0), -1.0, 1.0)
    return jnp.where(smoothness > 0, soft, jnp.where(tri >= 0, 1.0, -1.0))


def _bilinear(images, size, index, u, v):
    """Bilinear lookup with repeat; row 0 of an image is v = 1."""
    h, w = size[index, 0], size[index, 1]
    x = (u - jnp.floor(u)) * w - 0.5
    y = (1.0 - (v - jnp.floor(v))) * h - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    texel = lambda yy, xx: images[index, jnp.mod(yy, h), jnp.mod(xx, w)]
    top = texel(y0, x0) * (1 - fx) + texel(y0, x0 + 1) * fx
    bottom = texel(y0 + 1, x0) * (1 - fx) + texel(y0 + 1, x0 + 1) * fx
    return top * (1 - fy) + bottom * fy


def texture_color(kinds: tuple, rows, images, image_size, texture, uv):
    """Color of texture `texture` (an index into `rows`) at `uv`; `kinds` are the compiled ones."""
    row = rows[jnp.maximum(texture, 0)]
    kind = row[0].astype(jnp.int32)
    a, b = row[1:4], row[4:7]
    f, smoothness = row[7], row[8]
    u, v = uv[0] * row[9], uv[1] * row[10]
    color = jnp.zeros(3, jnp.float32)
    for name in kinds:
        if name == "checker":
            c = 0.5 - 0.5 * _square(f * u, smoothness) * _square(f * v, smoothness)
            value = a + (b - a) * c
        elif name == "sine":
            c = 0.5 + 0.5 * jnp.sin(2 * jnp.pi * f * u) * jnp.sin(2 * jnp.pi * f * v)
            value = a + (b - a) * c
        else:
            value = _bilinear(images, image_size, row[11].astype(jnp.int32), u, v)
        color = jnp.where(kind == TEXTURE_KINDS.index(name), value, color)
    return color
