"""Timings of occupancy-grid marching and packed compositing, reference (torch) vs native, side by side.

Used by `ngp bench`. The scene is synthetic and reproducible: a 128^3 single-cascade grid over [-1.5, 1.5]^3
with ~10% of its cells occupied in smooth blobs, rays from a sphere of radius 4 aimed at the box (as in the
Blender scenes); compositing runs forward + backward over `n_samples` samples in rays of ~64 samples.
"""

from __future__ import annotations

import torch

from ngpkit.bench.timing import median_seconds
from ngpkit.ops.backend import get_backend, set_backend
from ngpkit.ops.composite import composite
from ngpkit.ops.raymarch import GridMeta, block_radius, march_rays

AABB = torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])


def blob_occupancy(resolution: int, fraction: float, seed: int = 0) -> torch.Tensor:
    """Bool [res^3]: a smooth random field thresholded so that `fraction` of the cells are occupied."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, 8, 8, 8, generator=g)
    field = torch.nn.functional.interpolate(coarse, size=(resolution,) * 3, mode="trilinear", align_corners=False)
    field = field.reshape(-1)
    return field > torch.quantile(field[:: max(1, field.numel() // 1_000_000)], 1.0 - fraction)


def camera_rays(n_rays: int, radius: float = 4.0, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins on a sphere, unit directions towards random points inside the central half of the box."""
    g = torch.Generator().manual_seed(seed)
    origins = torch.nn.functional.normalize(torch.randn(n_rays, 3, generator=g), dim=1) * radius
    targets = (torch.rand(n_rays, 3, generator=g) - 0.5) * 1.5
    return origins, torch.nn.functional.normalize(targets - origins, dim=1)


def bench(
    n_rays: int = 1 << 14,
    occupancy: float = 0.1,
    n_samples: int = 1 << 18,
    repeats: int = 5,
    reference: bool = True,
) -> dict[str, float]:
    """Median wall-clock ms of marching and of compositing (forward + backward) per backend, and the ratios.

    Timings on a shared machine mean something only when nothing else runs: callers serialise benchmarks
    (e.g. under a lock file) and report the ratios, which are measured side by side.
    """
    from ngpkit.samplers.occupancy import pack_bits

    meta = GridMeta.from_aabb(AABB, 1, 128)
    bits = pack_bits(blob_occupancy(128, occupancy))
    origins, dirs = camera_rays(n_rays)
    t_near, t_far = torch.full((n_rays,), 2.0), torch.full((n_rays,), 6.0)
    jitter = torch.rand(n_rays, generator=torch.Generator().manual_seed(1))

    g = torch.Generator().manual_seed(2)
    comp_rays = max(1, n_samples // 64)
    counts = torch.randint(0, 129, (comp_rays,), generator=g)
    ray_indices = torch.repeat_interleave(torch.arange(comp_rays), counts)[:n_samples]
    s = ray_indices.numel()
    sigmas = (torch.rand(s, generator=g) * 50).requires_grad_()
    rgbs = torch.rand(s, 3, generator=g).requires_grad_()
    deltas = torch.full((s,), 0.005)
    t_mids = torch.rand(s, generator=g) * 4 + 2
    grad_rgb = torch.randn(comp_rays, 3, generator=g)

    blocks = block_radius(bits, meta)  # once, as the occupancy grid keeps it between updates

    def march():
        return march_rays(origins, dirs, t_near, t_far, bits, meta, blocks=blocks, jitter=jitter)

    def comp():
        out = composite(sigmas, rgbs, deltas, t_mids, ray_indices, comp_rays)
        torch.autograd.backward([out.rgb, out.opacity], [grad_rgb, torch.ones(comp_rays)])

    result: dict[str, float] = {"threads": float(torch.get_num_threads())}
    previous = get_backend()
    try:
        for name in (("torch", "native") if reference else ("native",)):
            set_backend(name)
            result["march_samples"] = float(march().samples.n_samples)
            result[f"march_ms_{name}"] = median_seconds(march, repeats if name == "native" else max(1, repeats // 2)) * 1e3
            result[f"composite_ms_{name}"] = median_seconds(comp, repeats) * 1e3
    finally:
        set_backend(previous)
    result["composite_samples"] = float(s)
    if reference:
        result["march_speedup"] = result["march_ms_torch"] / result["march_ms_native"]
        result["composite_speedup"] = result["composite_ms_torch"] / result["composite_ms_native"]
    return result


if __name__ == "__main__":
    for key, value in bench().items():
        print(f"{key:>22s}: {value:10.2f}")
