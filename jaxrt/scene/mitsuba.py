"""Mitsuba 3 XML scenes -> a validated `Scene` (the subset docs/mitsuba.md lists).

Only what jaxrt renders the way Mitsuba does is read. Every other element, plugin type or
property is refused with the file, its line, the element and what is supported: nothing is
dropped silently. `$name` in attribute values takes `<default name=... value=...>` or a value
given to `load_mitsuba(path, defines)` (the CLI's ``--define name=value``).
"""

from __future__ import annotations

import functools
import math
import os
import re
import xml.parsers.expat
from dataclasses import dataclass, field

import numpy as np

from jaxrt.errors import SceneError
from jaxrt.geometry import transform as tf

OBJECTS = ("bsdf", "texture", "shape", "emitter", "sensor", "film", "rfilter", "sampler", "integrator")
PROPERTIES = ("float", "integer", "boolean", "string", "rgb", "spectrum", "point", "vector", "transform")
SUPPORTED = {
    "integrator": ("direct", "path"),
    "sensor": ("perspective", "thinlens"),
    "film": ("hdrfilm",),
    "rfilter": ("box", "tent", "gaussian"),
    "sampler": ("independent", "stratified", "multijitter", "ldsampler", "orthogonal"),
    "shape": ("obj", "ply", "rectangle", "cube", "sphere", "disk"),
    "bsdf": ("diffuse", "twosided", "conductor", "dielectric"),
    "texture": ("bitmap",),
}
# jaxrt's sampler for each: the expectation is the same, only the noise differs (docs/mitsuba.md)
SAMPLERS = {"independent": "independent", "stratified": "stratified", "multijitter": "stratified",
            "ldsampler": "sobol", "orthogonal": "sobol"}
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)  # Mitsuba's focal_length is in 35 mm film units (diagonal field of view)
# Mitsuba's max_depth -1 (unbounded): jaxrt traces at most this many interactions (Russian
# roulette ends paths long before: a path that survives 64 diffuse bounces of albedo 0.8 carries 6e-7)
UNBOUNDED_DEPTH = 64
# Mitsuba's named indices of refraction (its documentation's table)
IOR_NAMES = {"vacuum": 1.0, "helium": 1.00004, "hydrogen": 1.00013, "air": 1.00028, "carbon dioxide": 1.00045,
             "water": 1.3330, "acetone": 1.36, "ethanol": 1.361, "carbon tetrachloride": 1.461, "glycerol": 1.4729,
             "benzene": 1.501, "silicone oil": 1.52045, "bromine": 1.661, "water ice": 1.31, "fused quartz": 1.458,
             "pyrex": 1.470, "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046, "sodium chloride": 1.544,
             "amber": 1.55, "pet": 1.5750, "diamond": 2.419}
_SUBSTITUTE = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")


@dataclass
class Node:
    tag: str
    attrs: dict
    line: int
    children: list = field(default_factory=list)

    def describe(self) -> str:
        kind = f' type="{self.attrs["type"]}"' if "type" in self.attrs else ""
        name = f' name="{self.attrs["name"]}"' if "name" in self.attrs else ""
        return f"<{self.tag}{kind}{name}>"


def parse_xml(path: str) -> Node:
    """The file as a tree of `Node`s with their line numbers (expat: ElementTree keeps none)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise SceneError(path, "scene file not found") from None
    except IsADirectoryError:
        raise SceneError(path, "is a directory, expected a scene file (.xml)") from None
    parser = xml.parsers.expat.ParserCreate()
    root, stack = [], []

    def start(tag, attrs):
        node = Node(tag, dict(attrs), parser.CurrentLineNumber)
        (stack[-1].children if stack else root).append(node)
        stack.append(node)

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise SceneError(f"{path}:{e.lineno}", f"invalid XML: {xml.parsers.expat.ErrorString(e.code)}") from None
    return root[0]


class _Reader:
    def __init__(self, path: str, defines: dict):
        self.path = path
        self.base = os.path.dirname(os.path.abspath(path))
        self.defines = dict(defines)
        self.user_defines = set(defines)
        self.named: dict[str, Node] = {}
        self.materials: dict = {}
        self.material_of: dict[tuple, str] = {}  # (id(bsdf node), v flipped) -> material name
        self.textures: dict = {}
        self.meshes: dict = {}
        self.shapes: list = []
        self.lights: list = []

    # ------------------------------------------------------------------ errors and values
    def where(self, node: Node) -> str:
        return f"{self.path}:{node.line}: {node.describe()}"

    def fail(self, node: Node, message: str):
        raise SceneError(self.where(node), message)

    def attr(self, node: Node, key: str, default=None) -> str:
        if key not in node.attrs:
            if default is None:
                self.fail(node, f"missing attribute `{key}`")
            return default

        def sub(m):
            if m.group(1) not in self.defines:
                self.fail(node, f"${m.group(1)} is not defined (add <default name=\"{m.group(1)}\" value=...> or --define)")
            return self.defines[m.group(1)]

        return _SUBSTITUTE.sub(sub, node.attrs[key])

    def numbers(self, node: Node, text: str, count: int | None = None) -> list[float]:
        try:
            values = [float(x) for x in re.split(r"[,\s]+", text.strip()) if x]
        except ValueError:
            self.fail(node, f"expected numbers, got {text!r}")
        if count is not None and len(values) != count or not all(math.isfinite(x) for x in values):
            self.fail(node, f"expected {count} finite numbers, got {text!r}")
        return values

    def vector(self, node: Node) -> np.ndarray:
        if "value" in node.attrs:
            return np.array(self.numbers(node, self.attr(node, "value"), 3))
        return np.array([self.numbers(node, self.attr(node, k, "0"), 1)[0] for k in "xyz"])

    def color(self, node: Node) -> tuple:
        if node.tag not in ("rgb", "spectrum"):
            self.fail(node, "expected an <rgb> or <spectrum> value (a texture is supported only as a diffuse reflectance)")
        text = self.attr(node, "value")
        if node.tag == "spectrum" and ":" in text:
            self.fail(node, "spectra given per wavelength are not supported; give one value or an <rgb>")
        values = self.numbers(node, text)
        if len(values) not in (1, 3):
            self.fail(node, f"expected 1 or 3 numbers, got {text!r}")
        return tuple(values * 3) if len(values) == 1 else tuple(values)

    def transform(self, node: Node) -> np.ndarray:
        steps = []
        for c in node.children:
            if c.tag == "translate":
                steps.append(tf.translate(self.vector(c)))
            elif c.tag == "scale":
                if "value" in c.attrs:
                    s = self.numbers(c, self.attr(c, "value"))
                    if len(s) not in (1, 3):
                        self.fail(c, "expected 1 or 3 numbers")
                    s = s * 3 if len(s) == 1 else s
                else:
                    s = [self.numbers(c, self.attr(c, k, "1"), 1)[0] for k in "xyz"]
                steps.append(tf.scale(s))
            elif c.tag == "rotate":
                axis = self.vector(c)
                if not np.any(axis):
                    self.fail(c, "the rotation axis is zero")
                steps.append(tf.rotate(axis, self.numbers(c, self.attr(c, "angle"), 1)[0]))
            elif c.tag == "matrix":
                m = np.array(self.numbers(c, self.attr(c, "value")))
                if m.size not in (9, 16):
                    self.fail(c, "expected 9 or 16 numbers (row-major)")
                full = np.eye(4)
                if m.size == 9:
                    full[:3, :3] = m.reshape(3, 3)
                else:
                    full = m.reshape(4, 4)
                    if not np.allclose(full[3], [0, 0, 0, 1]):
                        self.fail(c, "a projective matrix (last row not 0 0 0 1) is not supported")
                steps.append(full)
            elif c.tag == "lookat":
                origin, target = (np.array(self.numbers(c, self.attr(c, k), 3)) for k in ("origin", "target"))
                up = np.array(self.numbers(c, self.attr(c, "up", "0, 1, 0"), 3))
                steps.append(_look_at(origin, target, up, functools.partial(self.fail, c)))
            else:
                self.fail(c, "unsupported transform step; expected translate, rotate, scale, matrix or lookat")
        m = tf.compose(steps)
        if abs(np.linalg.det(m[:3, :3])) < 1e-12:
            self.fail(node, "the transform is singular")
        return m

    def props(self, node: Node) -> dict:
        """The node's named properties and nested objects: name -> Node (refs resolved). Each
        reader pops what it uses; `done` refuses what is left."""
        out = {}
        for c in node.children:
            if c.tag == "ref":
                target = self.named.get(self.attr(c, "id"))
                if target is None:
                    self.fail(c, f"no object with id {self.attr(c, 'id')!r} (defined: {sorted(self.named) or 'none'})")
                name, value = c.attrs.get("name", target.tag), target
            elif c.tag in PROPERTIES:
                name, value = self.attr(c, "name"), c
            elif c.tag in OBJECTS:
                name, value = c.attrs.get("name", c.tag), c
            else:
                self.fail(c, f"unsupported element inside {node.describe()}")
            if name in out:
                self.fail(c, f"{name!r} is given twice inside {node.describe()}")
            out[name] = value
        return out

    def done(self, node: Node, props: dict):
        for c in props.values():
            self.fail(c, f"not supported inside {node.describe()} (docs/mitsuba.md lists what is read)")

    def kind(self, node: Node) -> str:
        t = self.attr(node, "type")
        if t not in SUPPORTED[node.tag]:
            self.fail(node, f"{node.tag} type {t!r} is not supported; supported: {', '.join(SUPPORTED[node.tag])}")
        return t

    def scalar(self, props: dict, name: str, tag: str, default):
        c = props.pop(name, None)
        if c is None:
            return default
        if c.tag != tag:
            self.fail(c, f"expected <{tag} name=\"{name}\">")
        text = self.attr(c, "value")
        if tag == "boolean":
            if text.lower() not in ("true", "false"):
                self.fail(c, f"expected true or false, got {text!r}")
            return text.lower() == "true"
        if tag == "string":
            return text
        try:
            return int(text) if tag == "integer" else float(text)
        except ValueError:
            self.fail(c, f"expected a{'n integer' if tag == 'integer' else ' number'}, got {text!r}")

    def to_world(self, props: dict) -> np.ndarray:
        c = props.pop("to_world", None)
        if c is None:
            return np.eye(4)
        if c.tag != "transform":
            self.fail(c, "expected <transform name=\"to_world\">")
        return self.transform(c)

    def file(self, node: Node, props: dict, what: str) -> str:
        name = self.scalar(props, "filename", "string", None)
        if name is None:
            self.fail(node, "missing <string name=\"filename\">")
        path = os.path.normpath(os.path.join(self.base, os.path.expanduser(name)))
        if not os.path.isfile(path):
            self.fail(node, f"{what} file not found: {path}")
        return path

    # ------------------------------------------------------------------ the scene
    def read(self, root: Node) -> dict:
        if root.tag != "scene":
            self.fail(root, "expected a <scene> element at the top")
        version = root.attrs.get("version", "3.0.0")
        if not version.split(".")[0].isdigit() or int(version.split(".")[0]) < 2:
            self.fail(root, f"version {version!r}: Mitsuba 0.x scenes use other names; upgrade the file with Mitsuba 3 "
                      "(mitsuba.xml.upgrade_tree) first")
        for c in root.children:  # defaults and ids first: they may be used before they are written
            if c.tag == "default" and self.attr(c, "name") not in self.user_defines:
                self.defines[c.attrs["name"]] = self.attr(c, "value")
        self.named = {self.attr(c, "id"): c for c in root.children if "id" in c.attrs}
        sensor = integrator = None
        for c in root.children:
            if c.tag == "default":
                continue
            if c.tag == "sensor":
                if sensor is not None:
                    self.fail(c, "more than one sensor; jaxrt renders one camera per scene")
                sensor = c
            elif c.tag == "integrator":
                if integrator is not None:
                    self.fail(c, "more than one integrator")
                integrator = c
            elif c.tag == "shape":
                self.shape(c)
            elif c.tag == "emitter":
                self.emitter(c)
            elif c.tag in ("bsdf", "texture"):
                continue  # read where a shape uses it
            else:
                self.fail(c, "unsupported element at the top of the scene; expected default, integrator, sensor, shape, "
                          "bsdf, texture or emitter")
        if sensor is None:
            self.fail(root, "no <sensor>: give a perspective or thinlens sensor")
        render = self.integrator(integrator, root)
        camera, film = self.sensor(sensor)
        render.update(film)
        return {"camera": camera, "render": render, "materials": self.materials, "textures": self.textures,
                "meshes": self.meshes, "shapes": tuple(self.shapes), "lights": tuple(self.lights)}

    def integrator(self, node: Node | None, root: Node) -> dict:
        """Mitsuba's `direct` and `path` as jaxrt's path integrator: Mitsuba counts the camera ray's
        segment in max_depth, jaxrt surface interactions, so jaxrt's max_depth is one less, and
        `direct` is max_depth 1 (light and BSDF samples with the power heuristic, as Mitsuba's).
        No integrator is Mitsuba's default, `path` with max_depth -1."""
        if node is None:  # Mitsuba's default: path, unbounded
            return {"integrator": "path", "max_depth": UNBOUNDED_DEPTH, "rr_depth": 5}
        kind = self.kind(node)
        p = self.props(node)
        if self.scalar(p, "hide_emitters", "boolean", False):
            self.fail(node, "hide_emitters = true is not supported (jaxrt's camera rays see the lights)")
        if kind == "path":
            depth = self.scalar(p, "max_depth", "integer", -1)
            rr_depth = self.scalar(p, "rr_depth", "integer", 5)
            self.done(node, p)
            if depth == 0 or depth == 1 or depth < -1:
                self.fail(node, f"max_depth {depth}: jaxrt renders at least one surface interaction (max_depth >= 2, "
                          "or -1 for unbounded)")
            if rr_depth < 1:
                self.fail(node, f"rr_depth must be at least 1, got {rr_depth}")
            return {"integrator": "path", "max_depth": UNBOUNDED_DEPTH if depth == -1 else depth - 1, "rr_depth": rr_depth}
        shading = self.scalar(p, "shading_samples", "integer", 1)
        emitter = self.scalar(p, "emitter_samples", "integer", shading)
        bsdf = self.scalar(p, "bsdf_samples", "integer", shading)
        self.done(node, p)
        if emitter < 0 or bsdf < 0 or emitter + bsdf == 0:
            self.fail(node, "emitter_samples and bsdf_samples must be >= 0, and not both 0")
        # jaxrt takes one BSDF sample per hit: more in Mitsuba is the same expectation, less noise
        sampling = "mis" if emitter and bsdf else ("light" if emitter else "bsdf")
        return {"integrator": "path", "max_depth": 1, "light_samples": max(emitter, 1), "direct_sampling": sampling}

    def sensor(self, node: Node) -> tuple[dict, dict]:
        kind = self.kind(node)
        p = self.props(node)
        film, sampler = p.pop("film", None), p.pop("sampler", None)
        width, height, film_render = self.film(film)
        m = self.to_world(p)
        lin = m[:3, :3]
        left, up, forward = lin[:, 0], lin[:, 1], lin[:, 2]
        if not (np.allclose(lin.T @ lin, np.eye(3), atol=1e-5) and np.allclose(np.cross(up, forward), left, atol=1e-5)):
            self.fail(node, "the sensor's to_world must be a rotation and a translation (no scale, no mirror)")
        camera = {"position": tuple(m[:3, 3]), "look_at": tuple(m[:3, 3] + forward), "up": tuple(up),
                  "width": width, "height": height}
        fov = self.scalar(p, "fov", "float", None)
        focal = self.scalar(p, "focal_length", "string", None)
        axis = self.scalar(p, "fov_axis", "string", "x")
        if fov is not None and focal is not None:
            self.fail(node, "give fov or focal_length, not both")
        if fov is None:
            mm = re.fullmatch(r"\s*([0-9.]+)\s*(mm)?\s*", focal or "50mm")
            if not mm or float(mm.group(1)) <= 0:
                self.fail(node, f"focal_length: expected a length in mm such as \"50mm\", got {focal!r}")
            fov, axis = math.degrees(2 * math.atan(FILM_DIAGONAL_MM / (2 * float(mm.group(1))))), "diagonal"
        if axis in ("smaller", "larger"):
            axis = "x" if (width <= height) == (axis == "smaller") else "y"
        if axis == "diagonal":
            fov, axis = math.degrees(2 * math.atan(math.tan(math.radians(fov) / 2) * width / math.hypot(width, height))), "x"
        if axis not in ("x", "y"):
            self.fail(node, f"fov_axis {axis!r}: expected x, y, diagonal, smaller or larger")
        camera.update(fov=fov, fov_axis=axis)
        for name, default in (("near_clip", 1e-2), ("far_clip", 1e4)):
            value = self.scalar(p, name, "float", default)
            if value != default:
                self.fail(node, f"{name} = {value:g}: jaxrt has no clip planes; remove it (Mitsuba's default is {default:g})")
        if self.scalar(p, "shutter_open", "float", 0.0) != 0.0 or self.scalar(p, "shutter_close", "float", 0.0) != 0.0:
            self.fail(node, "shutter times are not read (no motion in Mitsuba XML here)")
        if kind == "thinlens":
            radius = self.scalar(p, "aperture_radius", "float", None)
            focus = self.scalar(p, "focus_distance", "float", None)
            if radius is None or focus is None:
                self.fail(node, "a thinlens sensor needs aperture_radius and focus_distance")
            camera.update(aperture=radius, focus_distance=focus)
        self.done(node, p)
        return camera, {**film_render, **self.sampler(sampler)}

    def film(self, node: Node | None) -> tuple[int, int, dict]:
        if node is None:
            return 768, 576, {"filter": "gaussian"}
        self.kind(node)
        p = self.props(node)
        width = self.scalar(p, "width", "integer", 768)
        height = self.scalar(p, "height", "integer", 576)
        for name, allowed in (("pixel_format", ("rgb", "rgba")), ("component_format", ("float16", "float32")),
                              ("file_format", ("openexr", "exr"))):
            value = self.scalar(p, name, "string", allowed[0])
            if value.lower() not in allowed:
                self.fail(node, f"{name} {value!r}: jaxrt writes linear RGB float32 EXR; expected one of {', '.join(allowed)}")
        # jaxrt's filters take samples beyond the image's border as sample_border = true does; with
        # Mitsuba's default (false) a tent or gaussian differs in the border pixels (docs/mitsuba.md)
        self.scalar(p, "sample_border", "boolean", False)
        rfilter = p.pop("rfilter", None)
        filter_name = "gaussian"
        if rfilter is not None:
            filter_name = self.kind(rfilter)
            rp = self.props(rfilter)
            if filter_name == "tent" and self.scalar(rp, "radius", "float", 1.0) != 1.0:
                self.fail(rfilter, "jaxrt's tent has radius 1 pixel")
            if filter_name == "gaussian" and self.scalar(rp, "stddev", "float", 0.5) != 0.5:
                self.fail(rfilter, "jaxrt's gaussian has stddev 0.5 pixel")
            self.done(rfilter, rp)
        self.done(node, p)
        if width < 1 or height < 1:
            self.fail(node, "width and height must be at least 1")
        return width, height, {"filter": filter_name}

    def sampler(self, node: Node | None) -> dict:
        if node is None:
            return {"sampler": "independent", "spp": 4}
        kind = self.kind(node)
        p = self.props(node)
        spp = self.scalar(p, "sample_count", "integer", 4)
        self.scalar(p, "seed", "integer", 0)  # jaxrt's key comes from --seed (docs/mitsuba.md)
        self.scalar(p, "jitter", "boolean", True)
        self.scalar(p, "scramble_seed", "integer", 0)
        self.scalar(p, "strength", "integer", 2)
        self.done(node, p)
        if spp < 1:
            self.fail(node, "sample_count must be at least 1")
        return {"sampler": SAMPLERS[kind], "spp": spp}

    # ------------------------------------------------------------------ materials
    def material(self, node: Node | None, v_flip: bool) -> str:
        """The name of the jaxrt material of a BSDF node (Mitsuba's default diffuse 0.5 if None)."""
        if node is None:
            self.materials.setdefault("mitsuba_default", {"diffuse": (0.5, 0.5, 0.5)})
            return "mitsuba_default"
        v_flip = v_flip and _textured(node, self)
        key = (id(node), v_flip)
        if key in self.material_of:
            return self.material_of[key]
        name = _unused(self.materials, node.attrs.get("id", f"bsdf_line{node.line}") + ("_vflip" if v_flip else ""))
        self.materials[name] = self.bsdf(node, v_flip)
        self.material_of[key] = name
        return name

    def bsdf(self, node: Node, v_flip: bool) -> dict:
        kind = self.kind(node)
        p = self.props(node)
        if kind == "twosided":  # jaxrt's surfaces reflect on both sides (docs/mitsuba.md)
            inner = [c for c in p.values() if c.tag == "bsdf"]
            if len(inner) != 1 or len(p) != 1:
                self.fail(node, "expected exactly one nested <bsdf> (two different sides are not supported)")
            return self.bsdf(inner[0], v_flip)
        if kind == "diffuse":
            c = p.pop("reflectance", None)
            self.done(node, p)
            if c is None:
                return {"diffuse": (0.5, 0.5, 0.5)}
            if c.tag == "texture":
                return {"diffuse": (1.0, 1.0, 1.0), "texture": self.texture(c, v_flip)}
            return {"diffuse": self.color(c)}
        if kind == "conductor":  # smooth: a mirror of the given reflectance (no metal's Fresnel)
            material = self.scalar(p, "material", "string", "none")
            for name in ("eta", "k"):
                if name in p:
                    self.fail(p[name], f"{name}: jaxrt's smooth conductor is a mirror of specular_reflectance "
                              "(material \"none\"), without a metal's Fresnel curve")
            if material != "none":
                self.fail(node, f"material {material!r}: jaxrt's smooth conductor is a mirror of specular_reflectance "
                          "(material \"none\")")
            reflectance = self._color_or(p, "specular_reflectance", (1.0, 1.0, 1.0))
            self.done(node, p)
            return {"diffuse": (0.0, 0.0, 0.0), "mirror": reflectance}
        interior, exterior = self.ior(p, "int_ior", "bk7"), self.ior(p, "ext_ior", "air")
        reflect = self._color_or(p, "specular_reflectance", (1.0, 1.0, 1.0))
        transmit = self._color_or(p, "specular_transmittance", (1.0, 1.0, 1.0))
        self.done(node, p)
        if reflect != (1.0, 1.0, 1.0) or max(transmit) != 1.0:
            self.fail(node, "jaxrt's dielectric reflects the Fresnel fraction unscaled: specular_reflectance must be 1 "
                      "and the largest channel of specular_transmittance 1")
        return {"diffuse": (0.0, 0.0, 0.0), "transmission": transmit, "ior": interior / exterior}

    def _color_or(self, props: dict, name: str, default: tuple) -> tuple:
        c = props.pop(name, None)
        return default if c is None else self.color(c)

    def ior(self, props: dict, name: str, default: str) -> float:
        """An index of refraction: a number, or one of Mitsuba's names (`IOR_NAMES`)."""
        c = props.pop(name, None)
        if c is None:
            return IOR_NAMES[default]
        text = self.attr(c, "value")
        if c.tag == "string":
            if text.lower() not in IOR_NAMES:
                self.fail(c, f"unknown index of refraction {text!r}; expected a number or one of {', '.join(IOR_NAMES)}")
            return IOR_NAMES[text.lower()]
        if c.tag != "float":
            self.fail(c, f"expected <float name=\"{name}\"> or a named <string>")
        value = self.scalar({name: c}, name, "float", None)
        if value <= 0:
            self.fail(c, f"{name} must be positive, got {value}")
        return value

    def texture(self, node: Node, v_flip: bool) -> str:
        self.kind(node)
        p = self.props(node)
        path = self.file(node, p, "texture")
        if self.scalar(p, "raw", "boolean", False) and not path.lower().endswith(".exr"):
            self.fail(node, "raw = true: jaxrt decodes PNG / JPEG textures from sRGB")
        for name, allowed in (("filter_type", "bilinear"), ("wrap_mode", "repeat")):
            value = self.scalar(p, name, "string", allowed)
            if value != allowed:
                self.fail(node, f"{name} {value!r}: jaxrt's image textures are {allowed}")
        self.done(node, p)
        name = _unused(self.textures, node.attrs.get("id", f"texture_line{node.line}") + ("_vflip" if v_flip else ""))
        # Mitsuba looks up row 0 of a bitmap at v = 0 of its shape's uv; jaxrt at v = 1 (scale -1 flips v)
        self.textures[name] = {"type": "image", "file": path, "scale": (1.0, -1.0 if v_flip else 1.0)}
        return name

    # ------------------------------------------------------------------ shapes and lights
    def shape(self, node: Node):
        kind = self.kind(node)
        p = self.props(node)
        m = self.to_world(p)
        flip = self.scalar(p, "flip_normals", "boolean", False)
        emitter, bsdf = p.pop("emitter", None), p.pop("bsdf", None)
        if emitter is not None:  # its BSDF, the light's own reflectance, is not modelled (docs/mitsuba.md)
            return self.area_light(node, kind, p, m, flip, emitter)
        textured = bsdf is not None and _textured(bsdf, self)
        if kind in ("obj", "ply"):
            path = self.file(node, p, "mesh")
            face_normals = self.scalar(p, "face_normals", "boolean", False)
            # Mitsuba flips an OBJ's v by default (flip_tex_coords) and a PLY's never
            flip_tex = self.scalar(p, "flip_tex_coords", "boolean", True) if kind == "obj" else False
            self.done(node, p)
            name = _unused(self.meshes, f"mesh_line{node.line}")
            self.meshes[name] = {"file": path, "smooth": not face_normals, "normals": "angle"}  # Mitsuba's weighting
            self.shapes.append({"type": "mesh", "mesh": name, "material": self.material(bsdf, v_flip=not flip_tex),
                                "transform": _matrix_step(m)})
            return
        if textured and kind != "rectangle":
            self.fail(node, f"textures on a {kind} are not supported (their uv layout is not checked against Mitsuba's)")
        if kind == "rectangle":
            self.done(node, p)
            corner, edge_u, edge_v = _rectangle(m)
            self.shapes.append({"type": "quad", "corner": corner, "edge_u": edge_u, "edge_v": edge_v,
                                "material": self.material(bsdf, v_flip=True)})
            return
        if kind == "sphere":
            center = _point(self, p, "center")
            radius = self.scalar(p, "radius", "float", 1.0)
            self.done(node, p)
            s = tf.similarity_scale(m, 1e-5)
            if s is None:
                self.fail(node, "a sphere's to_world must be a rotation, uniform scale and translation")
            self.shapes.append({"type": "sphere", "center": tuple(tf.apply_points(m, center)), "radius": radius * s,
                                "material": self.material(bsdf, v_flip=False)})
            return
        self.done(node, p)
        if kind == "disk":  # Mitsuba's: the unit disk in z = 0, facing +z, under to_world (exact: jaxrt's disk takes any transform)
            self.shapes.append({"type": "disk", "center": (0.0, 0.0, 0.0), "normal": (0.0, 0.0, 1.0), "radius": 1.0,
                                "material": self.material(bsdf, v_flip=False), "transform": _matrix_step(m)})
            return
        vertices, faces = _cube()
        name = _unused(self.meshes, f"{kind}_line{node.line}")
        self.meshes[name] = {"vertices": vertices, "faces": faces, "smooth": False}
        self.shapes.append({"type": "mesh", "mesh": name, "material": self.material(bsdf, v_flip=False),
                            "transform": _matrix_step(m)})

    def area_light(self, node, kind, p, m, flip, emitter):
        if self.attr(emitter, "type") != "area":
            self.fail(emitter, "a shape's emitter must be of type \"area\"")
        ep = self.props(emitter)
        radiance = self._color_or(ep, "radiance", (1.0, 1.0, 1.0))
        self.done(emitter, ep)
        normal_sign = -1.0 if flip else 1.0
        if kind == "rectangle":
            self.done(node, p)
            corner, edge_u, edge_v = _rectangle(m)
            normal = normal_sign * tf.apply_normals(m, np.array([0.0, 0.0, 1.0]))
            if np.dot(np.cross(edge_u, edge_v), normal) < 0:  # jaxrt's quad light emits along edge_u x edge_v
                edge_u, edge_v = edge_v, edge_u
            self.lights.append({"type": "quad", "corner": corner, "edge_u": edge_u, "edge_v": edge_v, "radiance": radiance})
        elif kind == "disk":
            self.done(node, p)
            lin = m[:3, :3]
            ex, ey = lin[:, 0], lin[:, 1]
            if not (math.isclose(np.linalg.norm(ex), np.linalg.norm(ey), rel_tol=1e-5) and abs(np.dot(ex, ey)) < 1e-5 * np.dot(ex, ex)):
                self.fail(node, "an emitting disk must stay round: its to_world may not scale x and y differently")
            normal = normal_sign * tf.apply_normals(m, np.array([0.0, 0.0, 1.0]))
            self.lights.append({"type": "disk", "center": tuple(m[:3, 3]), "normal": tuple(normal),
                                "radius": float(np.linalg.norm(ex)), "radiance": radiance})
        elif kind == "sphere":
            center = _point(self, p, "center")
            radius = self.scalar(p, "radius", "float", 1.0)
            self.done(node, p)
            s = tf.similarity_scale(m, 1e-5)
            if s is None or flip:
                self.fail(node, "an emitting sphere must emit outward and keep its shape (rotation, uniform scale, translation)")
            self.lights.append({"type": "sphere", "center": tuple(tf.apply_points(m, center)), "radius": radius * s,
                                "radiance": radiance})
        else:
            self.fail(emitter, f"area lights on a {kind} are not supported: jaxrt's area lights are rectangles, disks and spheres")

    def emitter(self, node: Node):
        kind = self.attr(node, "type")
        if kind not in ("point", "constant", "envmap"):
            self.fail(node, f"emitter type {kind!r} is not supported at the top level; supported: point, constant, "
                      "envmap (and area on a shape)")
        p = self.props(node)
        if kind == "envmap":
            path = self.file(node, p, "environment map")
            scale = self.scalar(p, "scale", "float", 1.0)
            m = self.to_world(p)
            self.done(node, p)
            lin = m[:3, :3]
            if not (np.allclose(lin.T @ lin, np.eye(3), atol=1e-5) and np.linalg.det(lin) > 0):
                self.fail(node, "an envmap's to_world must be a rotation")
            self.lights.append({"type": "environment", "file": path, "radiance": (scale, scale, scale),
                                "transform": _matrix_step(m)})
            return
        if kind == "constant":
            c = p.pop("radiance", None)
            self.done(node, p)
            self.lights.append({"type": "environment", "radiance": (1.0, 1.0, 1.0) if c is None else self.color(c)})
            return
        m = self.to_world(p)
        position = tf.apply_points(m, _point(self, p, "position"))
        c = p.pop("intensity", None)
        self.done(node, p)
        self.lights.append({"type": "point", "position": tuple(position),
                            "intensity": (1.0, 1.0, 1.0) if c is None else self.color(c)})


def _unused(table: dict, name: str) -> str:
    """`name`, or with a suffix where another element of the same line took it."""
    found, k = name, 2
    while found in table:
        found, k = f"{name}_{k}", k + 1
    return found


def _textured(bsdf: Node, reader: _Reader) -> bool:
    return any(c.tag == "texture" or (c.tag == "ref" and getattr(reader.named.get(c.attrs.get("id")), "tag", None) == "texture")
               or (c.tag == "bsdf" and _textured(c, reader)) for c in bsdf.children)


def _point(reader: _Reader, props: dict, name: str) -> np.ndarray:
    c = props.pop(name, None)
    if c is None:
        return np.zeros(3)
    if c.tag not in ("point", "vector"):
        reader.fail(c, f"expected <point name=\"{name}\">")
    return reader.vector(c)


def _look_at(origin, target, up, fail) -> np.ndarray:
    """Mitsuba's look_at: columns (left, up, forward) with left = up x forward."""
    forward = target - origin
    if not np.any(forward):
        fail("origin and target are the same point")
    forward = forward / np.linalg.norm(forward)
    left = np.cross(up, forward)
    if np.linalg.norm(left) < 1e-9:
        fail("up is parallel to the viewing direction")
    left /= np.linalg.norm(left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, np.cross(forward, left), forward, origin
    return m


def _matrix_step(m: np.ndarray) -> list:
    return [{"matrix": [list(map(float, row)) for row in m[:3]]}]


def _rectangle(m: np.ndarray):
    """Mitsuba's rectangle [-1, 1]^2 at z = 0 as jaxrt's quad; its uv runs along edge_u and edge_v
    as jaxrt's does, (x + 1) / 2 and (y + 1) / 2."""
    corner = tf.apply_points(m, np.array([-1.0, -1.0, 0.0]))
    return tuple(corner), tuple(m[:3, :3] @ [2.0, 0.0, 0.0]), tuple(m[:3, :3] @ [0.0, 2.0, 0.0])


def _cube():
    v = [(x, y, z) for z in (-1.0, 1.0) for y in (-1.0, 1.0) for x in (-1.0, 1.0)]
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]  # outward
    return tuple(v), tuple(f for a, b, c, d in quads for f in ((a, b, c), (a, c, d)))


def load_mitsuba(path: str, defines: dict | None = None):
    """Read a Mitsuba 3 XML scene (the subset docs/mitsuba.md lists) into a validated `Scene`."""
    from jaxrt.scene.load import scene_from_dict

    path = os.fspath(path)
    reader = _Reader(path, defines or {})
    return scene_from_dict(reader.read(parse_xml(path)), path)
