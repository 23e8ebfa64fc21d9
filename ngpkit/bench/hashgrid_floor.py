"""The hash grid's memory-traffic floor on this CPU, from the machine's measured access rates,
beside the native kernels' times on the same points (docs/design.md, "Hardware").

Per call of N points the kernels must move, level by level:

* forward: 8 corner rows of F floats per point, each a random cache line of the level's table
  (a row that is the same line as the previous point's same corner is charged at the rate of a
  table in L1, as a coherent batch reuses it), then the (N, L F) output written once;
* table backward: the same 8 rows per point as read-modify-writes into the level's gradient rows,
  the (N, L F) incoming gradient read once and the whole gradient table zeroed once.

The random rates are measured for a table of each level's size (`memprobe`, with both cores:
reads from one shared table, read-modify-writes each into a table of its own, as the backward's
threads own whole levels), the streaming rates with torch on buffers far larger than the cache.
Run it under the shared benchmark lock: `python -m ngpkit.bench.hashgrid_floor`.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import torch

from ngpkit.bench.hashgrid import bench_hashgrid, sample_points
from ngpkit.bench.timing import median_seconds
from ngpkit.heap import retain_freed_memory
from ngpkit.ops.hashgrid import HashGridMeta, clamp_unit, level_corners_torch
from ngpkit.ops.native import load

LINE = 64  # bytes per cache line
PROBE_ACCESSES = 2**22
STREAM_BYTES = 2**28


def machine() -> str:
    """The CPU in words: model, cores, and which of AVX2 / AVX-512 / AMX it has."""
    model, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not model:
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    isa = [name for name, flag in (("AVX2", "avx2"), ("AVX-512", "avx512f"), ("AMX", "amx_tile"), ("F16C", "f16c"))
           if flag in flags]
    return f"{model or platform.machine()}, {torch.get_num_threads()} threads, {'/'.join(isa) or 'no AVX'}"


def cache_sizes() -> dict[str, int]:
    """Bytes of the L1 data, L2 and L3 caches one core sees (sysfs; empty where it is not there)."""
    sizes: dict[str, int] = {}
    for index in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        try:
            kind, level = (index / "type").read_text().strip(), (index / "level").read_text().strip()
            size = (index / "size").read_text().strip()
        except OSError:
            continue
        if kind != "Instruction":
            sizes[f"L{level}"] = int(size[:-1]) * {"K": 1024, "M": 2**20}[size[-1]] if size[-1] in "KM" else int(size)
    return sizes


def fits(nbytes: float, caches: dict[str, int]) -> str:
    """The smallest cache a table of this size fits in, or 'memory'."""
    return next((name for name, size in sorted(caches.items()) if nbytes <= size), "memory")


def random_rates(rows: int, n_features: int, threads: int, seed: int = 0) -> dict:
    """Rows per second of random reads and read-modify-writes in a table of `rows` x F floats (the
    better of no prefetch and a prefetch 16 rows ahead)."""
    probe = load("memprobe")
    generator = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, rows, (PROBE_ACCESSES,), generator=generator, dtype=torch.int32)
    table = torch.rand(rows, n_features, generator=generator)
    tables = torch.zeros(threads, rows, n_features)
    read = min(median_seconds(lambda a=ahead: probe.read(table, idx, a, threads), 5) for ahead in (0, 16))
    rmw = min(median_seconds(lambda a=ahead: probe.rmw(tables, idx, a, threads), 5) for ahead in (0, 16))
    return {"read": PROBE_ACCESSES / read, "rmw": PROBE_ACCESSES / rmw}


def stream_rates() -> dict:
    """Bytes per second of streaming reads (a sum) and writes (a fill) of a buffer far beyond the cache."""
    buffer = torch.ones(STREAM_BYTES // 4)
    read = median_seconds(lambda: buffer.sum(), 5)
    write = median_seconds(lambda: buffer.fill_(0.5), 5)
    return {"read": STREAM_BYTES / read, "write": STREAM_BYTES / write}


def line_reuse(x: torch.Tensor, meta: HashGridMeta) -> list[float]:
    """Per level, the fraction of corner reads whose cache line is the previous point's same corner's."""
    x = clamp_unit(x)
    reuse = []
    for level in range(meta.n_levels):
        rows, _ = level_corners_torch(x, meta, level)
        lines = rows * (meta.n_features * 4) // LINE
        reuse.append((lines[1:] == lines[:-1]).float().mean().item() if len(x) > 1 else 0.0)
    return reuse


def traffic_floor(meta: HashGridMeta, n: int, reuse: list[float], rates: dict) -> dict:
    """Seconds that the forward and the table backward of n points cannot beat at these rates."""
    corners = 2**meta.dim
    row_bytes = meta.n_features * 4
    forward_rows = backward_rows = 0.0
    levels = []
    for level in range(meta.n_levels):
        size = meta.offsets[level + 1] - meta.offsets[level]
        rate, near = rates["random"][size], rates["random"][rates["l1_rows"]]
        hits, misses = corners * n * reuse[level], corners * n * (1 - reuse[level])
        fwd = misses / rate["read"] + hits / near["read"]
        bwd = misses / rate["rmw"] + hits / near["rmw"]
        forward_rows += fwd
        backward_rows += bwd
        levels.append({"level": level, "table_kib": size * row_bytes / 1024, "reuse": reuse[level],
                       "forward_ms": fwd * 1e3, "backward_ms": bwd * 1e3})
    features = n * meta.output_dim * 4
    forward_stream = features / rates["stream"]["write"] + n * meta.dim * 4 / rates["stream"]["read"]
    backward_stream = (features + n * meta.dim * 4) / rates["stream"]["read"] + \
        meta.total_entries * row_bytes / rates["stream"]["write"]
    return {"forward_ms": (forward_rows + forward_stream) * 1e3, "backward_ms": (backward_rows + backward_stream) * 1e3,
            "forward_stream_ms": forward_stream * 1e3, "backward_stream_ms": backward_stream * 1e3, "levels": levels}


def measure_rates(meta: HashGridMeta, threads: int) -> dict:
    """The random rates for every level's table size and a table of L1 size, and the streaming rates."""
    l1_rows = 4096 // meta.n_features  # 16 KiB: in L1 with room to spare
    sizes = sorted({meta.offsets[i + 1] - meta.offsets[i] for i in range(meta.n_levels)} | {l1_rows})
    return {"l1_rows": l1_rows, "random": {size: random_rates(size, meta.n_features, threads) for size in sizes},
            "stream": stream_rates()}


def bench_floor(n_points: tuple[int, ...] = (65536, 262144), patterns: tuple[str, ...] = ("random", "rays"),
                n_levels: int = 16, n_features: int = 2, log2_T: int = 19, n_max: int = 2048, repeats: int = 5) -> dict:
    """The floor and the native kernels' times (median of `repeats`) for each batch size and pattern."""
    meta = HashGridMeta.create(3, n_levels, n_features, log2_T, 16, n_max)
    threads = torch.get_num_threads()
    rates = measure_rates(meta, threads)
    result: dict = {"machine": machine(), "caches": cache_sizes(), "n_features": n_features, "rates": {
        "random_rows_per_s": {str(k): v for k, v in rates["random"].items()}, "stream_bytes_per_s": rates["stream"]},
        "runs": []}
    for pattern in patterns:
        for n in n_points:
            x = sample_points(n, 3, pattern, torch.Generator().manual_seed(0))
            floor = traffic_floor(meta, n, line_reuse(x, meta), rates)
            kernel = bench_hashgrid(n, 3, n_levels, n_features, log2_T, 16, n_max, pattern, repeats,
                                    include_reference=False)["native"]
            result["runs"].append({"pattern": pattern, "n_points": n, "floor": floor,
                                   "forward_ms": kernel["forward_ms"], "backward_ms": kernel["backward_ms"],
                                   "forward_ratio": kernel["forward_ms"] / floor["forward_ms"],
                                   "backward_ratio": kernel["backward_ms"] / floor["backward_ms"]})
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description="the hash grid's memory-traffic floor and the kernels' ratio to it")
    parser.add_argument("--n-points", default="65536,262144", help="comma-separated batch sizes")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print everything as JSON")
    args = parser.parse_args()
    retain_freed_memory()  # as every `ngp` command: the kernels' outputs reuse freed memory, as in training
    result = bench_floor(tuple(int(v) for v in args.n_points.split(",")), repeats=args.repeats)
    if args.json:
        print(json.dumps(result, indent=1))
        return
    print(result["machine"], "caches", ", ".join(f"{k} {v // 1024} KiB" for k, v in result["caches"].items()))
    for size, rate in result["rates"]["random_rows_per_s"].items():
        kib = int(size) * 4 * result["n_features"] / 1024
        print(f"  table {kib:8.0f} KiB ({fits(kib * 1024, result['caches'])}): random reads "
              f"{rate['read'] / 1e6:6.0f} M rows/s, read-modify-writes {rate['rmw'] / 1e6:6.0f} M rows/s")
    stream = result["rates"]["stream_bytes_per_s"]
    print(f"  streaming: read {stream['read'] / 1e9:.1f} GB/s, write {stream['write'] / 1e9:.1f} GB/s")
    for run in result["runs"]:
        floor = run["floor"]
        print(f"{run['pattern']:>6} {run['n_points']:7d}: forward {run['forward_ms']:6.2f} ms, floor "
              f"{floor['forward_ms']:6.2f} (x{run['forward_ratio']:.2f}); backward {run['backward_ms']:6.2f} ms, "
              f"floor {floor['backward_ms']:6.2f} (x{run['backward_ratio']:.2f})")


if __name__ == "__main__":
    main()
