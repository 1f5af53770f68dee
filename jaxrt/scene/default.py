"""The built-in default scene (what `jaxrt render` draws with no scene file): it shows a mesh used
through instancing in a transformed group, smooth shading, Lambert and Phong materials, a mirror,
glass, an emissive panel, two point lights and hard shadows."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from jaxrt.scene.description import Camera, Group, Material, MeshAsset, MeshInstance, PointLight, Quad, RenderSettings, Scene, Sphere

DATA = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data")


def default_scene() -> Scene:
    cow = lambda x, z, degrees, mat: MeshInstance(
        mesh="spot", material=mat,
        transform=({"rotate": {"axis": (0, 1, 0), "degrees": degrees}}, {"translate": (x, 0.0, z)}))
    return Scene(
        camera=Camera(position=(0.0, 1.9, 6.0), look_at=(0.0, 0.75, 0.0), fov=38.0, width=320, height=240),
        render=RenderSettings(spp=4, max_depth=6),
        background=(0.05, 0.06, 0.08),
        materials={
            "floor": Material(diffuse=(0.55, 0.55, 0.5)),
            "wall": Material(diffuse=(0.35, 0.4, 0.5)),
            "cow": Material(diffuse=(0.75, 0.55, 0.35), specular=0.15, exponent=60.0),
            "cow2": Material(diffuse=(0.3, 0.45, 0.7), specular=0.2, exponent=120.0),
            "mirror": Material(diffuse=0.0, mirror=0.9),
            "glass": Material(diffuse=0.0, transmission=1.0, ior=1.5),
            "red": Material(diffuse=(0.6, 0.08, 0.06), specular=0.3, exponent=200.0),
            "panel": Material(diffuse=0.0, emission=(4.0, 3.6, 3.0)),
        },
        meshes={"spot": MeshAsset(file=os.path.join(DATA, "spot.obj"), smooth=True)},
        lights=(
            PointLight(position=(3.0, 5.0, 4.0), intensity=(40.0, 38.0, 34.0)),
            PointLight(position=(-4.0, 3.0, 2.0), intensity=(6.0, 7.0, 9.0)),
        ),
        shapes=(
            Quad(corner=(-8.0, 0.0, 6.0), edge_u=(16.0, 0.0, 0.0), edge_v=(0.0, 0.0, -12.0), material="floor"),
            Quad(corner=(-8.0, 0.0, -6.0), edge_u=(16.0, 0.0, 0.0), edge_v=(0.0, 6.0, 0.0), material="wall"),
            Quad(corner=(-1.5, 2.2, -5.95), edge_u=(3.0, 0.0, 0.0), edge_v=(0.0, 0.6, 0.0), material="panel"),
            # The spot mesh stands on y = -0.737; the herd group lifts both instances onto the floor.
            Group(transform=({"translate": (0.0, 0.737, 0.0)},), children=(
                cow(-1.2, -0.6, 205.0, "cow"),
                cow(1.4, -1.4, 145.0, "cow2"),
            )),
            Sphere(center=(0.2, 0.6, 1.2), radius=0.6, material="glass"),
            Sphere(center=(-2.2, 0.9, -1.9), radius=0.9, material="mirror"),
            Sphere(center=(2.0, 0.35, 0.9), radius=0.35, material="red"),
        ),
    )


def transformed_default_scene(scale: float, shift=(0.0, 0.0, 0.0)) -> Scene:
    """The default scene scaled about the origin, then moved by `shift` (camera, lights and shapes
    alike); point-light intensities scale with scale^2, so the image is the same. For tests of
    scale and position invariance (tests/test_stability.py, experiments/stability.py)."""
    base, shift = default_scene(), np.asarray(shift, float)
    move = lambda p: tuple(float(x) for x in np.asarray(p) * scale + shift)
    camera = dataclasses.replace(base.camera, position=move(base.camera.position), look_at=move(base.camera.look_at))
    lights = tuple(dataclasses.replace(light, position=move(light.position),
                                       intensity=tuple(float(x) for x in np.asarray(light.intensity) * scale**2))
                   for light in base.lights)
    group = Group(transform=({"scale": scale}, {"translate": tuple(float(x) for x in shift)}), children=base.shapes)
    return base.replace(camera=camera, lights=lights, shapes=(group,))
