"""Two renders of one scene compared in expectation, each with the variance of its pixel means
(jaxrt's `RenderResult.variance`; a reference's from the spread of independent runs)."""

from __future__ import annotations

import numpy as np


def agreement(image, variance, reference, reference_variance) -> dict:
    """Per-pixel z-scores of the difference of two estimates, and of the difference of their means.

    * ``z_mean``: the difference of the image means over its standard error (normal if the
      renders agree in expectation);
    * ``beyond2``, ``beyond4``: the fractions of pixel channels with |z| > 2 and > 4 (a normal
      gives 0.0455 and 6.3e-5; a variance estimate of few degrees of freedom, more);
    * ``mean_ratio``: the image's mean over the reference's, per channel.

    Pixel channels where both variances are 0 (every sample the same, e.g. background both miss)
    have no z; they are counted apart as ``unresolved`` (their fraction), with ``unresolved_gap``
    the largest |image - reference| among them.
    """
    image, reference = np.asarray(image, np.float64), np.asarray(reference, np.float64)
    var = np.asarray(variance, np.float64) + np.asarray(reference_variance, np.float64)
    known = var > 0
    z = (image - reference)[known] / np.sqrt(var[known])
    z_mean = (image.mean() - reference.mean()) / np.sqrt(var.sum()) * image.size
    channels = image.reshape(-1, image.shape[-1])
    return {"z_mean": float(z_mean), "beyond2": float(np.mean(np.abs(z) > 2)), "beyond4": float(np.mean(np.abs(z) > 4)),
            "mean_ratio": (channels.mean(axis=0) / reference.reshape(channels.shape).mean(axis=0)).tolist(),
            "unresolved": float(np.mean(~known)),
            "unresolved_gap": float(np.max(np.abs(image - reference)[~known], initial=0.0))}


def floored_variance(variance, reference_variance, reference_spp: int, spp: int):
    """`variance` where it is positive; elsewhere the reference's per-sample variance scaled to
    `spp` samples. A pixel whose samples all came out the same (all missed a rare bright path, such
    as a defocused light's halo) reports variance 0, which would make any difference infinitely
    significant."""
    variance = np.asarray(variance, np.float64)
    return np.where(variance > 0, variance, np.asarray(reference_variance, np.float64) * reference_spp / spp)


def passes(a: dict, beyond2: tuple, *, mean_tolerance: float = 0.005, beyond4: float = 0.008, z_mean: float = 4.0,
           unresolved_gap: float = 1e-4) -> bool:
    """An `agreement` within limits: each channel's mean within `mean_tolerance` (relative), |z_mean|
    below `z_mean`, the fraction beyond 2 inside the window `beyond2` (too few: the variance is
    overstated), beyond 4 below `beyond4`, and pixels without variance equal to `unresolved_gap`."""
    return (abs(a["z_mean"]) < z_mean and max(abs(r - 1) for r in a["mean_ratio"]) < mean_tolerance
            and beyond2[0] < a["beyond2"] < beyond2[1] and a["beyond4"] < beyond4 and a["unresolved_gap"] < unresolved_gap)
