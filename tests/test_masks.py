"""Per-image masks: read from a masks/ folder (LLFF, COLMAP) or a frame's mask_path
(transforms.json), bit-packed, left out of the training batches (in memory and with the on-disk
image cache) and of every score; bad masks are one-line errors naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ngpkit.commands.data import describe
from ngpkit.data import load_scene
from ngpkit.data.image_store import image_storage
from ngpkit.data.masks import Masks
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.synthetic import generate
from ngpkit.errors import DatasetError
from ngpkit.evaluation import held_out
from ngpkit.evaluation.masks import masked_psnr
from ngpkit.evaluation.protocol import evaluate_views

RES = 16


@pytest.fixture(scope="module")
def llff(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("llff") / "scene", res=RES, views=6, layout="forward-facing")


def _left_half_mask(width: int, height: int) -> np.ndarray:
    """Keep the right half (white), ignore the left half (black)."""
    mask = np.full((height, width), 255, np.uint8)
    mask[:, : width // 2] = 0
    return mask


def _with_masks(src: Path, dst: Path, factor: int = 1) -> Path:
    import shutil

    shutil.copytree(src, dst)
    (dst / "masks").mkdir()
    for image in sorted((dst / "images").iterdir()):
        Image.fromarray(_left_half_mask(RES * factor, RES * factor)).save(dst / "masks" / image.name)
    return dst


def test_packed_masks_match_the_arrays():
    rng = np.random.default_rng(0)
    arrays = [rng.random((7, 9)) > 0.3, None, rng.random((5, 13)) > 0.6]
    masks = Masks(arrays)
    for i, a in enumerate(arrays):
        assert (masks[i] is None) if a is None else np.array_equal(masks[i], a)
    view = rng.integers(0, 3, 500)
    row, col = rng.integers(0, 5, 500), rng.integers(0, 9, 500)
    expect = [True if arrays[v] is None else bool(arrays[v][r, c]) for v, r, c in zip(view, row, col)]
    assert masks.gather(view, row, col).tolist() == expect
    assert masks.kept.tolist() == [int(arrays[0].sum()), -1, int(arrays[2].sum())]


def test_masks_folder_beside_images(llff, tmp_path):
    scene = load_scene(_with_masks(llff, tmp_path / "s"))
    assert scene.masks is not None and len(scene.masks) == len(scene)
    assert not scene.mask(0)[:, : RES // 2].any() and scene.mask(0)[:, RES // 2 :].all()


def test_full_resolution_masks_are_min_pooled(llff, tmp_path):
    root = _with_masks(llff, tmp_path / "s", factor=1)
    scene = load_scene(root, downscale=2)
    assert scene.mask(0).shape == (RES // 2, RES // 2)
    assert not scene.mask(0)[:, : RES // 4].any() and scene.mask(0)[:, RES // 4 :].all()


def test_numbered_masks_match_by_number(llff, tmp_path):
    """DTU-style names: images 000000.png, ... with masks 000.png, ...: matched by their number
    (each mask keeps a different number of columns, so a mix-up shows)."""
    import shutil

    root = tmp_path / "s"
    shutil.copytree(llff, root)
    (root / "masks").mkdir()
    for k, image in enumerate(sorted((root / "images").iterdir())):
        image.rename(root / "images" / f"{k:06d}.png")
        mask = np.zeros((RES, RES), np.uint8)
        mask[:, : k + 1] = 255
        Image.fromarray(mask).save(root / "masks" / f"{k:03d}.png")
    scene = load_scene(root)
    assert [int(scene.mask(k).sum()) for k in range(len(scene))] == [RES * (k + 1) for k in range(len(scene))]
    n = len(scene)  # `ngp data info` reports them
    assert describe(scene)["masks"] == {"views": n, "kept": pytest.approx(sum(range(1, n + 1)) / (n * RES))}


def test_a_missing_mask_names_the_file(llff, tmp_path):
    root = _with_masks(llff, tmp_path / "s")
    victim = sorted((root / "masks").iterdir())[2]
    victim.unlink()
    with pytest.raises(DatasetError, match=rf"{victim.name}: missing mask for image"):
        load_scene(root)


def test_a_mask_of_the_wrong_size_names_the_file(llff, tmp_path):
    root = _with_masks(llff, tmp_path / "s")
    victim = sorted((root / "masks").iterdir())[1]
    Image.fromarray(_left_half_mask(RES + 3, RES)).save(victim)
    with pytest.raises(DatasetError, match=rf"{victim}: mask of .* is {RES + 3}x{RES}, its image is {RES}x{RES}"):
        load_scene(root)


def test_transforms_mask_path(tmp_path):
    root = generate(tmp_path / "b", res=RES, views=5)
    source = root / "transforms_train.json"
    meta = json.loads(source.read_text())
    Image.fromarray(_left_half_mask(RES, RES)).save(root / "m0.png")
    meta["frames"][0]["mask_path"] = "m0.png"
    source.write_text(json.dumps(meta))
    scene = load_scene(root)
    first = scene.names.index("train/r_0")
    assert not scene.mask(first)[:, 0].any()
    assert all(scene.mask(i) is None for i in range(len(scene)) if i != first)  # frames without one keep all
    meta["frames"][0]["mask_path"] = "gone.png"
    source.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"transforms_train.json: frame 0: mask_path 'gone.png': no such file"):
        load_scene(root)


@pytest.mark.parametrize("cached", [False, True])
def test_batches_hold_only_unmasked_pixels(llff, tmp_path, cached):
    root = _with_masks(llff, tmp_path / "s")
    with image_storage(cache_dir=tmp_path / "cache" if cached else None, in_memory=not cached):
        scene = load_scene(root)
    assert type(scene.images).__name__ == ("CachedImages" if cached else "list")
    sampler = PixelSampler(scene, "train")
    batch = sampler.sample(4096, torch.Generator().manual_seed(0))
    assert len(batch) == 4096
    assert (batch.px >= RES // 2).all()  # no pixel of the masked left half
    # and the whole kept half is drawn from (uniformly: every kept column appears)
    assert set(torch.floor(batch.px).long().tolist()) == set(range(RES // 2, RES))


def test_cached_and_in_memory_masked_batches_agree(llff, tmp_path):
    root = _with_masks(llff, tmp_path / "s")
    with image_storage(in_memory=True):
        a = PixelSampler(load_scene(root), "train").sample(512, torch.Generator().manual_seed(4))
    with image_storage(cache_dir=tmp_path / "cache"):
        b = PixelSampler(load_scene(root), "train").sample(512, torch.Generator().manual_seed(4))
    assert torch.equal(a.rgba, b.rgba) and torch.equal(a.px, b.px) and torch.equal(a.view, b.view)


def test_masks_that_keep_nothing_are_refused(llff, tmp_path):
    root = _with_masks(llff, tmp_path / "s")
    for mask in (root / "masks").iterdir():
        Image.fromarray(np.zeros((RES, RES), np.uint8)).save(mask)
    with pytest.raises(DatasetError, match="leave no pixel to train on"):
        PixelSampler(load_scene(root), "train")


def test_masked_psnr_counts_only_kept_pixels():
    gt = np.full((4, 4, 3), 0.5, np.float32)
    pred = gt.copy()
    pred[:, :2] = 0.0  # wrong only where masked
    weight = np.ones((4, 4), np.float32)
    weight[:, :2] = 0
    assert masked_psnr(pred, gt, weight) == float("inf")
    pred[0, 3] = 0.0  # one kept pixel wrong by 0.5: MSE 0.25 over 8 pixels
    assert masked_psnr(pred, gt, weight) == pytest.approx(-10 * np.log10(0.25 / 8))


class GarbageWhereMasked:
    """Renders the ground truth, except for garbage in the masked left half."""

    def render_view(self, scene, index):
        rgb = scene.image_float(index).copy()
        rgb[:, : rgb.shape[1] // 2] = 1.0 - rgb[:, : rgb.shape[1] // 2]
        h, w = rgb.shape[:2]
        return {"rgb": rgb, "depth": np.ones((h, w), np.float32), "opacity": np.ones((h, w), np.float32)}


def test_evaluation_ignores_masked_pixels(llff, tmp_path):
    root = _with_masks(llff, tmp_path / "s")
    scene = load_scene(root)
    result = evaluate_views(GarbageWhereMasked(), scene, held_out(scene, "test"), tmp_path / "eval", with_lpips=False)
    assert result["mean"]["psnr"] == float("inf") and result["mean"]["ssim"] == pytest.approx(1.0)
    assert "Masked pixels" in result["protocol"]
    unmasked = evaluate_views(GarbageWhereMasked(), load_scene(llff), held_out(load_scene(llff), "test"),
                              tmp_path / "eval2", with_lpips=False)
    assert unmasked["mean"]["psnr"] < 20.0  # the same renders, scored without the masks
