"""`ngp data info PATH` (what a dataset holds) and `ngp data synth OUT` (a small synthetic scene)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ngpkit.cameras import DIST_NAMES, MODEL_NAMES, OPENCV, OPENCV_FISHEYE
from ngpkit.commands.common import add_json, positive_int
from ngpkit.data.background import BACKGROUNDS
from ngpkit.data.scene import SCENE_KINDS, Scene

RELEVANT_DIST = {OPENCV: ("k1", "k2", "p1", "p2", "k3"), OPENCV_FISHEYE: ("k1", "k2", "k3", "k4")}


KIND_TEXT = {
    "object": "cameras around a subject on a known background",
    "forward-facing": "every camera looks the same way",
    "unbounded": "cameras around a subject in real surroundings",
}
BACKGROUND_TEXT = {
    "white": "RGBA composited over white",
    "black": "RGBA composited over black",
    "random": "RGBA trained over random colours, scored over black",
    "none": "opaque images",
}


def register(subparsers) -> None:
    parser = subparsers.add_parser("data", help="inspect datasets, generate a synthetic one")
    actions = parser.add_subparsers(dest="data_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: _help(parser))

    info = actions.add_parser("info", help="format, views per split, resolution, intrinsics and bounds of a dataset")
    info.add_argument("path", type=Path, help="dataset folder (or transforms.json / poses_bounds.npy)")
    add_json(info)
    info.add_argument("--downscale", type=positive_int, default=1, help="integer image downscale factor (default 1)")
    info.add_argument("--strict", action="store_true", help="a missing image is an error instead of a skipped frame")
    info.add_argument("--allow-outside-paths", action="store_true",
                      help="read images, masks and depth maps the dataset's files name outside its folder")
    info.add_argument("--format", help="skip format detection: one of the registered formats "
                                       "(blender, instant-ngp, llff, colmap)")
    info.add_argument("--scene-kind", choices=SCENE_KINDS, help="override the detected scene kind")
    info.add_argument("--background", choices=BACKGROUNDS, help="override what transparent pixels mean")
    info.set_defaults(func=info_handler)

    synth = actions.add_parser("synth", help="generate a small synthetic scene with known geometry")
    synth.add_argument("out", type=Path, help="output folder")
    synth.add_argument("--res", type=positive_int, default=64, help="image width and height (default 64)")
    synth.add_argument("--views", type=positive_int, default=24, help="number of views (default 24)")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument("--textured", action="store_true",
                       help="high-frequency texture on every surface and an opaque textured backdrop "
                            "(enough features for structure from motion: `ngp process`)")
    synth.add_argument("--layout", choices=("object", "forward-facing", "360", "handheld", "turntable"), default="object",
                       help="camera layout: object (Blender format, cameras around the subject on a transparent "
                            "background; default), forward-facing or 360 (LLFF poses_bounds.npy, opaque images "
                            "with a far textured sky), handheld (instant-ngp transforms.json: a phone's arc "
                            "close to the subject before a textured wall; --res is the width of portrait images), "
                            "turntable (LLFF: the subject turning before a fixed camera and a still backdrop)")
    synth.set_defaults(func=synth_handler)


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 1


def _range(values: np.ndarray) -> list[float]:
    return [float(np.min(values)), float(np.max(values))]


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def describe(scene: Scene) -> dict:
    """A JSON-able summary of a scene; intrinsics and distortion are those of the first view."""
    cams = scene.cameras
    model = int(cams.model[0])
    dist = cams.dist[0].tolist()
    sizes = sorted({(int(w), int(h)) for w, h in zip(cams.width.tolist(), cams.height.tolist())})
    intrinsics = (cams.fx, cams.fy, cams.cx, cams.cy)
    varies = any(bool((t != t[0]).any()) for t in intrinsics) or bool((cams.dist != cams.dist[0]).any())
    return {
        "format": scene.format,
        "root": str(scene.root),
        "views": len(scene),
        "splits": {name: int(len(idx)) for name, idx in scene.splits.items()},
        "width": int(cams.width[0]),
        "height": int(cams.height[0]),
        "sizes": [list(s) for s in sizes],
        "channels": int(scene.images[0].shape[2]),
        "fl_x": float(cams.fx[0]),
        "fl_y": float(cams.fy[0]),
        "cx": float(cams.cx[0]),
        "cy": float(cams.cy[0]),
        "camera_model": MODEL_NAMES[model],
        "distortion": {name: dist[DIST_NAMES.index(name)] for name in RELEVANT_DIST.get(model, ())},
        "intrinsics_vary": varies,
        "aabb": np.asarray(scene.aabb, dtype=np.float64).tolist(),
        "near": _range(scene.near),
        "far": _range(scene.far),
        "kind": scene.kind,
        "background": scene.background,
        "extent_scale": scene.extent_scale,
        "center": [float(v) for v in scene.center()],
        "normalization": scene.normalization.to_dict(),
        "image_memory_mb": round(scene.memory_bytes() / 2**20, 2),
        "masks": _mask_summary(scene),
        "meta": _jsonable(scene.meta),
    }


def _mask_summary(scene: Scene) -> dict | None:
    """How many views carry a mask and what fraction of their pixels it keeps (None: no masks)."""
    masks = scene.masks
    if masks is None or not masks.present.any():
        return None
    present = masks.present
    pixels = int(np.prod(masks.shapes[present], axis=1).sum())
    return {"views": int(present.sum()), "kept": float(masks.kept[present].sum()) / max(pixels, 1)}


def _text(d: dict, seconds: float) -> str:
    sizes = ", ".join(f"{w}x{h}" for w, h in d["sizes"])
    dist = ", ".join(f"{k}={v:.6g}" for k, v in d["distortion"].items()) or "none"
    lo, hi = d["aabb"]
    lines = [
        f"dataset     {d['root']}",
        f"format      {d['format']}",
        f"kind        {d['kind']}  ({KIND_TEXT[d['kind']]})",
        f"views       {d['views']}: " + ", ".join(f"{k} {v}" for k, v in d["splits"].items()),
        f"resolution  {sizes}, {d['channels']} channels ({d['image_memory_mb']:.1f} MiB of uint8 images)",
        f"intrinsics  fl_x={d['fl_x']:.4f} fl_y={d['fl_y']:.4f} cx={d['cx']:.4f} cy={d['cy']:.4f}"
        + ("  (first view; they vary)" if d["intrinsics_vary"] else ""),
        f"camera      {d['camera_model']}, distortion: {dist}",
        "aabb        [" + ", ".join(f"{v:.4g}" for v in lo) + "] .. [" + ", ".join(f"{v:.4g}" for v in hi) + "]",
        "extent      " + ("unknown beyond the aabb" if d["extent_scale"] is None
                             else f"{d['extent_scale']:g} x the aabb about its centre"),
        "centre      [" + ", ".join(f"{v:.4g}" for v in d["center"]) + "] (what the cameras look at)",
        f"near/far    near {d['near'][0]:.4g}..{d['near'][1]:.4g}, far {d['far'][0]:.4g}..{d['far'][1]:.4g}",
        f"background  {d['background']}  ({BACKGROUND_TEXT[d['background']]})",
        "masks       " + ("none" if d["masks"] is None else
                          f"{d['masks']['views']} views, {100 * d['masks']['kept']:.1f} % of their pixels kept"),
        f"frame       scale {d['normalization']['scale']:.6g}, offset "
        + "[" + ", ".join(f"{v:.4g}" for v in d["normalization"]["offset"]) + "] (dataset -> scene)",
        f"loaded in   {seconds:.2f} s",
    ]
    if d.get("poses_report"):
        lines.insert(-1, f"poses       {d['poses_report']}")
    return "\n".join(lines)


def info_handler(args: argparse.Namespace) -> int:
    from ngpkit.data import load_scene
    from ngpkit.process.report import pose_summary

    start = time.perf_counter()
    scene = load_scene(args.path, downscale=args.downscale, strict=args.strict, format=args.format,
                       kind=args.scene_kind, background=args.background, allow_outside_paths=args.allow_outside_paths)
    seconds = time.perf_counter() - start
    summary = describe(scene)
    summary["poses_report"] = pose_summary(scene.root)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(_text(summary, seconds))
    return 0


def synth_handler(args: argparse.Namespace) -> int:
    from ngpkit.data.synthetic import generate

    path = generate(args.out, res=args.res, views=args.views, seed=args.seed, textured=args.textured,
                    layout=args.layout)
    height = round(args.res * 16 / 9) if args.layout == "handheld" else args.res
    print(f"wrote a synthetic {args.layout} scene ({args.views} views, {args.res}x{height}) to {path}")
    return 0
