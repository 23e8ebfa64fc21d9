"""`ngp process` on a turntable capture: the textured synthetic subject turning before a fixed
camera and a still backdrop (`ngp data synth --layout turntable`, 36 views, 256 px).

Before the still-background filter every view registered but the poses were those of the
backdrop's motion, not the subject's: a mean rotation error of 168 degrees and a centre error of
72 % of the orbit radius on this capture (41.7 s of mapping). The tests check the poses, the
filter's report, the per-image quality report with its check against misplaced (flipped) images,
the retry with the other mapper when the first model looks degenerate, the mapping progress
never counting past the number of images, and `ngp data info` pointing at the report."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from ngpkit.cli import main
from ngpkit.process import sfm
from ngpkit.process.evaluate import compare
from ngpkit.process.quality import assess, match_agreement

VIEWS, RES = 36, 256


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    """The turntable dataset (LLFF: images/ and the true poses in poses_bounds.npy)."""
    from ngpkit.data.synthetic import generate

    return generate(tmp_path_factory.mktemp("turntable") / "data", res=RES, views=VIEWS, layout="turntable")


@pytest.fixture(scope="module")
def processed(capture, tmp_path_factory) -> tuple[Path, dict, str]:
    """`ngp process images` through the CLI with its progress bars: the scene, its report and
    what it wrote on stderr."""
    out = tmp_path_factory.mktemp("scene") / "scene"
    err, stdout = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(stdout):
        assert main(["process", "images", str(capture / "images"), "--out", str(out), "--json"]) == 0
    return out, json.loads(stdout.getvalue()), err.getvalue()


@pytest.fixture(scope="module")
def mapped(capture, tmp_path_factory):
    """run_sfm itself, its database kept: (result, database path, image folder, names)."""
    images = capture / "images"
    names = sorted(p.name for p in images.iterdir())
    work = tmp_path_factory.mktemp("work")
    result = sfm.run_sfm(images, [names], work, sfm.SfmOptions(), progress=False)
    return result, work / "database.db", images, names


def test_turntable_poses_follow_the_subject(capture, processed) -> None:
    out, report, _ = processed
    assert report["images_registered"] == VIEWS and report["not_registered"] == []
    errors = compare(out, capture)
    assert errors["views"] == VIEWS
    assert errors["rotation_error_deg"]["mean"] < 2.0, errors
    assert errors["centre_error_of_radius_pct"]["mean"] < 3.0, errors


def test_the_still_background_is_found_dropped_and_reported(processed) -> None:
    _, report, err = processed
    still = report["static_background"]
    assert still["removed"] and still["images_with_static_keypoints"] == VIEWS
    assert still["no_parallax_pairs"] > 0.5 * still["verified_pairs"]
    assert 0 < still["verified_pairs_after"] < still["verified_pairs"] and still["removed_matches"] > 0
    assert any("stays still while the subject turns" in w for w in report["warnings"])
    assert "stays still while the subject turns" in err


def test_process_json_reports_quality_per_image(processed) -> None:
    out, report, _ = processed
    quality = json.loads((out / "process.json").read_text())["quality"]
    assert quality == report["quality"]
    assert not quality["degenerate"] and quality["problems"] == [] and quality["misplaced_images"] == []
    rows = {r["name"]: r for r in quality["images"]}
    assert sorted(rows) == sorted(p.name for p in (out / "images").iterdir())
    for row in rows.values():
        assert row["observations"] > 50 and 0 < row["reprojection_error_px"] < 2.0
        assert row["verified_matches"] > 0 and row["match_agreement"] > 0.8
    assert quality["median_observations"] == np.median([r["observations"] for r in rows.values()])
    (camera,) = quality["cameras"]
    assert camera["model"] == "SIMPLE_RADIAL" and not camera["bogus"] and camera["prior_focal_px"] is None
    assert report["mapper"] == "incremental" and [a["mapper"] for a in report["mapping_attempts"]] == ["incremental"]


def test_mapping_progress_never_counts_past_the_images(processed) -> None:
    _, report, err = processed
    counts = [int(n) for n, total in re.findall(r"mapping \(incremental\): (\d+)/(\d+) img", err) if int(total) == VIEWS]
    assert counts, err[-2000:]
    assert max(counts) <= VIEWS and counts[-1] == report["images_registered"]


def test_data_info_points_at_the_pose_report(processed, capsys) -> None:
    out, _, _ = processed
    assert main(["data", "info", str(out)]) == 0
    line = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("poses"))
    assert f"{VIEWS} of {VIEWS} images registered" in line and str(out / "process.json") in line


def _flipped(rec, name: str, onto: str):
    """A copy of `rec` where image `name` takes the pose of image `onto` (across the turntable)."""
    import pycolmap

    copy = pycolmap.Reconstruction(rec)
    image, other = copy.find_image_with_name(name), copy.find_image_with_name(onto)
    copy.frame(image.frame_id).rig_from_world = copy.frame(other.frame_id).rig_from_world
    return copy


def test_an_image_placed_across_the_subject_makes_the_model_degenerate(mapped) -> None:
    import pycolmap

    result, db, _, names = mapped
    rec = result.reconstruction
    good = assess(rec, names, None, match_agreement(pycolmap, rec, db))
    assert not good["degenerate"] and good["misplaced_images"] == []
    bad_rec = _flipped(rec, names[5], names[5 + VIEWS // 2])
    bad = assess(bad_rec, names, None, match_agreement(pycolmap, bad_rec, db))
    assert bad["degenerate"] and bad["misplaced_images"] == [names[5]]
    assert names[5] in bad["problems"][0]
    row = next(r for r in bad["images"] if r["name"] == names[5])
    assert row["match_agreement"] < 0.5


def test_a_degenerate_first_model_is_mapped_again_and_the_better_kept(mapped, monkeypatch) -> None:
    import pycolmap

    _, db, images, names = mapped
    real = sfm.run_mapper

    def first_one_flipped(pc, name, *args):
        out = real(pc, name, *args)
        if name == "incremental":
            out.models[0] = _flipped(out.models[0], names[5], names[5 + VIEWS // 2])
        return out

    monkeypatch.setattr(sfm, "run_mapper", first_one_flipped)
    (kept, quality), attempts = sfm._map(pycolmap, db, images, names, sfm.SfmOptions(), progress=False)
    assert [a["mapper"] for a in attempts] == ["incremental", "global"]
    assert attempts[0]["degenerate"] and not attempts[1]["degenerate"]
    assert kept.mapper == "global" and not quality["degenerate"] and len(quality["images"]) == VIEWS
