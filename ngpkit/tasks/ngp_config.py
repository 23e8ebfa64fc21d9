"""Instant-NGP's configuration (`ngpkit.tasks.ngp`): the field, the sampler (occupancy-grid
marching or proposal networks, by scene kind), the optimiser, and the presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

from ngpkit.tasks.config import Loop, Optim, SceneData, alias


@dataclass
class NgpModel:
    """The field: position encoding, density and colour MLPs."""

    encoding: Annotated[Literal["hash", "dense", "frequency"], alias("--encoding")] = "hash"
    """Position encoding (the paper's encoding comparison: hash, dense grid, frequency)."""
    n_levels: int = 16
    """Hash-grid levels L."""
    n_features: int = 2
    """Features per level F."""
    log2_T: Annotated[int, alias("--log2-T")] = 19
    """Hash-table size per level, 2^T entries (14..24)."""
    n_min: int = 16
    """Coarsest grid resolution."""
    n_max: int = 2048
    """Finest grid resolution in the unit cube (times 2^(cascades - 1) for larger scenes, 2 with contraction)."""
    hidden: int = 64
    """Width of the MLPs' hidden layers."""
    density_layers: int = 1
    """Hidden layers of the density MLP."""
    color_layers: int = 2
    """Hidden layers of the colour MLP."""
    freq_bands: int = 12
    """Frequency bands (frequency encoding only)."""
    appearance_dim: int | None = None
    """Per-image appearance embedding size fed to the colour MLP (0: none); None: 16 for real
    captures (forward-facing and unbounded scenes), 0 for objects on a known background. Held-out
    views use the mean of the training embeddings."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """MLP matrix products; auto: bf16 where the CPU has AMX (lego 10 min: 30.08 dB vs 29.66 fp32), else fp32."""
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


@dataclass
class NgpSampler:
    """Training rays and the sampling strategies: the occupancy grid and its march, the proposal
    networks, NDC."""

    target_samples: int | None = None
    """Samples per step that the differentiable pass sees (after compaction); the ray count adapts
    toward it. None: 2^18 on a GPU, 2^16 on a CPU."""
    compact: bool | None = None
    """Two-pass training march: densities of every marched sample without gradients, then the
    differentiable pass on the samples that matter only (alpha and transmittance thresholds).
    None: on for object scenes (lego 3 min: +1 dB), off for real captures (fern 3 min: 21.0 dB
    off, 19.5 on)."""
    compact_round: int = 16
    """Training with compact marches in rounds of this many samples per ray and stops a ray once
    it is opaque (on a trained lego grid 71 % of the one-pass march lies behind opaque points)."""
    alpha_threshold: float = 1e-2
    """Training: drop samples whose alpha is below this or below the mean alpha of the marched
    samples, whichever is smaller (with compact), from the end of the grid's warm-up on (at
    initialisation every alpha is about 2e-3: a fixed 1e-2 could drop every sample for good)."""
    render_alpha_threshold: float | None = None
    """Rendering: drop samples whose alpha is below this before shading (0: only those behind an
    opaque point, which changes no pixel by more than 1e-4). None: the threshold training compacted
    with at its last step (the samples it was trained on; lego: +0.04 dB and 0.8x the frame time
    of 0), 0 without compaction (fern's surfaces are many faint samples: 1e-2 costs 7.5 dB there)."""
    render_grid_threshold: float | None = None
    """Rendering: march only the cells whose density x step exceeds this (the occupancy rule at
    another threshold than grid_threshold). None: 0.05 where training compacts (lego: -0.013 dB
    on 5 val views for 0.8x the frame time; 0.1: -0.028 dB, 0.75x), else grid_threshold."""
    initial_rays: int | None = None
    """Rays in the first step; None: target_samples / 512 (the grid starts fully occupied)."""
    min_rays: int = 64
    """Fewest rays per step."""
    max_rays: int = 2**16
    """Most rays per step."""
    random_background: bool = True
    """Train RGBA data over a random colour per ray (the model learns alpha)."""
    pixel_jitter: bool = False
    """Training rays through a uniformly random point of their pixel (the official code's rule),
    not its centre; the colour is the pixel's either way."""
    grid_resolution: int = 128
    """Occupancy-grid cells per axis and cascade."""
    grid_every: int = 16
    """Update the occupancy grid every this many steps."""
    grid_warmup: int = 256
    """Steps during which every cell is updated."""
    grid_decay: float = 0.95
    """EMA decay of the cells' densities."""
    grid_threshold: float = 0.01
    """A cell is occupied if density x step > this."""
    cone_angle: float | None = None
    """Step growth with distance; None: 0 for object scenes, 1/256 otherwise."""
    max_samples_per_ray: int = 1024
    """Cap on samples per ray."""
    ndc: bool = False
    """March forward-facing scenes in NeRF's NDC instead of the box of the training frusta (fern,
    10 minutes: 25.13 dB on the test views in NDC, 24.34 in the box at the same step count; the
    small synthetic forward-facing scene of the tests: 19.17 in NDC, 23.21 in the box)."""
    strategy: str | None = None
    """How samples are placed along the rays (`ngpkit.tasks.ngp_samplings`): grid (march the
    occupancy grid), proposal (proposal networks), uniform (stratified, uniform in t: the worked
    example of a strategy). None: `proposal` decides."""
    proposal: bool | None = None
    """Place each ray's samples with mip-NeRF 360's proposal networks (`ngpkit.samplers.proposal`)
    instead of marching the occupancy grid: `samples_per_ray` samples on every ray however much
    semi-transparent fog the scene holds. None: on for real captures (forward-facing, unbounded;
    fern 10 min: 26.56 dB with 32 samples per ray against 24.34 with about 100 marched), off for
    objects on a known background (lego: the grid's empty space and opaque surfaces need fewer)."""
    proposal_samples: tuple[int, ...] = (64, 32)
    """With proposal: samples per ray of each proposal network (one small network per entry)."""
    proposal_n_max: tuple[int, ...] = (128, 256)
    """With proposal: the finest hash-grid resolution of each proposal network."""
    samples_per_ray: int = 32
    """With proposal: the radiance field's samples per ray."""
    proposal_min_near: float = 0.2
    """With proposal, unbounded scenes: rays start at least this far from the camera, in units of
    the subject's cube: a camera inside the grid has a near bound of almost 0 (1e-3 of the box's
    diagonal), where the proposals let each view explain itself with floaters in front of it (a
    1920x1080 capture, 2 minutes at 1/4 resolution: 12.27 dB from that near bound, 22.86 from 0.2,
    15.50 with the occupancy grid)."""
    proposal_anneal_steps: int = 0
    """With proposal: over the first this many steps, the samples follow the proposal histograms
    raised to a power rising from 0 (uniform in the ray coordinate) to 1 (nerfacto's annealing,
    slope 10; `ngpkit.samplers.proposal.anneal_factor`). 0: no annealing."""
    proposal_near_fraction: float = 0.5
    """With proposal, unbounded scenes: rays also start at least this fraction of the way from
    the camera to the subject's cube (the region of interest, the unit cube): a handheld capture
    looks at its subject across empty air, and the space right in front of each camera, seen by
    that camera alone, is where floaters grow (the fox, 2 minutes: 26.1 dB on held-out views at
    1/4 resolution with 0.5, 24.4 without, both with the near-camera gradient scaling). 0: off."""
    proposal_loss: float = 1.0
    """With proposal: weight of the interlevel loss that trains the proposal networks."""
    render_proposal_stride: int = 4
    """With proposal, rendering whole images: the first proposal network runs on every this-many-th
    pixel of each row and column, each pixel taking the maximum of the histograms at the corners
    of its cell (fern test views: 26.591 dB against 26.586 per pixel, for about a quarter less
    time); 1: every pixel."""
    render_proposal_samples: tuple[int, ...] | None = None
    """With proposal, rendering: samples per ray of each proposal network; None: proposal_samples.
    Fewer render faster at some cost in quality (`render_samples_per_ray`)."""
    render_samples_per_ray: int | None = None
    """With proposal, rendering: the radiance field's samples per ray; None: samples_per_ray. A
    10-minute fern model's test views with (64, 32) / 32, (48, 24) / 24, (32, 16) / 16: 26.59 /
    26.48 / 26.02 dB in 1 / 0.77 / 0.52 of the frame time (docs/measurements.md, "Render-time
    sample counts")."""
    near_gradient_distance: float | None = None
    """Training: scale the gradient of the field's density and colour at each sample by
    min(1, (t / this)^2), t its distance from the camera, in units of the subject's cube ("Floaters
    No More"; `ngpkit.render.gradient_scaling`): space right in front of a camera is seen by that
    camera's rays alone, many of them, and without this it takes floaters that fit that view only.
    0: off; None: 1 for unbounded scenes (cameras among the content: the fox, 2 minutes, 24.4 dB on
    held-out views at 1/4 resolution against 14.6 without), 0 for objects and forward-facing scenes."""
    distortion: float | None = None
    """Weight of mip-NeRF 360's distortion loss on the training weights (`ngpkit.render.losses`),
    which clears semi-transparent fog; None: 1e-3 for real captures (forward-facing, unbounded), 0 for objects."""


@dataclass
class NgpOptim(Optim):
    """Adam (beta 0.9, 0.99; eps 1e-15), L2 on the MLP weights, step decay of the learning rate."""

    weight_decay: float = 1e-6
    """L2 on the MLP weights only (none on the hash table)."""
    decay_start: int = 20000
    """Step of the first learning-rate decay."""
    decay_every: int = 10000
    """Steps between decays."""
    decay_factor: float = 0.33
    """Learning-rate factor per decay."""
    pose_lr: float = 1e-3
    """Learning rate of the pose corrections (`model.pose_refine`), scheduled as the others."""
    pose_rotation_l2: float = 1e-3
    """Loss weight of the corrections' mean squared rotation (radians^2)."""
    pose_translation_l2: float = 1e-2
    """Loss weight of the corrections' mean squared translation (scene units^2)."""
    budget_decay_start: float = 0.5
    """Under a time budget (--max-minutes), where the step schedule above cannot see the end, the
    learning rate also decays exponentially from this fraction of the budget ..."""
    budget_decay_final: float = 0.1
    """... to this factor at its end (1: no budget decay)."""


@dataclass
class NgpConfig:
    """Instant-NGP (Müller et al. 2022): hash encoding, tiny MLPs; samples placed by the occupancy grid
    (objects) or proposal networks (real captures), `sampler.strategy`."""

    data: SceneData = field(default_factory=SceneData)
    model: NgpModel = field(default_factory=NgpModel)
    sampler: NgpSampler = field(default_factory=NgpSampler)
    optim: NgpOptim = field(default_factory=NgpOptim)
    loop: Loop = field(default_factory=lambda: Loop(steps=30000, val_every=1000))


PRESETS: dict[str, dict] = {
    "paper": {},
    # Fewer samples per step so that a 2-core CPU takes many more optimizer steps per minute.
    "cpu": {"sampler.target_samples": 2**16},
    "gpu": {"sampler.target_samples": 2**18},
    # The encoding comparison of the paper (Fig. 8 / §5.4): frequency encoding with a larger MLP.
    "frequency": {"model.encoding": "frequency", "model.hidden": 128, "model.density_layers": 3, "model.color_layers": 2},
    "dense": {"model.encoding": "dense"},
}


# runs saved before these fields existed were trained (and render) as they were: before proposal
# sampling the occupancy grid marched; before the handheld-capture defaults nothing scaled
# near-camera gradients or moved the rays' start towards the subject
SAVED_RUN_DEFAULTS = {"sampler.proposal": False, "sampler.near_gradient_distance": 0.0,
                      "sampler.proposal_near_fraction": 0.0}
