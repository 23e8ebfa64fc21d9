"""How far to trust a structure-from-motion model without reference poses: process.json's
`quality` section.

Per registered image: its observations (2D points with a 3D point, the tracks it is part of),
the mean reprojection error of those, and its `match_agreement`: the share of its verified
matches with other registered images (the database's two-view inliers) that the model's poses
explain, within MAX_EPIPOLAR_PX of the epipolar lines those poses give. An image that the model
placed flipped or on the wrong side of a symmetric subject keeps a low reprojection error on the
points it made itself, but disagrees with the matches that tie it to its true neighbours.

From these: images weakly tied to the model (observations below WEAK_SHARE of the median
image's, or below MIN_OBSERVATIONS), images whose reprojection error stands out, and signs that
the model is wrong: images left out, images whose matches disagree with their poses (agreement
below MIN_AGREEMENT), implausible intrinsics (COLMAP's own bogus-parameter test), the camera
centres barely spread against the depth of what they see (a still camera or a panorama). A model
with any of those is `degenerate`; the pipeline then maps again with the other mapper and keeps
the better model (`better`).
"""

from __future__ import annotations

import numpy as np

WEAK_SHARE = 0.25  # an image with fewer observations than this share of the median image's is weak
MIN_OBSERVATIONS = 50
HIGH_ERROR_FACTOR = 2.0  # reprojection error above this many times the median image's ...
HIGH_ERROR_MIN_PX = 1.0  # ... and above this
MAX_EPIPOLAR_PX = 4.0  # a match agrees with the model within this distance of its epipolar line
MIN_AGREEMENT = 0.5  # an image whose matches agree with the model less than this is misplaced
MIN_PAIR_INLIERS = 15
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


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _epipolar_px(rec, image_a, image_b, xy_a: np.ndarray, xy_b: np.ndarray) -> np.ndarray:
    """Sampson distance (pixels of b's camera) of matches xy_a <-> xy_b from the epipolar
    geometry of the two images' poses in `rec`."""
    cam_a, cam_b = rec.camera(image_a.camera_id), rec.camera(image_b.camera_id)
    rel = image_b.cam_from_world() * image_a.cam_from_world().inverse()
    essential = _skew(np.asarray(rel.translation, dtype=np.float64)) @ np.asarray(rel.rotation.matrix(), dtype=np.float64)
    x = np.c_[np.asarray(cam_a.cam_from_img(xy_a), dtype=np.float64), np.ones(len(xy_a))]
    y = np.c_[np.asarray(cam_b.cam_from_img(xy_b), dtype=np.float64), np.ones(len(xy_b))]
    ex, ety = x @ essential.T, y @ essential
    num = np.einsum("ij,ij->i", y, ex) ** 2
    den = ex[:, 0] ** 2 + ex[:, 1] ** 2 + ety[:, 0] ** 2 + ety[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300)) * float(cam_b.mean_focal_length())


def match_agreement(pycolmap, rec, db) -> dict[str, tuple[int, int]]:
    """{image name: (matches the model's poses explain, verified matches)} over the database's
    verified pairs of registered images."""
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    counts = {name: [0, 0] for name in by_name}
    with pycolmap.Database.open(db) as database:
        names = {im.image_id: im.name for im in database.read_all_images()}
        keypoints = {i: database.read_keypoints(i)[:, :2].astype(np.float64) for i, n in names.items() if n in by_name}
        pair_ids, geometries = database.read_two_view_geometries()
    for pair_id, geometry in zip(pair_ids, geometries):
        matches = np.asarray(geometry.inlier_matches)
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if len(matches) < MIN_PAIR_INLIERS or a not in keypoints or b not in keypoints:
            continue
        image_a, image_b = by_name[names[a]], by_name[names[b]]
        error = _epipolar_px(rec, image_a, image_b, keypoints[a][matches[:, 0]], keypoints[b][matches[:, 1]])
        agree = int((error <= MAX_EPIPOLAR_PX).sum())
        for name in (names[a], names[b]):
            counts[name][0] += agree
            counts[name][1] += len(matches)
    return {name: (c[0], c[1]) for name, c in counts.items()}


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


def assess(rec, given: list[str], priors: dict[int, float] | None = None, agreement: dict | None = None) -> dict:
    """The quality section for the model `rec` of the images `given` (names); `priors`: the EXIF
    focal length per camera id, where there was one; `agreement`: `match_agreement`'s counts
    (left out: not checked)."""
    rows, centres, depths = [], [], []
    agreement = agreement or {}
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        row, centre, depth = _image_row(rec, image_id)
        agree, total = agreement.get(row["name"], (0, 0))
        row["verified_matches"] = total
        row["match_agreement"] = round(agree / total, 4) if total else None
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
    disagree = [r["name"] for r in rows if r["match_agreement"] is not None and r["match_agreement"] < MIN_AGREEMENT]
    problems = []
    if disagree:
        problems.append(
            f"{len(disagree)} image(s) placed against their own matches (under {MIN_AGREEMENT:.0%} of their verified "
            f"matches fit the poses; flipped or misplaced): {_listed(disagree)}"
        )  # fmt: skip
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
        "misplaced_images": disagree,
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
    """Whether quality `a` beats `b`: more images registered and not misplaced, then fewer
    problems, then fewer weak images, then the lower median reprojection error."""

    def key(q: dict) -> tuple:
        good = len(q["images"]) - len(q["misplaced_images"])
        return (good, -len(q["problems"]), -len(q["weak_images"]), -q["median_reprojection_error_px"])

    return key(a) > key(b)
