"""Side-by-side timing of the hash encoding: PyTorch reference vs native kernel, same inputs.

Run it under the shared benchmark lock (`flock /tmp/ngp-bench.lock python -m ngpkit.bench.hashgrid`);
the numbers are medians of `repeats` runs after one warm-up.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections.abc import Callable

import torch

from ngpkit.bench.timing import median_seconds
from ngpkit.ops.hashgrid import HashGridMeta, _HashEncodeNative, hash_encode_torch, new_table
from ngpkit.ops.native import load


def sample_points(n_points: int, dim: int, pattern: str, generator: torch.Generator) -> torch.Tensor:
    """'random': uniform in [0,1]^d. 'rays': runs of 256 consecutive samples along random rays with
    the Instant-NGP marching step sqrt(3)/1024, the spatially coherent pattern of a NeRF batch."""
    if pattern == "random":
        return torch.rand(n_points, dim, generator=generator)
    if pattern != "rays":
        raise ValueError(f"pattern must be 'random' or 'rays', got '{pattern}'")
    per_ray = 256
    n_rays = math.ceil(n_points / per_ray)
    origins = 0.1 + 0.8 * torch.rand(n_rays, dim, generator=generator)
    dirs = torch.nn.functional.normalize(torch.randn(n_rays, dim, generator=generator), dim=1)
    t = torch.arange(per_ray, dtype=torch.float32) * (math.sqrt(3) / 1024)
    points = origins[:, None, :] + dirs[:, None, :] * t[None, :, None]
    return points.reshape(-1, dim)[:n_points].clamp(0, 1).contiguous()


def _time_impl(encode: Callable, x: torch.Tensor, table: torch.Tensor, meta: HashGridMeta, repeats: int) -> dict:
    """Median forward, backward (table gradient) and total milliseconds, both timed in each repeat."""
    grad_out = torch.randn(x.shape[0], meta.output_dim, generator=torch.Generator().manual_seed(1))
    forward, backward, total = [], [], []
    for repeat in range(repeats + 1):  # the first is a warm-up
        t0 = time.perf_counter()
        out = encode(x, table, meta)
        t1 = time.perf_counter()
        torch.autograd.grad(out, table, grad_out)
        t2 = time.perf_counter()
        del out
        if repeat:
            forward.append((t1 - t0) * 1e3)
            backward.append((t2 - t1) * 1e3)
            total.append((t2 - t0) * 1e3)
    return {
        "forward_ms": statistics.median(forward),
        "backward_ms": statistics.median(backward),
        "total_ms": statistics.median(total),
    }


def bench_hashgrid(
    n_points: int = 2**18,
    dim: int = 3,
    n_levels: int = 16,
    n_features: int = 2,
    log2_T: int = 19,
    n_min: int = 16,
    n_max: int = 2048,
    pattern: str = "random",
    repeats: int = 5,
    include_reference: bool = True,
    seed: int = 0,
    half: bool = False,
) -> dict:
    """Median forward / backward (table gradient) milliseconds and samples per second, native and
    reference, with the native speed-up; the native entry is absent where the kernel did not build.
    half: also the native kernels reading a float16 copy of the table ("native_fp16", the same
    points), and the milliseconds of making that copy from the float32 table ("half_copy_ms")."""
    generator = torch.Generator().manual_seed(seed)
    meta = HashGridMeta.create(dim, n_levels, n_features, log2_T, n_min, n_max)
    x = sample_points(n_points, dim, pattern, generator)
    table = new_table(meta)
    with torch.no_grad():
        table.copy_(torch.rand(meta.total_entries, n_features, generator=generator) * 2e-4 - 1e-4)
    table.requires_grad_()
    result: dict = {
        "n_points": n_points,
        "dim": dim,
        "n_levels": n_levels,
        "n_features": n_features,
        "log2_T": log2_T,
        "pattern": pattern,
        "threads": torch.get_num_threads(),
        "repeats": repeats,
    }
    impls: dict[str, Callable] = {}
    if load("hashgrid") is not None:
        impls["native"] = _HashEncodeNative.apply
        if half:
            table_half = new_table(meta, torch.float16)
            result["half_copy_ms"] = median_seconds(lambda: table_half.copy_(table.detach()), repeats) * 1e3
            impls["native_fp16"] = lambda x, t, m: _HashEncodeNative.apply(x, t, m, table_half)
    if include_reference:
        impls["reference"] = hash_encode_torch
    for name, encode in impls.items():
        timing = _time_impl(encode, x, table, meta, repeats)
        timing["samples_per_s"] = n_points / (timing["total_ms"] * 1e-3)
        result[name] = timing
    if "native" in result and "reference" in result:
        for key in ("forward_ms", "backward_ms", "total_ms"):
            result[f"speedup_{key[:-3]}"] = result["reference"][key] / max(result["native"][key], 1e-9)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description="time the hash encoding, reference vs native")
    parser.add_argument("--n-points", type=int, default=2**18)
    parser.add_argument("--dim", type=int, default=3)
    parser.add_argument("--log2-T", type=int, default=19)
    parser.add_argument("--features", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--pattern", choices=["random", "rays", "both"], default="both")
    parser.add_argument("--no-reference", action="store_true")
    parser.add_argument("--half", action="store_true", help="also time the kernels on a float16 copy of the table")
    args = parser.parse_args()
    patterns = ["random", "rays"] if args.pattern == "both" else [args.pattern]
    for pattern in patterns:
        result = bench_hashgrid(
            n_points=args.n_points,
            dim=args.dim,
            n_features=args.features,
            log2_T=args.log2_T,
            pattern=pattern,
            repeats=args.repeats,
            include_reference=not args.no_reference,
            half=args.half,
        )
        print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
