"""What else ran on the machine during a benchmark, and whether the machine's speed held.

A shared machine's speed moves by large factors over hours without any process of ours to show
for it (the machines paragraph that opens docs/measurements.md), and a benchmark beside another
job measures neither. `MachineWatch` around a benchmark reports two things, so that its figures
say what they are worth:

- the share of all CPUs' time that other processes used while it ran: the busy time of
  `/proc/stat` (Linux) less this process's and its waited-for children's CPU time;
- a short fixed workload timed right before and right after (a float32 matrix product and random
  row reads from a 32 MiB table, the two kinds of work the kernels do: the MLPs' and the hash
  grid's), whose ratio says whether the machine ran at the same speed at the end as at the start.

Other processes are counted over all the CPUs /proc/stat lists (in a container, the host's).

Neither makes figures from different runs comparable; they say when figures from one run are not.
"""

from __future__ import annotations

import functools
import os
import resource
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType

import torch

from ngpkit.bench.timing import median_seconds
from ngpkit.ops.hashgrid import HashGridMeta, new_table

PROC_STAT = Path("/proc/stat")
BUSY_FIELDS = (0, 1, 2, 5, 6, 7)  # user, nice, system, irq, softirq, steal (idle and iowait are not)
OTHERS_WARN = 0.05  # other processes' share of the CPUs above which the figures are suspect
DRIFT_WARN = 0.15  # the gauge's change from start to end above which the machine's speed moved

GEMM_SIZE = 512  # the matrix product: 0.27 GFLOP a call
GEMM_REPEATS = 100
TABLE_LOG2_ROWS = 22  # random reads of 8-byte rows from a 32 MiB table (2 floats, as a hash level's)
READS = 1 << 20
READ_REPEATS = 20
WARM_CALLS = 20


@dataclass(frozen=True)
class CpuTimes:
    """Cumulative CPU time, in seconds: all CPUs busy and in total (None where /proc/stat is not
    readable), and this process with its waited-for children."""

    busy: float | None
    total: float | None
    own: float


@dataclass(frozen=True)
class Gauge:
    """The fixed workload's rates: float32 matrix product GFLOP/s and random row reads per second."""

    gemm_gflops: float
    reads_per_s: float


@dataclass(frozen=True)
class MachineReport:
    """What `MachineWatch` saw: other processes' share of all CPUs' time (None off Linux), the
    benchmark's wall seconds, and the gauge before and after."""

    others_share: float | None
    seconds: float
    before: Gauge
    after: Gauge

    @property
    def drift(self) -> float:
        """The largest relative change of a gauge rate from before to after (signed, after / before - 1)."""
        changes = (self.after.gemm_gflops / self.before.gemm_gflops - 1.0,
                   self.after.reads_per_s / self.before.reads_per_s - 1.0)
        return max(changes, key=abs)

    def warnings(self) -> list[str]:
        """Why the figures may not hold, one line each (none when the machine was quiet and steady)."""
        out = []
        if self.others_share is not None and self.others_share > OTHERS_WARN:
            out.append(f"other processes used {100 * self.others_share:.0f} % of the CPUs while this ran: "
                       f"its timings measure a shared machine")
        if abs(self.drift) > DRIFT_WARN:
            out.append(f"the machine's speed moved by {100 * self.drift:+.0f} % between the start and the end "
                       f"(the gauge's rates): compare only figures measured side by side")
        return out

    def summary(self) -> str:
        """One line of figures, then the warnings, each on its own line."""
        others = "unknown (no /proc/stat)" if self.others_share is None else f"{100 * self.others_share:.1f} %"
        line = (f"machine   : other processes {others} of the CPUs over {self.seconds:.0f} s; gauge before / after: "
                f"matrix product {self.before.gemm_gflops:.0f} / {self.after.gemm_gflops:.0f} GFLOP/s, random reads "
                f"{self.before.reads_per_s / 1e6:.0f} / {self.after.reads_per_s / 1e6:.0f} M/s")
        return "\n".join([line] + [f"warning   : {w}" for w in self.warnings()])

    def as_dict(self) -> dict:
        return {"others_share": self.others_share, "seconds": self.seconds, "before": asdict(self.before),
                "after": asdict(self.after), "drift": self.drift, "warnings": self.warnings()}


def parse_proc_stat(text: str, ticks_per_s: float) -> tuple[float, float]:
    """(busy, total) seconds of all CPUs from the text of /proc/stat (its aggregate `cpu` line)."""
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu":
            values = [float(v) for v in fields[1:]]
            # guest time is already counted in user; the first 8 fields are the whole
            total = sum(values[:8])
            busy = sum(values[i] for i in BUSY_FIELDS if i < len(values))
            return busy / ticks_per_s, total / ticks_per_s
    raise ValueError("/proc/stat: no aggregate 'cpu' line")


def cpu_times(stat: Path = PROC_STAT) -> CpuTimes:
    """The machine's and this process's CPU time now."""
    own = sum(getattr(resource.getrusage(who), field) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
              for field in ("ru_utime", "ru_stime"))
    try:
        busy, total = parse_proc_stat(stat.read_text(), float(os.sysconf("SC_CLK_TCK")))
    except (OSError, ValueError):
        busy, total = None, None
    return CpuTimes(busy, total, own)


def others_share(start: CpuTimes, end: CpuTimes) -> float | None:
    """Other processes' share of all CPUs' time between two readings, in [0, 1]; None without
    /proc/stat readings or with no time between them."""
    if start.busy is None or end.busy is None or start.total is None or end.total is None:
        return None
    elapsed = end.total - start.total
    if elapsed <= 0:
        return None
    others = (end.busy - start.busy) - (end.own - start.own)
    return min(max(others / elapsed, 0.0), 1.0)


def gauge() -> Gauge:
    """The fixed workload, at torch's thread count (about 0.6 s): the median call of each part
    (`median_seconds`). On the AVX-512 machine (2026-12-24) eight matrix-product gauges in a row
    read medians of 134-165 GFLOP/s, the machine's own unsteadiness within seconds; hence the 15 %
    before a change is called one."""
    a, b, table, rows = _gauge_inputs()
    for _ in range(WARM_CALLS):  # a process's first calls run slower (the threads and the clock rise)
        a @ b, table.index_select(0, rows)
    gemm = median_seconds(lambda: a @ b, GEMM_REPEATS)
    reads = median_seconds(lambda: table.index_select(0, rows), READ_REPEATS)
    return Gauge(2.0 * GEMM_SIZE**3 / gemm / 1e9, READS / reads)


@functools.cache
def _gauge_inputs() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The gauge's operands, made once and kept, the table allocated as the hash grid's are
    (`new_table`: advised to huge pages before its first touch). A plain table read at 51-61 M
    rows a second in a process's first gauge and 96-114 M in its second, seconds later (most
    likely its pages moved to huge ones meanwhile); allocated this way, 99-118 M in both."""
    generator = torch.Generator().manual_seed(0)
    meta = HashGridMeta.create(dim=3, n_levels=1, n_features=2, log2_T=TABLE_LOG2_ROWS, n_min=256, n_max=256)
    table = new_table(meta)  # one hashed level of 2^TABLE_LOG2_ROWS rows ((256 + 1)^3 is larger)
    table.copy_(torch.rand(table.shape, generator=generator))
    return (torch.rand(GEMM_SIZE, GEMM_SIZE, generator=generator), torch.rand(GEMM_SIZE, GEMM_SIZE, generator=generator),
            table, torch.randint(0, table.shape[0], (READS,), generator=generator))


class MachineWatch:
    """`with MachineWatch() as watch: ...` then `watch.report`: the gauge is timed at the start
    and the end (outside the readings of CPU time, so it does not count as another process)."""

    def __init__(self) -> None:
        self.report: MachineReport | None = None

    def __enter__(self) -> MachineWatch:
        self._before = gauge()
        self._start = cpu_times()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        seconds = time.perf_counter() - self._t0
        end = cpu_times()
        if kind is None:
            self.report = MachineReport(others_share(self._start, end), seconds, self._before, gauge())
