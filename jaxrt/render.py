"""Rendering: pixels -> radiance, as a pure function (`render`) and as a tiled host loop
(`render_tiles`) with progress, timing and interrupt handling. Both compute each pixel with the
same function of (key, pixel index, sample index), so they agree bit for bit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.camera import PinholeCamera
from jaxrt.integrator import trace
from jaxrt.sampling.keys import sample_uniforms
from jaxrt.scene.compile import SceneArrays


@dataclass(frozen=True)
class RenderOptions:
    """Static render settings (they decide what is compiled).

    spp: samples per pixel (box filter: a pixel is the mean of its samples, jittered uniformly
    over the pixel's area). max_depth: surface interactions per path (1 = direct light only).
    min_throughput: adaptive depth control threshold. tile_size: tiles are tile_size^2 pixels.
    """

    spp: int = 4
    max_depth: int = 5
    min_throughput: float = 1e-3
    tile_size: int = 32

    def __post_init__(self):
        for name in ("spp", "max_depth", "tile_size"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"RenderOptions.{name} must be an integer >= 1, got {getattr(self, name)!r}")


def render_pixels(scene: SceneArrays, camera: PinholeCamera, key, pixel_ids, options: RenderOptions):
    """Mean radiance `(P, 3)` of the pixels `pixel_ids` (row-major indices; negative = padding)."""

    def pixel(pid):
        pid = jnp.maximum(pid, 0)
        col = (pid % camera.width).astype(jnp.float32)
        row = (pid // camera.width).astype(jnp.float32)

        def sample(acc, s):
            u = sample_uniforms(key, pid, s, 2)
            o, d = camera.generate_ray(col + u[0], row + u[1])
            return acc + trace(scene, o, d, max_depth=options.max_depth, min_throughput=options.min_throughput), None

        total, _ = jax.lax.scan(sample, jnp.zeros(3, jnp.float32), jnp.arange(options.spp))
        return total / options.spp

    return jax.vmap(pixel)(pixel_ids)


def tile_layout(width: int, height: int, tile_size: int) -> np.ndarray:
    """Pixel ids `(n_tiles, tile_size**2)` in square-block order (coherent rays), -1 for padding."""
    tiles = []
    for y0 in range(0, height, tile_size):
        for x0 in range(0, width, tile_size):
            ys, xs = np.mgrid[y0 : y0 + tile_size, x0 : x0 + tile_size]
            ids = ys * width + xs
            ids[(ys >= height) | (xs >= width)] = -1
            tiles.append(ids.ravel())
    return np.asarray(tiles, np.int32)


def render(scene: SceneArrays, camera: PinholeCamera, key, options: RenderOptions = RenderOptions()) -> jax.Array:
    """Linear radiance image `(height, width, 3)` float32: a pure function of its inputs, jittable.

    >>> img = jax.jit(render, static_argnums=3)(compiled.arrays, compiled.camera, jax.random.key(0), RenderOptions())
    """
    tiles = tile_layout(camera.width, camera.height, options.tile_size)
    values = jax.lax.map(lambda ids: render_pixels(scene, camera, key, ids, options), jnp.asarray(tiles))
    flat_ids = tiles.ravel()
    keep = np.nonzero(flat_ids >= 0)[0]
    image = jnp.zeros((camera.width * camera.height, 3), jnp.float32)
    image = image.at[flat_ids[keep]].set(values.reshape(-1, 3)[keep])
    return image.reshape(camera.height, camera.width, 3)


@dataclass
class RenderResult:
    """A tiled render: the image, which pixels are done, and the timings."""

    image: np.ndarray  # (H, W, 3) float32; unfinished pixels are 0
    done: np.ndarray  # (H, W) bool
    compile_seconds: float
    render_seconds: float
    tiles_done: int
    tiles_total: int
    interrupted: bool = False

    @property
    def complete(self) -> bool:
        return self.tiles_done == self.tiles_total



def render_tiles(scene: SceneArrays, camera: PinholeCamera, key, options: RenderOptions = RenderOptions(), *,
                 progress: bool = False, on_tile: Callable[[int, int], None] | None = None) -> RenderResult:
    """Render tile by tile on the host: one compile, a progress bar, and Ctrl-C keeps finished tiles.

    Compile time is measured apart (ahead-of-time `lower().compile()`). `on_tile(done, total)` is
    called after each tile (tests use it to simulate an interrupt).
    """
    tiles = tile_layout(camera.width, camera.height, options.tile_size)
    fn = jax.jit(render_pixels, static_argnums=4)
    t0 = time.perf_counter()
    compiled = fn.lower(scene, camera, key, jnp.asarray(tiles[0]), options).compile()
    compile_seconds = time.perf_counter() - t0
    image = np.zeros((camera.width * camera.height, 3), np.float32)
    done = np.zeros(camera.width * camera.height, bool)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tiles), unit="tile", desc="render", leave=False)
    n_done, interrupted = 0, False
    t1 = time.perf_counter()
    try:
        for ids in tiles:
            values = np.asarray(compiled(scene, camera, key, jnp.asarray(ids)))
            keep = ids >= 0
            image[ids[keep]] = values[keep]
            done[ids[keep]] = True
            n_done += 1
            if bar is not None:
                bar.update(1)
            if on_tile is not None:
                on_tile(n_done, len(tiles))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    render_seconds = time.perf_counter() - t1
    h, w = camera.height, camera.width
    return RenderResult(image.reshape(h, w, 3), done.reshape(h, w), compile_seconds, render_seconds,
                        n_done, len(tiles), interrupted)
