"""Up-front memory estimates of training: refuse a size this machine cannot hold before any work,
with the estimate in the message, instead of a MemoryError (or an allocator traceback) minutes
later.

The estimates are lower bounds of the large allocations only: a hash grid's table (exact, from
`HashGridMeta`: 2^log2_T entries for each hashed level, (N + 1)^dim for each dense one) times four
(weights, gradients and Adam's two moments), MLP weights likewise, the occupancy grid, one step's
activations, the SDF fit's validation points and marching-cubes grid. What is refused needs at
least the stated amount; what passes may still need somewhat more.

`check_training_memory` is called by `ngpkit.runs.start_session` once the data is read (an NGP
grid's finest resolution depends on the scene's extent). Every registered method has an
estimator in `TRAINING` (a test checks it). Camera paths are checked in `ngpkit.cameras.paths`;
what is available and the refusal's message are `ngpkit.memory`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from ngpkit.errors import NgpError
from ngpkit.memory import Need, check_needs

FLOAT = 4  # bytes of a float32
TRAINED = 4  # a trained float32 parameter: the weight, its gradient and Adam's two moments


# --- parts --------------------------------------------------------------------------------


def grid_entries(dim: int, n_levels: int, n_features: int, log2_T: int, n_min: int, n_max: int,
                 kind: str = "hash") -> int:
    """Rows of a multiresolution grid's table (`HashGridMeta`, exact); NgpError for impossible ones."""
    from ngpkit.ops.hashgrid import HashGridMeta

    return HashGridMeta.create(dim, n_levels, n_features, log2_T, n_min, max(n_min, n_max), kind).total_entries


def grid_need(dim: int, model: Any, n_max: int, kind: str = "hash") -> Need:
    entries = grid_entries(dim, model.n_levels, model.n_features, model.log2_T, model.n_min, n_max, kind)
    return Need("hash-grid table with gradients and Adam's moments", entries * model.n_features * FLOAT * TRAINED,
                f"model.log2_T={model.log2_T}, model.n_levels={model.n_levels}, "
                f"model.n_features={model.n_features}, finest resolution {n_max}")


def mlp_need(layers: list[tuple[int, int]], because: str) -> Need:
    weights = sum(i * o + o for i, o in layers)
    return Need("MLP weights with gradients and Adam's moments", weights * FLOAT * TRAINED, because)


def activations_need(samples: int, width: int, because: str) -> Need:
    """One step's saved activations (forward values and their gradients) of `samples` points
    through `width` floats of features and hidden units."""
    return Need("one step's activations", samples * width * FLOAT * 2, because)


# --- per method ---------------------------------------------------------------------------


def _ngp(config: Any, data: Any, device: torch.device) -> list[Need]:
    from ngpkit.tasks.ngp import n_cascades_for
    from ngpkit.tasks.ngp_grid import GridSamplerConfig
    from ngpkit.tasks.ngp_samplings import settled

    m = config.model
    cascades = n_cascades_for(data) if data is not None else 1
    # the occupancy grid's cells where the grid samples (`sampler:auto` on an object, or no scene yet)
    sampler = settled(config.sampler, data) if data is not None else config.sampler
    grid = sampler if isinstance(sampler, GridSamplerConfig) else GridSamplerConfig() if data is None else None
    needs = []
    if m.encoding == "frequency":
        enc_dim = 3 + 6 * m.freq_bands
    else:
        needs.append(grid_need(3, m, m.n_max * 2 ** (cascades - 1), "dense" if m.encoding == "dense" else "hash"))
        enc_dim = m.n_levels * m.n_features
    layers = [(enc_dim, m.hidden)] + [(m.hidden, m.hidden)] * max(m.density_layers - 1, 0) + [(m.hidden, 16)]
    layers += [(32, m.hidden)] + [(m.hidden, m.hidden)] * max(m.color_layers - 1, 0) + [(m.hidden, 3)]
    needs.append(mlp_need(layers, f"model.hidden={m.hidden}"))
    if grid is not None:
        cells = cascades * grid.resolution**3
        needs.append(Need("occupancy grid", cells * (FLOAT + 1), f"sampler.resolution={grid.resolution}, "
                                                               f"{cascades} cascade(s)"))
    samples = config.rays.target_samples or (2**18 if device.type == "cuda" else 2**16)
    width = enc_dim + m.hidden * (m.density_layers + m.color_layers) + 48
    needs.append(activations_need(samples, width, f"rays.target_samples={samples}"))
    return needs


def _nerf(config: Any, data: Any, device: torch.device) -> list[Need]:
    m, s = config.model, config.sampler
    pos, dirs = 3 + 6 * m.pos_freqs, 3 + 6 * m.dir_freqs
    layers = [(pos, m.width)] + [(m.width + (pos if k == m.skip_layer + 1 else 0), m.width) for k in range(1, m.layers)]
    layers += [(m.width, m.width + 1), (m.width + dirs, m.width // 2 or 1), (m.width // 2 or 1, 3)]
    nets = 2 if s.n_fine > 0 else 1
    needs = [mlp_need(layers * nets, f"model.layers={m.layers}, model.width={m.width}")]
    per_pass = s.pass_samples or (2**21 if device.type == "cuda" else 2**18)
    samples = min(s.rays * (s.n_coarse + s.n_fine), per_pass)
    needs.append(activations_need(samples, m.width * (m.layers + 2) + pos + dirs,
                                  f"sampler.rays={s.rays} x {s.n_coarse + s.n_fine} samples, at most "
                                  f"sampler.pass_samples={per_pass} per pass"))
    return needs


def _image(config: Any, data: Any, device: torch.device) -> list[Need]:
    m = config.model
    size = (getattr(data, "width", None), getattr(data, "height", None))
    n_max = m.n_max or (max(int(size[0]), int(size[1])) if None not in size else m.n_min)
    needs = [grid_need(2, m, max(n_max, min(m.n_min, n_max)))]
    enc = m.n_levels * m.n_features
    layers = [(enc, m.hidden)] + [(m.hidden, m.hidden)] * max(m.n_hidden - 1, 0) + [(m.hidden, 3)]
    needs.append(mlp_need(layers, f"model.hidden={m.hidden}, model.n_hidden={m.n_hidden}"))
    width = enc + m.hidden * m.n_hidden + 8
    needs.append(activations_need(config.sampler.batch, width, f"sampler.batch={config.sampler.batch}"))
    return needs


def _sdf(config: Any, data: Any, device: torch.device) -> list[Need]:
    m, e = config.model, config.eval
    needs = [grid_need(3, m, m.n_max)]
    enc = m.n_levels * m.n_features
    layers = [(enc, m.hidden)] + [(m.hidden, m.hidden)] * max(m.n_hidden - 1, 0) + [(m.hidden, 1)]
    needs.append(mlp_need(layers, f"model.hidden={m.hidden}, model.n_hidden={m.n_hidden}"))
    width = enc + m.hidden * m.n_hidden + 8
    needs.append(activations_need(config.sampler.batch, width, f"sampler.batch={config.sampler.batch}"))
    needs.append(Need("validation points", 2 * e.points * 4 * FLOAT, f"eval.points={e.points}"))
    if e.mesh_resolution:
        needs.append(Need("marching-cubes grid", (e.mesh_resolution + 1) ** 3 * FLOAT * 2,
                          f"eval.mesh_resolution={e.mesh_resolution}"))
    return needs


TRAINING: dict[str, Callable[[Any, Any, torch.device], list[Need]]] = {
    "ngp": _ngp, "nerf": _nerf, "image": _image, "sdf": _sdf,
}


def training_needs(method: str, config: Any, data: Any = None, device: torch.device | str = "cpu") -> list[Need]:
    """The large allocations of training `method` with `config` on `data` (None: before it is read)."""
    if method not in TRAINING:
        raise NgpError(f"no memory estimate for method '{method}' (add one to ngpkit.tasks.memory.TRAINING)")
    return TRAINING[method](config, data, torch.device(device))


def check_training_memory(method: str, config: Any, data: Any = None, device: torch.device | str = "cpu",
                          available: int | None = None) -> None:
    """NgpError with the estimate when training cannot fit in the memory available."""
    check_needs(training_needs(method, config, data, device), f"training {method}", device, available,
                "lower the sizes named above")
