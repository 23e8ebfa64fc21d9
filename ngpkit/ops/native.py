"""The one loader for all native kernels, built as one binding module.

Each kernel family lives in `csrc/<name>.cpp` and registers its functions with `bind_<name>`;
`csrc/bindings.cpp` gathers them into a single extension, `ngpkit_native`, with one submodule per
family. It is compiled on first use with torch.utils.cpp_extension (ninja builds the translation
units in parallel; -O3 -march=native, OpenMP) and cached under $NGPKIT_CACHE (default
~/.cache/ngpkit), keyed by every source and header, the torch version and the CPU. A failed build
warns once and `load` returns None for every family, so callers fall back to the PyTorch reference.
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
KERNELS = ("composite", "hashgrid", "mesh_sdf", "mlp", "raymarch")
_UNBUILT = object()
_extension: ModuleType | None | object = _UNBUILT


def cache_root() -> Path:
    return Path(os.environ.get("NGPKIT_CACHE", Path.home() / ".cache" / "ngpkit"))


def _build_dir(files: list[Path]) -> Path:
    """A directory keyed by the sources, torch version and CPU, so stale builds are never reused."""
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    digest.update(torch.__version__.encode())
    digest.update(platform.machine().encode())
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
        digest.update(flags.encode())
    except (OSError, StopIteration):
        pass
    path = cache_root() / "extensions" / f"native_{digest.hexdigest()[:16]}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _build() -> ModuleType | None:
    """Compile (once per source state) and import the extension, or warn and return None."""
    if os.environ.get("NGPKIT_NO_NATIVE"):
        return None
    try:
        sources = [CSRC / "bindings.cpp"] + [CSRC / f"{name}.cpp" for name in KERNELS]
        missing = [s.name for s in sources if not s.is_file()]
        if missing:
            raise FileNotFoundError(f"missing kernel sources: {', '.join(missing)}")
        from torch.utils.cpp_extension import load as cpp_load

        return cpp_load(
            name="ngpkit_native",
            sources=[str(s) for s in sources],
            extra_cflags=["-O3", "-march=native", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
            build_directory=str(_build_dir(sources + sorted(CSRC.glob("*.h")))),
            verbose=bool(os.environ.get("NGPKIT_VERBOSE_BUILD")),
        )
    except Exception as exc:  # any build failure means: use the reference path
        warnings.warn(
            f"ngpkit: the native kernels could not be built ({type(exc).__name__}: {str(exc)[:300]}); "
            "using the PyTorch reference path",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def load(name: str) -> ModuleType | None:
    """The native kernel family `name` (a submodule of the one extension), or None if the
    extension cannot be built here."""
    global _extension
    if name not in KERNELS:
        raise ValueError(f"unknown native kernel family {name!r} (known: {', '.join(KERNELS)})")
    if _extension is _UNBUILT:
        _extension = _build()
    return None if _extension is None else getattr(_extension, name)
