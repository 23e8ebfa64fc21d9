"""Structure from motion in-process with pycolmap (pinned 4.2.1): SIFT features on the CPU,
exhaustive or sequential matching with geometric verification, incremental mapping, the largest
model kept. Each stage runs in chunks so that it can show a progress bar.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from ngpkit.errors import DatasetError

MATCHERS = ("auto", "exhaustive", "sequential")
CAMERA_MODELS = {
    "auto": "SIMPLE_RADIAL",  # COLMAP's own default: one focal length, one radial term
    "pinhole": "PINHOLE",
    "simple_radial": "SIMPLE_RADIAL",
    "opencv": "OPENCV",
    "opencv_fisheye": "OPENCV_FISHEYE",
}
AUTO_EXHAUSTIVE_MAX = 200  # auto matches unordered sets up to this size exhaustively
MIN_MODEL_SIZE = 3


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
    seconds: dict[str, float] = field(default_factory=dict)


def resolve_matcher(matcher: str, count: int, ordered: bool) -> str:
    """auto: sequential for video frames (or sets above AUTO_EXHAUSTIVE_MAX), else exhaustive."""
    if matcher not in MATCHERS:
        raise DatasetError(f"unknown matcher '{matcher}' (have {', '.join(MATCHERS)})")
    if matcher != "auto":
        return matcher
    return "sequential" if ordered or count > AUTO_EXHAUSTIVE_MAX else "exhaustive"


def _bar(total: int, desc: str, unit: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not progress, dynamic_ncols=True)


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
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.max_num_trials = int(opt.ransac_trials)
    verification.ransac.random_seed = int(opt.seed)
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


def _map(pycolmap, db: Path, image_dir: Path, work: Path, count: int, opt: SfmOptions, progress: bool) -> list:
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = MIN_MODEL_SIZE
    options.num_threads = opt.threads
    options.random_seed = int(opt.seed)
    options.extract_colors = True
    out = work / "models"
    out.mkdir(parents=True, exist_ok=True)
    with _bar(count, "mapping", "img", progress) as bar:

        def first_pair() -> None:
            bar.update(2)

        def next_image() -> None:
            bar.update(1)

        models = pycolmap.incremental_mapping(
            db, image_dir, out, options, initial_image_pair_callback=first_pair, next_image_callback=next_image
        )
    return sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)


def run_sfm(
    image_dir: Path,
    groups: list[list[str]],
    work: Path,
    opt: SfmOptions,
    ordered: bool = False,
    progress: bool = True,
    source: Path | None = None,
) -> SfmResult:
    """Features, matches and the largest incremental model of the images in `image_dir`.

    groups: image names, one list per camera (the images of a list share their intrinsics).
    work: a scratch folder (the COLMAP database and pair lists go there). ordered: the names are
    in capture order (video frames), which the auto matcher uses. source: what errors name (the
    user's folder or video; default image_dir). Raises DatasetError when no model of
    MIN_MODEL_SIZE images could be built.
    """
    import pycolmap

    if opt.camera_model not in CAMERA_MODELS:
        raise DatasetError(f"unknown camera model '{opt.camera_model}' (have {', '.join(CAMERA_MODELS)})")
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
    models = _map(pycolmap, db, image_dir, work, len(names), opt, progress) if verified else []
    seconds["mapping"] = time.perf_counter() - start
    if not models:
        raise DatasetError(
            f"{source}: structure from motion found no model of {MIN_MODEL_SIZE} or more images "
            f"({verified} of {len(pairs)} image pairs matched with {matcher} matching); "
            + ADVICE
        )
    return SfmResult(
        reconstruction=models[0],
        matcher=matcher,
        camera_model=CAMERA_MODELS[opt.camera_model],
        pairs=len(pairs),
        verified_pairs=verified,
        mean_keypoints=float(mean_kp),
        model_sizes=[int(m.num_reg_images()) for m in models],
        seconds=seconds,
    )


ADVICE = (
    "try --matcher exhaustive (or sequential with a larger --overlap for video), a larger --max-side, "
    "more --max-features, or photos with more overlap (each part of the scene seen from 3+ nearby views)"
)
