"""The one loader for all native kernels.

Each kernel family lives in `csrc/<name>.cpp` and is compiled on first use with
torch.utils.cpp_extension (ninja, -O3 -march=native, OpenMP), cached under
$NGPKIT_CACHE (default ~/.cache/ngpkit). A failed build warns once and returns None, so callers
fall back to the PyTorch reference.
"""

from __future__ import annotations

import hashlib
import os
import platform
import warnings
from pathlib import Path
from types import ModuleType

import torch

CSRC = Path(__file__).parent / "csrc"
_modules: dict[str, ModuleType | None] = {}


def cache_root() -> Path:
    return Path(os.environ.get("NGPKIT_CACHE", Path.home() / ".cache" / "ngpkit"))


def _build_dir(name: str, sources: list[Path]) -> Path:
    """A directory keyed by the sources, torch version and CPU, so stale builds are never reused."""
    digest = hashlib.sha256()
    for src in sources:
        digest.update(src.read_bytes())
    digest.update(torch.__version__.encode())
    digest.update(platform.machine().encode())
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
        digest.update(flags.encode())
    except (OSError, StopIteration):
        pass
    path = cache_root() / "extensions" / f"{name}_{digest.hexdigest()[:16]}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def load(name: str) -> ModuleType | None:
    """Compile (once) and import the native extension `name`, or None if that is impossible."""
    if name in _modules:
        return _modules[name]
    module = None
    if os.environ.get("NGPKIT_NO_NATIVE"):
        _modules[name] = None
        return None
    sources = sorted(CSRC.glob(f"{name}.cpp"))
    try:
        if not sources:
            raise FileNotFoundError(f"no source csrc/{name}.cpp")
        from torch.utils.cpp_extension import load as cpp_load

        module = cpp_load(
            name=f"ngpkit_{name}",
            sources=[str(s) for s in sources],
            extra_cflags=["-O3", "-march=native", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
            build_directory=str(_build_dir(name, sources + sorted(CSRC.glob(f"{name}*.h")))),
            verbose=bool(os.environ.get("NGPKIT_VERBOSE_BUILD")),
        )
    except Exception as exc:  # any build failure means: use the reference path
        warnings.warn(
            f"ngpkit: native kernel '{name}' could not be built ({type(exc).__name__}: {str(exc)[:300]}); "
            "using the PyTorch reference path",
            RuntimeWarning,
            stacklevel=2,
        )
        module = None
    _modules[name] = module
    return module
