"""Generalized rays: beam tracing of primary visibility, with analytic pixel coverage.

A pixel's beam is the pyramid from the pinhole through the pixel's square. Inside it:

* A triangle's image is the intersection of three half-planes of the film: the planes through the
  pinhole and each edge (homogeneous rasterization, Olano & Greer 1997). A film point sees the
  triangle iff its direction is a positive combination of the three vertices, so triangles that
  reach behind the camera need no clipping, and the depth is exact: 1/z is affine on the film.
* A sphere's image is an ellipse (the cone of directions that meet it, cut by the film). Its
  coverage of the pixel is computed on a convex polygon that follows the ellipse where the pixel
  is: `sphere_vertices` points on the arc the pixel subtends, placed at the radius that makes each
  chord's area equal its arc's (the pixel-sized error is second order in the arc's angle).
* Visibility inside the pixel is resolved exactly for polygons, with no depth sort. 1/depth of a
  plane is affine on the film, so the part of the film where plane Y is in front of plane X is a
  half-plane. Primitive X is seen where it covers the pixel minus, for every other candidate Y,
  the convex set "Y's region and that half-plane" (kept as up to `pieces` convex polygons).
  So the depth order may change inside a pixel: a panel standing on a floor that runs on behind
  it, primitives that cross. Two triangles that share an edge (a quad's diagonal, the corner of
  two walls) cover the pixel exactly once; coverage used as alpha (Amanatides' cone tracing)
  would let the background through such edges. Spheres take part with their tangent plane at
  the centroid of their coverage: right wherever a sphere is wholly in front of or behind the
  other primitive within the pixel.
* Most pixels need none of that: one primitive covers them and is in front of every other's
  plane at all four corners (then across the whole square). Those are shaded once at their
  center; the others (edges) are gathered and resolved in vectorized rounds.

The pixel is ``sum_j A_j L_j + A_rest * background``: A_j is primitive j's visible area (the box
filter's weight) and L_j the radiance the integrator computes on primitive j along the ray
through the centroid of its visible part (lights, shadows, mirrors, glass as for any camera ray).
That is the box-filtered pixel exactly where each visible part's radiance is affine in the film
point. What is not resolved: radiance that is not affine across a visible part (a shadow edge or
a texture inside it, a highlight), a sphere's curved depth against a plane that cuts it inside
a pixel, more than `layers` primitives in one pixel or more than `pieces` pieces. The
last two are measured: `BeamImage.unresolved` is the area per pixel they may have got wrong.

Primary visibility only: a pinhole camera (no lens samples), static scenes (no shutter time), box
filter. Every primitive is tested against every pixel, so the cost grows with the primitive
count; this is for scenes of spheres and planar primitives, not meshes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrt.camera import ThinLensCamera
from jaxrt.errors import JaxrtError
from jaxrt.integrator import ROOT_DIMENSION, Context, Node, trace
from jaxrt.devices import resolve_devices
from jaxrt.driver import HostLoop, pipelined
from jaxrt.options import RenderOptions
from jaxrt.render import compile_program
from jaxrt.sampling.keys import pixel_seed
from jaxrt.arrays import SceneArrays

# A triangle seen within this relative margin of edge-on covers nothing (its edge planes coincide).
_EDGE_ON = 1e-7
BEAM_KINDS = ("triangle", "sphere")  # the primitive kinds whose pixel coverage is computed here
_INSIDE = (0.0, 0.0, 1.0)  # a half-plane that holds everything (pads a polygon's edge list)
_OUTSIDE = (0.0, 0.0, -1.0)  # a half-plane that holds nothing
_CORNERS = ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5))  # the pixel's square, pixel-local, counter-clockwise


@dataclass(frozen=True)
class BeamOptions:
    """How a pixel's beam is resolved.

    * layers: candidates per pixel (those that overlap it, nearest at its center first); a pixel
      that more overlap gets its uncovered area counted as unresolved.
    * pieces: convex pieces a candidate's visible part is kept in; splitting beyond it drops the
      smallest (counted as unresolved).
    * vertices: most vertices of a piece (a pixel square cut by a few edges needs 4 + one per cut).
    * sphere_vertices: points on a sphere's arc per pixel.
    * batch: pixels per step (a multiple of edge_batch); large, so that the edge pixels of a
      batch fill their vectorized steps (memory grows with batch times the primitive count).
    * edge_batch: edge pixels (those no one primitive covers wholly) resolved per vectorized step.
    """

    layers: int = 4
    pieces: int = 4
    vertices: int = 10
    sphere_vertices: int = 4
    batch: int = 4096
    edge_batch: int = 64

    def __post_init__(self):
        for name, least in (("layers", 1), ("pieces", 1), ("vertices", 4), ("sphere_vertices", 3), ("batch", 1),
                            ("edge_batch", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or value < least:
                raise ValueError(f"BeamOptions.{name} must be an integer >= {least}, got {value!r}")
        if self.batch % self.edge_batch:
            raise ValueError(f"BeamOptions.batch ({self.batch}) must be a multiple of edge_batch ({self.edge_batch})")


class BeamImage(NamedTuple):
    image: jax.Array  # (H, W, 3) linear radiance, box-filtered
    unresolved: jax.Array  # (H, W) pixel area whose visibility the layer / piece limits may have got wrong
    layers_used: jax.Array  # (H, W) primitives that overlap the pixel (capped at `layers`)


# ---------------------------------------------------------------------------------------------
# Convex polygons of fixed capacity: (V, 2) vertices, of which the first `count` are used.


def clip_polygon(poly, count, plane):
    """Sutherland-Hodgman: the part of convex `poly` where ``a*x + b*y + c >= 0``.
    Returns (vertices, count, overflow); on overflow the vertices beyond capacity are lost."""
    cap = poly.shape[0]
    idx = jnp.arange(cap)
    valid = idx < count
    nxt = jnp.where(idx + 1 < count, idx + 1, 0)
    p, q = poly, poly[nxt]
    sp = p @ plane[:2] + plane[2]
    sq = q @ plane[:2] + plane[2]
    keep_p = valid & (sp >= 0)
    crosses = valid & ((sp >= 0) != (sq >= 0))
    denom = sp - sq
    x = p + (sp / jnp.where(denom != 0, denom, 1.0))[:, None] * (q - p)
    cand = jnp.stack([p, x], axis=1).reshape(2 * cap, 2)
    mask = jnp.stack([keep_p, crosses], axis=1).reshape(2 * cap)
    n_out = jnp.sum(mask.astype(jnp.int32))
    slot = jnp.cumsum(mask.astype(jnp.int32)) - 1
    # Compaction as a one-hot product: dense arithmetic, no scatter, in a vmapped loop body.
    pick = (mask[:, None] & (slot[:, None] == idx[None, :])).astype(poly.dtype)
    return jnp.einsum("kv,kd->vd", pick, cand), jnp.minimum(n_out, cap), n_out > cap


def polygon_area_centroid(poly, count):
    """Area (>= 0 for counter-clockwise polygons) and centroid of the first `count` vertices."""
    cap = poly.shape[0]
    idx = jnp.arange(cap)
    nxt = jnp.where(idx + 1 < count, idx + 1, 0)
    q = poly[nxt]
    cr = jnp.where(idx < count, poly[:, 0] * q[:, 1] - q[:, 0] * poly[:, 1], 0.0)
    area = 0.5 * jnp.sum(cr)
    safe = jnp.where(jnp.abs(area) > 0, area, 1.0)
    centroid = jnp.sum((poly + q) * cr[:, None], axis=0) / (6.0 * safe)
    ok = (count >= 3) & (area > 0)
    return jnp.where(ok, area, 0.0), jnp.where(ok, centroid, 0.0)


def polygon_planes(vertices):
    """Half-planes (E, 3) whose intersection is the counter-clockwise convex polygon `vertices` (E, 2)."""
    nxt = jnp.roll(vertices, -1, axis=0)
    e = nxt - vertices
    length = jnp.linalg.norm(e, axis=1)
    a, b = -e[:, 1], e[:, 0]
    c = e[:, 1] * vertices[:, 0] - e[:, 0] * vertices[:, 1]
    planes = jnp.stack([a, b, c], axis=1) / jnp.where(length > 0, length, 1.0)[:, None]
    return jnp.where((length > 0)[:, None], planes, jnp.array(_INSIDE, planes.dtype)[None, :])


def _square(cap: int):
    """The pixel's square in pixel-local coordinates (center 0), counter-clockwise."""
    return jnp.zeros((cap, 2), jnp.float32).at[:4].set(jnp.array(_CORNERS, jnp.float32))


def _clip_all(poly, count, planes):
    """`poly` cut by every half-plane of `planes` (E, 3): (vertices, count, overflow)."""
    def step(carry, plane):
        p, n, ovf = carry
        p, n, o = clip_polygon(p, n, plane)
        return (p, n, ovf | o), None

    return jax.lax.scan(step, (poly, count, jnp.bool_(False)), planes)[0]


def split_polygon(poly, count, planes):
    """`poly` against convex region `planes` (E, 3): the part inside it, and the part outside as E
    convex pieces (piece j: inside planes 0..j-1, outside plane j). Returns
    (inside, inside_count, outside (E, V, 2), outside_counts (E,), overflow)."""
    def step(carry, plane):
        p, n, ovf = carry
        out, n_out, o1 = clip_polygon(p, n, -plane)
        p, n, o2 = clip_polygon(p, n, plane)
        return (p, n, ovf | o1 | o2), (out, n_out)

    (inside, n_in, ovf), (outside, n_outside) = jax.lax.scan(step, (poly, count, jnp.bool_(False)), planes)
    return inside, n_in, outside, n_outside, ovf


# ---------------------------------------------------------------------------------------------
# The primitives as film-space regions.


class _View(NamedTuple):
    """The pinhole's rays: a film point (x, y) in pixels looks along origin_dir + x*du + y*dv
    (a direction whose component along the view axis is 1, so ray parameter = depth)."""

    position: jax.Array
    forward: jax.Array
    origin_dir: jax.Array
    du: jax.Array
    dv: jax.Array


def _direction(view: _View, x, y):
    """The direction (view-axis component 1) through film point (x, y); (K, 1) columns give (K, 3)."""
    lead = (1,) * max(jnp.ndim(x) - 1, 0)
    r = lambda v: v.reshape(lead + (3,))
    return r(view.origin_dir) + x * r(view.du) + y * r(view.dv)


def _view(camera: ThinLensCamera) -> _View:
    forward, right, up = camera.basis()
    tx, ty = camera.half_extent()
    du = (2.0 * tx / camera.width) * right
    dv = (-2.0 * ty / camera.height) * up
    return _View(camera.position, forward, forward - tx * right + ty * up, du, dv)


class _Triangles(NamedTuple):
    planes: jax.Array  # (T, 3, 3) edge half-planes in film coordinates (unnormalized)
    det: jax.Array  # (T,) signed volume of (pinhole, vertices); 0 when edge-on
    depth_normal: jax.Array  # (T, 3): depth at a film point's direction d is det / dot(depth_normal, d)


def _triangles(view: _View, tris) -> _Triangles:
    v = tris.reshape(-1, 3, 3) - view.position[None, None, :]
    p, q, r = v[:, 0], v[:, 1], v[:, 2]
    normals = jnp.stack([jnp.cross(q, r), jnp.cross(r, p), jnp.cross(p, q)], axis=1)  # barycentric weights
    det = jnp.sum(p * normals[:, 0], axis=1)
    scale = jnp.linalg.norm(p, axis=1) * jnp.linalg.norm(q, axis=1) * jnp.linalg.norm(r, axis=1)
    det = jnp.where(jnp.abs(det) > _EDGE_ON * scale, det, 0.0)
    s = jnp.sign(det)[:, None, None]
    basis = jnp.stack([view.du, view.dv, view.origin_dir], axis=1)  # (3, 3): columns du, dv, origin_dir
    planes = s * (normals @ basis)  # a*x + b*y + c = sign(det) * dot(N_i, d(x, y))
    # edge-on: nothing inside (the plane -1 holds nowhere)
    planes = jnp.where(det[:, None, None] == 0, jnp.array(_OUTSIDE)[None, None, :], planes)
    return _Triangles(planes, det, jnp.sum(normals, axis=1))


class _Spheres(NamedTuple):
    center: jax.Array  # (S, 2) film-space center of the image ellipse
    chol: jax.Array  # (S, 3): l11, l21, l22 of the ellipse matrix A = L L^T, |L^T (x - center)| <= 1
    rel: jax.Array  # (S, 3) sphere center relative to the pinhole
    radius: jax.Array  # (S,)
    k: jax.Array  # (S,) |rel|^2 - r^2
    visible: jax.Array  # (S,) wholly in front of the camera plane
    unsupported: jax.Array  # (S,) the camera is inside or the sphere crosses the camera plane


def _spheres(view: _View, spheres) -> _Spheres:
    rel = spheres[:, :3] - view.position[None, :]
    radius = spheres[:, 3]
    k = jnp.sum(rel * rel, axis=1) - radius * radius
    m = jnp.stack([view.du, view.dv, view.origin_dir], axis=1)  # direction = m @ (x, y, 1)
    # directions that meet the sphere: dot(d, c)^2 - |d|^2 k >= 0; as a conic of (x, y, 1): G
    mc = rel @ m  # (S, 3): dot(m_col, c)
    mm = m.T @ m
    g = mc[:, :, None] * mc[:, None, :] - k[:, None, None] * mm[None, :, :]
    g2, g1, g0 = g[:, :2, :2], g[:, :2, 2], g[:, 2, 2]
    det2 = g2[:, 0, 0] * g2[:, 1, 1] - g2[:, 0, 1] * g2[:, 1, 0]
    safe_det = jnp.where(det2 != 0, det2, 1.0)
    inv = jnp.stack([jnp.stack([g2[:, 1, 1], -g2[:, 0, 1]], -1), jnp.stack([-g2[:, 1, 0], g2[:, 0, 0]], -1)], 1) / safe_det[:, None, None]
    center = -jnp.einsum("sij,sj->si", inv, g1)
    value = g0 + jnp.sum(g1 * center, axis=1)
    depth_c = rel @ view.forward
    visible = (depth_c > radius) & (value > 0) & (det2 > 0) & (g2[:, 0, 0] < 0)
    a = -g2 / jnp.where(visible, value, 1.0)[:, None, None]
    l11 = jnp.sqrt(jnp.where(visible, a[:, 0, 0], 1.0))
    l21 = a[:, 1, 0] / l11
    l22 = jnp.sqrt(jnp.where(visible, jnp.maximum(a[:, 1, 1] - l21 * l21, 1e-30), 1.0))
    unsupported = (k <= 0) | (jnp.abs(depth_c) <= radius)
    return _Spheres(center, jnp.stack([l11, l21, l22], axis=1), rel, radius, k, visible, unsupported)


def _sphere_polygon(center_local, chol, n: int):
    """The convex polygon (n + 1, 2), pixel-local, that follows the unit-circle image of a sphere
    where the pixel is: the sector the pixel subtends from the ellipse's center, or the whole
    ellipse when the center is inside the pixel."""
    l11, l21, l22 = chol[0], chol[1], chol[2]
    to_circle = lambda x: jnp.stack([l11 * x[..., 0] + l21 * x[..., 1], l22 * x[..., 1]], axis=-1)  # L^T x
    from_circle = lambda w: jnp.stack([w[..., 0] / l11 - w[..., 1] * l21 / (l11 * l22), w[..., 1] / l22], axis=-1)
    corners = to_circle(jnp.array(_CORNERS, jnp.float32) - center_local[None, :])
    edges = jnp.roll(corners, -1, axis=0) - corners
    center_inside = jnp.all(edges[:, 0] * (-corners[:, 1]) - edges[:, 1] * (-corners[:, 0]) >= 0)
    mid = jnp.mean(corners, axis=0)
    phi_mid = jnp.arctan2(mid[1], mid[0])
    turn = jnp.arctan2(corners[:, 1], corners[:, 0]) - phi_mid
    rel = jnp.arctan2(jnp.sin(turn), jnp.cos(turn))  # wrapped to (-pi, pi]
    lo, hi = jnp.min(rel) - 1e-6, jnp.max(rel) + 1e-6

    def fan(start, span, points):
        step = span / (points - 1 if points > 1 else 1)
        # each chord's triangle from the center has the area of its sector: radius^2 sin(step) = step
        ratio = jnp.where(step > 1e-4, step / jnp.sin(jnp.where(step > 1e-4, step, 1.0)), 1.0)
        angles = start + step * jnp.arange(points)
        return jnp.sqrt(ratio) * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)

    full = fan(0.0, 2 * jnp.pi * n / (n + 1), n + 1)
    sector = jnp.concatenate([jnp.zeros((1, 2)), fan(phi_mid + lo, hi - lo, n)], axis=0)
    w = jnp.where(center_inside, full, sector)
    return center_local[None, :] + from_circle(w)


def _sphere_depth(rel, k, direction):
    """Depth along the view axis where `direction` (view-axis component 1) first meets the
    sphere (its closest approach when it grazes past)."""
    b = jnp.dot(direction, rel)
    a = jnp.dot(direction, direction)
    disc = b * b - a * k
    return (b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a


# ---------------------------------------------------------------------------------------------


class _Geometry(NamedTuple):
    view: _View
    tri: _Triangles | None
    sph: _Spheres | None
    n_tri: int  # triangles in the tables (global ids: triangles first, then spheres)
    n_edges: int  # half-planes per primitive region (triangles are padded with always-inside ones)
    n_layers: int


def _triangle_planes(g: _Geometry, rows, xy):
    """Edge half-planes of triangles (their `_Triangles.planes` rows) in pixel-local coordinates,
    scaled to distances in pixels, padded to `n_edges`."""
    planes = rows.at[..., 2].add(xy[0] * rows[..., 0] + xy[1] * rows[..., 1])
    norm = jnp.linalg.norm(planes[..., :2], axis=-1, keepdims=True)
    planes = planes / jnp.where(norm > 0, norm, 1.0)
    pad = jnp.broadcast_to(jnp.array(_INSIDE, jnp.float32), planes.shape[:-2] + (g.n_edges - 3, 3))
    return jnp.concatenate([planes, pad], axis=-2)


def _sphere_planes(g: _Geometry, centers, chols, visible, xy, n_vertices: int):
    local = centers - xy[None, :]
    polys = jax.vmap(lambda c, l: _sphere_polygon(c, l, n_vertices))(local, chols)
    planes = jax.vmap(polygon_planes)(polys)
    return jnp.where(visible[:, None, None], planes, jnp.array(_OUTSIDE)[None, None, :])


class _Candidates(NamedTuple):
    order: jax.Array  # (K,) global ids of the nearest primitives that may overlap the pixel (depth at its center)
    active: jax.Array  # (K,) the slot holds one
    overlapping: jax.Array  # primitives that may overlap the pixel
    simple: jax.Array  # none overlaps, or one covers it wholly and is in front of every other that overlaps
    front: jax.Array  # that one (-1 if none)


def _inverse_depth_rows(g: _Geometry, ids, directions):
    """Each primitive's plane as inverse depth, ``1 / depth = dot(u, d)`` for a direction d
    (view-axis component 1): exact for a triangle (affine on the film), a sphere's tangent plane
    where directions[i] meets it (or passes closest)."""
    u = None
    if g.tri is not None:
        k = jnp.clip(ids, 0, g.n_tri - 1)
        det = g.tri.det[k]
        u = g.tri.depth_normal[k] / jnp.where(det != 0, det, 1.0)[:, None]
    if g.sph is not None:
        k = jnp.clip(ids - g.n_tri, 0, g.sph.center.shape[0] - 1)
        rel = g.sph.rel[k]
        t = jax.vmap(_sphere_depth)(rel, g.sph.k[k], directions)
        p = t[:, None] * directions
        n = p - rel  # outward normal (unnormalized); the tangent plane is dot(n, q) = dot(n, p)
        np_ = jnp.sum(n * p, axis=1)
        u_s = n / jnp.where(np_ != 0, np_, 1.0)[:, None]
        u = u_s if u is None else jnp.where((ids >= g.n_tri)[:, None], u_s, u)
    return u


def _candidates(g: _Geometry, xy) -> _Candidates:
    """Which primitives may overlap the pixel, and whether one covers it wholly in front of all
    the others, from tests at the pixel's corners: no clipping, so every pixel can afford it."""
    corners = jnp.array(_CORNERS, jnp.float32)
    view = g.view
    centre_dir = _direction(view, xy[0], xy[1])
    corner_dirs = centre_dir[None, :] + corners[:, 0:1] * view.du[None, :] + corners[:, 1:2] * view.dv[None, :]
    overlaps, covers = [], []
    if g.tri is not None:
        planes = _triangle_planes(g, g.tri.planes, xy)[:, :3]  # (T, 3, 3)
        f = planes[:, :, None, 0] * corners[None, None, :, 0] + planes[:, :, None, 1] * corners[None, None, :, 1] + planes[:, :, None, 2]
        overlaps.append(~jnp.any(jnp.all(f < 0, axis=2), axis=1))  # no edge has every corner outside
        covers.append(jnp.all(f >= 0, axis=(1, 2)))
    if g.sph is not None:
        s = g.sph
        l11, l21, l22 = s.chol[:, 0:1], s.chol[:, 1:2], s.chol[:, 2:3]
        rel = corners[None] - (s.center - xy[None, :])[:, None, :]  # (S, 4, 2)
        w = jnp.stack([l11 * rel[..., 0] + l21 * rel[..., 1], l22 * rel[..., 1]], axis=-1)  # the ellipse as a unit circle
        covers.append(s.visible & jnp.all(jnp.sum(w * w, axis=-1) <= 1.0, axis=1))
        overlaps.append(s.visible & (jax.vmap(_distance_to_quad)(w) <= 1.0))
    overlap, cover = jnp.concatenate(overlaps), jnp.concatenate(covers)
    n_prims = overlap.shape[0]
    ids = jnp.arange(n_prims)
    inv_depth = _inverse_depth_rows(g, ids, jnp.broadcast_to(centre_dir, (n_prims, 3))) @ corner_dirs.T  # (P, 4)
    centre_inv = jnp.mean(inv_depth, axis=1)  # affine: the mean of the corners is the center
    # the candidates to resolve: the overlapping ones nearest at the center
    rank = jnp.where(overlap, -centre_inv, jnp.inf)
    neg_rank, order = jax.lax.top_k(-rank, g.n_layers)
    active = jnp.isfinite(neg_rank)
    # the whole pixel is one primitive's if it covers it and is in front of every other's plane at
    # all four corners (inverse depth is affine, so then across the whole square)
    front_score = jnp.where(cover, jnp.min(inv_depth, axis=1), -jnp.inf)
    front = jnp.argmax(front_score)
    nearest = inv_depth  # a triangle's plane; for a sphere, its nearest point's depth (center depth - radius)
    if g.sph is not None:
        sph_near = 1.0 / jnp.maximum(g.sph.rel @ view.forward - g.sph.radius, 1e-30)
        nearest = nearest.at[g.n_tri:].set(jnp.broadcast_to(sph_near[:, None], (sph_near.shape[0], 4)))
    ahead = jnp.all(inv_depth[front][None, :] > nearest, axis=1) | (ids == front) | ~overlap
    any_overlap = jnp.any(overlap)
    simple = ~any_overlap | (cover[front] & jnp.all(ahead))
    return _Candidates(order, active, jnp.sum(overlap), simple, jnp.where(any_overlap & cover[front], front, -1))


def _distance_to_quad(quad):
    """Distance from the origin to the convex counter-clockwise quadrilateral `quad` (4, 2) (0 inside)."""
    e = jnp.roll(quad, -1, axis=0) - quad
    inside = jnp.all(e[:, 0] * (-quad[:, 1]) - e[:, 1] * (-quad[:, 0]) >= 0)
    t = jnp.clip(-jnp.sum(quad * e, axis=1) / jnp.maximum(jnp.sum(e * e, axis=1), 1e-30), 0.0, 1.0)
    closest = quad + t[:, None] * e
    return jnp.where(inside, 0.0, jnp.sqrt(jnp.min(jnp.sum(closest * closest, axis=1))))


def _region_planes(g: _Geometry, ids, xy, beam: BeamOptions):
    """Half-planes (K, n_edges, 3), pixel-local, of the primitives `ids`."""
    planes = _triangle_planes(g, g.tri.planes[jnp.clip(ids, 0, g.n_tri - 1)], xy) if g.tri is not None else None
    if g.sph is not None:
        s, k = g.sph, jnp.clip(ids - g.n_tri, 0, g.sph.center.shape[0] - 1)
        sph_planes = _sphere_planes(g, s.center[k], s.chol[k], s.visible[k], xy, beam.sphere_vertices)
        planes = sph_planes if planes is None else jnp.where((ids >= g.n_tri)[:, None, None], sph_planes, planes)
    return planes


def _subtract(pieces, counts, planes, on, n_keep: int):
    """Pieces minus the convex region `planes` (where `on`): (pieces, counts, area dropped)."""
    cap = pieces.shape[1]
    areas_of = jax.vmap(lambda p, n: polygon_area_centroid(p, n)[0])
    _, _, outside, n_out, ovf = jax.vmap(lambda p, n: split_polygon(p, n, planes))(pieces, counts)
    outside, n_out = outside.reshape(-1, cap, 2), n_out.reshape(-1)
    a_out = areas_of(outside, n_out)
    kept_area, kept = jax.lax.top_k(a_out, n_keep)  # the largest pieces stay; the rest is lost
    lost = jnp.sum(a_out) - jnp.sum(kept_area) + jnp.sum(jnp.where(ovf, areas_of(pieces, counts), 0.0))
    new_counts = jnp.where(kept_area > 0, n_out[kept], 0)
    return jnp.where(on, outside[kept], pieces), jnp.where(on, new_counts, counts), jnp.where(on, lost, 0.0)


def _resolve(g: _Geometry, xy, cand: _Candidates, beam: BeamOptions):
    """Exact visibility of the candidates (`cand.order`) inside the pixel, for planar primitives: primitive X is
    seen where it covers the pixel minus, for every other Y, the part of Y's region where Y's plane
    is in front of X's (inverse depth is affine on the film, so that part is convex: Y's region
    and one half-plane). Depth order may change inside the pixel (a panel standing on a floor,
    primitives that cross), and there is no sort. Spheres enter with their tangent plane where the
    centroid of their coverage looks. Returns the candidates' visible areas (K,), the pixel-local
    centroids (K, 2) of their visible parts, the uncovered area and the unresolved area."""
    cap, n_keep = beam.vertices, beam.pieces
    view = g.view
    ids = cand.order
    planes = _region_planes(g, ids, xy, beam)
    covered, n_covered, _ = jax.vmap(lambda pl: _clip_all(_square(cap), jnp.int32(4), pl))(planes)
    area, centroid = jax.vmap(polygon_area_centroid)(covered, n_covered)
    on = cand.active & (area > 0)
    u = _inverse_depth_rows(g, ids, _direction(view, xy[0] + centroid[:, 0:1], xy[1] + centroid[:, 1:2]))  # (K, 3)
    centre_dir = _direction(view, xy[0], xy[1])
    n_slots = ids.shape[0]
    # the ordered pairs (x, y), x != y, by max(x, y): the first n (n - 1) are those of the first n
    # slots, so the loop runs only over the pairs of the candidates there are (active come first)
    pairs = jnp.array(sorted(((x, y) for x in range(n_slots) for y in range(n_slots) if x != y), key=lambda q: max(q)),
                      jnp.int32).reshape(-1, 2)
    n_on = jnp.sum(on.astype(jnp.int32))
    pieces = jnp.zeros((n_slots, n_keep, cap, 2), jnp.float32).at[:, 0].set(covered)
    counts = jnp.zeros((n_slots, n_keep), jnp.int32).at[:, 0].set(n_covered)

    def minus(state):
        p, pieces, counts, lost = state
        x, y = pairs[p, 0], pairs[p, 1]
        v = u[y] - u[x]  # Y is in front of X where dot(v, d) > 0
        plane = jnp.stack([jnp.dot(v, view.du), jnp.dot(v, view.dv), jnp.dot(v, centre_dir)])
        norm = jnp.hypot(plane[0], plane[1])
        tie = jnp.array([0.0, 0.0, 1.0]) * jnp.where(y < x, 1.0, -1.0)  # coplanar: the lower slot in front
        plane = jnp.where(norm > 0, plane / jnp.where(norm > 0, norm, 1.0), jnp.where(plane[2] != 0, plane, tie))
        region = jnp.concatenate([planes[y], plane[None, :]])
        new_pieces, new_counts, dropped = _subtract(pieces[x], counts[x], region, on[x] & on[y], n_keep)
        return p + 1, pieces.at[x].set(new_pieces), counts.at[x].set(new_counts), lost.at[x].add(dropped)

    state = (jnp.int32(0), pieces, counts, jnp.zeros(n_slots, jnp.float32))
    if n_slots > 1:
        _, pieces, counts, lost = jax.lax.while_loop(lambda st: st[0] < n_on * (n_on - 1), minus, state)
    else:
        lost = state[3]
    a, c = jax.vmap(jax.vmap(polygon_area_centroid))(pieces, counts)
    areas = jnp.where(on, jnp.sum(a, axis=1), 0.0)
    centroids = jnp.sum(a[..., None] * c, axis=1) / jnp.where(areas > 0, areas, 1.0)[:, None]
    rest = jnp.maximum(1.0 - jnp.sum(areas) - jnp.sum(lost), 0.0)
    unresolved = jnp.sum(lost) + jnp.where(cand.overlapping > g.n_layers, rest, 0.0)
    return areas, centroids, rest, jnp.maximum(unresolved, 0.0)


def beam_pixels(scene: SceneArrays, camera: ThinLensCamera, key, pixel_ids, options: RenderOptions = RenderOptions(),
                beam: BeamOptions = BeamOptions()):
    """Pixels `pixel_ids` (row-major; a multiple of `beam.batch` of them; negative = padding) with
    one beam each: (radiance (N, 3), unresolved area (N,), primitives overlapping (N,), capped at
    `layers`). A pure function of its inputs and `key`; a pixel's value does not depend on which
    other pixels are in the call.

    Pixels go in batches of `beam.batch`: every pixel's coverage by every primitive is computed,
    and a pixel that one primitive covers wholly (or none touches) is shaded once. The others
    (edges) are gathered and resolved `beam.edge_batch` at a time, so their cost follows their count.
    """
    check_beam_inputs(scene, camera, options)
    view = _view(camera)
    feats = scene.features
    triangles, spheres = scene.shapes["triangle"].vertices, scene.shapes["sphere"].rows
    n_tri = triangles.shape[0] if "triangle" in feats.shape_kinds else 0
    n_sph = spheres.shape[0] if "sphere" in feats.shape_kinds else 0
    tri = _triangles(view, triangles[:n_tri]) if n_tri else None
    sph = _spheres(view, spheres) if n_sph else None
    n_edges = max(3 if n_tri else 0, beam.sphere_vertices + 1 if n_sph else 0)
    g = _Geometry(view, tri, sph, n_tri, n_edges, min(beam.layers, n_tri + n_sph))
    width, height = camera.width, camera.height
    n_pixels = width * height
    batch = beam.batch
    if pixel_ids.shape[0] % batch:
        raise ValueError(f"beam_pixels: {pixel_ids.shape[0]} pixel ids is not a multiple of BeamOptions.batch ({batch})")
    unsupported = jnp.any(sph.unsupported) if sph is not None else jnp.bool_(False)

    def shade(pid, slot, prim, film_xy, n_points):
        ctx = Context(pixel_seed(key, pid), jnp.float32(0.0))
        o, d = camera.generate_ray(film_xy[0], film_xy[1])
        node = Node(jnp.uint32(0), jnp.asarray(slot, jnp.uint32), jnp.uint32(n_points), jnp.uint32(ROOT_DIMENSION))
        return trace(scene, o, d, ctx, node, options, prim)

    def pixel_xy(pid):
        return jnp.stack([(pid % width).astype(jnp.float32) + 0.5, (pid // width).astype(jnp.float32) + 0.5])

    def simple_pixel(pid, cand: _Candidates):  # wholly covered by a primitive in front of all others, or by none
        radiance = shade(pid, 0, cand.front, pixel_xy(pid), 1)
        return jnp.where(cand.front >= 0, radiance, scene.background), jnp.float32(0.0)

    def edge_pixel(pid, cand: _Candidates):
        xy = pixel_xy(pid)
        areas, centroids, rest, unresolved = _resolve(g, xy, cand, beam)
        radiance = jax.vmap(lambda j, prim, c: shade(pid, j, prim, xy + c, g.n_layers))(
            jnp.arange(g.n_layers), cand.order, centroids)
        value = jnp.sum(jnp.where((areas > 0)[:, None], areas[:, None] * radiance, 0.0), axis=0) + rest * scene.background
        return value, unresolved

    def one_batch(pids):
        pids = jnp.clip(pids, 0, n_pixels - 1)
        if g.n_layers == 0:  # an empty scene
            return jnp.broadcast_to(scene.background, (batch, 3)), jnp.zeros(batch), jnp.zeros(batch, jnp.int32)
        cand = jax.vmap(lambda p: _candidates(g, pixel_xy(p)))(pids)
        value, unresolved = jax.vmap(simple_pixel)(pids, cand)
        n_edge = jnp.sum(~cand.simple)
        # edge pixels first, grouped by their number of candidates (a round loops over the pairs of its most)
        n_active = jnp.sum(cand.active.astype(jnp.int32), axis=1)
        order = jnp.argsort(jnp.where(cand.simple, g.n_layers + 1, n_active), stable=True)
        step = beam.edge_batch

        def edge_round(state):
            r, value, unresolved = state
            at = order[r * step + jnp.arange(step)]
            real = r * step + jnp.arange(step) < n_edge
            v, u = jax.vmap(edge_pixel)(pids[at], jax.tree.map(lambda a: a[at], cand))
            value = value.at[at].set(jnp.where(real[:, None], v, value[at]))
            unresolved = unresolved.at[at].set(jnp.where(real, u, unresolved[at]))
            return r + 1, value, unresolved

        _, value, unresolved = jax.lax.while_loop(lambda st: st[0] * step < n_edge, edge_round,
                                                  (jnp.int32(0), value, unresolved))
        unresolved = jnp.where(unsupported, 1.0, unresolved)
        return value, jnp.minimum(unresolved, 1.0), jnp.minimum(cand.overlapping, g.n_layers)

    values, unresolved, used = jax.lax.map(one_batch, pixel_ids.reshape(-1, batch))
    flat = lambda a: a.reshape((-1,) + a.shape[2:])
    return flat(values), flat(unresolved), flat(used)


def padded_pixel_ids(n_pixels: int, batch: int):
    """Row-major ids 0 .. n_pixels - 1, padded with -1 to a multiple of `batch`."""
    n = -(-n_pixels // batch) * batch
    return jnp.where(jnp.arange(n) < n_pixels, jnp.arange(n, dtype=jnp.int32), -1)


def render_beams(scene: SceneArrays, camera: ThinLensCamera, key, options: RenderOptions = RenderOptions(),
                 beam: BeamOptions = BeamOptions()) -> BeamImage:
    """The whole image with one beam per pixel (see `beam_pixels`; jit / vmap it).

    `options` sets the shading of the visible surfaces (max_depth, min_throughput, light_samples,
    glossy_samples, sampler); its spp and filter play no part (the pixel's box is integrated)."""
    n_pixels = camera.width * camera.height
    values, unresolved, used = beam_pixels(scene, camera, key, padded_pixel_ids(n_pixels, beam.batch), options, beam)
    shape = lambda a: a[:n_pixels].reshape((camera.height, camera.width) + a.shape[1:])
    return BeamImage(shape(values), shape(unresolved), shape(used))


def check_beam_inputs(scene: SceneArrays, camera: ThinLensCamera, options: RenderOptions):
    """Refuse what beam tracing does not model, naming the setting (raises JaxrtError)."""
    if camera.thin_lens:
        raise JaxrtError("beam tracing renders through a pinhole: set the camera's aperture to 0 "
                         "(depth of field needs lens samples; render with rays instead)")
    if hasattr(scene.accel, "instance_mesh"):
        raise JaxrtError("beam tracing reads the scene's flattened triangles: this scene shares its mesh instances "
                         "(set [render] instancing = \"flatten\", or --instancing flatten)")
    if scene.features.has_motion:
        raise JaxrtError("beam tracing renders static scenes: this scene has moving primitives "
                         "(motion blur needs time samples; render with rays instead)")
    if scene.features.has_environment_map:
        raise JaxrtError("beam tracing shows missed pixels the background: an environment map is not supported with beams")
    if options.integrator != "cook":
        raise JaxrtError("beam tracing shades what it sees with the cook integrator's ray trees: "
                         f"RenderOptions.integrator must be 'cook', got {options.integrator!r}")
    if options.filter != "box":
        raise JaxrtError(f"beam tracing integrates the pixel's box: RenderOptions.filter must be 'box', got {options.filter!r}")
    others = set(scene.features.shape_kinds) - set(BEAM_KINDS)
    if others:
        raise JaxrtError(f"beam tracing covers pixels analytically by {' and '.join(BEAM_KINDS)} only: this scene has "
                         f"{', '.join(sorted(others))} (render with rays instead)")
    if "sphere" not in scene.features.shape_kinds:
        return
    try:  # concrete inputs only: under jit the pixels are marked unresolved instead
        spheres = np.asarray(scene.shapes["sphere"].rows, np.float64)
        rel = spheres[:, :3] - np.asarray(camera.position, np.float64)
        forward = np.asarray(camera.basis()[0], np.float64)
    except jax.errors.TracerArrayConversionError:
        return
    bad = np.nonzero(np.abs(rel @ forward) <= spheres[:, 3])[0]
    if len(bad):
        raise JaxrtError(f"beam tracing needs every sphere wholly in front of or behind the camera: sphere {int(bad[0])} "
                         "crosses the camera's plane (or holds the camera)")


@dataclass
class BeamRender:
    """What `render_beams_host` produced; a Ctrl-C keeps the finished batches (`complete` False)."""

    image: np.ndarray  # (H, W, 3); pixels not rendered are 0
    unresolved: np.ndarray  # (H, W)
    done: np.ndarray  # (H, W) bool
    compile_seconds: float
    render_seconds: float
    batches_done: int
    batches_total: int
    interrupted: bool

    @property
    def complete(self) -> bool:
        return bool(self.done.all())


def render_beams_host(scene: SceneArrays, camera: ThinLensCamera, key, options: RenderOptions = RenderOptions(),
                      beam: BeamOptions = BeamOptions(), *, progress: bool = False, on_batch=None) -> BeamRender:
    """`render_beams` batch by batch on the host: one compile (timed apart; 0 when a program for
    the same shapes and options is reused), a progress bar, and Ctrl-C keeps the batches already
    done. `on_batch(done, total)` follows each batch."""
    import time

    check_beam_inputs(scene, camera, options)
    n_pixels = camera.width * camera.height
    ids = np.asarray(padded_pixel_ids(n_pixels, beam.batch)).reshape(-1, beam.batch)
    t0 = time.perf_counter()
    # the renderer's program cache: a re-render or manifest replay of the same shapes compiles nothing
    fn = lambda a, cam, k, i: beam_pixels(a, cam, k, i, options, beam)
    program = compile_program("beam_pixels", fn, (scene, camera, key, jnp.asarray(ids[0])), (False,) * 4,
                              resolve_devices(None), (options, beam))
    compile_seconds = time.perf_counter() - t0
    image = np.zeros((n_pixels, 3), np.float32)
    unresolved = np.zeros(n_pixels, np.float32)
    done = np.zeros(n_pixels, bool)

    def fold(batch_ids, out):
        keep = batch_ids >= 0
        image[batch_ids[keep]] = np.asarray(out[0])[keep]
        unresolved[batch_ids[keep]] = np.asarray(out[1])[keep]
        done[batch_ids[keep]] = True

    with HostLoop(progress, len(ids), "batch", "beams", on_step=on_batch) as loop:
        pipelined(ids, lambda batch_ids: program(scene, camera, key, jnp.asarray(batch_ids)), fold, loop.step)
    shape = (camera.height, camera.width)
    return BeamRender(image.reshape(shape + (3,)), unresolved.reshape(shape), done.reshape(shape), compile_seconds,
                      loop.seconds, loop.done, len(ids), loop.interrupted)


def beam_options_from_args(items) -> BeamOptions:
    """BeamOptions from ``NAME=VALUE`` strings (the CLI's --beam-option), naming a bad one."""
    fields = {f: getattr(BeamOptions(), f) for f in BeamOptions.__dataclass_fields__}
    values = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in fields:
            raise JaxrtError(f"--beam-option {item!r}: expected NAME=VALUE with NAME one of {', '.join(fields)}")
        try:
            values[name] = int(text)
        except ValueError:
            raise JaxrtError(f"--beam-option {name}: expected an integer, got {text!r}") from None
    try:
        return BeamOptions(**values)
    except ValueError as e:
        raise JaxrtError(f"--beam-option: {e}") from None
