"""Scattering functions against analytic results and numerical integration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrt.shading.materials import brdf_times_cos, fresnel_dielectric, specular_children


def _albedo(kd, ks, exponent, theta_o, n_dirs=400_000, seed=0):
    """Directional albedo by Monte Carlo over the hemisphere (uniform in solid angle, float64 enough)."""
    u = np.random.default_rng(seed).random((n_dirs, 2))
    ct = u[:, 0]
    st = np.sqrt(1 - ct**2)
    ph = 2 * np.pi * u[:, 1]
    wi = np.stack([st * np.cos(ph), st * np.sin(ph), ct], 1).astype(np.float32)
    wo = jnp.array([np.sin(theta_o), 0.0, np.cos(theta_o)], jnp.float32)
    n = jnp.array([0.0, 0.0, 1.0])
    f = jax.jit(jax.vmap(lambda w: brdf_times_cos(jnp.full(3, kd), jnp.full(3, ks), exponent, n, wo, w)))(wi)
    return float(np.asarray(f)[:, 0].mean() * 2 * np.pi)


@pytest.mark.parametrize("exponent", [1.0, 10.0, 100.0])
def test_phong_lobe_is_normalized_and_never_creates_energy(exponent):
    # at normal incidence the lobe integrates to exactly ks (here 1); at oblique incidence it loses energy
    assert _albedo(0.0, 1.0, exponent, 0.0) == pytest.approx(1.0, rel=0.02)
    for theta in (0.5, 1.0, 1.4):
        assert _albedo(0.0, 1.0, exponent, theta) <= 1.0


def test_lambert_albedo_equals_kd():
    assert _albedo(0.6, 0.0, 1.0, 0.7) == pytest.approx(0.6, rel=0.01)


def test_brdf_zero_below_surface_and_nan_free():
    n = jnp.array([0.0, 0.0, 1.0])
    wo = jnp.array([0.0, 0.0, 1.0])
    below = brdf_times_cos(jnp.ones(3), jnp.ones(3), 0.0, n, wo, jnp.array([0.0, 0.6, -0.8]))
    assert float(below.max()) == 0.0
    grazing = brdf_times_cos(jnp.ones(3), jnp.ones(3), 1e4, n, wo, jnp.array([1.0, 0.0, 0.0]))
    assert np.isfinite(np.asarray(grazing)).all()


def test_fresnel_normal_incidence_and_total_internal_reflection():
    for n in (1.33, 1.5, 2.4):
        f, cos_t = fresnel_dielectric(jnp.float32(1.0), jnp.float32(n))
        assert float(f) == pytest.approx(((n - 1) / (n + 1)) ** 2, rel=1e-5)
        assert float(cos_t) == pytest.approx(1.0)
    # from glass (1.5) to air: critical angle asin(1/1.5) = 41.8 degrees
    f, _ = fresnel_dielectric(jnp.cos(jnp.deg2rad(45.0)), jnp.float32(1 / 1.5))
    assert float(f) == 1.0
    f, _ = fresnel_dielectric(jnp.cos(jnp.deg2rad(40.0)), jnp.float32(1 / 1.5))
    assert float(f) < 1.0


def test_refraction_obeys_snell_and_reflection_mirrors():
    n = jnp.array([0.0, 0.0, 1.0])
    theta = np.deg2rad(30.0)
    d = jnp.array([np.sin(theta), 0.0, -np.cos(theta)], jnp.float32)
    d_refl, w_refl, d_refr, w_refr = specular_children(d, n, jnp.asarray(True), jnp.zeros(3), jnp.ones(3), jnp.float32(1.5))
    np.testing.assert_allclose(np.asarray(d_refl), [np.sin(theta), 0.0, np.cos(theta)], atol=1e-6)
    sin_t = float(jnp.linalg.norm(d_refr[:2]))
    assert sin_t == pytest.approx(np.sin(theta) / 1.5, rel=1e-5) and float(d_refr[2]) < 0
    # energy: F + (1 - F) with the radiance scaling undone
    assert float(w_refl[0] + w_refr[0] * 1.5**2) == pytest.approx(1.0, rel=1e-6)
