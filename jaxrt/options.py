"""Static render settings: they decide what is compiled (change one, and the program recompiles)."""

from __future__ import annotations

from dataclasses import dataclass

from jaxrt.sampling.samplers import SAMPLERS

FILTERS = ("box", "tent", "gaussian")
GAUSSIAN_SIGMA, GAUSSIAN_RADIUS = 0.5, 1.5  # pixels
TENT_RADIUS = 1.0  # pixels


@dataclass(frozen=True)
class RenderOptions:
    """How a pixel is computed.

    * spp: samples per pixel (camera rays); a pixel is the mean of its samples.
    * sampler: "independent", "stratified" or "sobol" (see `jaxrt.sampling.samplers`).
    * replicates: the stratified and sobol samplers can split a pixel's spp samples into this many
      independently randomized point sets (the largest divisor of spp not above it), so that the
      variance of the pixel's mean is estimated honestly from the spread of their means
      (replicates - 1 degrees of freedom; `replicate_size`). 1 (the default) keeps one point set:
      the smallest error (measured: 4 replicates have 1.46-1.56x its RMSE on the Cornell box,
      experiments/variance.py) and no variance estimate (inf, and no EXR variance channels).
      Adaptive sampling needs the estimate: use 4 (the scene file's and CLI's default with
      adaptive sampling). The independent sampler's samples are i.i.d., so its variance always
      has spp - 1 degrees of freedom whatever this says.
    * filter: pixel reconstruction by filter importance sampling: film positions are drawn from
      the filter ("box": the pixel's square; "tent": radius 1 px; "gaussian": sigma 0.5 px
      truncated at 1.5 px), so every sample has weight 1.
    * light_samples: shadow rays per area light per shading point (soft shadows).
    * glossy_samples: rays drawn from the glossy lobe per glossy hit (each carries 1/N).
    * max_depth: surface interactions per path (1 = direct light only); min_throughput: adaptive
      depth control, a child ray is traced only if its throughput (max channel) exceeds it.
    * tile_size: pixels are traced in square blocks of tile_size^2 (ray coherence), `batch` pixels
      per call of the compiled program (the progress and interrupt granularity). The image does
      not depend on tile_size, tile order, batch or device count. `batch` must be a multiple of
      64: then no pixel falls in the scalar tail of a vector loop (a batch of 36 was measured to
      round one pixel differently; 64, 128 and 256 give the same bits, tested).
    * reverse_mode: run the ray tree (mirror, glossy and refraction rays) as a loop of fixed trip
      count (the full tree's size), so `jax.grad` / `jax.vjp` work through the render. The image
      is the same; the cost is the full tree's trips for every pixel, not the longest path of a
      batch. Forward mode (`jax.jvp`, `jax.jacfwd`) needs no such option.
    """

    spp: int = 4
    max_depth: int = 5
    min_throughput: float = 1e-3
    tile_size: int = 16
    batch: int = 256
    sampler: str = "sobol"
    filter: str = "box"
    light_samples: int = 1
    glossy_samples: int = 1
    reverse_mode: bool = False
    replicates: int = 1

    def __post_init__(self):
        for name in ("spp", "max_depth", "tile_size", "batch", "light_samples", "glossy_samples", "replicates"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"RenderOptions.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not isinstance(self.reverse_mode, bool):
            raise ValueError(f"RenderOptions.reverse_mode must be True or False, got {self.reverse_mode!r}")
        if self.batch % 64:
            raise ValueError(f"RenderOptions.batch must be a multiple of 64, got {self.batch!r}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"RenderOptions.sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.filter not in FILTERS:
            raise ValueError(f"RenderOptions.filter must be one of {', '.join(FILTERS)}, got {self.filter!r}")
        # Point indices of deep glossy trees must fit in 32 bits (stratified / sobol index them).
        if self.spp * self.glossy_samples ** (self.max_depth - 1) * self.light_samples >= 2**32 and self.sampler != "independent":
            raise ValueError("spp * glossy_samples^(max_depth - 1) * light_samples must stay below 2^32 for the "
                             f"{self.sampler} sampler; use sampler='independent' or fewer samples")

    @property
    def replicate_size(self) -> int:
        """Samples per independently randomized replicate: spp divided by the largest divisor of
        spp not above `replicates` (1 for the independent sampler, whose samples are i.i.d.)."""
        if self.sampler == "independent":
            return 1
        return self.spp // max(r for r in range(1, min(self.replicates, self.spp) + 1) if self.spp % r == 0)
