"""Side-by-side timing of the fused MLP against plain torch on the Instant-NGP shapes.

Each variant runs forward + backward (gradients for x and every weight) on the same inputs; the
variants are interleaved round-robin so machine noise hits them alike, and medians are reported.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from ngpkit.ops.backend import get_backend, set_backend
from ngpkit.ops.mlp import bf16_uses_amx, fused_mlp, fused_mlp_torch

# name -> (widths, output activation): the density and colour networks of the Instant-NGP NeRF.
SHAPES: dict[str, tuple[tuple[int, ...], str]] = {
    "density": ((32, 64, 16), "none"),
    "colour": ((32, 64, 64, 3), "sigmoid"),
}


def _inputs(widths: tuple[int, ...], n: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, widths[0], generator=gen).requires_grad_()
    ws = [
        (torch.randn(o, i, generator=gen) * (2.0 / i) ** 0.5).requires_grad_() for i, o in zip(widths[:-1], widths[1:])
    ]
    grad = torch.randn(n, widths[-1], generator=gen)
    return x, ws, grad


def _step(fn: Callable[[], torch.Tensor], x: torch.Tensor, ws: list[torch.Tensor], grad: torch.Tensor) -> float:
    for t in (x, *ws):
        t.grad = None
    start = time.perf_counter()
    y = fn()
    y.float().backward(grad)
    return (time.perf_counter() - start) * 1e3


def bench_mlp(n: int = 2**18, repeats: int = 7, seed: int = 0) -> dict:
    """Median ms of forward+backward for torch fp32, torch bf16 autocast, native fp32 and native bf16.

    Returns {"n", "threads", "bf16_amx", "<net>": {"<variant>_ms": ..., "speedup_*": ...}}; native
    entries are None when the kernel could not be built.
    """
    from ngpkit.ops.native import load

    native = load("mlp") is not None
    result: dict = {"n": n, "threads": torch.get_num_threads(), "bf16_amx": bf16_uses_amx()}
    previous = get_backend()
    try:
        for name, (widths, out_act) in SHAPES.items():
            x, ws, grad = _inputs(widths, n, seed)

            def torch_fp32():
                return fused_mlp_torch(x, ws, "relu", out_act)

            def torch_bf16():
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return fused_mlp_torch(x, ws, "relu", out_act)

            def native_of(precision: str) -> Callable[[], torch.Tensor]:
                def run() -> torch.Tensor:
                    set_backend("native")
                    return fused_mlp(x, ws, "relu", out_act, precision)

                return run

            variants = {"torch_fp32": torch_fp32, "torch_bf16": torch_bf16}
            if native:
                variants.update(native_fp32=native_of("fp32"), native_bf16=native_of("bf16"))
            times: dict[str, list[float]] = {k: [] for k in variants}
            for fn in variants.values():  # warm-up (builds, page faults, thread pools)
                _step(fn, x, ws, grad)
            for _ in range(repeats):
                for k, fn in variants.items():
                    times[k].append(_step(fn, x, ws, grad))
            row = {f"{k}_ms": round(statistics.median(v), 2) for k, v in times.items()}
            for k in ("native_fp32", "native_bf16"):
                row.setdefault(f"{k}_ms", None)
            tf, tb = row["torch_fp32_ms"], row["torch_bf16_ms"]
            nf, nb = row["native_fp32_ms"], row["native_bf16_ms"]
            row["speedup_native_fp32_vs_torch_fp32"] = round(tf / nf, 2) if nf else None
            row["speedup_native_bf16_vs_torch_fp32"] = round(tf / nb, 2) if nb else None
            row["speedup_native_bf16_vs_torch_bf16"] = round(tb / nb, 2) if nb else None
            result[name] = row
    finally:
        set_backend(previous)
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(bench_mlp(), indent=2))
