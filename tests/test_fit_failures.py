"""Where fitting fails, it says so: textureless scenes, noisy targets, and fits
that diverge (split from test_fit.py so the two run on different workers)."""

import dataclasses
import os

import jax
import numpy as np
import pytest

import jaxrt

from test_fit import FIT_OPTS, REPO, TEXTURED, _target


FAILURES = {
    # case: (scene (None: textured_focus.toml without its textures), size, (focus, aperture) of the target,
    #        target key, target spp, noise, expect a warning, multi-start, objective).
    # textureless: a target of another key, as a real one is (probed at 24x18 and 48x36 over two
    # target keys, both objectives: every fit wrong, by 70% to 1e4x in focus, and every one warned);
    # noisy target: the target's own key and the "squared" objective, so that only the added
    # Gaussian noise stands between the fit and the truth.
    "textureless": (None, (24, 18), (2.6, 0.15), 5, 16, 0.0, True, 3, "cross"),
    "noisy target": ("textured_focus.toml", (16, 12), (2.6, 0.15), 3, 4, 0.05, False, 1, "squared"),
}


@pytest.mark.parametrize("case", FAILURES)
def test_where_the_fit_fails_it_says_so(case):
    """Never a silent wrong answer: a textureless scene (blur only at silhouettes, which forward
    derivatives do not see) is reported as poorly determined; a noisy target is recovered within
    its standard errors. (A target with other samples: test_fit.py asserts the accuracy.)"""
    name, (w, h), (focus, aperture), key, spp, noise, warn, multistart, objective = FAILURES[case]
    scene = jaxrt.load_scene(TEXTURED if name is None else os.path.join(REPO, "scenes", name))
    if name is None:
        scene = scene.replace(materials={k: dataclasses.replace(m, texture=None) for k, m in scene.materials.items()})
    scene = scene.replace(camera=dataclasses.replace(scene.camera, aperture=0.08, f_number=None, focal_length=None,
                                                     focus_distance=4.5))
    c = jaxrt.compile_scene(scene, width=w, height=h)
    target = _target(c, jax.random.key(key), focus, aperture, dataclasses.replace(FIT_OPTS, spp=spp))
    target = target + np.random.default_rng(0).normal(scale=noise * target.mean(), size=target.shape).astype(np.float32)
    r = jaxrt.fit_focus(c, target, key=jax.random.key(3), options=FIT_OPTS, multistart=multistart, max_steps=30,
                        objective=objective, verbose=False)
    err_f = abs(r.values["camera.focus_distance"] / focus - 1)
    err_a = abs(r.values["camera.aperture"] / aperture - 1)
    correct = err_f < 0.01 and err_a < 0.05
    if warn:
        assert not correct and any("poorly determined" in m or "confounded" in m for m in r.warnings), r
    else:
        assert correct and not r.warnings, r
        for path, truth in (("camera.focus_distance", focus), ("camera.aperture", aperture)):
            assert abs(r.values[path] - truth) < 4 * r.stderr[path], (path, r.values[path], r.stderr[path])


def test_a_fit_that_diverged_far_outside_its_bounds_says_so():
    """Measured in experiments/fit.py: from one start, Levenberg-Marquardt did not converge and
    an unbounded Nelder-Mead ran the focus distance off to 2.9e4 (bounds 0.87..7.8). Nelder-Mead
    now keeps to the bounds; a value beyond them (Levenberg-Marquardt is unbounded) or stopped at
    one is reported."""
    from jaxrt.fit import _diagnose
    paths = ["camera.focus_distance", "camera.aperture"]
    corr = np.eye(2)
    far = _diagnose(paths, [2.886e4, 0.032], [0.1, 1e-4], corr, [(0.87, 7.8), (0.05, 0.45)])
    assert len(far) == 1 and "focus_distance = 2.886e+04 is far outside" in far[0]  # 0.032 is within 3x of 0.05
    assert _diagnose(paths, [2.6, 0.15], [1e-3, 1e-4], corr, [(0.87, 7.8), (0.05, 0.45)]) == []
    edge = _diagnose(paths, [7.8, 0.15], [1e-3, 1e-4], corr, [(0.87, 7.8), (0.05, 0.45)])
    assert len(edge) == 1 and "stopped at a search bound" in edge[0]
