"""jaxrt against an independent renderer: Mitsuba 3's `direct` integrator on the Cornell box under
its area light (reference image and its variance made by experiments/mitsuba_reference.py)."""

import os

import jax
import numpy as np

import jaxrt

from conftest import REPO

REFERENCE = os.path.join(REPO, "scenes", "reference", "cornell_area_light_mitsuba.exr")


def test_cornell_box_agrees_with_mitsuba_per_pixel_and_in_the_mean(key):
    ref, header = jaxrt.read_exr(REFERENCE)
    ref_var = np.stack([header["channels_data"][f"variance.{c}"] for c in "RGB"], axis=-1)
    h, w = ref.shape[:2]
    c = jaxrt.compile_scene(jaxrt.load_scene(os.path.join(REPO, "scenes", "cornell_area_light.toml")), width=w, height=h)
    result = jaxrt.render_tiles(c.arrays, c.camera, key, jaxrt.RenderOptions(spp=32, max_depth=1, light_samples=4))
    img = result.image
    # in the mean within 1%, per channel
    np.testing.assert_allclose(img.mean(axis=(0, 1)), ref.mean(axis=(0, 1)), rtol=0.01)
    # per pixel within noise: z-scores against both variance estimates
    z = (img - ref) / np.sqrt(result.variance + ref_var + 1e-12)
    assert np.mean(np.abs(z) > 4) < 0.005, np.argwhere(np.abs(z).max(axis=-1) > 4)
    assert np.abs(z).mean() < 1.0
