"""What every primitive kind's module shares: `ShapeSet`, one kind's primitives on the host, and
the padding of device arrays. (The kinds' modules import this; `jaxrt.shapes` imports them.)"""

from __future__ import annotations

from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class ShapeSet:
    """One kind's primitives on the host, in world space (float64) and in the order of their ids.

    `geometry` is what the kind's `pack` takes (triangles: (N, 3, 3) vertices; spheres: (N, 4)
    center and radius; disks: (N, 3, 3) center, u, v), `geometry_end` the same at time 1 (equal where static); `attributes` holds
    what the kind's `surface` reads besides its geometry (triangles: corner normals at both ends
    and uvs), each (N, ...)."""

    geometry: np.ndarray
    geometry_end: np.ndarray
    material: np.ndarray  # (N,) int32
    attributes: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.geometry)

    @property
    def moving(self) -> bool:
        return bool(np.any(self.geometry_end != self.geometry))

    @staticmethod
    def static(geometry, material: int) -> "ShapeSet":
        """Primitives that do not move (an area light's emitter), all of `material`."""
        geometry = np.asarray(geometry, np.float64)
        return ShapeSet(geometry, geometry, np.full(len(geometry), material, np.int32))

    @staticmethod
    def concatenate(kind, parts: list) -> "ShapeSet":
        """The sets `parts` of the kind module `kind` one after another; empty: none of that kind
        (shaped by the kind's `GEOMETRY_SHAPE` and `ATTRIBUTE_SHAPES`)."""
        def cat(arrays, shape, dtype):
            return np.concatenate(arrays).astype(dtype) if arrays else np.zeros((0, *shape), dtype)

        return ShapeSet(cat([p.geometry for p in parts], kind.GEOMETRY_SHAPE, np.float64),
                        cat([p.geometry_end for p in parts], kind.GEOMETRY_SHAPE, np.float64),
                        cat([p.material for p in parts], (), np.int32),
                        {name: cat([p.attributes[name] for p in parts], shape, np.float64)
                         for name, shape in kind.ATTRIBUTE_SHAPES.items()})


def device_rows(a: np.ndarray, width: int | None = None) -> jax.Array:
    """`a` as a device array of rows (float32 flattened to `width` columns, or as it is with none);
    jax arrays need at least one row to be gathered from, so an empty one gets a zero row, which
    nothing references."""
    if width is not None:
        a = a.reshape(-1, width).astype(np.float32)
    return jnp.asarray(a if len(a) else np.zeros((1, *a.shape[1:]), a.dtype))


class RowArrays(eqx.Module):
    """The device arrays of a kind whose surface reads nothing but its geometry (spheres, disks):
    its rows of `width` floats at time 0 and at time 1, and its materials, in id order."""

    rows: jax.Array  # (N, width)
    rows_end: jax.Array  # (N, width) at time 1 ((1, width) when static)
    material: jax.Array  # (N,)


def row_arrays(s: ShapeSet, moving: bool, width: int) -> RowArrays:
    """`s` on the device (float32); the end pose only where the scene moves."""
    return RowArrays(device_rows(s.geometry, width), device_rows(s.geometry_end if moving else np.zeros((0, width)), width),
                     device_rows(s.material))
