"""Scenes: description (builder API), file loading, flattening and compilation to arrays."""

from jaxrt.scene.compile import CompiledScene, Features, SceneArrays, compile_scene
from jaxrt.scene.description import (
    Camera, Disk, DiskLight, EnvironmentLight, Group, Material, MeshAsset, MeshInstance, PointLight, Quad, QuadLight, RenderSettings, Scene,
    Sphere, SphereLight, Texture,
)
from jaxrt.scene.load import load_scene

__all__ = [
    "Disk", "DiskLight", "EnvironmentLight", "QuadLight", "SphereLight", "Texture", "Camera", "CompiledScene", "Features", "Group", "Material", "MeshAsset", "MeshInstance", "PointLight",
    "Quad", "RenderSettings", "Scene", "SceneArrays", "Sphere", "compile_scene", "load_scene",
]
