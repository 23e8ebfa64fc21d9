"""The memory probes behind the hash grid's floor (ngpkit.bench.hashgrid_floor) against PyTorch."""

from __future__ import annotations

import pytest
import torch

from ngpkit.bench.hashgrid_floor import fits, line_reuse, traffic_floor
from ngpkit.ops.hashgrid import HashGridMeta
from ngpkit.ops.native import load


@pytest.fixture(scope="module")
def probe():
    ext = load("memprobe")
    assert ext is not None, "the native extension failed to build"
    return ext


@pytest.mark.parametrize("n_features,ahead,threads", [(1, 0, 1), (2, 16, 2), (4, 0, 2), (8, 16, 1)])
def test_probe_read_sums_the_rows(probe, n_features, ahead, threads):
    generator = torch.Generator().manual_seed(n_features)
    table = torch.rand(1000, n_features, generator=generator)
    idx = torch.randint(0, 1000, (10007,), generator=generator, dtype=torch.int32)
    expected = table.double()[idx.long()].sum().item()
    assert probe.read(table, idx, ahead, threads) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("n_features,ahead,threads", [(2, 0, 1), (2, 16, 2), (8, 16, 2)])
def test_probe_rmw_counts_each_row(probe, n_features, ahead, threads):
    generator = torch.Generator().manual_seed(10 + n_features)
    idx = torch.randint(0, 500, (9001,), generator=generator, dtype=torch.int32)
    tables = torch.zeros(threads, 500, n_features)
    probe.rmw(tables, idx, ahead, threads)
    counts = torch.bincount(idx.long(), minlength=500).float()
    assert torch.equal(tables.sum(0), counts[:, None].expand(500, n_features))


def test_line_reuse_and_floor():
    meta = HashGridMeta.create(3, 4, 2, 12, 4, 64)
    same = torch.full((100, 3), 0.3)
    assert line_reuse(same, meta) == [1.0] * 4
    spread = torch.rand(1000, 3, generator=torch.Generator().manual_seed(0))
    assert max(line_reuse(spread, meta)[2:]) < 0.2  # the hashed levels: hardly a line twice in a row
    sizes = {meta.offsets[i + 1] - meta.offsets[i] for i in range(4)} | {2048}
    rates = {"l1_rows": 2048, "random": {s: {"read": 1e9, "rmw": 5e8} for s in sizes},
             "stream": {"read": 1e10, "write": 1e10}}
    floor = traffic_floor(meta, 1000, [0.0] * 4, rates)
    # 8 corners x 4 levels x 1000 points at 1e9 reads/s, then 1000 x 8 floats out and 3 in at 1e10 B/s
    assert floor["forward_ms"] == pytest.approx((32000 / 1e9 + 32000 / 1e10 + 12000 / 1e10) * 1e3)
    assert floor["backward_ms"] == pytest.approx(
        (32000 / 5e8 + (32000 + 12000) / 1e10 + meta.total_entries * 8 / 1e10) * 1e3)
    assert fits(40 * 1024, {"L1": 48 * 1024, "L2": 2**20}) == "L1" and fits(2**21, {"L1": 1, "L2": 2**20}) == "memory"
