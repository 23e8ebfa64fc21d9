"""Kernels: the only package that knows native code exists.

Every op has a pure-PyTorch reference (`*_torch`) and, where it pays, a native implementation;
`backend` picks one per call (auto | torch | native).
"""

from ngpkit.ops.backend import get_backend, set_backend, use_native

__all__ = ["get_backend", "set_backend", "use_native"]
