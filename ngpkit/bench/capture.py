"""`python -m ngpkit.bench.capture`: training on a capture larger than memory, from the image cache.

Generates (once, in --work, outside the repository) an instant-ngp capture of --frames JPEG
frames at --width x --height: a textured sphere inside a textured backdrop sphere, cameras on a
helix around it, ray-traced analytically in torch. Then, each training run in its own process
(so that its peak RSS is its own):

1. side by side, the first --compare-frames frames (a capture that also fits in memory) trained
   for --steps Instant-NGP steps from RAM (`--in-memory`) and from the cache (`--cache-dir`):
   both runs draw the same rays and take the same steps, so their rays/s compare the pixel
   reads alone (each pair is repeated --repeats times, alternating);
2. every frame, trained from the cache: peak RSS and rays/s.

Prints one JSON with every figure (and writes it with --json). Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from ngpkit.bench.child import report, run_json_child
from ngpkit.memory import peak_rss_gb

CENTER = np.array([0.5, 0.5, 0.5])  # the scene frame of instant-ngp files with scale 1, offset 0
OBJECT_RADIUS, BACKDROP_RADIUS, CAMERA_RADIUS = 0.3, 1.6, 0.9
AABB_SCALE = 4  # the backdrop lies within 4x the unit cube about its centre


def _octaves(seed: int) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
    """(directions x frequency (3, 3), phases (3,), weight) of three octaves of sinusoids."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for freq, weight in ((6.0, 0.25), (19.0, 0.17), (53.0, 0.11)):
        dirs = torch.nn.functional.normalize(torch.randn(3, 3, generator=g), dim=1) * freq
        out.append((dirs.T.contiguous(), torch.rand(3, generator=g) * 2 * math.pi, weight))
    return out


OBJECT_TEXTURE, BACKDROP_TEXTURE = _octaves(1), _octaves(2)


def _texture(p: torch.Tensor, octaves) -> torch.Tensor:
    """(N, 3) colours in [0, 1]: oriented sinusoids per channel in world space."""
    out = torch.full((p.shape[0], 3), 0.5)
    for dirs, phase, weight in octaves:  # p @ dirs as three broadcasts (a 3-wide GEMM is slow on a CPU)
        arg = p[:, :1] * dirs[0] + p[:, 1:2] * dirs[1] + p[:, 2:] * dirs[2] + phase
        out += weight * torch.sin_(arg)
    return out.clamp_(0, 1)


def _pose(k: int, frames: int) -> np.ndarray:
    """Camera-to-world (OpenGL axes) of frame k: a helix of 5 turns looking at the centre."""
    turn = 2 * math.pi * 5 * k / frames
    elevation = math.radians(-25 + 50 * k / max(frames - 1, 1))
    eye = CENTER + CAMERA_RADIUS * np.array([math.cos(turn) * math.cos(elevation),
                                              math.sin(turn) * math.cos(elevation), math.sin(elevation)])
    forward = (CENTER - eye) / np.linalg.norm(CENTER - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, -forward, eye
    return c2w


def render_frame(c2w: np.ndarray, width: int, height: int, focal: float) -> np.ndarray:
    """(H, W, 3) uint8: the sphere (Lambert-shaded texture) or else the backdrop's texture, traced
    at half the resolution and upsampled bilinearly (4x fewer rays: a 1080p frame in ~0.3 s)."""
    from PIL import Image

    half = _trace(c2w, (width + 1) // 2, (height + 1) // 2, focal / 2)
    return np.asarray(Image.fromarray(half).resize((width, height), Image.BILINEAR))


def _trace(c2w: np.ndarray, width: int, height: int, focal: float) -> np.ndarray:
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32) + 0.5,
                            torch.arange(width, dtype=torch.float32) + 0.5, indexing="ij")
    cam = torch.stack([(xs - width / 2) / focal, -(ys - height / 2) / focal, -torch.ones_like(xs)], -1).reshape(-1, 3)
    rot = torch.from_numpy(c2w[:3, :3]).float()
    d = cam[:, :1] * rot[:, 0] + cam[:, 1:2] * rot[:, 1] + cam[:, 2:] * rot[:, 2]
    d /= d.norm(dim=1, keepdim=True)
    o = torch.from_numpy(c2w[:3, 3] - CENTER).float()
    b = (d * o).sum(1)
    oo = float(o @ o)
    disc = b * b - (oo - OBJECT_RADIUS**2)
    hit = disc > 0
    colour = torch.empty(d.shape[0], 3)
    idx = hit.nonzero().squeeze(1)
    p = o + (-b[idx] - disc[idx].sqrt())[:, None] * d[idx]  # the near side of the object sphere
    light = torch.nn.functional.normalize(torch.tensor([0.4, -0.3, 0.85]), dim=0)
    shade = 0.45 + 0.55 * ((p * light).sum(1) / OBJECT_RADIUS).clamp_min(0)
    colour[idx] = _texture(p, OBJECT_TEXTURE) * shade[:, None]
    idx = (~hit).nonzero().squeeze(1)
    bi = b[idx]
    p = o + (-bi + (bi * bi - (oo - BACKDROP_RADIUS**2)).sqrt())[:, None] * d[idx]  # the backdrop, from inside
    colour[idx] = _texture(p * (0.6 / BACKDROP_RADIUS), BACKDROP_TEXTURE)
    return (colour.reshape(height, width, 3) * 255 + 0.5).to(torch.uint8).numpy()


def generate_capture(out: Path, frames: int, width: int, height: int) -> Path:
    """Write out/transforms.json and out/images/NNNNN.jpg (skipped when already complete)."""
    from PIL import Image

    from ngpkit.runio import write_json

    transforms = out / "transforms.json"
    focal = 0.5 * width / math.tan(math.radians(60) / 2)  # 60 degrees horizontal field of view
    record = {"fl_x": focal, "fl_y": focal, "cx": width / 2, "cy": height / 2, "w": width, "h": height,
              "scale": 1.0, "offset": [0.0, 0.0, 0.0], "aabb_scale": AABB_SCALE,
              "frames": [{"file_path": f"images/{k:05d}.jpg", "transform_matrix": _pose(k, frames).tolist()}
                         for k in range(frames)]}
    if transforms.is_file() and json.loads(transforms.read_text()) == json.loads(json.dumps(record)):
        return transforms
    (out / "images").mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    def save(k: int, img: np.ndarray) -> None:
        path = out / "images" / f"{k:05d}.jpg"
        tmp = path.with_name(f".{path.name}.tmp")
        Image.fromarray(img).save(tmp, format="JPEG", quality=92)
        os.replace(tmp, path)

    with ThreadPoolExecutor(max_workers=1) as pool:  # JPEG encoding overlaps the next frame's tracing
        pending = None
        for k in range(frames):
            img = render_frame(_pose(k, frames), width, height, focal)
            if pending is not None:
                pending.result()
            pending = pool.submit(save, k, img)
            if k % 100 == 0:
                print(f"  generating frame {k}/{frames} ({time.perf_counter() - start:.0f} s)", flush=True)
        pending.result()
    write_json(transforms, record)
    return transforms


def subset(transforms: Path, frames: int) -> Path:
    """A transforms file beside `transforms` with its first `frames` frames."""
    record = json.loads(transforms.read_text())
    record["frames"] = record["frames"][:frames]
    path = transforms.with_name(f"transforms_first{frames}.json")
    path.write_text(json.dumps(record))
    return path


# --- one training run per process ------------------------------------------------------------


def train_child(data: Path, storage: list[str], steps: int, out: Path, warmup: int) -> dict:
    """Load `data` (with the storage options), train `steps` steps; figures of this process."""
    from ngpkit.ops import set_backend
    from ngpkit.runs import start_session
    from ngpkit.tasks import build_config, get_method

    set_backend("auto")
    method = get_method("ngp")
    overrides = {"data.path": str(data), "loop.steps": steps, "loop.val_every": 0, "loop.val_views": 1,
                 "loop.checkpoint_every": 0, "loop.progress": False, "loop.tensorboard": False}
    if "--in-memory" in storage:
        overrides["data.in_memory"] = True
    else:
        overrides["data.cache_dir"] = storage[storage.index("--cache-dir") + 1]
    config = build_config(method, overrides=overrides)
    t0 = time.perf_counter()
    session = start_session(method, config, out)
    load_seconds = time.perf_counter() - t0
    rss_loaded = peak_rss_gb()
    task, starts, rays = session.task, [], []
    train_step = task.train_step

    def timed_step(step, generator):  # the start of every step and its rays
        starts.append(time.perf_counter())
        result = train_step(step, generator)
        rays.append(result.rays)
        return result

    task.train_step = timed_step
    # no validation: a full-resolution render of a model this young marches every cell of every
    # cascade (minutes per 1080p view) and says nothing about the pixel reads measured here
    session.trainer.validator = lambda step, out_dir: {}
    summary = session.fit()
    # Throughput of whole steps (sampling, forward, backward, Adam) from step `warmup` on, once the
    # ray count has adapted: the rays of steps warmup..n-2 over the time from their first start to
    # the last step's start.
    first = min(warmup, len(starts) - 2)
    rays_per_s = sum(rays[first:-1]) / (starts[-1] - starts[first])
    return {"storage": "memory" if "--in-memory" in storage else "cache", "views": len(task.scene),
            "train_views": int(len(task.scene.train_indices())), "steps": int(summary["step"]),
            "load_seconds": round(load_seconds, 2), "train_seconds": round(session.trainer.train_seconds, 2),
            "timed_steps": len(starts) - 1 - first, "rays_per_step": sum(rays[first:-1]) / (len(starts) - 1 - first),
            "rays_per_s": rays_per_s,
            "peak_rss_gb_after_load": rss_loaded,
            "peak_rss_gb": peak_rss_gb()}


def run_child(data: Path, storage: list[str], steps: int, warmup: int = 50) -> dict:
    with tempfile.TemporaryDirectory(prefix="ngp-capture-run-") as tmp:
        cmd = [sys.executable, "-m", "ngpkit.bench.capture", "--child", str(data), "--steps", str(steps),
               "--warmup", str(warmup), "--out", tmp, "--", *storage]
        result = run_json_child(cmd, "training run")
    print(f"  {result['storage']:6s} {result['views']:5d} views: {result['rays_per_s']:9.0f} rays/s "
          f"({result['rays_per_step']:.0f} rays/step), "
          f"peak RSS {result['peak_rss_gb']:.2f} GB (after loading {result['peak_rss_gb_after_load']:.2f}), "
          f"load {result['load_seconds']:.1f} s", flush=True)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ngpkit.bench.capture", description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "ngp-capture",
                   help="folder for the generated capture and its image cache (outside the repository)")
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--height", type=int, default=1080)
    p.add_argument("--compare-frames", type=int, default=200, help="frames of the in-memory vs cache comparison")
    p.add_argument("--steps", type=int, default=300, help="training steps per run")
    p.add_argument("--warmup", type=int, default=50, help="steps not timed (the ray count adapts)")
    p.add_argument("--repeats", type=int, default=2, help="in-memory / cache pairs of the comparison")
    p.add_argument("--json", type=Path, help="also write the figures to this file")
    p.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args, storage = p.parse_known_args(argv)
    storage = [s for s in storage if s != "--"]
    if args.child is not None:
        print(json.dumps(train_child(args.child, storage, args.steps, args.out, args.warmup)))
        return 0
    cache = args.work / "cache"
    transforms = generate_capture(args.work / "capture", args.frames, args.width, args.height)
    pixels_gb = args.frames * args.width * args.height * 3 / 1e9
    print(f"capture: {args.frames} frames at {args.width}x{args.height} ({pixels_gb:.2f} GB of pixels) in "
          f"{transforms.parent}", flush=True)
    small = subset(transforms, min(args.compare_frames, args.frames))
    results: dict = {"frames": args.frames, "size": [args.width, args.height], "pixels_gb": pixels_gb,
                     "threads": torch.get_num_threads(), "steps": args.steps, "compare": [], "full": None}
    print(f"side by side, first {args.compare_frames} frames, {args.steps} steps:", flush=True)
    run_child(small, ["--cache-dir", str(cache)], 2, 0)  # builds the small capture's cache (not timed)
    for _ in range(args.repeats):
        results["compare"].append(run_child(small, ["--in-memory"], args.steps, args.warmup))
        results["compare"].append(run_child(small, ["--cache-dir", str(cache)], args.steps, args.warmup))
    memory = [r["rays_per_s"] for r in results["compare"] if r["storage"] == "memory"]
    cached = [r["rays_per_s"] for r in results["compare"] if r["storage"] == "cache"]
    results["cache_vs_memory_rays"] = float(np.median(cached) / np.median(memory))
    print(f"  cache / in-memory rays/s: {results['cache_vs_memory_rays']:.3f}", flush=True)
    print(f"every frame ({args.frames}) from the cache:", flush=True)
    results["full"] = run_child(transforms, ["--cache-dir", str(cache)], args.steps, args.warmup)
    report(results, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
