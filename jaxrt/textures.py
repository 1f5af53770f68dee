"""Textures on the device: a color at surface coordinates (u, v), differentiable in (u, v).

A texture is one packed row (`texture_rows`): kind, the two colors, frequency, smoothness, the
(u, v) scale and the image index. Images are stacked into one array padded to the largest
(`images`, with each one's size in `image_size`). Only the kinds a scene uses are compiled
(`Features.texture_kinds`). Host-side packing is here too (`pack_textures`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrt.io.image import read_linear_image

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


def pack_textures(textures: dict, source: str) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """Host: (names in order, rows (X, ROW), images (I, H, W, 3), sizes (I, 2))."""
    names = list(textures)
    rows = np.zeros((max(len(names), 1), ROW), np.float32)
    images = []
    for i, name in enumerate(names):
        t = textures[name]
        rows[i, 0] = TEXTURE_KINDS.index(t.type)
        rows[i, 1:4], rows[i, 4:7] = t.color_a, t.color_b
        rows[i, 7], rows[i, 8], rows[i, 9:11] = t.frequency, t.smoothness, t.scale
        if t.type == "image":
            rows[i, 11] = len(images)
            images.append(read_linear_image(t.file, f"{source}: textures.{name}.file"))
    if not images:
        return names, rows, np.zeros((1, 1, 1, 3), np.float32), np.ones((1, 2), np.int32)
    h = max(im.shape[0] for im in images)
    w = max(im.shape[1] for im in images)
    stack = np.zeros((len(images), h, w, 3), np.float32)
    for k, im in enumerate(images):
        stack[k, : im.shape[0], : im.shape[1]] = im
    return names, rows, stack, np.array([im.shape[:2] for im in images], np.int32)
