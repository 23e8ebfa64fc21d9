"""Structure from motion in-process with pycolmap (pinned 4.2.1): SIFT features on the CPU,
exhaustive or sequential matching with geometric verification, the matches of a background that
stays still while the subject turns dropped (`ngpkit.process.background`), then mapping
(`ngpkit.process.mapping`): the model is checked (`ngpkit.process.quality`) and, when it looks
degenerate, mapped again with the other mapper, the better model kept. Each stage shows a
progress bar.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from ngpkit.errors import DatasetError
from ngpkit.process.mapping import MAPPERS, MIN_MODEL_SIZE, run_mapper

MATCHERS = ("auto", "exhaustive", "sequential")
CAMERA_MODELS = {
    "auto": "SIMPLE_RADIAL",  # COLMAP's own default: one focal length, one radial term
    "pinhole": "PINHOLE",
    "simple_radial": "SIMPLE_RADIAL",
    "opencv": "OPENCV",
    "opencv_fisheye": "OPENCV_FISHEYE",
}
AUTO_EXHAUSTIVE_MAX = 200  # auto matches unordered sets up to this size exhaustively
STATIC_BACKGROUND = ("auto", "keep")  # auto: drop a still background's matches when one is found


@dataclass
class SfmOptions:
    """What `ngp process` exposes of pycolmap's options (the rest keep COLMAP's defaults)."""

    matcher: str = "auto"
    camera_model: str = "auto"
    single_camera: bool = False  # one camera for all images (else one per size and EXIF camera)
    max_side: int = 1600  # longest image side that features are extracted at
    max_features: int = 4096  # SIFT features per image (largest scales kept)
    overlap: int = 10  # sequential matcher: neighbours each frame is matched with
    ransac_trials: int = 2000  # geometric verification: RANSAC iterations at most per pair
    static_background: str = "auto"  # auto: drop the matches of a background that does not turn with the subject
    mapper: str = "auto"  # auto: incremental, then global when the incremental model looks degenerate
    mapper_seconds: float = 300.0  # the incremental mapper stops after this long
    seed: int = 0
    threads: int = -1  # -1: all cores


@dataclass
class SfmResult:
    """The largest model and what it took to get it."""

    reconstruction: object  # pycolmap.Reconstruction
    matcher: str
    camera_model: str
    pairs: int
    verified_pairs: int
    mean_keypoints: float
    model_sizes: list[int]
    mapper: str = ""
    quality: dict = field(default_factory=dict)  # ngpkit.process.quality.assess of the model kept
    static_background: dict = field(default_factory=dict)
    attempts: list[dict] = field(default_factory=list)  # each mapper run: mapper, images, degenerate, seconds
    seconds: dict[str, float] = field(default_factory=dict)


def resolve_matcher(matcher: str, count: int, ordered: bool) -> str:
    """auto: sequential for video frames (or sets above AUTO_EXHAUSTIVE_MAX), else exhaustive."""
    if matcher not in MATCHERS:
        raise DatasetError(f"unknown matcher '{matcher}' (have {', '.join(MATCHERS)})")
    if matcher != "auto":
        return matcher
    return "sequential" if ordered or count > AUTO_EXHAUSTIVE_MAX else "exhaustive"


def _bar(total: int, desc: str, unit: str, progress: bool):
    """A bar in a terminal, plain lines in a log (`ngpkit.progress.bar`)."""
    from ngpkit.progress import bar

    return bar(total=total, desc=desc, unit=unit, enabled=progress)


def _extract(
    pycolmap, db: Path, image_dir: Path, source: Path, groups: list[list[str]], opt: SfmOptions, progress: bool
) -> float:
    mode = pycolmap.CameraMode.SINGLE
    names = [n for group in groups for n in group]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = CAMERA_MODELS[opt.camera_model]
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(opt.max_side)
    extraction.num_threads = opt.threads
    extraction.sift.max_num_features = int(opt.max_features)
    # Import each camera group (one camera each), then extract in chunks: COLMAP reuses the
    # images and cameras already in the database.
    for group in groups:
        pycolmap.import_images(db, image_dir, mode, group, reader)
    chunk = 8
    with _bar(len(names), "features", "img", progress) as bar:
        for i in range(0, len(names), chunk):
            part = names[i : i + chunk]
            pycolmap.extract_features(
                db, image_dir, image_names=part, camera_mode=mode, reader_options=reader,
                extraction_options=extraction, device=pycolmap.Device.cpu,
            )  # fmt: skip
            bar.update(len(part))
    with pycolmap.Database.open(db) as database:
        missing = [im.name for im in database.read_all_images() if database.num_keypoints_for_image(im.image_id) == 0]
        mean = database.num_keypoints() / max(database.num_images(), 1)
    if missing:
        raise DatasetError(
            f"{source}: {missing[0]}: no SIFT features found" + (f" (and in {len(missing) - 1} more)" if len(missing) > 1 else "")
            + "; is it blank or out of focus?"
        )  # fmt: skip
    return mean


def _pairs(pycolmap, db: Path, matcher: str, opt: SfmOptions) -> list[tuple[str, str]]:
    with pycolmap.Database.open(db) as database:
        names = {im.image_id: im.name for im in database.read_all_images()}
        if matcher == "exhaustive":
            generator = pycolmap.ExhaustivePairGenerator(pycolmap.ExhaustivePairingOptions(), database)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = int(opt.overlap)
            pairing.quadratic_overlap = True
            generator = pycolmap.SequentialPairGenerator(pairing, database)
        return [(names[a], names[b]) for a, b in generator.all_pairs()]


def _match(pycolmap, db: Path, work: Path, pairs: list[tuple[str, str]], opt: SfmOptions, progress: bool) -> int:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = opt.threads
    verification = _verification(pycolmap, opt)
    chunk = max(100, len(pairs) // 25)  # big enough that per-call overhead stays small
    listing = work / "pairs.txt"
    with _bar(len(pairs), "matching", "pair", progress) as bar:
        for i in range(0, len(pairs), chunk):
            part = pairs[i : i + chunk]
            listing.write_text("".join(f"{a} {b}\n" for a, b in part))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = listing
            pycolmap.match_image_pairs(
                db, matching_options=matching, pairing_options=pairing,
                verification_options=verification, device=pycolmap.Device.cpu,
            )  # fmt: skip
            bar.update(len(part))
    with pycolmap.Database.open(db) as database:
        _, geometries = database.read_two_view_geometries()
        return sum(1 for g in geometries if len(g.inlier_matches) > 0)


def _static_background(pycolmap, db: Path, work: Path, opt: SfmOptions, progress: bool) -> dict:
    """Find a still background; drop its matches unless opt.static_background is "keep"."""
    from ngpkit.process.background import find_static_keypoints, is_still_background, remove_static_matches

    with _bar(1, "still background", "step", progress) as bar:
        static, found = find_static_keypoints(pycolmap, db, int(opt.seed))
        if is_still_background(found.to_dict()) and opt.static_background != "keep":
            found = remove_static_matches(pycolmap, db, work, static, _verification(pycolmap, opt), found)
        bar.update(1)
    return found.to_dict()


def _prior_focals(pycolmap, db: Path) -> dict[int, float]:
    """The focal length COLMAP read from EXIF, per camera id (cameras without one are left out)."""
    with pycolmap.Database.open(db) as database:
        return {int(c.camera_id): float(c.mean_focal_length()) for c in database.read_all_cameras() if c.has_prior_focal_length}


def _mappers(opt: SfmOptions) -> list[str]:
    if opt.mapper not in MAPPERS:
        raise DatasetError(f"unknown mapper '{opt.mapper}' (have {', '.join(MAPPERS)})")
    return ["incremental", "global"] if opt.mapper == "auto" else [opt.mapper]


def _map(pycolmap, db: Path, image_dir: Path, names: list[str], opt: SfmOptions, progress: bool):
    """Map with the first mapper; while the model kept looks degenerate, with the next one.
    Returns the best model's Mapped result, its quality and every attempt."""
    from ngpkit.process.quality import assess, better, match_agreement

    priors = _prior_focals(pycolmap, db)
    best, attempts = None, []
    for name in _mappers(opt):
        mapped = run_mapper(pycolmap, name, db, image_dir, len(names), opt, progress)
        quality = None
        if mapped.models:
            model = mapped.models[0]
            quality = assess(model, names, priors, match_agreement(pycolmap, model, db))
        attempts.append({
            "mapper": name, "images": len(quality["images"]) if quality else 0,
            "models": [int(m.num_reg_images()) for m in mapped.models],
            "degenerate": quality["degenerate"] if quality else True,
            "problems": (quality["problems"] + ([f"{len(quality['not_registered'])} images not registered"]
                         if quality["not_registered"] else [])) if quality else ["no model"],
            "stopped_at_time_limit": mapped.stopped_at_limit, "seconds": round(mapped.seconds, 3),
        })  # fmt: skip
        if quality is not None and (best is None or better(quality, best[1])):
            best = (mapped, quality)
        if best is not None and not best[1]["degenerate"]:
            break
    return best, attempts


def _verification(pycolmap, opt: SfmOptions):
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.max_num_trials = int(opt.ransac_trials)
    verification.ransac.random_seed = int(opt.seed)
    return verification


def run_sfm(
    image_dir: Path,
    groups: list[list[str]],
    work: Path,
    opt: SfmOptions,
    ordered: bool = False,
    progress: bool = True,
    source: Path | None = None,
) -> SfmResult:
    """Features, matches, a still background's matches dropped, and the best model of the images
    in `image_dir`.

    groups: image names, one list per camera (the images of a list share their intrinsics).
    work: a scratch folder (the COLMAP database and pair lists go there). ordered: the names are
    in capture order (video frames), which the auto matcher uses. source: what errors name (the
    user's folder or video; default image_dir). Raises DatasetError when no model of
    MIN_MODEL_SIZE images could be built.
    """
    import pycolmap

    if opt.camera_model not in CAMERA_MODELS:
        raise DatasetError(f"unknown camera model '{opt.camera_model}' (have {', '.join(CAMERA_MODELS)})")
    if opt.static_background not in STATIC_BACKGROUND:
        raise DatasetError(f"unknown static background choice '{opt.static_background}' (have {', '.join(STATIC_BACKGROUND)})")
    _mappers(opt)
    pycolmap.logging.minloglevel = 2  # errors only: stages report through the progress bars
    pycolmap.set_random_seed(int(opt.seed))
    source = image_dir if source is None else source
    names = [n for group in groups for n in group]
    matcher = resolve_matcher(opt.matcher, len(names), ordered)
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    pycolmap.Database.open(db).close()
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    mean_kp = _extract(pycolmap, db, image_dir, source, groups, opt, progress)
    seconds["features"] = time.perf_counter() - start
    start = time.perf_counter()
    pairs = _pairs(pycolmap, db, matcher, opt)
    verified = _match(pycolmap, db, work, pairs, opt, progress)
    seconds["matching"] = time.perf_counter() - start
    start = time.perf_counter()
    background = _static_background(pycolmap, db, work, opt, progress) if verified else {}
    seconds["background"] = time.perf_counter() - start
    start = time.perf_counter()
    best, attempts = _map(pycolmap, db, image_dir, names, opt, progress) if verified else (None, [])
    seconds["mapping"] = time.perf_counter() - start
    if best is None:
        raise DatasetError(
            f"{source}: structure from motion found no model of {MIN_MODEL_SIZE} or more images "
            f"({verified} of {len(pairs)} image pairs matched with {matcher} matching); "
            + ADVICE
        )
    mapped, quality = best
    return SfmResult(
        reconstruction=mapped.models[0],
        matcher=matcher,
        camera_model=CAMERA_MODELS[opt.camera_model],
        pairs=len(pairs),
        verified_pairs=verified,
        mean_keypoints=float(mean_kp),
        model_sizes=[int(m.num_reg_images()) for m in mapped.models],
        mapper=mapped.mapper,
        quality=quality,
        static_background=background,
        attempts=attempts,
        seconds=seconds,
    )


ADVICE = (
    "try --matcher exhaustive (or sequential with a larger --overlap for video), a larger --max-side, "
    "more --max-features, or photos with more overlap (each part of the scene seen from 3+ nearby views)"
)
