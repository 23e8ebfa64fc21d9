"""`python -m ngpkit.bench.gigapixel`: fitting a 1-gigapixel image that is never whole in memory.

Generates (once, in --work, outside the repository) a --size x --size RGB image as a tiled
uncompressed BigTIFF, band by band: every channel is a sum of multi-octave 1D value noises along
x, y and both diagonals plus products of x and y noises (2D structure), with periods from 4 px to
8192 px, so there is detail at every scale for the hash grid to fit. Then, in a child process (so
that its peak RSS is its own), `ngp image fit` streams it (tiled cache in --work) for --max-minutes of
training and scores it on --crops fixed random 256 x 256 crops.

Prints one JSON with the figures (peak RSS, PSNR over the crops, steps, samples/s, cache build
time) and writes it with --json. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ngpkit.bench.child import report, run_json_child
from ngpkit.memory import peak_rss_gb

PERIODS = (4, 9, 19, 41, 89, 193, 419, 911, 1979, 4297, 8192)  # px, roughly doubling


def _noise_1d(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) float32 multi-octave value noise (smoothstep between random knots), unit-ish variance."""
    x = np.arange(n, dtype=np.float64)
    out = np.zeros(n, dtype=np.float64)
    for period in PERIODS:
        knots = rng.standard_normal(n // period + 2)
        t = x / period
        i = t.astype(np.int64)
        f = t - i
        f = f * f * (3 - 2 * f)
        out += (period / PERIODS[-1]) ** 0.25 * (knots[i] * (1 - f) + knots[i + 1] * f)
    return (out / out.std()).astype(np.float32)


class Texture:
    """The procedural image: rows(r0, r1) -> (r1 - r0, size, 3) uint8."""

    def __init__(self, size: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.size = size
        self.parts = [{k: _noise_1d(n, rng) for k, n in (("x", size), ("y", size), ("px", size), ("py", size),
                                                        ("d", 2 * size), ("a", 2 * size))} for _ in range(3)]

    def rows(self, r0: int, r1: int) -> np.ndarray:
        n = self.size
        x = np.arange(n)
        y = np.arange(r0, r1)[:, None]
        out = np.empty((r1 - r0, n, 3), dtype=np.uint8)
        for c, p in enumerate(self.parts):
            v = p["x"][None, :] + p["y"][y]  # (rows, 1) + (1, n)
            v += 1.5 * p["px"][None, :] * p["py"][y]
            v += p["d"][x[None, :] + y]
            v += p["a"][x[None, :] - y + n]
            out[..., c] = np.clip(127.5 + 22.0 * v, 0, 255).astype(np.uint8)
        return out


def generate_image(path: Path, size: int, tile: int = 256) -> Path:
    """Write the texture as a tiled, uncompressed BigTIFF (skipped when it exists at this size)."""
    import tifffile

    if path.is_file():
        with tifffile.TiffFile(path) as tif:
            if tuple(tif.pages[0].shape) == (size, size, 3):
                return path
    path.parent.mkdir(parents=True, exist_ok=True)
    texture = Texture(size)
    start = time.perf_counter()

    def tiles():
        for r0 in range(0, size, tile):
            band = texture.rows(r0, min(size, r0 + tile))
            if r0 % (tile * 16) == 0:
                print(f"  generating rows {r0}/{size} ({time.perf_counter() - start:.0f} s)", flush=True)
            for c0 in range(0, size, tile):
                block = np.zeros((tile, tile, 3), dtype=np.uint8)
                part = band[:, c0 : c0 + tile]
                block[: part.shape[0], : part.shape[1]] = part
                yield block

    tmp = path.with_name(f".{path.name}.tmp")
    tifffile.imwrite(tmp, tiles(), shape=(size, size, 3), dtype=np.uint8, tile=(tile, tile), photometric="rgb",
                     bigtiff=True)
    tmp.replace(path)
    return path


def fit_child(image: Path, minutes: float, cache: Path, crops: int, out: Path) -> dict:
    """`ngp image fit` of `image` for `minutes`, in this process; its figures."""
    from ngpkit.ops import set_backend
    from ngpkit.runs import start_session
    from ngpkit.tasks import build_config, get_method

    set_backend("auto")
    method = get_method("image")
    config = build_config(method, overrides={
        "data.path": str(image), "data.cache_dir": str(cache), "loop.steps": 10**9, "loop.max_minutes": minutes,
        "loop.val_every": 0, "loop.val_minutes": 0, "loop.checkpoint_every": 0, "loop.progress": False,
        "loop.tensorboard": False, "eval.val_crops": crops})
    t0 = time.perf_counter()
    session = start_session(method, config, out)
    load_seconds = time.perf_counter() - t0
    summary = session.fit()
    return {"size": [session.task.width, session.task.height], "streamed": session.task.tiled,
            "load_seconds": round(load_seconds, 1), "steps": int(summary["step"]),
            "train_seconds": round(summary["train_seconds"], 1), "samples_per_s": summary["samples_per_s"],
            "psnr_random_crops": summary["psnr"], "crops": crops, "crop_size": config.eval.val_crop_size,
            "log2_T": config.model.log2_T, "peak_rss_gb": peak_rss_gb()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ngpkit.bench.gigapixel", description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "ngp-gigapixel",
                   help="folder for the generated image and its tile cache (outside the repository)")
    p.add_argument("--size", type=int, default=32768, help="side of the square image in pixels")
    p.add_argument("--max-minutes", type=float, default=5.0, help="training time")
    p.add_argument("--crops", type=int, default=64, help="random 256 x 256 crops scored")
    p.add_argument("--json", type=Path, help="also write the figures to this file")
    p.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    cache = args.work / "cache"
    if args.child is not None:
        print(json.dumps(fit_child(args.child, args.max_minutes, cache, args.crops, args.out)))
        return 0
    t0 = time.perf_counter()
    image = generate_image(args.work / f"texture_{args.size}.tif", args.size)
    print(f"image: {image} ({args.size}x{args.size}, {args.size**2 / 1e9:.2f} gigapixels; "
          f"{time.perf_counter() - t0:.0f} s)", flush=True)
    with tempfile.TemporaryDirectory(prefix="ngp-gigapixel-run-") as tmp:
        cmd = [sys.executable, "-m", "ngpkit.bench.gigapixel", "--child", str(image), "--work", str(args.work),
               "--max-minutes", str(args.max_minutes), "--crops", str(args.crops), "--out", tmp]
        results = run_json_child(cmd, "fit")
    report(results, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
