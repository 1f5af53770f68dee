"""Auxiliary images (AOVs) of the camera rays' first hits: what denoisers and learning pipelines
read beside the radiance.

* ``depth``: distance along the camera ray to its first hit (0 where it misses);
* ``normal``: the world-space shading normal there, facing the ray (0 where it misses);
* ``albedo``: the diffuse reflectance there, textures applied (0 where it misses);
* ``prim_id``: the primitive id of the pixel's first sample's hit, -1 where it misses (float32:
  exact below 2^24 primitives).

The first three are means over the pixel's camera samples, the very rays the radiance render
draws with the same key and options (`render.camera_ray`), so edges are antialiased as the image
is. They are a pass of their own, in calls of at most `RAYS_PER_CALL` camera rays: the radiance
program is not recompiled for them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.integrator import evaluate_hit
from jaxrt.render import camera_ray
from jaxrt.sampling.keys import pixel_seed
from jaxrt.shading.materials import reflectance

AOV_CHANNELS = {"depth": ("depth",), "normal": ("normal.X", "normal.Y", "normal.Z"),
                "albedo": ("albedo.R", "albedo.G", "albedo.B"), "prim_id": ("prim_id",)}
AOV_NAMES = tuple(AOV_CHANNELS)
_COLUMNS = [c for channels in AOV_CHANNELS.values() for c in channels]  # the columns `_first_hits` returns
RAYS_PER_CALL = 1 << 16  # camera rays per call (pixels x samples): bounds the pass's memory


def _first_hits(scene, camera, key, pixel_ids, n_samples: int, options):
    """(P, 8): the mean depth, normal and albedo over each pixel's samples, then sample 0's id."""
    pid = jnp.repeat(pixel_ids, n_samples)
    sample = jnp.tile(jnp.arange(n_samples, dtype=jnp.uint32), pixel_ids.shape[0])
    o, d, ctx, _ = jax.vmap(lambda p, k: camera_ray(scene, camera, pixel_seed(key, p), p, k, options))(pid, sample)
    h = scene.accel.closest_hit_batch(o, d, jnp.inf, ctx.time)
    s = jax.vmap(lambda o_, d_, p, t, tm: evaluate_hit(scene, o_, d_, p, t, tm))(o, d, h.prim, h.t, ctx.time)
    kd = jax.vmap(lambda m, uv: reflectance(scene, m, uv).diffuse)(s.material, s.uv if s.uv is not None else jnp.zeros((pid.shape[0], 2)))
    hit = (h.prim >= 0)[:, None]
    depth = jnp.linalg.norm(s.p - o, axis=-1, keepdims=True)
    values = jnp.where(hit, jnp.concatenate([depth, s.n_shade, kd], axis=-1), 0.0)
    mean = values.reshape(-1, n_samples, 7).mean(axis=1)
    first_id = h.prim.reshape(-1, n_samples)[:, 0].astype(jnp.float32)
    return jnp.concatenate([mean, first_id[:, None]], axis=-1)


_first_hits_jit = jax.jit(_first_hits, static_argnames=("n_samples", "options"))


def render_aovs(scene, camera, key, options, names=AOV_NAMES, n_samples: int | None = None) -> dict:
    """The AOVs `names` (a subset of `AOV_NAMES`) of the image: {channel name: (H, W) float32},
    over `n_samples` camera samples per pixel (default: `options.spp`)."""
    unknown = [n for n in names if n not in AOV_CHANNELS]
    if unknown:
        raise ValueError(f"unknown AOV {unknown[0]!r}; expected one of {', '.join(AOV_NAMES)}")
    n = n_samples or options.spp
    count = camera.width * camera.height
    per_call = max(1, RAYS_PER_CALL // n)
    ids = np.arange(-(-count // per_call) * per_call, dtype=np.int32)
    parts = [np.asarray(_first_hits_jit(scene, camera, key, jnp.asarray(np.minimum(chunk, count - 1)), n, options))
             for chunk in ids.reshape(-1, per_call)]
    table = np.concatenate(parts)[:count].reshape(camera.height, camera.width, len(_COLUMNS))
    return {channel: table[..., _COLUMNS.index(channel)] for name in names for channel in AOV_CHANNELS[name]}
