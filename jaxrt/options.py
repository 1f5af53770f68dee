"""Render settings, defined once.

`RenderOptions` (what is compiled), `AdaptiveOptions` (refinement rounds) and `AccelSpec` (which
structure is built, and how) are the definitions: each field states its default, its limits and
its help here. The scene file's ``[render]`` table (`jaxrt.RenderSettings`), the command-line
flags and the manifest are made from them (`RENDER_TABLE`), so a new option is one field here.

This module does not import jax (nor does `jaxrt.validate`, whose checks it uses).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax

import jaxrt.validate as v

SAMPLER_NAMES = ("independent", "stratified", "sobol")  # jaxrt.sampling.samplers implements them (tested equal)
FILTERS = ("box", "tent", "gaussian")
SCHEDULES = ("auto", "wavefront", "per_sample")
INTEGRATORS = ("cook", "path")  # jaxrt.integrator (distributed ray tracing), jaxrt.path (path tracing)
DIRECT_SAMPLING = ("mis", "light", "bsdf")  # the path integrator's strategies for light from lights
ACCEL_NAMES = ("bvh", "bvh_stack", "grid", "kdtree", "octree", "nested_grid", "bsp", "brute", "auto")  # = jaxrt.accel.ACCEL_BUILDERS (tested)
BVH_SPLITS = ("sah", "midpoint", "median", "hierarchy")
INSTANCING = ("auto", "share", "flatten")  # how mesh placements are stored (`jaxrt.scene.flatten.flatten`)
MAX_LEAF_SIZE = 7  # the BVH's leaf count field has 3 bits (= jaxrt.accel.bvh_build.MAX_LEAF_SIZE, tested)
GAUSSIAN_SIGMA, GAUSSIAN_RADIUS = 0.5, 1.5  # pixels
TENT_RADIUS = 1.0  # pixels


def setting(default, help: str, *, minimum=None, maximum=None, positive=False, choices=None, flag: bool = True):
    """A field with its default, limits and help (`flag`: also a scene key and command-line flag)."""
    kind = type(default)
    meta = dict(help=help, kind=kind, minimum=minimum, maximum=maximum, positive=positive, choices=choices, flag=flag)
    if isinstance(default, dict):
        return field(default_factory=dict, metadata=meta)
    return field(default=default, metadata=meta)


def checker(meta: dict):
    """The validator `(value, where) -> value` of a setting's metadata (`jaxrt.validate`): one check
    for the Python options, the scene file's [render] table and the command line."""
    kind = meta["kind"]
    if kind is dict:
        return lambda x, w: dict(v.table(x, w))
    if meta["choices"] is not None:
        return v.choice(meta["choices"])
    if kind is bool:
        return v.boolean
    if kind is int:
        return lambda x, w: v.integer(x, w, minimum=meta["minimum"], maximum=meta["maximum"])
    return lambda x, w: v.number(x, w, minimum=meta["minimum"], maximum=meta["maximum"], positive=meta["positive"])


def _check_fields(obj) -> None:
    """Each field against its setting; the error (a ValueError) names `Class.field`."""
    for f in dataclasses.fields(obj):
        checker(f.metadata)(getattr(obj, f.name), f"{type(obj).__name__}.{f.name}")


@jax.tree_util.register_static  # a pytree of no leaves: jax.jit(render) needs no static_argnums
@dataclass(frozen=True)
class RenderOptions:
    """How a pixel is computed (static: change one, and the program recompiles).

    * integrator: "cook" (the default) is distributed ray tracing (`jaxrt.integrator`): direct
      light at every hit, mirror, glass and glossy rays followed, no diffuse interreflection;
      `min_throughput` and `glossy_samples` are its. "path" is path tracing (`jaxrt.path`): one
      path per sample through every lobe, light samples and BSDF samples combined
      (`direct_sampling`), Russian roulette from `rr_depth` on; max_depth 1 is direct light with
      MIS (Mitsuba's `direct`). Both read `max_depth` as surface interactions per path.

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
    * tile_size, batch: pixels are traced in square blocks of tile_size^2 (ray coherence), `batch`
      pixels per call of the compiled program (the progress and interrupt granularity). The image
      does not depend on tile_size, tile order, batch or device count. `batch` must be a multiple
      of 64: then no pixel falls in the scalar tail of a vector loop (a batch of 36 was measured to
      round one pixel differently; 64, 128 and 256 give the same bits, tested).
    * reverse_mode: run the ray tree (mirror, glossy and refraction rays) as a loop of fixed trip
      count (the full tree's size), so `jax.grad` / `jax.vjp` work through the render. The image
      is the same; the cost is the full tree's trips for every pixel, not the longest path of a
      batch. Forward mode (`jax.jvp`, `jax.jacfwd`) needs no such option.
    """

    integrator: str = setting("cook", "cook: distributed ray tracing (direct light at every hit, mirror, glass and glossy "
                              "rays followed); path: path tracing with next-event estimation (all indirect light)",
                              choices=INTEGRATORS)
    spp: int = setting(4, "samples per pixel (camera rays); a pixel is the mean of its samples", minimum=1)
    max_depth: int = setting(5, "surface interactions per path (1 = direct light only)", minimum=1)
    direct_sampling: str = setting("mis", "path: how light from lights is sampled: mis (light and BSDF samples, power "
                                   "heuristic), light (light samples only), bsdf (BSDF samples only; point lights "
                                   "still by light samples)", choices=DIRECT_SAMPLING)
    rr_depth: int = setting(5, "path: Russian roulette from this surface interaction on (survival probability "
                            "min(max throughput, 0.95), as Mitsuba 3)", minimum=1)
    min_throughput: float = setting(1e-3, "cook: adaptive depth control: a child ray is traced only if its throughput "
                                    "(max channel) exceeds this", minimum=0.0)
    tile_size: int = setting(16, "tile edge in pixels (ray coherence; the image does not depend on it)", minimum=1)
    batch: int = setting(256, "pixels per call of the compiled program (a multiple of 64)", minimum=64, flag=False)
    sampler: str = setting("sobol", "sample generator", choices=SAMPLER_NAMES)
    filter: str = setting("box", "pixel reconstruction filter", choices=FILTERS)
    light_samples: int = setting(1, "shadow rays per area light per shading point (soft shadows)", minimum=1, maximum=1024)
    glossy_samples: int = setting(1, "cook: rays drawn from the glossy lobe per glossy hit (each carries 1/N)", minimum=1, maximum=64)
    reverse_mode: bool = setting(False, "the ray tree as a fixed-trip loop, for jax.grad", flag=False)
    schedule: str = setting("auto", "how a call's rays are scheduled: wavefront (all rays through one queue, "
                            "jaxrt.wavefront), per_sample (each sample's ray tree on its own stack, pixels in lockstep), "
                            "auto (wavefront where the structure is searched by the work queue, else per_sample)",
                            choices=SCHEDULES)
    replicates: int = setting(1, "stratified / sobol: independently randomized point sets a pixel's samples are split "
                              "into, for an honest variance of its mean (1: one set, the smallest error, no variance "
                              "channels)", minimum=1, maximum=1024)

    def __post_init__(self):
        _check_fields(self)
        if self.batch % 64:
            raise ValueError(f"RenderOptions.batch must be a multiple of 64, got {self.batch!r}")
        if self.integrator == "path" and self.schedule == "per_sample":
            raise ValueError("RenderOptions: the path integrator traces waves of paths; schedule='per_sample' is "
                             "the cook integrator's (use 'auto')")
        # Point indices of deep glossy trees must fit in 32 bits (stratified / sobol index them).
        if self.integrator == "cook" and self.spp * self.glossy_samples ** (self.max_depth - 1) * self.light_samples >= 2**32 and self.sampler != "independent":
            raise ValueError("spp * glossy_samples^(max_depth - 1) * light_samples must stay below 2^32 for the "
                             f"{self.sampler} sampler; use sampler='independent' or fewer samples")

    @property
    def replicate_size(self) -> int:
        """Samples per independently randomized replicate: spp divided by the largest divisor of
        spp not above `replicates` (1 for the independent sampler, whose samples are i.i.d.)."""
        if self.sampler == "independent":
            return 1
        return self.spp // max(r for r in range(1, min(self.replicates, self.spp) + 1) if self.spp % r == 0)


ADAPTIVE_REPLICATES = 4  # the scene file's and CLI's replicates with adaptive sampling (3 dof per pass)


@dataclass(frozen=True)
class AdaptiveOptions:
    """Adaptive sampling: after `RenderOptions.spp` samples everywhere, pixels whose estimated
    relative standard error ``stderr / (mean + floor)`` (worst channel) exceeds `error`, and their
    3 x 3 neighbours, double their samples in each round, until they meet it or reach `max_spp`
    (rounded down to a multiple of spp). Only those pixels are traced (compacted into full
    batches), so converged regions cost nothing.
    `floor` (radiance) keeps near-black pixels from demanding samples for a meaningless relative error."""

    error: float = setting(0.05, "target relative error of a pixel's mean", positive=True)
    max_spp: int = setting(64, "most samples per pixel", minimum=1)
    floor: float = setting(1e-2, "radiance added to the mean in the relative error", minimum=0.0, flag=False)

    def __post_init__(self):
        _check_fields(self)


@dataclass(frozen=True)
class AccelSpec:
    """Which acceleration structure is built, and with which parameters of its build.
    `bvh_split`, `bvh_leaf_size` and `grid_density` are shorthands for the BVHs' `method` and
    `max_leaf_size` and the grid's `density`; `accel_params` holds any parameter of the build
    (`jaxrt.accel.accel_parameters`) and wins over a shorthand."""

    accel: str = setting("auto", "acceleration structure; auto: chosen per scene by a cost model (a bvh_* or "
                         "grid_density setting without accel names the BVH or the grid)", choices=ACCEL_NAMES)
    bvh_split: str = setting("sah", "BVH build; hierarchy follows the scene's groups", choices=BVH_SPLITS)
    bvh_leaf_size: int = setting(2, "most primitives per BVH leaf", minimum=1, maximum=MAX_LEAF_SIZE)
    grid_density: float = setting(2.0, "uniform grid: cells per primitive", positive=True)
    accel_params: dict = setting({}, "parameters of the structure's build, e.g. intersection_cost = 40 (kdtree)")
    instancing: str = setting("auto", "mesh placements: share (each mesh stored once, traced through a two-level "
                              "structure under the accel of everything else), flatten (copied into world space), "
                              "auto (share when flattening would make more than 250,000 triangles)",
                              choices=INSTANCING)

    def params_for(self, name: str) -> dict:
        """Build parameters for structure `name`: the shorthands that apply to it, then
        `accel_params` when they are for it (they name the parameters of `accel`'s build)."""
        shorthand = {"bvh": dict(method=self.bvh_split, max_leaf_size=self.bvh_leaf_size),
                     "bvh_stack": dict(method=self.bvh_split, max_leaf_size=self.bvh_leaf_size),
                     "grid": dict(density=self.grid_density)}
        return {**shorthand.get(name, {}), **(self.accel_params if name == self.accel else {})}


# the shorthands' structure: setting one without naming `accel` asks for it (else "auto" would ignore it)
SHORTHAND_STRUCTURE = {"bvh_split": "bvh", "bvh_leaf_size": "bvh", "grid_density": "grid"}


def implied_accel(given) -> str | None:
    """The structure that the shorthand settings among `given` (names) ask for, or None. Shorthands
    of two structures at once are a ValueError naming them."""
    wanted = {SHORTHAND_STRUCTURE[k]: k for k in sorted(given) if k in SHORTHAND_STRUCTURE}
    if len(wanted) > 1:
        raise ValueError(f"{' and '.join(wanted.values())} are settings of different structures; name accel")
    return next(iter(wanted), None)


def _table():
    """Scene key -> (definition class, its field, what differs for the scene file and CLI)."""
    table = {f.name: (cls, f.name, {}) for cls in (RenderOptions, AccelSpec) for f in dataclasses.fields(cls) if f.metadata["flag"]}
    table["adaptive_error"] = (AdaptiveOptions, "error", dict(
        default=0.0, positive=False, minimum=0.0,
        help="adaptive sampling: target relative error of a pixel's mean (0 = off); pixels get spp samples first, "
             "then more in rounds up to max_spp"))
    table["max_spp"] = (AdaptiveOptions, "max_spp", dict(help="adaptive sampling: most samples per pixel"))
    table["replicates"] = (RenderOptions, "replicates", dict(
        default=0, minimum=0, help=_field(RenderOptions, "replicates").metadata["help"]
        + f"; 0: automatic, 1, or {ADAPTIVE_REPLICATES} with adaptive sampling"))
    return table


def _field(cls, name: str) -> dataclasses.Field:
    return next(f for f in dataclasses.fields(cls) if f.name == name)


RENDER_TABLE = _table()


def table_setting(key: str) -> dict:
    """The metadata of scene key `key` (default, limits, help), as the scene file and CLI use it."""
    cls, name, override = RENDER_TABLE[key]
    f = _field(cls, name)
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    return {**f.metadata, "default": default, **override}


def options_from_settings(settings, where: str = "render settings") -> tuple[RenderOptions, AdaptiveOptions | None]:
    """A scene's [render] settings (`jaxrt.RenderSettings`) as (RenderOptions, AdaptiveOptions or
    None). Settings valid one by one but not together (too many sample indices for the sampler)
    raise a JaxrtError that names `where`."""
    try:
        return _options_from_settings(settings)
    except ValueError as e:
        from jaxrt.errors import JaxrtError

        raise JaxrtError(f"{where}: {e}") from None


def _options_from_settings(settings) -> tuple[RenderOptions, AdaptiveOptions | None]:
    values = {key: getattr(settings, key) for key in RENDER_TABLE}
    of = lambda cls: {name: values[key] for key, (c, name, _) in RENDER_TABLE.items() if c is cls}
    adaptive = values["adaptive_error"] > 0
    render = of(RenderOptions)
    render["replicates"] = render["replicates"] or (ADAPTIVE_REPLICATES if adaptive else 1)
    return RenderOptions(**render), (AdaptiveOptions(**of(AdaptiveOptions)) if adaptive else None)


def accel_spec(settings) -> AccelSpec:
    """A scene's [render] settings' structure and build parameters."""
    return AccelSpec(**{f.name: getattr(settings, f.name) for f in dataclasses.fields(AccelSpec)})
