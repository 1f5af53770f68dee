"""jaxrt: a functional, differentiable-ready distributed ray tracer written as pure JAX functions.

>>> import jax, jaxrt
>>> compiled = jaxrt.compile_scene(jaxrt.default_scene())
>>> image = jaxrt.render(compiled.arrays, compiled.camera, jax.random.key(0), jaxrt.RenderOptions(spp=1))
"""

from jaxrt import signals as _signals

if _signals.started_as_cli():  # before JAX is imported: a signal in the first seconds is handled too
    _signals.install()

from jaxrt.errors import JaxrtError, SceneError
from jaxrt.io.image import read_exr, read_linear_image, write_exr, write_png
from jaxrt.camera import ThinLensCamera
from jaxrt.options import AccelSpec, AdaptiveOptions, RenderOptions, options_from_settings
from jaxrt.render import RenderResult, render, render_pixels, render_tiles
from jaxrt.scene import (
    Camera, CompiledScene, Disk, DiskLight, EnvironmentLight, Features, Group, Material, MeshAsset, MeshInstance, PointLight, Quad, QuadLight,
    RenderSettings, Scene, SceneArrays, Sphere, SphereLight, Texture, compile_scene, load_scene,
)
from jaxrt.scene.default import default_scene
from jaxrt.devices import bitwise_mode, configure_host
from jaxrt.params import Parameter, parameter, parameter_paths
from jaxrt.sweep import SweepResult, sweep, sweep_values
from jaxrt.fit import FitResult, fit_focus
from jaxrt.beam import BeamImage, BeamOptions, render_beams, render_beams_host
from jaxrt.aovs import AOV_NAMES, render_aovs

__version__ = "0.1.0"

__all__ = [
    "AccelSpec", "AdaptiveOptions", "options_from_settings", "ThinLensCamera", "Disk", "DiskLight", "EnvironmentLight", "QuadLight", "SphereLight", "Camera", "CompiledScene", "Features", "Group", "JaxrtError", "Material", "MeshAsset", "MeshInstance",
    "PointLight", "Quad", "RenderOptions", "RenderResult", "RenderSettings", "Scene",
    "SceneArrays", "SceneError", "Sphere", "compile_scene", "default_scene", "load_scene", "read_exr", "render",
    "render_pixels", "render_tiles", "read_linear_image", "write_exr", "write_png", "Parameter", "parameter", "parameter_paths",
    "SweepResult", "sweep", "sweep_values", "FitResult", "fit_focus", "Texture", "bitwise_mode", "configure_host",
    "BeamImage", "BeamOptions", "render_beams", "render_beams_host", "AOV_NAMES", "render_aovs",
]
