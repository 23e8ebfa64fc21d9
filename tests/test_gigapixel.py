"""Images larger than memory (on small files): the tiled cache holds the source's pixels, streamed
training draws the same targets as the in-memory lookup and stays uniform over the image, nothing
is memory-mapped, `ngp image render` writes tiled TIFFs and crops, and oversized inputs and outputs
are refused up front with the estimate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
from PIL import Image

from ngpkit.cli import main as ngp
from ngpkit.data import tiled_image
from ngpkit.data.tiled_image import TILES, TiledImage, open_tiled
from ngpkit.errors import DatasetError
from ngpkit.imageio_utils import StoredImage
from ngpkit.tasks.image import ImageConfig, ImageTask, bilinear_sample, pack_rgb, render_image

W, H = 150, 100


def textured(h: int = H, w: int = W) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    rgb = np.stack([np.sin(x / 7.0) * np.cos(y / 5.0), np.sin((x + y) / 11.0), np.cos(x / 3.0 - y / 13.0)], -1)
    return ((rgb * 0.5 + 0.5) * 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("giga") / "image.npy"
    np.save(path, textured())
    return path


def test_tiles_hold_the_source_pixels(source: Path, tmp_path: Path) -> None:
    img = open_tiled(source, tile=32, cache_dir=tmp_path)
    pixels = np.load(source)
    assert (img.width, img.height, img.tiles_x, img.tiles_y, img.dtype) == (W, H, 5, 4, np.uint8)
    np.testing.assert_array_equal(img.read_region(0, 0, W, H), pixels)
    np.testing.assert_array_equal(img.read_region(31, 63, 40, 5), pixels[63:68, 31:71])
    tile = img.read_tile(1 * img.tiles_x + 4)  # tile (1, 4), last column of tiles: 22 valid columns, then the edge repeated
    np.testing.assert_array_equal(tile[1:33, 1:23], pixels[32:64, 128:150])
    np.testing.assert_array_equal(tile[1:33, 23:], np.repeat(pixels[32:64, 149:150], 11, axis=1))
    np.testing.assert_array_equal(tile[0, 1:23], pixels[31, 128:150])  # the border row above
    assert img.tile_areas().sum() == W * H
    with pytest.raises(DatasetError, match="outside the 150x100 image"):
        img.read_region(140, 0, 20, 5)
    again = open_tiled(source, tile=32, cache_dir=tmp_path)
    assert again.folder == img.folder and len(list(tmp_path.iterdir())) == 1


@pytest.mark.parametrize("kind", ["contiguous", "tiled-zlib", "uint16", "float32-npy"])
def test_tiff_and_npy_variants(kind: str, tmp_path: Path) -> None:
    pixels = textured()
    expected = pixels
    if kind == "contiguous":
        path = tmp_path / "a.tif"
        tifffile.imwrite(path, pixels)
    elif kind == "tiled-zlib":
        path = tmp_path / "a.tiff"
        tifffile.imwrite(path, pixels, tile=(48, 64), compression="zlib")
    elif kind == "uint16":
        path = tmp_path / "a.tif"
        tifffile.imwrite(path, pixels.astype(np.uint16) * 257)
        expected = (pixels.astype(np.float32) / 255.0).astype(np.float16)
    else:
        path = tmp_path / "a.npy"
        np.save(path, pixels.astype(np.float32) / 255.0)
        expected = (pixels.astype(np.float32) / 255.0).astype(np.float16)
    img = open_tiled(path, tile=40, cache_dir=tmp_path / "cache")
    got = img.read_region(0, 0, W, H)
    assert got.dtype == expected.dtype and img.scale == (1 / 255 if expected.dtype == np.uint8 else 1.0)
    np.testing.assert_array_equal(got, expected)
    assert not any(p.name.startswith(".") for p in (tmp_path / "cache").iterdir())  # scratch files removed


def streamed_task(source: Path, cache: Path, **eval_overrides) -> ImageTask:
    config = ImageConfig()
    config.data.path, config.data.stream, config.data.tile, config.data.cache_dir = str(source), "always", 32, str(cache)
    config.model.log2_T, config.model.n_levels = 12, 4
    for key, value in eval_overrides.items():
        setattr(config.eval, key, value)
    from ngpkit.tasks.image import load_image

    image = load_image(config.data)
    assert isinstance(image, TiledImage)
    torch.manual_seed(0)
    return ImageTask(config, image)


def test_streamed_targets_are_the_in_memory_lookup(source: Path, tmp_path: Path) -> None:
    task = streamed_task(source, tmp_path)
    full = pack_rgb(StoredImage(np.load(source), source, linear=False))
    uv, target = task.tile_batch(5000, torch.Generator().manual_seed(3))
    assert uv.shape == (5000, 2) and target.shape == (5000, 3)
    torch.testing.assert_close(target, bilinear_sample(full, uv, 1 / 255)[:, :3], atol=2e-6, rtol=0)


def test_streamed_coordinates_are_uniform_over_the_image(source: Path, tmp_path: Path) -> None:
    task = streamed_task(source, tmp_path)
    task.config.sampler.tiles_per_step = 32  # many tile draws (each batch clusters in its tiles)
    g = torch.Generator().manual_seed(0)
    uv = torch.cat([task.tile_batch(128, g)[0] for _ in range(1000)])
    assert float(uv.min()) >= 0 and float(uv.max()) < 1
    # Fractions of the draws in the 5 x 4 grid of 30 x 25 px cells (which straddle the 32 px tiles).
    cells = (uv[:, 1] * 4).long() * 5 + (uv[:, 0] * 5).long()
    fractions = torch.bincount(cells, minlength=20).double() / len(uv)
    torch.testing.assert_close(fractions, torch.full((20,), 1 / 20, dtype=torch.float64), atol=0.006, rtol=0)


def test_tiles_are_read_not_mapped(source: Path, tmp_path: Path) -> None:
    task = streamed_task(source, tmp_path)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        task.tile_batch(1000, g)
    task.psnr_metrics()
    assert str(task.image.folder / TILES) not in Path("/proc/self/maps").read_text()


def test_fit_scores_crops_and_renders_tiled_tiff_and_crops(source: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = ["image", "fit", str(source), "--out", str(run), "--steps", "60", "--no-progress",
            "--set=tensorboard=false", "--set=stream=\"always\"", "--set=tile=32", f"--cache-dir={tmp_path / 'c'}",
            "--set=log2_T=12", "--set=n_levels=8", "--set=val_crops=4", "--set=val_crop_size=40", "--lr=0.02"]
    assert ngp(args) == 0
    metrics = json.loads((run / "metrics.json").read_text())["final"]
    assert metrics["psnr"] > 16.0, metrics  # learnt the texture (an untrained field is far below)
    frame = json.loads((run / "frame.json").read_text())
    assert frame["source"]["streamed"] and frame["source"]["width"] == W
    assert (run / "crop_comparison.png").is_file() and (run / "reconstruction.png").is_file()

    assert ngp(["image", "render", str(run), "--out", str(tmp_path / "full.tif"), "--device", "cpu"]) == 0
    full = tifffile.imread(tmp_path / "full.tif")
    with tifffile.TiffFile(tmp_path / "full.tif") as tif:
        assert tif.pages[0].is_tiled
    from ngpkit.commands.image import open_image_run

    task = open_image_run(run)
    np.testing.assert_array_equal(full, render_image(task.field, W, H, False))
    assert ngp(["image", "render", str(run), "--out", str(tmp_path / "crop.png"), "--crop", "10,20,50,30"]) == 0
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "crop.png")), full[20:50, 10:60])
    assert ngp(["image", "render", str(run), "--out", str(tmp_path / "x.png"), "--crop", "140,0,20,5"]) == 2


def test_oversized_inputs_and_outputs_are_refused(source: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    png = tmp_path / "big.png"
    Image.fromarray(textured()).save(png)
    monkeypatch.setattr(tiled_image, "available_memory", lambda: 50_000)
    assert ngp(["image", "fit", str(png), "--steps", "1", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("ngp: error")]
    assert len(errors) == 1 and "Traceback" not in err and not (tmp_path / "r" / "checkpoint.pt").exists()
    assert "needs about" in errors[0] and "GiB" in errors[0] and "TIFF or .npy" in errors[0] and str(png) in errors[0]

    run = tmp_path / "run"
    assert ngp(["image", "fit", str(source), "--out", str(run), "--steps", "2", "--no-progress",
                "--set=tensorboard=false", "--set=log2_T=10", "--set=n_levels=2"]) == 0
    from ngpkit.commands import image as image_command

    monkeypatch.setattr(image_command, "MAX_IN_MEMORY_PIXELS", 1000)
    assert ngp(["image", "render", str(run), "--out", str(tmp_path / "o.png")]) == 2
    assert "write a .tif" in capsys.readouterr().err
    with pytest.raises(DatasetError, match="image file not found"):
        open_tiled(tmp_path / "missing.npy")
