"""The report of a processing run: what process.json holds and the summary printed on stdout."""

from __future__ import annotations

import dataclasses

STAGES = ("frames", "images", "features", "matching", "background", "mapping", "write")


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
        still = r.get("static_background") or {}
        if still.get("removed"):
            lines.append(
                f"background  still in {still['images_with_static_keypoints']} images (turntable): "
                f"{still['removed_matches']} matches dropped, {still['verified_pairs_after']} pairs verified after"
            )
    if "mapper" in r:
        tries = ", ".join(f"{a['mapper']} {a['images']} images" + (" (degenerate)" if a["degenerate"] else "")
                          for a in r.get("mapping_attempts", []))
        lines.append(f"mapping     {r['mapper']} kept" + (f" (tried {tries})" if len(r.get("mapping_attempts", [])) > 1 else ""))
    q = r.get("quality")
    if q:
        weak = f"; weakly tied: {_names(q['weak_images'])}" if q["weak_images"] else ""
        lines.append(
            f"poses       per image: median {q['median_observations']:.0f} observations, "
            f"{q['median_reprojection_error_px']:.2f} px; "
            + ("DEGENERATE: " + "; ".join(q["problems"] or ["images not registered"]) if q["degenerate"] else "no sign of a degenerate model")
            + weak + " (process.json: quality)"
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


REPORT_NAME = "process.json"


def pose_summary(root) -> str | None:
    """One line on the poses of a scene `ngp process` wrote (its process.json beside the data),
    for `ngp data info`; None when there is no such report. An unreadable report says so."""
    import json
    from pathlib import Path

    path = Path(root) / REPORT_NAME
    if not path.is_file():
        return None
    try:
        r = json.loads(path.read_text())
        q = r.get("quality") or {}
        text = f"{r['images_registered']} of {r['images_given']} images registered"
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        return f"{path}: unreadable ngp process report ({exc})"
    if q:
        text += f", median {q['median_observations']:.0f} observations and {q['median_reprojection_error_px']:.2f} px per image"
        if q.get("degenerate"):
            text += "; the model looks DEGENERATE"
        if q.get("weak_images"):
            text += f"; {len(q['weak_images'])} weakly tied"
    warned = len(r.get("warnings") or [])
    return text + (f"; {warned} warning(s)" if warned else "") + f" (per image: {path}, 'quality')"
