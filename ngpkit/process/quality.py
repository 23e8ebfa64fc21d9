"""How far to trust a structure-from-motion model without reference poses: process.json's
`quality` section.

Per registered image: its observations (2D points with a 3D point, the tracks it is part of)
and the mean reprojection error of those. From them, images that are weakly tied to the model
(observations below WEAK_SHARE of the median image's, or below MIN_OBSERVATIONS), images whose
reprojection error stands out, and signs that the model as a whole is wrong: images left out,
implausible intrinsics (COLMAP's own bogus-parameter test), the camera centres barely spread
against the depth of what they see (a still camera or a panorama: no triangulation). A model with
images left out or any of the latter is `degenerate`; the pipeline then maps again with the other mapper and keeps
the better model (`better`).
"""

from __future__ import annotations

import numpy as np

WEAK_SHARE = 0.25  # an image with fewer observations than this share of the median image's is weak
MIN_OBSERVATIONS = 50
HIGH_ERROR_FACTOR = 2.0  # reprojection error above this many times the median image's ...
HIGH_ERROR_MIN_PX = 1.0  # ... and above this
MIN_SPREAD_OF_DEPTH = 0.02  # camera centres' RMS spread below this share of the median depth: collapsed
# COLMAP's own limits (IncrementalMapperOptions defaults): focal within 0.1..10 x the
# image's size-derived focal, distortion parameters within +-1.
BOGUS_LIMITS = (0.1, 10.0, 1.0)


def _image_row(rec, image_id: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """Per-image statistics, its camera centre and the depths of the points it sees."""
    image = rec.image(image_id)
    camera = rec.camera(image.camera_id)
    observed = [p for p in image.points2D if p.has_point3D()]
    row = {"name": image.name, "observations": len(observed), "reprojection_error_px": None}
    centre = np.asarray(image.projection_center(), dtype=np.float64)
    if not observed:
        return row, centre, np.zeros(0)
    xy = np.array([p.xy for p in observed], dtype=np.float64)
    world = np.array([rec.point3D(p.point3D_id).xyz for p in observed], dtype=np.float64)
    cam = np.asarray(image.cam_from_world() * world, dtype=np.float64)
    projected = np.asarray(camera.img_from_cam(cam), dtype=np.float64)
    row["reprojection_error_px"] = round(float(np.linalg.norm(projected - xy, axis=1).mean()), 4)
    return row, centre, cam[:, 2]


def _listed(names: list[str], limit: int = 8) -> str:
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def camera_rows(rec, priors: dict[int, float]) -> list[dict]:
    """Each camera's model, parameters, prior focal length (EXIF, when the database had one) and
    whether COLMAP's test calls its parameters bogus."""
    rows = []
    for camera_id, camera in sorted(rec.cameras.items()):
        focal = float(camera.mean_focal_length())
        prior = priors.get(int(camera_id))
        rows.append({
            "camera_id": int(camera_id), "model": camera.model_name,
            "params": [round(float(v), 6) for v in camera.params], "focal_px": round(focal, 2),
            "prior_focal_px": None if prior is None else round(prior, 2),
            "focal_over_prior": None if prior is None else round(focal / prior, 4),
            "bogus": bool(camera.has_bogus_params(*BOGUS_LIMITS)),
        })  # fmt: skip
    return rows


def assess(rec, given: list[str], priors: dict[int, float] | None = None) -> dict:
    """The quality section for the model `rec` of the images `given` (names); `priors`: the EXIF
    focal length per camera id, where there was one."""
    rows, centres, depths = [], [], []
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        row, centre, depth = _image_row(rec, image_id)
        rows.append(row)
        centres.append(centre)
        depths.append(depth)
    obs = np.array([r["observations"] for r in rows], dtype=np.float64)
    errors = np.array([r["reprojection_error_px"] or 0.0 for r in rows])
    median_obs = float(np.median(obs)) if len(obs) else 0.0
    median_err = float(np.median(errors)) if len(errors) else 0.0
    weak = [r["name"] for r in rows if r["observations"] < max(MIN_OBSERVATIONS, WEAK_SHARE * median_obs)]
    high = [r["name"] for r, e in zip(rows, errors) if e > max(HIGH_ERROR_MIN_PX, HIGH_ERROR_FACTOR * median_err)]
    registered = {r["name"] for r in rows}
    missing = [n for n in given if n not in registered]
    cameras = camera_rows(rec, priors or {})
    spread = depth = 0.0
    if len(centres) >= 2:
        c = np.stack(centres)
        spread = float(np.sqrt(((c - c.mean(axis=0)) ** 2).sum(axis=1).mean()))
        all_depths = np.concatenate(depths)
        depth = float(np.median(all_depths[all_depths > 0])) if (all_depths > 0).any() else 0.0
    problems = []
    bogus = [str(c["camera_id"]) for c in cameras if c["bogus"]]
    if bogus:
        problems.append(f"camera {', '.join(bogus)} has implausible intrinsics (focal length or distortion out of COLMAP's bounds)")
    if depth > 0 and spread < MIN_SPREAD_OF_DEPTH * depth:
        problems.append(
            f"the camera centres spread {spread:.3g} against a median depth of {depth:.3g}: the cameras barely move "
            "(a still camera or a panorama), so depth and poses are not determined"
        )  # fmt: skip
    return {
        "degenerate": bool(problems or missing),
        "problems": problems,
        "not_registered": missing,
        "median_observations": median_obs,
        "median_reprojection_error_px": round(median_err, 4),
        "weak_images": weak,
        "high_error_images": high,
        "camera_spread_over_depth": round(spread / depth, 4) if depth > 0 else None,
        "cameras": cameras,
        "images": rows,
    }


def warnings_of(quality: dict) -> list[str]:
    """The warnings a quality section gives, each naming its images."""
    found = [f"the model looks degenerate: {p}" for p in quality["problems"]]
    if quality["weak_images"]:
        found.append(
            f"{len(quality['weak_images'])} image(s) weakly tied to the model (fewer than {WEAK_SHARE:.0%} of the median "
            f"image's {quality['median_observations']:.0f} observations), their poses the least certain: "
            + _listed(quality["weak_images"])
        )  # fmt: skip
    if quality["high_error_images"]:
        found.append(
            f"{len(quality['high_error_images'])} image(s) with a reprojection error over {HIGH_ERROR_FACTOR:g}x the median "
            f"({quality['median_reprojection_error_px']:.2f} px): " + _listed(quality["high_error_images"])
        )  # fmt: skip
    return found


def better(a: dict, b: dict) -> bool:
    """Whether quality `a` beats `b`: more images registered, then not degenerate, then fewer
    weak images, then the lower median reprojection error."""

    def key(q: dict) -> tuple:
        return (len(q["images"]), not q["degenerate"], -len(q["weak_images"]), -q["median_reprojection_error_px"])

    return key(a) > key(b)
