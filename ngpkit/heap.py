"""Keep freed memory in the process heap (glibc), so that training steps reuse it.

A training step allocates and frees the same large activation tensors every time. glibc serves
blocks above its mmap threshold with fresh mmap()s and trims the heap on free, so each step pays
page faults on tens of megabytes (docs/design.md, "Hardware": a fresh tensor is written ~5x slower than a
reused one); measured on a 2-core CPU, a NeRF step got 25-35 % faster with the heap kept, and a
fern frame with proposal sampling (chunks of 4,096 rays) 1.95 s instead of 2.3 s. This is a
process-wide setting, so only the command-line entry point calls it, for every command; memory
then stays with the process until it exits (the peak is unchanged).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_done = False


def retain_freed_memory() -> bool:
    """Serve every allocation from the heap and never trim it; True when applied (glibc only)."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    return _done
