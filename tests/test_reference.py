"""jaxrt against an independent renderer: Mitsuba 3's `direct` integrator on the Cornell box under
its area light (reference image and its variance made by experiments/mitsuba_reference.py)."""

import os

import jax
import numpy as np

import jaxrt

from conftest import REPO

REFERENCE = os.path.join(REPO, "scenes", "reference", "cornell_area_light_mitsuba.exr")


def agreement(img, var, ref, ref_var):
    """(z of the image mean, fraction of pixel channels with |z| > 2, with |z| > 4)."""
    z = (img - ref) / np.sqrt(var + ref_var + 1e-12)
    z_mean = (img.mean() - ref.mean()) / np.sqrt((var + ref_var).sum()) * img.size
    return float(z_mean), float(np.mean(np.abs(z) > 2)), float(np.mean(np.abs(z) > 4))


def test_cornell_box_agrees_with_mitsuba_per_pixel_and_in_the_mean(key):
    ref, header = jaxrt.read_exr(REFERENCE)
    ref_var = np.stack([header["channels_data"][f"variance.{c}"] for c in "RGB"], axis=-1)  # 7 dof, 32768 spp
    h, w = ref.shape[:2]
    c = jaxrt.compile_scene(jaxrt.load_scene(os.path.join(REPO, "scenes", "cornell_area_light.toml")), width=w, height=h)
    # The independent sampler: its variance has spp - 1 = 31 degrees of freedom, so z is close to
    # normal (a 4-replicate sobol variance has 3, and z would be Student-t with 3 dof).
    options = jaxrt.RenderOptions(spp=32, max_depth=1, light_samples=4, sampler="independent")
    result = jaxrt.render_tiles(c.arrays, c.camera, key, options)
    img, var = result.image, result.variance

    def accepted(img, var):
        z_mean, beyond2, beyond4 = agreement(img, var, ref, ref_var)
        # Measured over 8 keys: |z_mean| < 2, beyond2 0.044..0.055 (Student-t with 31 dof: 0.054;
        # sd 0.004, so [0.03, 0.07] fails by chance about once in 10^4), beyond4 0.0037..0.0062
        # (t31: 0.0004; the excess is real: 19 pixels where all 32 samples missed a bright sliver
        # of the light, or slivers of the boxes' sides that jaxrt renders 40-60% darker).
        return abs(z_mean) < 4 and 0.03 < beyond2 < 0.07 and beyond4 < 0.01

    assert accepted(img, var), agreement(img, var, ref, ref_var)
    # The checks have the power to reject plausible errors (each measured on 8 keys):
    sd = np.sqrt(var.max(axis=-1))
    lit = ref.max(axis=-1) > 0
    noisiest = lit & (sd >= np.quantile(sd[lit], 0.9))
    wrong = {"+20% on the noisiest tenth of lit pixels": np.where(noisiest[..., None], img * 1.2, img),  # beyond2 >= 0.08
             "+5% everywhere": img * 1.05,  # z_mean ~ 30
             "a 1-pixel shift": np.roll(img, 1, axis=1)}  # beyond2 ~ 0.55
    for name, image in wrong.items():
        assert not accepted(image, var), (name, agreement(image, var, ref, ref_var))
    assert not accepted(img, var / 2) and not accepted(img, var * 2)  # beyond2 ~ 0.13 / ~ 0.013
