"""Instant-NGP's configuration (`ngpkit.tasks.ngp`): the field, the training rays, the sampler
(one strategy's settings: occupancy-grid marching or proposal networks, by scene kind unless
chosen), the regularisers, the optimiser, and the presets. Runs saved with the one flat sampler
section of earlier versions are read by `ngpkit.tasks.ngp_saved`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, ClassVar, Literal, Union

import tyro

from ngpkit.tasks.config import Loop, Optim, SceneData, alias
from ngpkit.tasks.ngp_samplings import SAMPLER_CONFIGS, AutoSamplerConfig
from ngpkit.tasks.validation import N_MIN_AT_MOST_N_MAX, Relation, at_least, between, fraction, positive


@dataclass
class NgpModel:
    """The field: position encoding, density and colour MLPs."""

    encoding: Annotated[Literal["hash", "dense", "frequency"], alias("--encoding")] = "hash"
    """Position encoding (the paper's encoding comparison: hash, dense grid, frequency)."""
    n_levels: Annotated[int, between(1, 64)] = 16
    """Hash-grid levels L."""
    n_features: Annotated[int, between(1, 64)] = 2
    """Features per level F."""
    log2_T: Annotated[int, alias("--log2-T"), between(1, 30)] = 19
    """Hash-table size per level, 2^T entries (14..24)."""
    n_min: Annotated[int, at_least(1)] = 16
    """Coarsest grid resolution."""
    n_max: Annotated[int, at_least(1)] = 2048
    """Finest grid resolution in the unit cube (times 2^(cascades - 1) for larger scenes, 2 with contraction)."""
    hidden: Annotated[int, at_least(1)] = 64
    """Width of the MLPs' hidden layers."""
    density_layers: Annotated[int, at_least(0)] = 1
    """Hidden layers of the density MLP."""
    color_layers: Annotated[int, at_least(0)] = 2
    """Hidden layers of the colour MLP."""
    freq_bands: Annotated[int, between(0, 32)] = 12
    """Frequency bands (frequency encoding only)."""
    appearance_dim: Annotated[int | None, between(0, 256)] = None
    """Per-image appearance embedding size fed to the colour MLP (0: none); None: 16 for real
    captures (forward-facing and unbounded scenes), 0 for objects on a known background. Held-out
    views use the mean of the training embeddings."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """MLP matrix products; auto: bf16 where the CPU has AMX (lego 10 min: 30.08 dB vs 29.66 fp32), else fp32."""
    table_precision: Literal["fp32", "fp16"] = "fp32"
    """Grid-table values the encoding reads: fp32, or rounded to fp16 (the paper's storage) from
    fp32 master weights that Adam updates (`ngpkit.encodings.hashgrid`). fp16 on lego (AVX-512
    CPU): 8 % more field samples a second (the encoding's forward 1.5x as fast), 2,000 steps 11 %
    sooner and level there (30.74 dB against 30.72, two seeds), but 0.50 dB behind at 500 steps,
    so fp32 stays the default."""
    pose_refine: bool | None = None
    """Learn a per-training-image SE(3) correction of the camera poses (nerfacto's camera
    optimiser; `ngpkit.cameras.refinement`) with its own learning rate (`optim.pose_lr`); held-out
    views are rendered with their given poses. None: off (the fox from `ngp process` poses, 10
    minutes: 3 held-out views 24.9 dB with it, 27.3 without, its steps being slower)."""
    contraction: bool = False
    """Unbounded scenes: encode points through mip-NeRF 360's contraction of space (L-infinity
    norm, `ngpkit.fields.ngp.contract`; the subject's cube fills the middle half of the encoding)
    instead of the whole cascaded box linearly (Instant-NGP's aabb). The field and the proposal
    networks keep n_max cells per side over the subject's cube either way; rays are bounded by
    the cascaded box either way."""
    relations: ClassVar[tuple[Relation, ...]] = (N_MIN_AT_MOST_N_MAX,)


@dataclass
class NgpRays:
    """The training rays: how many per step, through which point of their pixel, over which
    background, and the frame they are marched in (the scene's, or NDC)."""

    target_samples: Annotated[int | None, at_least(1)] = None
    """Samples per step that the differentiable pass sees (after compaction); the ray count adapts
    toward it. None: 2^18 on a GPU, 2^16 on a CPU (lego 10 minutes, AVX2: 33.96 dB at 2^16,
    33.79 and 33.95 at 2^15 in 1.4-1.5x the steps, 33.60 at 2^17; docs/measurements.md, "Lego's
    ten minutes by rays per step and by seed")."""
    initial_rays: Annotated[int | None, at_least(1)] = None
    """Rays in the first step; None: target_samples / 512 (the grid starts fully occupied)."""
    min_rays: Annotated[int, at_least(1)] = 64
    """Fewest rays per step."""
    max_rays: Annotated[int, at_least(1)] = 2**16
    """Most rays per step."""
    random_background: bool = True
    """Train RGBA data over a random colour per ray (the model learns alpha)."""
    pixel_jitter: bool = False
    """Training rays through a uniformly random point of their pixel (the official code's rule),
    not its centre; the colour is the pixel's either way."""
    ndc: bool = False
    """March forward-facing scenes in NeRF's NDC instead of the box of the training frusta (fern,
    10 minutes: 25.13 dB on the test views in NDC, 24.34 in the box at the same step count; the
    small synthetic forward-facing scene of the tests: 19.17 in NDC, 23.21 in the box)."""
    error_map: bool = False
    """Draw the training pixels in proportion to a running map of each training image's loss
    (Instant-NGP's official error-map sampling, `ngpkit.data.error_map`; a tenth of them uniformly), so
    that steps go where the images are not yet fitted; off: every pixel equally likely. lego 10
    minutes: 35.12 dB with it against 34.61, but LPIPS 0.0137 against 0.0115 (sharper edges, grain
    on flat faces); the fox 5 minutes: 28.49 against 28.19 dB, LPIPS 0.325 against 0.347; fern 10
    minutes: 26.37 against 26.79 dB (docs/measurements.md, "Error-map sampling")."""
    error_map_window: Annotated[int, at_least(1)] = 128
    """With `error_map`: steps of the first window over which the map is gathered before it draws
    the pixels (the official Instant-NGP code's 128); each later window is 1.5 times as long."""
    relations: ClassVar[tuple[Relation, ...]] = (
        (("min_rays", "max_rays"), lambda s: s.min_rays <= s.max_rays, "min_rays ({min_rays}) must not exceed max_rays ({max_rays})"),
    )


@dataclass
class NgpRegularizers:
    """What training adds against floaters and fog, whatever the sampler."""

    near_gradient_distance: Annotated[float | None, at_least(0)] = None
    """Scale the gradient of the field's density and colour at each sample by min(1, (t / this)^2),
    t its distance from the camera, in units of the subject's cube ("Floaters No More";
    `ngpkit.render.gradient_scaling`): space right in front of a camera is seen by that camera's
    rays alone, many of them, and without this it takes floaters that fit that view only. 0: off;
    None: 1 for unbounded scenes (cameras among the content: the fox, 2 minutes, 24.4 dB on
    held-out views at 1/4 resolution against 14.6 without), 0 for objects and forward-facing scenes."""
    distortion: Annotated[float | None, at_least(0)] = None
    """Weight of mip-NeRF 360's distortion loss on the training weights (`ngpkit.render.losses`),
    which clears semi-transparent fog; None: 1e-3 for real captures (forward-facing, unbounded), 0 for objects."""


# `sampler` is one strategy's settings: `sampler:auto` (chosen by the scene), `sampler:grid`,
# `sampler:proposal`, `sampler:uniform` on the command line (tyro subcommands; `--set sampler=grid`)
SamplerConfig = Union[tuple(Annotated[cls, tyro.conf.subcommand(cls.strategy)]  # type: ignore[valid-type]  # noqa: UP007
                            for cls in SAMPLER_CONFIGS)]


@dataclass
class NgpOptim(Optim):
    """Adam (beta 0.9, 0.99; eps 1e-15), L2 on the MLP weights, step decay of the learning rate."""

    weight_decay: Annotated[float, at_least(0)] = 1e-6
    """L2 on the MLP weights only (none on the hash table)."""
    decay_start: Annotated[int, at_least(0)] = 20000
    """Step of the first learning-rate decay."""
    decay_every: Annotated[int, at_least(1)] = 10000
    """Steps between decays."""
    decay_factor: Annotated[float, between(0, 1, open_low=True)] = 0.33
    """Learning-rate factor per decay."""
    lazy_tables: bool = False
    """Update only the hash-table entries this step's gradient touched (lazy Adam,
    `ngpkit.train.lazy_adam`; untouched entries and their moments stay as they are); off: dense
    Adam over every entry, as the paper. Measured off by default: on lego it trails dense Adam by
    0.5-0.6 dB at 500 and 2,000 steps (docs/measurements.md, "The optimiser")."""
    pose_lr: Annotated[float, positive()] = 1e-3
    """Learning rate of the pose corrections (`model.pose_refine`), scheduled as the others."""
    pose_rotation_l2: Annotated[float, at_least(0)] = 1e-3
    """Loss weight of the corrections' mean squared rotation (radians^2)."""
    pose_translation_l2: Annotated[float, at_least(0)] = 1e-2
    """Loss weight of the corrections' mean squared translation (scene units^2)."""
    budget_decay_start: Annotated[float, fraction()] = 0.8
    """Under a time budget (--max-minutes), where the step schedule above cannot see the end, the
    learning rate also decays exponentially from this fraction of the budget ... (lego, 4,000
    steps, down to 0.1: 33.69 / 33.85 / 33.93 dB from 0.5 / 0.7 / 0.8; docs/measurements.md,
    "The learning rate's decay under a time budget")"""
    budget_decay_final: Annotated[float, between(0, 1, open_low=True)] = 0.1
    """... to this factor at its end (1: no budget decay)."""


@dataclass
class NgpConfig:
    """Instant-NGP (Müller et al. 2022): hash encoding, tiny MLPs; samples placed by the occupancy grid
    (objects) or proposal networks (real captures): the `sampler` section, one strategy's settings."""

    data: SceneData = field(default_factory=SceneData)
    model: NgpModel = field(default_factory=NgpModel)
    rays: Annotated[NgpRays, at_least(1)] = field(default_factory=NgpRays)
    sampler: SamplerConfig = field(default_factory=AutoSamplerConfig)
    regularize: NgpRegularizers = field(default_factory=NgpRegularizers)
    optim: NgpOptim = field(default_factory=NgpOptim)
    loop: Loop = field(default_factory=lambda: Loop(steps=30000, val_every=1000))


PRESETS: dict[str, dict] = {
    "paper": {},
    # Fewer samples per step so that a 2-core CPU takes many more optimizer steps per minute.
    "cpu": {"rays.target_samples": 2**16},
    "gpu": {"rays.target_samples": 2**18},
    # The encoding comparison of the paper (Fig. 8 / §5.4): frequency encoding with a larger MLP.
    "frequency": {"model.encoding": "frequency", "model.hidden": 128, "model.density_layers": 3, "model.color_layers": 2},
    "dense": {"model.encoding": "dense"},
}


# runs saved before these fields existed were trained (and render) as they were
SAVED_RUN_DEFAULTS: dict = {}
