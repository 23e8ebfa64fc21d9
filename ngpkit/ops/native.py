"""The one loader for all native kernels, built as one binding module.

Each kernel family lives in `csrc/<name>.cpp` and registers its functions with `bind_<name>`;
`csrc/bindings.cpp` gathers them into a single extension, `ngpkit_native`, with one submodule per
family. It is compiled once (torch.utils.cpp_extension: ninja builds the translation units in
parallel; -O3 -march=native, OpenMP), by `ngp build-kernels` or on first use, into
$NGPKIT_CACHE/extensions (default ~/.cache/ngpkit) under a key of everything the build depends on:
every source and header, the flags, the compiler and its version, torch, Python and the CPU.

The sources are copied into the build directory and compiled from there, so every checkout and
every process runs the same build command (two checkouts never rebuild each other's cache). One
process builds while holding a file lock; the others say they are waiting and then import the
result. A finished build is marked by `ready.json` and later imported without invoking ninja.
A failed build warns once and `load` returns None for every family, so callers fall back to the
PyTorch reference; `build()` raises instead (what `ngp build-kernels` reports).

$NGPKIT_NATIVE_ARCH names another -march target than `native`: x86-64-v3 builds the AVX2 + FMA
paths on a CPU that has AVX-512, so that they are tested and timed there (`docs/design.md`,
Hardware); it is a build of its own, under its own key.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib.util
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import sysconfig
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import torch

from ngpkit.errors import NgpError
from ngpkit.progress import phase

CSRC = Path(__file__).parent / "csrc"
KERNELS = ("composite", "grid_render", "hashgrid", "memprobe", "mesh_sdf", "mlp", "pdf", "raymarch")
CFLAGS = ("-O3", "-march=native", "-fopenmp")
ARCH_VARIABLE = "NGPKIT_NATIVE_ARCH"
LDFLAGS = ("-fopenmp",)
READY = "ready.json"
_UNBUILT = object()
_first_load = threading.Lock()
_extension: ModuleType | None | object = _UNBUILT


class NativeBuildError(NgpError):
    """The native extension could not be compiled or imported here."""


@dataclass(frozen=True)
class ExtensionSpec:
    """What one extension is built from: compiled sources, included headers, flags."""

    name: str
    sources: tuple[Path, ...]
    headers: tuple[Path, ...] = ()
    cflags: tuple[str, ...] = CFLAGS
    ldflags: tuple[str, ...] = LDFLAGS


@dataclass
class BuildResult:
    module: ModuleType
    directory: Path
    built: bool  # compiled by this call (False: an earlier build was imported)
    waited: bool  # another process held the build lock first
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


def cache_root() -> Path:
    return Path(os.environ.get("NGPKIT_CACHE", Path.home() / ".cache" / "ngpkit"))


def target_arch() -> str:
    """The -march target of the build: $NGPKIT_NATIVE_ARCH (e.g. x86-64-v3), else `native`."""
    arch = os.environ.get(ARCH_VARIABLE, "").strip() or "native"
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.+-]*", arch):
        raise NativeBuildError(f"${ARCH_VARIABLE}={arch!r} is not a compiler -march target (e.g. native, x86-64-v3)")
    return arch


def native_spec() -> ExtensionSpec:
    """The spec of `ngpkit_native` from the package's csrc/ folder, for `target_arch()`."""
    cflags = tuple(f"-march={target_arch()}" if flag == "-march=native" else flag for flag in CFLAGS)
    return ExtensionSpec("ngpkit_native", tuple([CSRC / "bindings.cpp"] + [CSRC / f"{name}.cpp" for name in KERNELS]),
                         tuple(sorted(CSRC.glob("*.h"))), cflags)


def _compiler() -> str:
    """The C++ compiler torch will call ($CXX, else c++) and its version banner."""
    cxx = os.environ.get("CXX", "c++")
    where = shutil.which(cxx)
    if where is None:
        return f"{cxx}: not found"
    try:
        banner = subprocess.run([where, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        banner = f"unavailable ({exc})"
    return f"{os.path.realpath(where)}\n{banner.strip()}"


def _cpu_flags() -> str:
    try:
        return next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return platform.processor()


def build_key(spec: ExtensionSpec) -> str:
    """A digest of everything the compiled module depends on (not of where the sources live)."""
    missing = [p.name for p in spec.sources + spec.headers if not p.is_file()]
    if missing:
        raise NativeBuildError(f"missing kernel sources: {', '.join(missing)}")
    digest = hashlib.sha256()
    for kind, paths in (("source", spec.sources), ("header", spec.headers)):
        for path in paths:
            digest.update(f"{kind}:{path.name}:".encode())
            digest.update(path.read_bytes())
    parts = [spec.name, " ".join(spec.cflags), " ".join(spec.ldflags), _compiler(), torch.__version__,
             str(torch.compiled_with_cxx11_abi()), sys.version, str(sysconfig.get_config_var("EXT_SUFFIX")),
             platform.machine(), _cpu_flags()]
    for part in parts:
        digest.update(b"\0" + part.encode())
    return digest.hexdigest()[:16]


def build_dir(spec: ExtensionSpec) -> Path:
    return cache_root() / "extensions" / f"{spec.name}-{build_key(spec)}"


@contextlib.contextmanager
def _build_lock(path: Path, what: str) -> Iterator[bool]:
    """Hold an exclusive lock on `path` (released by the OS if the holder dies); yields whether
    another process held it first, saying so while waiting."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        waited = False
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            waited = True
            with phase(f"waiting for another process building {what} (lock {path})", delay=0.0):
                fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield waited
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _import(name: str, library: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, library)
    if spec is None or spec.loader is None:
        raise NativeBuildError(f"{library}: not an importable extension")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _library(directory: Path, name: str) -> Path:
    return directory / f"{name}{'.pyd' if sys.platform == 'win32' else '.so'}"


def _compile(spec: ExtensionSpec, sources: list[Path], directory: Path, verbose: bool) -> ModuleType:
    """Compile `sources` (copies inside `directory`) with torch's JIT builder and import them."""
    from torch.utils.cpp_extension import load as cpp_load

    return cpp_load(name=spec.name, sources=[str(s) for s in sources], extra_cflags=list(spec.cflags),
                    extra_ldflags=list(spec.ldflags), extra_include_paths=[str(directory / "src")],
                    build_directory=str(directory), verbose=verbose)


def _ready(directory: Path, name: str) -> dict | None:
    try:
        info = json.loads((directory / READY).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return info if _library(directory, name).is_file() else None


def ensure_built(spec: ExtensionSpec, force: bool = False, verbose: bool | None = None) -> BuildResult:
    """Import the extension, compiling it first unless this exact build is cached; concurrent
    callers (threads or processes) build it once. Raises NativeBuildError when it cannot."""
    verbose = bool(os.environ.get("NGPKIT_VERBOSE_BUILD")) if verbose is None else verbose
    directory = build_dir(spec)
    info = None if force else _ready(directory, spec.name)
    if info is not None:
        return BuildResult(_import(spec.name, _library(directory, spec.name)), directory, False, False, 0.0, info)
    what = f"the native kernels ({spec.name})"
    with _build_lock(directory.with_name(directory.name + ".lock"), what) as waited:
        info = None if (force and not waited) else _ready(directory, spec.name)
        if info is not None:  # built by the process we waited for
            return BuildResult(_import(spec.name, _library(directory, spec.name)), directory, False, waited, 0.0, info)
        (directory / READY).unlink(missing_ok=True)
        (directory / "lock").unlink(missing_ok=True)  # older torch: a killed build's baton would block forever
        src = directory / "src"
        src.mkdir(parents=True, exist_ok=True)
        copies = []
        for path in spec.sources + spec.headers:
            shutil.copyfile(path, src / path.name)
            if path in spec.sources:
                copies.append(src / path.name)
        start = time.time()
        units = _object_counter(directory, len(copies), start)
        try:
            with phase(f"compiling {what}, once per kernel version (about a minute or two; cache {directory})",
                       total=len(copies), count=units, unit="files", every=10.0, delay=0.0):
                module = _compile(spec, copies, directory, verbose)
        except Exception as exc:
            raise NativeBuildError(f"the native kernels could not be built: {_diagnosis(exc, directory)} (set "
                                   "NGPKIT_VERBOSE_BUILD=1 for the compiler's whole output)") from exc
        seconds = time.time() - start
        info = {"key": directory.name, "seconds": round(seconds, 1), "built": time.strftime("%Y-%m-%d %H:%M:%S"),
                "compiler": _compiler().splitlines()[0], "torch": torch.__version__, "flags": list(spec.cflags)}
        (directory / (READY + ".tmp")).write_text(json.dumps(info, indent=2))
        os.replace(directory / (READY + ".tmp"), directory / READY)
        return BuildResult(module, directory, True, waited, seconds, info)


def _diagnosis(exc: Exception, directory: Path) -> str:
    """The compiler's first error line (else the exception's first line) as one line, with the
    build directory's path left out."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    errors = [line for line in lines if ": error" in line or ": fatal error" in line]
    text = (errors or lines or [type(exc).__name__])[0].replace(f"{directory / 'src'}/", "")
    return f"{type(exc).__name__}: {text[:300]}"


def _object_counter(directory: Path, total: int, since: float) -> Callable[[], int]:
    """How many translation units ninja has finished (object files newer than `since`)."""
    def count() -> int:
        done = 0
        for path in directory.glob("*.o"):
            with contextlib.suppress(OSError):
                done += path.stat().st_mtime >= since - 1.0
        return min(done, total)

    return count


def build(force: bool = False) -> BuildResult:
    """Build (or find already built) `ngpkit_native`; raises NativeBuildError on failure."""
    global _extension
    if os.environ.get("NGPKIT_NO_NATIVE"):
        raise NativeBuildError("NGPKIT_NO_NATIVE is set: the native kernels are disabled here")
    result = ensure_built(native_spec(), force=force)
    _extension = result.module
    return result


def _build() -> ModuleType | None:
    """The extension, or None (with one warning) when it cannot be built here."""
    if os.environ.get("NGPKIT_NO_NATIVE"):
        return None
    try:
        return ensure_built(native_spec()).module
    except Exception as exc:  # any build failure means: use the reference path
        warnings.warn(f"ngpkit: {exc}; using the PyTorch reference path", RuntimeWarning, stacklevel=3)
        return None


def load(name: str) -> ModuleType | None:
    """The native kernel family `name` (a submodule of the one extension), or None if the
    extension cannot be built here."""
    global _extension
    if name not in KERNELS:
        raise ValueError(f"unknown native kernel family {name!r} (known: {', '.join(KERNELS)})")
    if _extension is _UNBUILT:
        with _first_load:  # threads rendering chunks side by side may all arrive first
            if _extension is _UNBUILT:
                _extension = _build()
    return None if _extension is None else getattr(_extension, name)
