"""Backend selection for ops: 'auto' (native where it built, else torch), 'torch', or 'native'."""

from __future__ import annotations

import torch

from ngpkit.errors import NgpError

_BACKENDS = ("auto", "torch", "native")
_backend = "auto"


def set_backend(name: str) -> None:
    global _backend
    if name not in _BACKENDS:
        raise NgpError(f"unknown backend '{name}' (choose from {', '.join(_BACKENDS)})")
    _backend = name


def get_backend() -> str:
    return _backend


def use_native(extension: str, *tensors: torch.Tensor) -> bool:
    """True when the native `extension` should run for these tensors.

    'native' raises if the extension cannot be built or the tensors are not on the CPU;
    'auto' falls back to the reference quietly (after the loader's one-time warning).
    """
    if _backend == "torch":
        return False
    on_cpu = all(t.device.type == "cpu" for t in tensors)
    if _backend == "native":
        if not on_cpu:
            raise NgpError("backend 'native' runs on the CPU; use 'auto' or 'torch' for CUDA tensors")
        from ngpkit.ops.native import load

        if load(extension) is None:
            raise NgpError(f"backend 'native' requested but the '{extension}' extension failed to build")
        return True
    if not on_cpu:
        return False
    from ngpkit.ops.native import load

    return load(extension) is not None
