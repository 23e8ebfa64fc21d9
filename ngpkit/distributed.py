"""Data-parallel training and sharded rendering on torch.distributed (docs/design.md, "Distribution").

A `Comm` says which worker this process is (rank, world size) and does the few collectives
ngpkit needs: the weighted average of gradients, sums of counts, the agreement on when to stop,
a module's buffers computed on rank 0 and broadcast, and views or frames rendered in shards and
gathered on rank 0. A command joins the workers (`init_from_env`) and passes the Comm it gets to
what needs it (the Trainer, the task, evaluation, rendering); nothing reads it from a global. In
one process (`Comm()`) every collective is the identity, so the single-process code path is
unchanged.

Workers are started by torch.distributed's elastic launcher (`launch`, what `--nproc N` uses) or
by `torchrun` across hosts; both set RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE, MASTER_ADDR
and MASTER_PORT, which `init_from_env` reads. Backend: gloo on CPU, NCCL for CUDA tensors (with
gloo beside it for CPU tensors). Collectives time out after `NGP_DIST_TIMEOUT` seconds (default
1800: rank 0's validation of a large split runs while the others wait); a failed or timed-out
collective is one `CollectiveError` naming this worker's rank, never a hang.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import sys
import uuid
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

import torch
import torch.distributed as dist

from ngpkit.errors import NgpError

TIMEOUT_ENV = "NGP_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 1800.0
_STOP_CODES = {None: 0, "Ctrl-C": 1, "SIGTERM": 2}
T = TypeVar("T")


def _timeout_seconds() -> float:
    text = os.environ.get(TIMEOUT_ENV)
    if text is None:
        return DEFAULT_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if value <= 0:
        raise NgpError(f"{TIMEOUT_ENV}={text!r}: give the collective timeout in seconds (a positive number)")
    return value


class CollectiveError(NgpError):
    """A collective failed: another worker stopped or cannot be reached. The process group is
    broken; `exit_now_if_broken` ends the process once the error is said."""


@dataclasses.dataclass
class Comm:
    """This process's place among the workers, and the collectives between them."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))  # NCCL: this GPU

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one worker that writes files and prints."""
        return self.rank == 0

    # --- sharding --------------------------------------------------------------------------
    def shard(self, n: int) -> slice:
        """This worker's contiguous part of n items (the first n % world workers take one more)."""
        base, extra = divmod(n, self.world)
        start = self.rank * base + min(self.rank, extra)
        return slice(start, start + base + (1 if self.rank < extra else 0))

    def row_share(self, generator: torch.Generator, total: int) -> torch.Generator | RowShare:
        """Where per-ray draws made after the batch split (a sampler's jitter) come from: `generator`
        itself in one process; with several, this worker's rows of a global batch of `total` rays
        (`RowShare`), so that every ray is drawn the numbers one process draws for it."""
        return RowShare(generator, self.shard(total), total) if self.distributed else generator

    def rank_generator(self, generator: torch.Generator, step: int) -> torch.Generator:
        """The generator for this worker's own per-sample draws at `step`: `generator` itself in
        one process; with several, a fresh one seeded by (seed, step, rank), so the shared stream
        that draws the global batch stays in step on every worker, the workers' streams are
        disjoint, and a resume with any worker count draws the same numbers."""
        if not self.distributed:
            return generator
        seed = hash((int(generator.initial_seed()), int(step), self.rank)) & ((1 << 63) - 1)
        return torch.Generator(device=generator.device).manual_seed(seed)

    # --- collectives -----------------------------------------------------------------------
    def _run(self, what: str, fn: Callable[[], T]) -> T:
        try:
            return fn()
        except (RuntimeError, ValueError) as exc:  # DistBackendError and gloo's socket errors are RuntimeErrors
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            raise CollectiveError(f"rank {self.rank} of {self.world}: {what} failed: another worker stopped or cannot be "
                           f"reached ({first})") from None

    def _tensor(self, values: list[float]) -> torch.Tensor:
        return torch.tensor(values, dtype=torch.float64, device=self.device)

    def sum(self, values: list[float], what: str = "summing counts") -> list[float]:
        """Element-wise sums over the workers."""
        if not self.distributed:
            return list(values)
        t = self._tensor(values)
        self._run(what, lambda: dist.all_reduce(t, dist.ReduceOp.SUM))
        return t.tolist()

    def sum_tensor(self, t: torch.Tensor, what: str = "summing a map") -> torch.Tensor:
        """`t` summed element-wise over the workers, in place (`t` itself when not distributed)."""
        if self.distributed:
            moved = t.to(self.device)
            self._run(what, lambda: dist.all_reduce(moved, dist.ReduceOp.SUM))
            if moved is not t:
                t.copy_(moved)
        return t

    def average_gradients(self, params: Iterable[torch.nn.Parameter], weight: float, loss: float,
                          samples: int) -> tuple[int, float, int]:
        """Replace every gradient by the average over the workers weighted by `weight` (this
        worker's rays), so the result is the gradient of the mean loss over the global batch
        whatever the split. Returns (global rays, global mean loss, global samples). A parameter
        without a gradient counts as a zero gradient on this worker."""
        total, loss_sum, total_samples = self.sum([weight, loss * weight, samples], "gradient all-reduce")
        scale = weight / max(total, 1e-30)
        for p in params:
            if not p.requires_grad:
                continue
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            grad = p.grad
            grad.mul_(scale)
            self._run("gradient all-reduce", lambda g=grad: dist.all_reduce(g, dist.ReduceOp.SUM))
        return int(round(total)), loss_sum / max(total, 1e-30), int(round(total_samples))

    def agree_stop(self, limit: bool, used: float, requested: str | None) -> tuple[bool, float, str | None]:
        """(whether any worker reached a limit, the largest fraction of the budget used, the stop
        any worker was asked for): every worker stops, and schedules its learning rate, alike."""
        if not self.distributed:
            return limit, used, requested
        t = self._tensor([float(limit), used, float(_STOP_CODES.get(requested, 1))])
        self._run("agreeing on the step to stop at", lambda: dist.all_reduce(t, dist.ReduceOp.MAX))
        code = int(t[2].item())
        names = {v: k for k, v in _STOP_CODES.items()}
        return bool(t[0].item()), float(t[1].item()), names.get(code, "Ctrl-C") if code else None

    def broadcast_tensors(self, tensors: Iterable[torch.Tensor], what: str) -> None:
        """Overwrite the tensors of every worker with rank 0's (in place; bool as uint8)."""
        if not self.distributed:
            return
        for t in tensors:
            view = t.data.view(torch.uint8) if t.dtype == torch.bool else t.data
            moved = view.to(self.device)
            self._run(what, lambda m=moved: dist.broadcast(m, src=0))
            if moved is not view:
                view.copy_(moved)

    def on_main_then_broadcast(self, fn: Callable[[], Any], module: torch.nn.Module, what: str) -> None:
        """Run `fn` (which updates `module`'s buffers) on rank 0 only; every worker then holds its
        result (the Instant-NGP occupancy-grid update: computed once, marched by all)."""
        if self.is_main:
            fn()
        self.broadcast_tensors(list(module.buffers()), what)

    def broadcast_object(self, obj: T, what: str = "sharing settings") -> T:
        """Rank 0's `obj` (picklable) on every worker."""
        if not self.distributed:
            return obj
        box = [obj if self.is_main else None]
        self._run(what, lambda: dist.broadcast_object_list(box, src=0))
        return box[0]

    def sharded_map(self, fn: Callable[[Any], T], items: Iterable[Any], what: str = "gathering renders"
                    ) -> Iterator[tuple[Any, T]]:
        """(item, fn(item)) for every item, in order, on rank 0 (nothing on the others): worker r
        computes items r, r + world, ...; each round's results are gathered on rank 0, so it
        holds at most `world` results at a time."""
        items = list(items)
        if not self.distributed:
            for item in items:
                yield item, fn(item)
            return
        for start in range(0, len(items), self.world):
            mine = start + self.rank
            result = fn(items[mine]) if mine < len(items) else None
            gathered: list | None = [None] * self.world if self.is_main else None
            self._run(what, lambda r=result, g=gathered: dist.gather_object(r, g, dst=0))
            if self.is_main:
                for k, value in enumerate(gathered):
                    if start + k < len(items):
                        yield items[start + k], value


def exit_now_if_broken(error: BaseException, code: int) -> None:
    """End this process with `code` at once if `error` is a failed collective: the process group's
    threads, still tied to the dead worker's sockets, would otherwise abort the interpreter's
    exit ("terminate called without an active exception") after the one-line error. Called once
    the command has raised, so its files are closed and its outputs renamed."""
    if isinstance(error, CollectiveError):
        _leave(code)


def shutdown(code: int = 0) -> None:
    """End this worker once its command has finished with exit status `code`: a barrier (no
    worker leaves while another still needs it), the process group torn down, then `_leave`.
    The interpreter's own exit can abort a worker after its work is done ("terminate called
    without an active exception": static C++ objects of torch.distributed whose threads are
    still joinable), which failed finished two-worker runs in CI twice, once with the group
    already destroyed (how often is not measured). When another worker has already failed (and
    said so), this one leaves at once with its own status, so that the launcher names the worker
    that failed. A group whose collectives failed is left to `exit_now_if_broken` (the command
    raised). Nothing to do in a single process."""
    if not (dist.is_available() and dist.is_initialized()):
        return
    try:
        dist.barrier()
        dist.destroy_process_group()
    except RuntimeError:
        pass
    _leave(code)


def _leave(code: int) -> None:
    """Exit now with `code`, skipping the interpreter's teardown: the command has returned, its
    outputs are written and renamed and its files closed; stdio and logging are flushed here."""
    import logging

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@dataclasses.dataclass(frozen=True)
class RowShare:
    """A worker's rays `part` of a global batch of `total`, for the per-ray draws made after the
    batch is split: each worker draws the whole batch's numbers from the shared stream `generator`
    and keeps its rows (`rand_rows`), so the stream stays in step on every worker, whatever their
    shares, and each ray gets the numbers one process gives it."""

    generator: torch.Generator
    part: slice
    total: int


def rand_rows(draws: torch.Generator | RowShare, rows: int, cols: int) -> torch.Tensor:
    """(rows, cols) uniforms in [0, 1), one row per ray: `torch.rand` from a generator, or this
    worker's rows of the global batch's draw (`RowShare`)."""
    if isinstance(draws, RowShare):
        start, stop, _ = draws.part.indices(draws.total)
        if rows != stop - start:
            raise ValueError(f"rand_rows: {rows} rows asked of a share of {stop - start}")
        return torch.rand(draws.total, cols, generator=draws.generator)[draws.part]
    return torch.rand(rows, cols, generator=draws)


def shard_dataclass(obj: T, part: slice) -> T:
    """A dataclass of tensors sharing their leading dimension (a ray batch), cut to `part`."""
    return dataclasses.replace(obj, **{f.name: getattr(obj, f.name)[part] for f in dataclasses.fields(obj)})


def in_worker() -> bool:
    """Whether a launcher (ngp's --nproc or torchrun) started this process as one of several."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def init_from_env(device: torch.device | str = "cpu") -> Comm:
    """Join the workers described by the launcher's environment (nothing to do in one process):
    the process group (gloo; NCCL too for CUDA), this worker's GPU, its share of the machine's
    cores (torch.set_num_threads), and silence on stdout for every rank but 0. The Comm it
    returns is the caller's to pass on; joined already, it describes the same group again."""
    if not in_worker():
        return Comm()
    env = os.environ
    try:
        rank, world = int(env["RANK"]), int(env["WORLD_SIZE"])
        local_rank, local_world = int(env.get("LOCAL_RANK", rank)), int(env.get("LOCAL_WORLD_SIZE", world))
        env["MASTER_ADDR"], env["MASTER_PORT"]  # noqa: B018  (init_process_group reads them)
    except (KeyError, ValueError) as exc:
        raise NgpError(f"worker environment: RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT must be set by the "
                       f"launcher (torchrun or --nproc); {exc!s} is missing or not a number") from None
    device = torch.device(device)
    collective_device = torch.device("cpu")
    backend = "gloo"
    if device.type == "cuda":
        index = local_rank if device.index is None else device.index
        torch.cuda.set_device(index)
        collective_device = torch.device("cuda", index)
        backend = "cpu:gloo,cuda:nccl"
    comm = Comm(rank, world, local_rank, local_world, collective_device)
    if dist.is_initialized():
        return comm
    torch.set_num_threads(max(1, _cores() // max(local_world, 1)))
    timeout = datetime.timedelta(seconds=_timeout_seconds())
    comm._run("joining the other workers", lambda: dist.init_process_group(
        backend, rank=rank, world_size=world, timeout=timeout,
        device_id=collective_device if device.type == "cuda" else None))
    if rank > 0:
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (for the life of the process) rank 0 alone prints
    return comm


def environment(comm: Comm) -> dict:
    """What a run records about its workers (config.json's environment)."""
    return {"world_size": comm.world, "threads_per_worker": torch.get_num_threads()}


def strip_nproc(argv: list[str]) -> list[str]:
    """`argv` without its --nproc option (the workers get the rest)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--nproc":
            skip = True
        elif not a.startswith("--nproc="):
            out.append(a)
    return out


def launch(nproc: int, words: list[str], argv: list[str]) -> int:
    """Run `ngp WORDS ARGV` as `nproc` local workers with torch.distributed's elastic launcher
    (torchrun's machinery: rendezvous on a free local port, no restarts). When a worker fails the
    launcher stops the others; the failure is one NgpError naming the first failed rank."""
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    if nproc < 1:
        raise NgpError(f"--nproc must be at least 1, got {nproc}")
    if in_worker():
        raise NgpError("--nproc starts its own workers; under torchrun give the worker count to torchrun "
                       "(--nproc-per-node) instead")
    config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=nproc, run_id=uuid.uuid4().hex,
                          rdzv_backend="c10d", rdzv_endpoint="127.0.0.1:0", max_restarts=0, monitor_interval=0.2,
                          start_method="spawn")
    import logging

    logging.getLogger("torch.distributed.elastic").setLevel(logging.CRITICAL)  # its INFO lines are not ours
    from torch.distributed.elastic.multiprocessing.api import SignalException

    try:
        elastic_launch(config, sys.executable)("-m", "ngpkit.cli", *words, *argv)
    except SignalException:  # Ctrl-C / SIGTERM reached every worker too: rank 0 saved and said so
        return 130
    except ChildFailedError as exc:
        rank, failure = first_failure(exc.failures)
        if failure.exitcode == 130:  # interrupted (checkpoint saved), not failed
            return 130
        how = f"signal {failure.signal_name()}" if failure.exitcode < 0 else f"exit status {failure.exitcode}"
        raise NgpError(f"worker rank {rank} of {nproc} failed ({how}); the other workers were stopped") from None
    return 0


def first_failure(failures: dict) -> tuple[int, Any]:
    """(rank, failure) of the elastic launcher's failed workers that failed first by itself: not one
    the launcher stopped with SIGTERM after another failed, then the earliest, then the lowest rank."""
    return min(failures.items(), key=lambda item: (item[1].signal_name() == "SIGTERM", item[1].timestamp, item[0]))
