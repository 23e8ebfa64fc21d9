"""Chunks of a frame rendered by one worker thread per core, each running its kernels on one
thread: a chunk's Python and small tensor operations, which occupy one core, overlap another
chunk's kernels instead of leaving the second core idle (the native kernels release Python's GIL,
`ngpkit/ops/csrc/no_gil.h`). Results are the same whoever renders a chunk: every kernel's result
is independent of its thread count."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

Item = TypeVar("Item")
Result = TypeVar("Result")

_worker = threading.local()  # .active: this thread is one of the workers (no pool inside a pool)


def map_in_workers(fn: Callable[[Item], Result], items: Iterable[Item], device: torch.device | str = "cpu",
                   workers: int | None = None) -> list[Result]:
    """[fn(item) for item in items], in order, computed by `workers` threads (default: torch's
    intra-op thread count) of one intra-op thread each, with the caller's gradient mode. In the
    caller's thread where that would not help: one item, one thread, a device other than the CPU
    (whose kernels run elsewhere), or a call from inside a worker."""
    items = list(items)
    threads = torch.get_num_threads()
    workers = threads if workers is None else workers
    if workers < 2 or len(items) < 2 or torch.device(device).type != "cpu" or getattr(_worker, "active", False):
        return [fn(item) for item in items]
    grad = torch.is_grad_enabled()

    def start() -> None:
        _worker.active = True
        torch.set_num_threads(1)  # this thread's own count (OpenMP's per-thread setting)

    def run(item: Item) -> Result:
        with torch.set_grad_enabled(grad):
            return fn(item)

    pool = ThreadPoolExecutor(max_workers=min(workers, len(items)), initializer=start)
    try:
        return list(pool.map(run, items))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # after an error or Ctrl-C no further chunk starts
        torch.set_num_threads(threads)  # what threads created from now on start with, as before
