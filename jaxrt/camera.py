"""The camera as a pure function of explicit film, lens and time samples.

Pixel convention (kept everywhere, also when comparing with other renderers): the image is an
array ``image[row, column]`` with row 0 at the top. Pixel (i, j) = (column i, row j) covers the
film area ``[i, i+1) x [j, j+1)`` in film coordinates (x to the right, y downward); its center is
``(i + 0.5, j + 0.5)``. Camera +x (``right``) points to the viewer's right in the image.

Thin lens: a lens disk of radius `aperture` at `position`, perpendicular to the view direction,
focused on the plane at distance `focus_distance` along it. A scene point at depth z is blurred
into a disk of radius ``aperture * |1 - focus_distance / z|`` measured on the plane of focus.
The pinhole is aperture 0.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxrt.geometry.ray import normalize
from jaxrt.sampling.warps import concentric_disk


class ThinLensCamera(eqx.Module, strict=True):
    """Pose, field of view, lens and shutter are traced arrays (differentiable, vmappable);
    resolution and whether a lens is sampled at all (`thin_lens`) are static.

    | parameter | meaning | differentiable |
    |---|---|---|
    | position, look_at, up | pose, world space | yes |
    | fov | full field of view in degrees along `fov_axis` | yes |
    | aperture | lens radius, world units (0 = pinhole) | yes |
    | focus_distance | distance of the plane in focus along the view direction | yes |
    | shutter | (open, close) within the scene's motion interval [0, 1] | yes (as sample times) |
    | width, height, fov_axis, thin_lens | resolution, "x" or "y", sample the lens | static |
    """

    position: Float[Array, "3"]
    look_at: Float[Array, "3"]
    up: Float[Array, "3"]
    fov: Float[Array, ""]
    aperture: Float[Array, ""]
    focus_distance: Float[Array, ""]
    shutter: Float[Array, "2"]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    fov_axis: str = eqx.field(static=True, default="y")
    thin_lens: bool = eqx.field(static=True, default=False)

    @staticmethod
    def create(position, look_at, up=(0.0, 1.0, 0.0), fov=40.0, *, width: int, height: int, fov_axis: str = "y",
               aperture=0.0, focus_distance=None, shutter=(0.0, 1.0), thin_lens: bool | None = None):
        """`focus_distance` defaults to the distance to `look_at`; `thin_lens` to ``aperture > 0``."""
        f = lambda x: jnp.asarray(x, jnp.float32)
        if focus_distance is None:
            focus_distance = jnp.linalg.norm(f(look_at) - f(position))
        if thin_lens is None:
            thin_lens = bool(float(aperture) > 0)
        return ThinLensCamera(f(position), f(look_at), f(up), f(fov), f(aperture), f(focus_distance), f(shutter),
                              width, height, fov_axis, thin_lens)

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

    def generate_ray(self, film_x, film_y, lens_u=None) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
        """Ray through film point (x, y) in pixel units and lens sample `lens_u` in [0, 1)^2:
        (origin, unit direction). Without a lens sample (or `thin_lens` False) it is the pinhole ray."""
        forward, right, up = self.basis()
        tx, ty = self.half_extent()
        sx = (2.0 * film_x / self.width - 1.0) * tx
        sy = (1.0 - 2.0 * film_y / self.height) * ty
        pinhole = forward + sx * right + sy * up  # reaches the plane at distance 1 along forward
        if not self.thin_lens or lens_u is None:
            return self.position, normalize(pinhole)
        disk = concentric_disk(lens_u) * self.aperture
        origin = self.position + disk[0] * right + disk[1] * up
        focus_point = self.position + pinhole * self.focus_distance
        return origin, normalize(focus_point - origin)

    def sample_time(self, u):
        """Shutter time for a uniform `u` in [0, 1)."""
        return self.shutter[0] + u * (self.shutter[1] - self.shutter[0])

    def project(self, p) -> tuple[jax.Array, jax.Array]:
        """Film coordinates (x, y) of world point `p` through the lens center (the pinhole image)."""
        forward, right, up = self.basis()
        tx, ty = self.half_extent()
        q = p - self.position
        z = jnp.dot(q, forward)
        x = (jnp.dot(q, right) / z / tx + 1.0) * 0.5 * self.width
        y = (1.0 - jnp.dot(q, up) / z / ty) * 0.5 * self.height
        return x, y

    def blur_radius_pixels(self, depth):
        """Radius in pixels of the circle of confusion of a point at `depth` along the view axis."""
        _, ty = self.half_extent()
        on_focus_plane = self.aperture * jnp.abs(1.0 - self.focus_distance / depth)
        return on_focus_plane / (2.0 * self.focus_distance * ty) * self.height
