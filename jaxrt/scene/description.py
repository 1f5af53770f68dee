"""The scene description: plain Python dataclasses, validated, shared by files and the builder API.

Every field is checked when an object is made; a scene loaded from a file reports errors with
the file and key path (``scenes/x.toml: shapes[2].radius: expected a positive number``), one
built in Python with ``<python>`` and the class and field.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Union

import numpy as np

from jaxrt.errors import SceneError
from jaxrt.geometry import transform as tf
from jaxrt.accel import accel_parameters
from jaxrt.options import BVH_SPLITS, RENDER_TABLE, checker, implied_accel, table_setting
from jaxrt.geometry.volumes import VOLUME_KINDS
from jaxrt.io.mesh import NORMAL_WEIGHTINGS
import jaxrt.validate as v
from jaxrt.shading.lights import AREA_LIGHT_KINDS

FOV_AXES = ("x", "y")


class _Validated:
    """Mixin: `_SPEC` maps each field to a validator; `__post_init__` runs them."""

    _SPEC: ClassVar[dict[str, Any]] = {}

    def __post_init__(self):
        for name, check in self._SPEC.items():
            object.__setattr__(self, name, check(getattr(self, name), f"<python>: {type(self).__name__}.{name}"))
        self._check(f"<python>: {type(self).__name__}")

    def _check(self, where: str) -> None:
        """Cross-field checks; `where` names the object."""

    @classmethod
    def from_dict(cls, d, where: str, **extra):
        """Build from a parsed table; unknown and missing keys are reported with `where.key`."""
        if not isinstance(d, dict):
            raise SceneError(where, f"expected a table, got {type(d).__name__} {d!r}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        known = set(cls._SPEC)
        unknown = sorted(set(d) - known)
        if unknown:
            raise SceneError(f"{where}.{unknown[0]}", f"unknown key; expected one of {', '.join(sorted(known))}")
        kwargs = dict(extra)
        for name in known:
            f = fields[name]
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            if name not in d:
                if required:
                    raise SceneError(f"{where}.{name}", "missing required key")
                continue
            kwargs[name] = cls._SPEC[name](d[name], f"{where}.{name}")
        try:
            obj = cls.__new__(cls)
            for name, f in fields.items():
                if name in kwargs:
                    value = kwargs[name]
                elif f.default is not dataclasses.MISSING:
                    value = f.default
                else:
                    value = f.default_factory()
                object.__setattr__(obj, name, value)
        except Exception as e:  # pragma: no cover - defensive
            raise SceneError(where, str(e)) from e
        obj._check(where)
        return obj


@dataclass(frozen=True)
class Camera(_Validated):
    """Thin-lens camera. `fov` is the full field of view in degrees along image axis `fov_axis`.

    The lens is either `aperture` (radius, world units) or `f_number` with `focal_length` (radius
    = focal_length / (2 f_number)); 0 is a pinhole. `focus_distance` (along the view direction)
    defaults to the distance to `look_at`. `shutter` = (open, close) within the motion interval
    [0, 1] over which shapes move from `transform` to `transform_end`.
    """

    position: tuple = (0.0, 0.0, 5.0)
    look_at: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    fov: float = 40.0
    fov_axis: str = "y"
    width: int = 320
    height: int = 240
    aperture: float | None = None
    f_number: float | None = None
    focal_length: float | None = None
    focus_distance: float | None = None
    shutter: tuple = (0.0, 1.0)

    _SPEC: ClassVar = dict(
        aperture=v.optional(lambda x, w: v.number(x, w, minimum=0.0)),
        f_number=v.optional(lambda x, w: v.number(x, w, positive=True)),
        focal_length=v.optional(lambda x, w: v.number(x, w, positive=True)),
        focus_distance=v.optional(lambda x, w: v.number(x, w, positive=True)),
        shutter=lambda x, w: v.vector(2)(x, w),
        position=v.vec3, look_at=v.vec3, up=v.direction3,
        fov=lambda x, w: v.number(x, w, positive=True, maximum=179.0),
        fov_axis=v.choice(FOV_AXES),
        width=lambda x, w: v.integer(x, w, minimum=1),
        height=lambda x, w: v.integer(x, w, minimum=1),
    )

    def _check(self, where):
        f = [b - a for a, b in zip(self.position, self.look_at)]
        if math.sqrt(sum(c * c for c in f)) == 0:
            raise SceneError(f"{where}.look_at", "must differ from position")
        cross = (f[1] * self.up[2] - f[2] * self.up[1], f[2] * self.up[0] - f[0] * self.up[2], f[0] * self.up[1] - f[1] * self.up[0])
        if math.sqrt(sum(c * c for c in cross)) <= 1e-9 * math.sqrt(sum(c * c for c in f)) * math.sqrt(sum(c * c for c in self.up)):
            raise SceneError(f"{where}.up", "must not be parallel to the viewing direction (look_at - position)")
        if self.aperture is not None and (self.f_number is not None or self.focal_length is not None):
            raise SceneError(f"{where}.aperture", "give either aperture or f_number with focal_length, not both")
        if (self.f_number is None) != (self.focal_length is None):
            raise SceneError(f"{where}.{'focal_length' if self.focal_length is None else 'f_number'}",
                             "f_number and focal_length go together")
        lo, hi = self.shutter
        if not 0.0 <= lo <= hi <= 1.0:
            raise SceneError(f"{where}.shutter", f"expected [open, close] with 0 <= open <= close <= 1, got {list(self.shutter)}")

    @property
    def lens_radius(self) -> float:
        if self.f_number is not None:
            return self.focal_length / (2.0 * self.f_number)
        return self.aperture or 0.0

    @property
    def focus(self) -> float:
        if self.focus_distance is not None:
            return self.focus_distance
        return math.sqrt(sum((b - a) ** 2 for a, b in zip(self.position, self.look_at)))


@dataclass(frozen=True)
class Material(_Validated):
    """Whitted-style material; all colors are linear RGB reflectances in [0, 1] (emission is radiance).

    * ``diffuse``: Lambertian albedo (BRDF albedo / pi).
    * ``specular`` and ``exponent``: normalized Phong highlight from point lights,
      BRDF ``specular * (exponent + 2) / (2 pi) * cos^exponent(alpha)``, alpha the angle to
      the mirror direction (energy conserving: albedo <= specular).
    * ``mirror``: perfect mirror reflectance (a reflected ray).
    * ``glossy``: blurred mirror reflectance: reflected rays drawn from the Phong lobe
      ``(exponent + 1) / (2 pi) cos^exponent(alpha)`` about the mirror direction, each carrying
      ``glossy`` (directions below the surface carry nothing). The mirror is its limit as
      exponent -> infinity. It reflects what the rays see (emitters and area lights included).
    * ``transmission`` and ``ior``: dielectric; Fresnel-weighted reflected and refracted rays.
    * ``emission``: emitted radiance, seen by camera and secondary rays.
    * ``texture``: name of a texture in ``[textures]``; it multiplies ``diffuse`` at the hit's (u, v).
    """

    diffuse: tuple = (0.8, 0.8, 0.8)
    specular: tuple = (0.0, 0.0, 0.0)
    exponent: float = 32.0
    mirror: tuple = (0.0, 0.0, 0.0)
    transmission: tuple = (0.0, 0.0, 0.0)
    ior: float = 1.5
    emission: tuple = (0.0, 0.0, 0.0)
    glossy: tuple = (0.0, 0.0, 0.0)
    texture: str | None = None

    _SPEC: ClassVar = dict(
        texture=v.optional(v.string),
        diffuse=v.color, specular=v.color,
        exponent=lambda x, w: v.number(x, w, minimum=0.0),
        mirror=v.color, transmission=v.color, glossy=v.color,
        ior=lambda x, w: v.number(x, w, positive=True),
        emission=v.color,
    )

    def _check(self, where):
        for c, name in enumerate("RGB"):
            total = self.diffuse[c] + self.specular[c] + self.mirror[c] + self.glossy[c] + self.transmission[c]
            if total > 1.0 + 1e-6:
                raise SceneError(where, f"diffuse + specular + mirror + glossy + transmission is {total:g} in channel {name}; "
                                 "it must be <= 1 or the material creates energy")

    @property
    def is_dielectric(self) -> bool:
        return any(t > 0 for t in self.transmission)


TEXTURE_TYPES = ("checker", "sine", "image")
QUAD_LIGHT_SAMPLING = ("area", "solid_angle")
RIGHT_ANGLE_COSINE = 1e-6  # a quad light's edges this close to perpendicular make a rectangle


@dataclass(frozen=True)
class Texture(_Validated):
    """A color over surface coordinates (u, v), repeated with period 1 after scaling by `scale`.

    * ``checker``: squares of `color_a` and `color_b`, `frequency` per unit of (u, v); the edges
      are blended over `smoothness` (a fraction of a square, 0 = sharp), so that derivatives see
      them move.
    * ``sine``: ``color_a + (color_b - color_a) * (0.5 + 0.5 sin(2 pi f u) sin(2 pi f v))``.
    * ``image``: the pixels of `file` (PNG: sRGB, decoded to linear; EXR: linear), bilinear
      filtering, v up (row 0 of the image is v = 1).

    Quads have (u, v) along ``edge_u`` and ``edge_v`` in [0, 1]; spheres longitude / latitude;
    meshes the file's texture coordinates (or ``uvs`` given inline).
    """

    type: str = "checker"
    color_a: tuple = (0.9, 0.9, 0.9)
    color_b: tuple = (0.1, 0.1, 0.1)
    frequency: float = 8.0
    smoothness: float = 0.1
    scale: tuple = (1.0, 1.0)
    file: str | None = None

    _SPEC: ClassVar = dict(
        type=v.choice(TEXTURE_TYPES), color_a=v.color, color_b=v.color,
        frequency=lambda x, w: v.number(x, w, positive=True),
        smoothness=lambda x, w: v.number(x, w, minimum=0.0, maximum=1.0),
        scale=lambda x, w: v.vector(2)(x, w), file=v.optional(v.string),
    )

    def _check(self, where):
        if (self.type == "image") != (self.file is not None):
            raise SceneError(where, "an image texture needs `file`, and only image textures take one")


@dataclass(frozen=True)
class PointLight(_Validated):
    """Isotropic point light; `intensity` in W/sr per channel (radiance falls off as 1/r^2)."""

    position: tuple = (0.0, 5.0, 0.0)
    intensity: tuple = (10.0, 10.0, 10.0)
    _SPEC: ClassVar = dict(position=v.vec3, intensity=v.color)


@dataclass(frozen=True)
class QuadLight(_Validated):
    """Parallelogram area light ``corner + s edge_u + t edge_v``, emitting `radiance` (W/(sr m^2) per
    channel) from its front side, the side edge_u x edge_v points to. Visible to all rays.

    `sampling`: how its light samples are drawn. ``area`` (uniform over the quad) costs least;
    ``solid_angle`` (a rectangle only: edges at right angles) draws directions uniformly in the
    solid angle it subtends wherever that is at least `shading.lights.MIN_SPHERICAL_SOLID_ANGLE`,
    which removes the noise of distance and slant near a large or close light (measured:
    experiments/light_sampling.py) at some cost per sample."""

    corner: tuple = (-0.5, 2.0, -0.5)
    edge_u: tuple = (1.0, 0.0, 0.0)
    edge_v: tuple = (0.0, 0.0, 1.0)
    radiance: tuple = (5.0, 5.0, 5.0)
    sampling: str = "area"
    _SPEC: ClassVar = dict(corner=v.vec3, edge_u=v.direction3, edge_v=v.direction3, radiance=v.color,
                           sampling=v.choice(QUAD_LIGHT_SAMPLING))

    def _check(self, where):
        Quad._check(self, where)
        if self.sampling == "solid_angle":
            u, w = np.asarray(self.edge_u, np.float64), np.asarray(self.edge_v, np.float64)
            cos = abs(np.dot(u, w)) / (np.linalg.norm(u) * np.linalg.norm(w))
            if cos > RIGHT_ANGLE_COSINE:
                raise SceneError(f"{where}.sampling", f'"solid_angle" samples a rectangle: edge_u and edge_v must be at '
                                 f"right angles (the cosine between them is {cos:.3g}); use \"area\" for this parallelogram")

    @property
    def device_kind(self) -> str:
        """The `shading.lights.AREA_LIGHTS` kind that packs and samples it."""
        return "rectangle" if self.sampling == "solid_angle" else "quad"


@dataclass(frozen=True)
class DiskLight(_Validated):
    """Disk area light emitting `radiance` from the side `normal` points to. Sampled exactly (by
    area), and seen by rays as exactly that disk."""

    center: tuple = (0.0, 2.0, 0.0)
    normal: tuple = (0.0, -1.0, 0.0)
    radius: float = 0.5
    radiance: tuple = (5.0, 5.0, 5.0)
    _SPEC: ClassVar = dict(center=v.vec3, normal=v.direction3, radius=lambda x, w: v.number(x, w, positive=True),
                           radiance=v.color)


@dataclass(frozen=True)
class SphereLight(_Validated):
    """Spherical area light emitting `radiance` outward; sampled uniformly in the cone it subtends."""

    center: tuple = (0.0, 2.0, 0.0)
    radius: float = 0.25
    radiance: tuple = (5.0, 5.0, 5.0)
    _SPEC: ClassVar = dict(center=v.vec3, radius=lambda x, w: v.number(x, w, positive=True), radiance=v.color)


@dataclass(frozen=True)
class EnvironmentLight(_Validated):
    """Light from every direction at infinity: `radiance` (W/(sr m^2) per channel), uniform over the
    sphere, or an equirectangular map (`file`: EXR linear, PNG / JPEG decoded from sRGB; relative
    to the scene file) times `radiance`, its frame turned by `transform` (rotations only; y is the
    map's up, as in Mitsuba 3: `jaxrt.shading.environment`). It lights the scene (`light_samples`
    shadow rays to infinity per shading point: a uniform sky cosine-weighted over the hemisphere,
    a map by its luminance) and is what missed rays see. At most one per scene, and the scene's
    `background` (which lights nothing) must then be black."""

    radiance: tuple = (1.0, 1.0, 1.0)
    file: str | None = None
    transform: tuple = ()
    _SPEC: ClassVar = dict(radiance=v.color, file=v.optional(v.string), transform=lambda x, w: transform_list(x, w))

    def _check(self, where):
        if self.transform and self.file is None:
            raise SceneError(f"{where}.transform", "only an environment map (with `file`) can be turned")
        lin = tf.local_matrix(self.transform)[:3, :3]
        if not (np.allclose(lin.T @ lin, np.eye(3), atol=1e-6) and np.linalg.det(lin) > 0):
            raise SceneError(f"{where}.transform", "must be rotations only (no scale, mirror or shear)")


LIGHT_TYPES = {"point": PointLight, "quad": QuadLight, "disk": DiskLight, "sphere": SphereLight,
               "environment": EnvironmentLight}
# the area lights: the kinds `jaxrt.shading.lights` packs and samples (a light type of that name,
# or one whose `device_kind` may name it)
AREA_LIGHTS = tuple(LIGHT_TYPES[kind] for kind in AREA_LIGHT_KINDS if kind in LIGHT_TYPES)


def light_kind(light) -> str:
    """The light's `type` name (`LIGHT_TYPES`; for area lights also its `jaxrt.shading.lights` kind)."""
    return next(name for name, cls in LIGHT_TYPES.items() if type(light) is cls)


def area_lights(scene) -> list[tuple[str, object]]:
    """(device kind name, light) of the scene's area lights, in scene order (the device's row order)."""
    return [(getattr(l, "device_kind", None) or light_kind(l), l) for l in scene.lights if isinstance(l, AREA_LIGHTS)]


def _transform_step(step, where):
    if not isinstance(step, dict) or len(step) != 1:
        raise SceneError(where, f"expected a table with exactly one of translate, rotate, scale, matrix; got {step!r}")
    (kind, value), = step.items()
    w = f"{where}.{kind}"
    if kind == "translate":
        return {"translate": v.vec3(value, w)}
    if kind == "scale":
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            s = v.number(value, w)
            value = (s, s, s)
        s3 = v.vec3(value, w)
        if any(c == 0 for c in s3):
            raise SceneError(w, f"scale factors must be nonzero, got {value!r}")
        return {"scale": s3}
    if kind == "rotate":
        if not isinstance(value, dict) or set(value) != {"axis", "degrees"}:
            raise SceneError(w, f"expected a table {{axis = [x, y, z], degrees = angle}}, got {value!r}")
        return {"rotate": {"axis": v.direction3(value["axis"], f"{w}.axis"), "degrees": v.number(value["degrees"], f"{w}.degrees")}}
    if kind == "matrix":
        if not isinstance(value, (list, tuple)) or len(value) not in (3, 4):
            raise SceneError(w, "expected 3 or 4 rows of 4 numbers (an affine matrix, row-major)")
        rows = [v.vector(4)(r, f"{w}[{i}]") for i, r in enumerate(value)]
        if len(rows) == 4 and rows[3] != (0.0, 0.0, 0.0, 1.0):
            raise SceneError(f"{w}[3]", f"the last row of an affine matrix must be [0, 0, 0, 1], got {list(rows[3])}")
        lin = [r[:3] for r in rows[:3]]
        det = (lin[0][0] * (lin[1][1] * lin[2][2] - lin[1][2] * lin[2][1])
               - lin[0][1] * (lin[1][0] * lin[2][2] - lin[1][2] * lin[2][0])
               + lin[0][2] * (lin[1][0] * lin[2][1] - lin[1][1] * lin[2][0]))
        if det == 0:
            raise SceneError(w, "the matrix is singular")
        return {"matrix": tuple(rows[:3])}
    raise SceneError(w, "unknown transform; expected translate, rotate, scale or matrix")


def transform_list(value, where):
    if not isinstance(value, (list, tuple)):
        raise SceneError(where, f"expected a list of transform steps, got {value!r}")
    return tuple(_transform_step(s, f"{where}[{i}]") for i, s in enumerate(value))


_material_ref = v.optional(v.string)


@dataclass(frozen=True)
class Sphere(_Validated):
    KIND: ClassVar = "sphere"  # the primitive kind (`jaxrt.shapes.SHAPES`) whose `flatten` places it
    center: tuple = (0.0, 0.0, 0.0)
    radius: float = 1.0
    material: str | None = None
    transform: tuple = ()
    transform_end: tuple | None = None
    _SPEC: ClassVar = dict(center=v.vec3, radius=lambda x, w: v.number(x, w, positive=True), material=_material_ref,
                           transform=transform_list, transform_end=v.optional(transform_list))


@dataclass(frozen=True)
class Quad(_Validated):
    """Parallelogram ``corner + s * edge_u + t * edge_v``, s, t in [0, 1]; normal along edge_u x edge_v."""

    KIND: ClassVar = "triangle"  # two triangles (`jaxrt.shapes.triangle.flatten`)

    corner: tuple = (0.0, 0.0, 0.0)
    edge_u: tuple = (1.0, 0.0, 0.0)
    edge_v: tuple = (0.0, 0.0, 1.0)
    material: str | None = None
    transform: tuple = ()
    transform_end: tuple | None = None
    _SPEC: ClassVar = dict(corner=v.vec3, edge_u=v.direction3, edge_v=v.direction3, material=_material_ref,
                           transform=transform_list, transform_end=v.optional(transform_list))

    def _check(self, where):
        u, w = self.edge_u, self.edge_v
        cross = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
        if math.sqrt(sum(c * c for c in cross)) == 0:
            raise SceneError(f"{where}.edge_v", "edge_u and edge_v are parallel: the quad has no area")


@dataclass(frozen=True)
class Disk(_Validated):
    """Disk of `radius` about `center`, facing along `normal` (both sides are surfaces). Any
    transform applies exactly: an uneven scale or shear makes it an ellipse."""

    KIND: ClassVar = "disk"  # `jaxrt.shapes.disk`
    center: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 0.0, 1.0)
    radius: float = 1.0
    material: str | None = None
    transform: tuple = ()
    transform_end: tuple | None = None
    _SPEC: ClassVar = dict(center=v.vec3, normal=v.direction3, radius=lambda x, w: v.number(x, w, positive=True),
                           material=_material_ref, transform=transform_list, transform_end=v.optional(transform_list))


@dataclass(frozen=True)
class MeshAsset(_Validated):
    """A triangle mesh, from a file (OBJ, PLY, STL, ... through trimesh) or given inline.

    `file` is relative to the scene file. `smooth` interpolates vertex normals for shading, made
    from the faces' normals weighted by their `normals` ("area", or "angle" at the vertex as
    Mitsuba 3 does).
    """

    file: str | None = None
    vertices: tuple | None = None
    faces: tuple | None = None
    uvs: tuple | None = None  # per vertex (u, v), with `vertices`; files bring their own
    smooth: bool = False
    normals: str = "area"
    _SPEC: ClassVar = dict(file=v.optional(v.string), vertices=v.optional(lambda x, w: _rows(x, w, 3, float)),
                           faces=v.optional(lambda x, w: _rows(x, w, 3, int)),
                           uvs=v.optional(lambda x, w: _rows(x, w, 2, float)), smooth=v.boolean,
                           normals=v.choice(NORMAL_WEIGHTINGS))

    def _check(self, where):
        if (self.file is None) == (self.vertices is None):
            raise SceneError(where, "give exactly one of `file` or `vertices` (with `faces`)")
        if (self.vertices is None) != (self.faces is None):
            raise SceneError(where, "`vertices` and `faces` go together")
        if self.uvs is not None and (self.vertices is None or len(self.uvs) != len(self.vertices)):
            raise SceneError(f"{where}.uvs", "give one (u, v) per vertex, with `vertices`")
        if self.faces is not None:
            n = len(self.vertices)
            for i, f in enumerate(self.faces):
                if any(k < 0 or k >= n for k in f):
                    raise SceneError(f"{where}.faces[{i}]", f"vertex index out of range 0..{n - 1}: {list(f)}")


def _rows(value, where, width, kind):
    if not isinstance(value, (list, tuple)):
        raise SceneError(where, f"expected a list of rows of {width}")
    check = v.vector(width) if kind is float else (lambda r, w: tuple(v.integer(k, f"{w}[{j}]") for j, k in enumerate(_len(r, w, width))))
    return tuple(check(r, f"{where}[{i}]") for i, r in enumerate(value))


def _len(r, where, width):
    if not isinstance(r, (list, tuple)) or len(r) != width:
        raise SceneError(where, f"expected a list of {width} integers, got {r!r}")
    return r


@dataclass(frozen=True)
class MeshInstance(_Validated):
    """One placement of a mesh asset (by name); several instances share one asset."""

    mesh: str = ""
    material: str | None = None
    transform: tuple = ()
    transform_end: tuple | None = None
    _SPEC: ClassVar = dict(mesh=v.string, material=_material_ref, transform=transform_list,
                           transform_end=v.optional(transform_list))


@dataclass(frozen=True)
class Group(_Validated):
    """A transformed group; children without a material take the group's."""

    children: tuple = ()
    material: str | None = None
    transform: tuple = ()
    transform_end: tuple | None = None
    _SPEC: ClassVar = dict(children=lambda x, w: _shapes(x, w), material=_material_ref, transform=transform_list,
                           transform_end=v.optional(transform_list))


SHAPE_TYPES = {"sphere": Sphere, "quad": Quad, "disk": Disk, "mesh": MeshInstance, "group": Group}
Shape = Union[tuple(SHAPE_TYPES.values())]


def _shape(d, where):
    if isinstance(d, tuple(SHAPE_TYPES.values())):
        return d
    if not isinstance(d, dict):
        raise SceneError(where, f"expected a shape table, got {type(d).__name__}")
    if "type" not in d:
        raise SceneError(f"{where}.type", f"missing required key; expected one of {', '.join(SHAPE_TYPES)}")
    kind = v.choice(tuple(SHAPE_TYPES))(d["type"], f"{where}.type")
    return SHAPE_TYPES[kind].from_dict({k: x for k, x in d.items() if k != "type"}, where)


def _shapes(value, where):
    if not isinstance(value, (list, tuple)):
        raise SceneError(where, "expected a list of shapes")
    return tuple(_shape(s, f"{where}[{i}]") for i, s in enumerate(value))


def _lights(value, where):
    if not isinstance(value, (list, tuple)):
        raise SceneError(where, "expected a list of lights")
    out = []
    for i, d in enumerate(value):
        w = f"{where}[{i}]"
        if isinstance(d, tuple(LIGHT_TYPES.values())):
            out.append(d)
            continue
        if not isinstance(d, dict):
            raise SceneError(w, "expected a light table")
        kind = v.choice(tuple(LIGHT_TYPES))(d.get("type", "point"), f"{w}.type")
        out.append(LIGHT_TYPES[kind].from_dict({k: x for k, x in d.items() if k != "type"}, w))
    return tuple(out)


def _table_of(cls):
    def check(value, where):
        if not isinstance(value, dict):
            raise SceneError(where, f"expected a table of named {cls.__name__} entries")
        return {k: (x if isinstance(x, cls) else cls.from_dict(x, f"{where}.{k}")) for k, x in value.items()}

    return check


_ACCEL_PARAM_RANGES = {"empty_bonus": (0.0, 1.0), "max_storage": (1.0, None)}  # (min, max) beyond ">= 0"
_ACCEL_PARAM_CHOICES = {"volume": VOLUME_KINDS, "method": BVH_SPLITS}


def check_accel_params(accel: str, params: dict, where: str) -> dict:
    """Parameters of the acceleration structure's build, typed after their defaults (SceneError
    naming `where`.key for one the build does not have or a value it cannot take)."""
    known = accel_parameters(accel)
    out = {}
    for key, value in params.items():
        w = f"{where}.{key}"
        if key not in known:
            raise SceneError(w, f"not a parameter of accel {accel!r}; expected one of {', '.join(sorted(known)) or 'none'}")
        default = known[key]
        if isinstance(default, bool):
            out[key] = v.boolean(value, w)
        elif isinstance(default, int) or default is None:
            out[key] = v.integer(value, w, minimum=1)
        elif isinstance(default, float):
            low, high = _ACCEL_PARAM_RANGES.get(key, (0.0, None))
            out[key] = v.number(value, w, minimum=low, maximum=high)
        elif key in _ACCEL_PARAM_CHOICES:
            out[key] = v.choice(_ACCEL_PARAM_CHOICES[key])(value, w)
        else:
            out[key] = v.string(value, w)
    return out


def _table_field(key: str):
    default = table_setting(key)["default"]
    return (key, type(default), field(default_factory=dict) if isinstance(default, dict) else field(default=default))


def _check_render(self, where):
    object.__setattr__(self, "accel_params", check_accel_params(self.accel, self.accel_params, f"{where}.accel_params"))
    if self.adaptive_error > 0 and self.max_spp < self.spp:
        raise SceneError(f"{where}.max_spp", f"must be >= spp ({self.spp}) for adaptive sampling, got {self.max_spp}")
    if self.adaptive_error > 0 and self.replicates == 1 and self.sampler != "independent":
        raise SceneError(f"{where}.replicates", f"adaptive sampling with the {self.sampler} sampler needs a variance "
                         "estimate: replicates >= 2 (or 0, automatic: 4)")


def _render_from_dict(cls, d, where: str, **extra):
    """As `from_dict`, but a shorthand of one structure (bvh_split, grid_density, ...) with no
    `accel` key asks for that structure (`jaxrt.options.implied_accel`)."""
    if isinstance(d, dict) and "accel" not in d:
        try:
            implied = implied_accel(d)
        except ValueError as e:
            raise SceneError(f"{where}.accel", str(e)) from None
        if implied:
            d = {**d, "accel": implied}
    return _Validated.from_dict.__func__(cls, d, where, **extra)


# The [render] table: one key per field of `jaxrt.options.RENDER_TABLE` (RenderOptions, AccelSpec and
# AdaptiveOptions), with their defaults and limits; a new option there is a new key here.
RenderSettings = dataclasses.make_dataclass(
    "RenderSettings", [_table_field(key) for key in RENDER_TABLE], bases=(_Validated,), frozen=True,
    namespace=dict(__module__=__name__, _SPEC={key: checker(table_setting(key)) for key in RENDER_TABLE}, _check=_check_render,
                   from_dict=classmethod(_render_from_dict), __doc__="""How to render: the scene file's [render] table. Its keys are the fields of
    `RenderOptions` (samples, sampler, filter, ray counts, recursion limits), `AccelSpec` (the
    acceleration structure `accel`, with its build's parameters in `accel_params`, e.g.
    ``{"intersection_cost": 40.0}`` for the k-d tree; see `jaxrt.accel.accel_parameters`) and
    adaptive sampling (`adaptive_error` > 0 turns it on: pixels get `spp` samples first, then more
    in rounds, up to `max_spp`, until the estimated relative error of their mean is below
    `adaptive_error`); see `jaxrt.options.RENDER_TABLE`."""))


@dataclass(frozen=True)
class Scene(_Validated):
    """A whole scene. `source` is the file it came from (for messages and relative mesh paths)."""

    camera: Camera = field(default_factory=Camera)
    render: RenderSettings = field(default_factory=RenderSettings)
    background: tuple = (0.0, 0.0, 0.0)
    materials: dict = field(default_factory=dict)
    meshes: dict = field(default_factory=dict)
    textures: dict = field(default_factory=dict)
    lights: tuple = ()
    shapes: tuple = ()
    source: str = "<python>"

    _SPEC: ClassVar = dict(
        camera=lambda x, w: x if isinstance(x, Camera) else Camera.from_dict(x, w),
        render=lambda x, w: x if isinstance(x, RenderSettings) else RenderSettings.from_dict(x, w),
        background=v.color,
        materials=_table_of(Material),
        meshes=_table_of(MeshAsset),
        textures=_table_of(Texture),
        lights=_lights,
        shapes=_shapes,
    )

    def __post_init__(self):
        for name, check in self._SPEC.items():
            object.__setattr__(self, name, check(getattr(self, name), f"{self.source}: {name}"))
        self._check(self.source)

    def _check(self, where):
        if not self.shapes:
            raise SceneError(f"{where}: shapes", "the scene is empty; add at least one shape")
        skies = [i for i, light in enumerate(self.lights) if isinstance(light, EnvironmentLight)]
        if len(skies) > 1:
            raise SceneError(f"{where}: lights[{skies[1]}]", "a scene has at most one environment light")
        if skies and any(self.background):
            raise SceneError(f"{where}: background", "must be black with an environment light, which is what "
                             "missed rays see (give the sky as its radiance)")
        for name, m in self.materials.items():
            if m.texture is not None and m.texture not in self.textures:
                raise SceneError(f"{where}: materials.{name}.texture",
                                 f"no texture named {m.texture!r}; defined: {sorted(self.textures) or 'none'}")

        def walk(shapes, path, inherited):
            for i, s in enumerate(shapes):
                p = f"{path}[{i}]"
                mat = s.material if s.material is not None else inherited
                if mat is not None and mat not in self.materials:
                    raise SceneError(f"{where}: {p}.material", f"no material named {mat!r}; defined: {sorted(self.materials) or 'none'}")
                if isinstance(s, Group):
                    walk(s.children, f"{p}.children", mat)
                    continue
                if mat is None:
                    raise SceneError(f"{where}: {p}.material", "missing: give the shape (or an enclosing group) a material")
                if isinstance(s, MeshInstance) and s.mesh not in self.meshes:
                    raise SceneError(f"{where}: {p}.mesh", f"no mesh named {s.mesh!r} in [meshes]; defined: {sorted(self.meshes) or 'none'}")

        walk(self.shapes, "shapes", None)

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)
