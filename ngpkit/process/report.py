"""The report of a processing run: what process.json holds and the summary printed on stdout."""

from __future__ import annotations

import dataclasses

STAGES = ("frames", "images", "features", "matching", "mapping", "write")


def model_stats(rec) -> dict:
    """Registration and accuracy figures of a pycolmap Reconstruction."""
    return {
        "images_registered": int(rec.num_reg_images()),
        "cameras": int(rec.num_cameras()),
        "points3D": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image()),
    }


def build_report(command: str, source, out, given: list[str], rec, seconds: dict, **extra) -> dict:
    """process.json: inputs, registration (with the names that failed), model statistics, the
    similarity to the COLMAP frame, time per stage, and whatever `extra` the command adds."""
    import pycolmap

    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    report = {
        "command": command,
        "source": str(source),
        "scene": str(out),
        "images_given": len(given),
        **model_stats(rec),
        "not_registered": [n for n in given if n not in registered],
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "pycolmap": pycolmap.__version__,
    }
    for key, value in extra.items():
        report[key] = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
    report["seconds"]["total"] = round(sum(seconds.values()), 3)
    return report


def _names(names: list[str], limit: int = 5) -> str:
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def summary(report: dict) -> str:
    """A few lines for stdout."""
    r = report
    models = r.get("model_sizes") or [r["images_registered"]]
    lines = [
        f"registered  {r['images_registered']} / {r['images_given']} images"
        + (f" (largest of {len(models)} models: {models})" if len(models) > 1 else "")
        + (f"; not registered: {_names(r['not_registered'])}" if r["not_registered"] else ""),
    ]
    if "matcher" in r:
        lines.append(
            f"matching    {r['matcher']}: {r['verified_pairs']} of {r['pairs']} pairs verified, "
            f"{r['mean_keypoints']:.0f} SIFT features per image"
        )
    lines += [
        f"cameras     {r['cameras']} ({r.get('camera_model', 'from the model')})",
        f"points      {r['points3D']} sparse points, mean track length {r['mean_track_length']:.2f}, "
        f"mean reprojection error {r['mean_reprojection_error_px']:.3f} px",
        f"scene       {r['scene']}: transforms.json (aabb_scale {r['aabb_scale']}), sparse/0, points.ply, process.json",
        "time        " + ", ".join(f"{k} {v:.1f} s" for k, v in r["seconds"].items() if k != "total")
        + f"; total {r['seconds']['total']:.1f} s",
    ]
    return "\n".join(lines)
