"""A background that does not move with the subject: turntable captures.

When the subject turns on a turntable in front of a fixed camera (or the photos are crops of
such frames), the room behind it stays put in the image, or moves by one 2D shift and turn
per photo (a crop). Its features match between every two photos, also between photos taken
from opposite sides of the subject, with no parallax: a 2D similarity of scale 1 explains
them. Structure from motion sees one rigid scene, the room with the camera still and the
subject with the camera going round, and mixes the two: views that share nothing but the
room are tied together, the room's long tracks pull the poses, and the mapper spends its time
re-triangulating and re-running bundle adjustment (see docs/process.md).

`find_static_keypoints` finds those features: in each pair of images whose verified matches
are mostly (NO_PARALLAX_SHARE) explained by one 2D similarity of scale about 1, the matches
that fit it; a keypoint that fits it with at least `static_partners(n)` other images is the
still background. `remove_static_matches` drops every match of those keypoints and verifies
the pairs again, so the subject's own matches are all that is left to map. A capture where
the moving camera sees a still scene has no such pairs beyond a few close views, and keeps
its matches: the filter acts only when the still keypoints are in at least MIN_IMAGES_SHARE of
the images and the pairs explained by a 2D motion alone are at least MIN_PAIRS_SHARE of the
verified pairs (a turntable: 83 % of ethiopian_head's pairs; a forward-facing capture, whose far
background moves almost as a whole between close views: fern 13 %; the fox 1 %).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

MIN_PAIR_INLIERS = 15  # fewer verified matches than this: a pair says nothing here
NO_PARALLAX_SHARE = 0.7  # the 2D similarity explains this share of a pair's verified matches
SCALE_TOLERANCE = 0.05  # its two singular values within this of 1 (no zoom, no perspective)
MAX_ERROR_PX = 4.0  # a match fits the 2D motion within this many pixels (COLMAP's RANSAC default)
PARTNER_SHARE = 0.1  # a still keypoint fits the 2D motion with this share of the other images
MIN_PARTNERS = 3
MIN_IMAGES_SHARE = 0.5  # act only when this share of the images holds still keypoints ...
MIN_PAIRS_SHARE = 0.5  # ... and this share of the verified pairs is explained by a 2D motion alone
FIT_SAMPLE = 400  # the 2D motion is fitted to at most this many of a pair's matches (then tested on all)


@dataclass
class StaticBackground:
    """What the search found (process.json's `static_background`)."""

    no_parallax_pairs: int  # pairs explained by one 2D motion of scale 1
    verified_pairs: int
    images_with_static_keypoints: int
    images: int
    static_keypoints_median: float  # per image holding any
    removed: bool  # whether their matches were dropped and the pairs verified again
    removed_matches: int = 0
    verified_pairs_after: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def is_still_background(found: dict) -> bool:
    """Whether the counts of `find_static_keypoints` (as a dict) show a still background."""
    images, pairs = found.get("images", 0), found.get("verified_pairs", 0)
    return (
        images > 0 and pairs > 0 and found["images_with_static_keypoints"] >= MIN_IMAGES_SHARE * images
        and found["no_parallax_pairs"] >= MIN_PAIRS_SHARE * pairs
    )  # fmt: skip


def static_partners(images: int) -> int:
    """Images a keypoint must share the 2D motion with to count as still background."""
    return max(MIN_PARTNERS, math.ceil(PARTNER_SHARE * (images - 1)))


def _similarity_inliers(pycolmap, src: np.ndarray, dst: np.ndarray, seed: int) -> np.ndarray | None:
    """Inlier mask of the best 2D affine map src -> dst when it is a similarity of scale ~1 that
    explains NO_PARALLAX_SHARE of the matches, else None. The map is fitted to an even subsample
    of FIT_SAMPLE matches (LO-RANSAC's time grows faster than the matches)."""
    step = max(1, len(src) // FIT_SAMPLE)
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = MAX_ERROR_PX
    ransac.min_inlier_ratio = 0.5  # bounds the trials: a pair of interest has 0.7 or more
    ransac.min_num_trials, ransac.max_num_trials = 50, 500
    ransac.random_seed = seed
    found = pycolmap.estimate_affine2d_robust(src[::step], dst[::step], ransac)
    if found is None:
        return None
    affine = np.asarray(found["tgt_from_src"], dtype=np.float64)
    singular = np.linalg.svd(affine[:, :2], compute_uv=False)
    if np.abs(singular - 1.0).max() > SCALE_TOLERANCE:
        return None
    inliers = np.linalg.norm(src @ affine[:, :2].T + affine[:, 2] - dst, axis=1) <= MAX_ERROR_PX
    if inliers.sum() < max(MIN_PAIR_INLIERS, NO_PARALLAX_SHARE * len(src)):
        return None
    return inliers


def find_static_keypoints(pycolmap, db: Path, seed: int = 0) -> tuple[dict[int, np.ndarray], StaticBackground]:
    """{image id: indices of its still-background keypoints} and the counts behind them."""
    with pycolmap.Database.open(db) as database:
        image_ids = [im.image_id for im in database.read_all_images()]
        points = {i: database.read_keypoints(i)[:, :2].astype(np.float64) for i in image_ids}
        pair_ids, geometries = database.read_two_view_geometries()
    triples = []  # (image, keypoint, partner image) for each match that fits its pair's 2D motion
    verified = no_parallax = 0
    for pair_id, geometry in zip(pair_ids, geometries):
        matches = np.asarray(geometry.inlier_matches)
        if len(matches) < MIN_PAIR_INLIERS:
            continue
        verified += 1
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        inliers = _similarity_inliers(pycolmap, points[a][matches[:, 0]], points[b][matches[:, 1]], seed)
        if inliers is None:
            continue
        no_parallax += 1
        kept = matches[inliers].astype(np.int64)
        triples.append(np.stack([np.full(len(kept), a), kept[:, 0], np.full(len(kept), b)], axis=1))
        triples.append(np.stack([np.full(len(kept), b), kept[:, 1], np.full(len(kept), a)], axis=1))
    static: dict[int, np.ndarray] = {}
    if triples:
        rows = np.unique(np.concatenate(triples), axis=0)  # one row per (image, keypoint, partner)
        keys, partners = np.unique(rows[:, :2], axis=0, return_counts=True)
        keys = keys[partners >= static_partners(len(image_ids))]
        for image in np.unique(keys[:, 0]):
            static[int(image)] = keys[keys[:, 0] == image, 1]
    counts = [len(v) for v in static.values()]
    found = StaticBackground(
        no_parallax_pairs=no_parallax, verified_pairs=verified, images_with_static_keypoints=len(static),
        images=len(image_ids), static_keypoints_median=float(np.median(counts)) if counts else 0.0, removed=False,
    )  # fmt: skip
    return static, found


def remove_static_matches(
    pycolmap, db: Path, work: Path, static: dict[int, np.ndarray], verification, found: StaticBackground
) -> StaticBackground:
    """Drop every match of a still keypoint and verify the changed pairs again (`verification`:
    pycolmap.TwoViewGeometryOptions); returns `found` with what was removed."""
    changed: list[tuple[int, int]] = []
    removed = 0
    with pycolmap.Database.open(db) as database:
        names = {im.image_id: im.name for im in database.read_all_images()}
        pair_ids, all_matches = database.read_all_matches()
        for pair_id, matches in zip(pair_ids, all_matches):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if len(matches) == 0 or (a not in static and b not in static):
                continue
            keep = ~np.isin(matches[:, 0], static.get(a, [])) & ~np.isin(matches[:, 1], static.get(b, []))
            if keep.all():
                continue
            removed += int((~keep).sum())
            database.delete_matches(a, b)
            database.write_matches(a, b, matches[keep])
            if database.exists_two_view_geometry(a, b):
                database.delete_two_view_geometry(a, b)
            changed.append((a, b))
    if changed:
        listing = work / "static_pairs.txt"
        listing.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in changed))
        pycolmap.verify_matches(db, listing, verification)
    with pycolmap.Database.open(db) as database:
        _, geometries = database.read_two_view_geometries()
        after = sum(1 for g in geometries if len(g.inlier_matches) > 0)
    found.removed, found.removed_matches, found.verified_pairs_after = True, removed, after
    return found
