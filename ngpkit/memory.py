"""Memory needs: how much memory a new allocation can get here, and the one-line refusal of a
list of needs that add up to more (with the estimate and its largest parts in the message).

The estimates themselves are made where the sizes are known: `ngpkit.tasks.memory` for training
(hash tables, MLPs, grids, activations), `ngpkit.cameras.paths` for camera paths.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from ngpkit.errors import NgpError


@dataclass(frozen=True)
class Need:
    """One large allocation: what it is, its size, and the settings that make it so."""

    what: str
    bytes: float
    because: str = ""


def peak_rss_gb() -> float:
    """This process's peak resident memory so far, in GiB (Linux reports kB), to 3 decimals."""
    import resource  # Unix only: imported here so that importing this module does not need it

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3)


def format_bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n / 1e3:.1f} kB"


def available_bytes(device: torch.device | str = "cpu") -> int | None:
    """Memory a new allocation can get now: free GPU memory on CUDA; on the CPU, MemAvailable plus
    free swap from /proc/meminfo (else the physical memory); None when unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        try:
            return int(torch.cuda.mem_get_info(device)[0])
        except (RuntimeError, AssertionError):
            return None
    try:
        fields = {}
        with open("/proc/meminfo") as f:
            for line in f:
                key, _, rest = line.partition(":")
                fields[key] = int(rest.split()[0]) * 1024
        if "MemAvailable" in fields:
            return fields["MemAvailable"] + fields.get("SwapFree", 0)
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_needs(needs: list[Need], what: str, device: torch.device | str = "cpu", available: int | None = None,
                hint: str = "") -> None:
    """NgpError when the needs add up to more than `available` (default: `available_bytes`)."""
    total = sum(n.bytes for n in needs)
    available = available_bytes(device) if available is None else available
    if available is None or total <= available:
        return
    big = sorted(needs, key=lambda n: -n.bytes)[:3]
    parts = "; ".join(f"{n.what} {format_bytes(n.bytes)}" + (f" ({n.because})" if n.because else "") for n in big)
    raise NgpError(f"{what} needs at least {format_bytes(total)} of memory but {format_bytes(available)} is "
                   f"available on {torch.device(device).type}: {parts}" + (f"; {hint}" if hint else ""))


def release_freed_memory() -> None:
    """Hand the memory that freed tensors left in the C allocator's heap back to the system
    (glibc's malloc_trim; nothing elsewhere), so that one long process running several heavy
    stages (`ngp capture`) peaks at its largest stage's memory and not at their sum. After
    `ngp eval` of the fox this returns 0.55 GB of 1.33 GB."""
    import ctypes
    import ctypes.util
    import gc

    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    name = ctypes.util.find_library("c")
    try:
        trim = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc (musl, macOS): its allocator returns memory itself
        trim = None
    if trim is not None:
        trim(0)
