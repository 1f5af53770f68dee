"""Cameras as pure functions of explicit film samples.

Pixel convention (kept everywhere, also when comparing with other renderers): the image is an
array ``image[row, column]`` with row 0 at the top. Pixel (i, j) = (column i, row j) covers the
film area ``[i, i+1) x [j, j+1)`` in film coordinates (x to the right, y downward); its center is
``(i + 0.5, j + 0.5)``. Camera +x (``right``) points to the viewer's right in the image.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxrt.geometry.ray import normalize


class PinholeCamera(eqx.Module, strict=True):
    """Pinhole camera. Pose and `fov` are traced arrays (differentiable, vmappable); resolution is static.

    | parameter | meaning | differentiable |
    |---|---|---|
    | position, look_at, up | pose, world space | yes |
    | fov | full field of view in degrees along `fov_axis` | yes |
    | width, height, fov_axis | resolution in pixels, "x" or "y" | static |
    """

    position: Float[Array, "3"]
    look_at: Float[Array, "3"]
    up: Float[Array, "3"]
    fov: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    fov_axis: str = eqx.field(static=True, default="y")

    @staticmethod
    def create(position, look_at, up=(0.0, 1.0, 0.0), fov=40.0, *, width: int, height: int, fov_axis: str = "y"):
        f = lambda x: jnp.asarray(x, jnp.float32)
        return PinholeCamera(f(position), f(look_at), f(up), f(fov), width, height, fov_axis)

    def basis(self):
        forward = normalize(self.look_at - self.position)
        right = normalize(jnp.cross(forward, self.up))
        up = jnp.cross(right, forward)
        return forward, right, up

    def half_extent(self):
        """tan of the half field of view along x and y."""
        t = jnp.tan(jnp.deg2rad(self.fov) * 0.5)
        aspect = self.width / self.height
        if self.fov_axis == "y":
            return t * aspect, t
        return t, t / aspect

    def generate_ray(self, film_x, film_y) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
        """Primary ray through film point (x, y) in pixel units: (origin, unit direction)."""
        forward, right, up = self.basis()
        tx, ty = self.half_extent()
        sx = (2.0 * film_x / self.width - 1.0) * tx
        sy = (1.0 - 2.0 * film_y / self.height) * ty
        return self.position, normalize(forward + sx * right + sy * up)

    def project(self, p) -> tuple[jax.Array, jax.Array]:
        """Film coordinates (x, y) of world point `p` (the inverse of `generate_ray`)."""
        forward, right, up = self.basis()
        tx, ty = self.half_extent()
        q = p - self.position
        z = jnp.dot(q, forward)
        x = (jnp.dot(q, right) / z / tx + 1.0) * 0.5 * self.width
        y = (1.0 - jnp.dot(q, up) / z / ty) * 0.5 * self.height
        return x, y
