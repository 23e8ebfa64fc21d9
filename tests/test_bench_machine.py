"""`ngpkit.bench.machine`: other processes' share of the CPUs from /proc/stat readings, the speed
gauge's drift, and the warnings a benchmark prints from them."""

from __future__ import annotations

import json
import math

import pytest

from ngpkit.bench.machine import (
    CpuTimes,
    Gauge,
    MachineReport,
    MachineWatch,
    cpu_times,
    others_share,
    parse_proc_stat,
)
from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import generate

STAT = """cpu  1000 20 300 5000 40 5 15 60 0 0
cpu0 500 10 150 2500 20 2 8 30 0 0
cpu1 500 10 150 2500 20 3 7 30 0 0
intr 12345
"""


def test_parse_proc_stat_reads_the_aggregate_line():
    # busy: user, nice, system, irq, softirq, steal; total adds idle and iowait
    busy, total = parse_proc_stat(STAT, ticks_per_s=100.0)
    assert busy == pytest.approx((1000 + 20 + 300 + 5 + 15 + 60) / 100.0)
    assert total == pytest.approx((1000 + 20 + 300 + 5000 + 40 + 5 + 15 + 60) / 100.0)
    with pytest.raises(ValueError, match="no aggregate 'cpu' line"):
        parse_proc_stat("intr 1\n", 100.0)


def test_others_share_is_the_busy_time_not_ours():
    start = CpuTimes(busy=10.0, total=100.0, own=3.0)
    # 20 s of both CPUs (40 CPU-seconds): 30 busy, 18 of them ours -> 12 / 40 others
    assert others_share(start, CpuTimes(busy=40.0, total=140.0, own=21.0)) == pytest.approx(0.3)
    # our own time counted beyond the busy time (clock granularity) never makes a negative share
    assert others_share(start, CpuTimes(busy=20.0, total=140.0, own=15.0)) == 0.0
    assert others_share(start, CpuTimes(busy=None, total=None, own=5.0)) is None
    assert others_share(start, CpuTimes(busy=10.0, total=100.0, own=3.0)) is None  # no time between them


def test_cpu_times_without_proc_stat(tmp_path):
    times = cpu_times(tmp_path / "missing")
    assert times.busy is None and times.total is None and times.own > 0


def report(others: float | None, before: Gauge, after: Gauge) -> MachineReport:
    return MachineReport(others, 60.0, before, after)


def test_warnings_name_the_share_and_the_drift():
    steady = Gauge(100.0, 2e8)
    quiet = report(0.01, steady, Gauge(104.0, 1.95e8))
    assert quiet.warnings() == [] and quiet.drift == pytest.approx(0.04)
    assert "warning" not in quiet.summary() and "1.0 %" in quiet.summary()
    busy = report(0.25, steady, steady)
    assert busy.warnings() == ["other processes used 25 % of the CPUs while this ran: its timings measure a "
                               "shared machine"]
    slowed = report(None, steady, Gauge(99.0, 1.4e8))  # the larger change of the two rates
    assert slowed.drift == pytest.approx(-0.3)
    [warning] = slowed.warnings()
    assert "moved by -30 %" in warning and "unknown" in slowed.summary()
    assert slowed.summary().splitlines()[1].startswith("warning   : the machine's speed moved")
    assert report(0.0, steady, steady).as_dict()["warnings"] == []


def test_watch_reports_a_real_interval():
    with MachineWatch() as watch:
        sum(i * i for i in range(200_000))  # our own work: not another process's
    got = watch.report
    assert got is not None and got.seconds > 0
    for g in (got.before, got.after):
        assert math.isfinite(g.gemm_gflops) and g.gemm_gflops > 0 and g.reads_per_s > 0
    assert got.others_share is None or 0.0 <= got.others_share <= 1.0


def test_watch_leaves_no_report_after_an_error():
    watch = MachineWatch()
    with pytest.raises(RuntimeError, match="boom"):
        with watch:
            raise RuntimeError("boom")
    assert watch.report is None


def test_bench_ngp_reports_the_machine(tmp_path, capsys):
    """`ngp bench ngp --json`: the benchmark's figures with the machine's (what else ran, the gauge)."""
    scene = generate(tmp_path / "scene", res=16, views=6)
    tiny = ["--set", "model.n_levels=4", "--set", "model.log2_T=12", "--set", "model.n_max=64",
            "--set", "rays.target_samples=2048", "--set", "sampler=grid", "--set", "sampler.resolution=16"]
    assert ngp(["bench", "ngp", str(scene), "--steps", "4", "--val-views", "1", "--repeats", "1", "--skip-reference",
                "--json", *tiny]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    machine = result["machine"]
    assert machine["seconds"] > 0 and machine["before"]["gemm_gflops"] > 0 and machine["after"]["reads_per_s"] > 0
    assert machine["others_share"] is None or 0.0 <= machine["others_share"] <= 1.0
    assert "machine   : other processes" in captured.err  # the text line goes to stderr beside the JSON
