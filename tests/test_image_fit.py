"""Image fitting: image IO (PNG, 16-bit, EXR half/float), bilinear targets, a short fit, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import OpenEXR
import pytest
import torch
from PIL import Image

from ngpkit.cli import main
from ngpkit.errors import DatasetError
from ngpkit.imageio_utils import StoredImage, read_image, srgb_encode, to_display, write_exr
from ngpkit.metrics import mse_to_psnr
from ngpkit.runio import load_checkpoint
from ngpkit.tasks import build_config, get_method
from ngpkit.tasks.image import ImageTask, bilinear_sample, pack_rgb, pixel_centres
from ngpkit.train import Trainer


def synthetic_rgb(n: int = 64) -> np.ndarray:
    """A smooth colour image with some structure: gradients and a sinusoid."""
    y, x = np.mgrid[0:n, 0:n] / (n - 1)
    r = x
    g = 0.5 + 0.5 * np.sin(6 * np.pi * x * y)
    b = 0.5 + 0.4 * np.cos(4 * np.pi * y)
    return (np.stack([r, g, b], axis=-1) * 255 + 0.5).astype(np.uint8)


def write_exr_file(path, channels: dict[str, np.ndarray]) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, dict(channels)) as f:  # the binding replaces the dict's values
        f.write(str(path))


# --- bilinear targets ---------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.uint8, np.float16])
def test_bilinear_hand_cases(dtype):
    # 2 rows x 3 columns, one channel repeated: value = 10 * row + col.
    values = np.array([[0, 1, 2], [10, 11, 12]], dtype=np.float64)
    pixels = torch.from_numpy(np.repeat(values[..., None], 3, axis=2).astype(dtype))
    w, h = 3, 2
    uv = torch.tensor([
        [0.5 / w, 0.5 / h],  # centre of pixel (0, 0)
        [2.5 / w, 1.5 / h],  # centre of pixel (2, 1)
        [1.0 / w, 0.5 / h],  # halfway between columns 0 and 1 on row 0
        [1.5 / w, 1.0 / h],  # halfway between the rows at column 1
        [1.25 / w, 0.75 / h],  # x = 0.75 between cols 0-1, y = 0.25 between rows
        [0.0, 0.0],  # corner: clamps to pixel (0, 0)
        [1.0, 1.0],  # opposite corner: pixel (2, 1)
        [1.0, 0.5 / h],  # right edge of row 0: pixel (2, 0)
    ])
    expected = torch.tensor([0.0, 12.0, 0.5, 6.0, 0.75 + 10 * 0.25, 0.0, 12.0, 2.0])
    out = bilinear_sample(pixels, uv)
    assert out.dtype == torch.float32
    assert torch.allclose(out, expected[:, None].expand(-1, 3), atol=1e-6)
    # The packed 4-channel layout gives the same values.
    img = StoredImage(np.repeat(values[..., None], 3, axis=2).astype(dtype), None, linear=False)
    assert torch.equal(bilinear_sample(pack_rgb(img), uv)[:, :3], out)
    # Scale maps stored values to floats (uint8 -> [0, 1]).
    assert torch.allclose(bilinear_sample(pixels, uv, 1 / 255), out / 255)


def test_bilinear_matches_a_dense_reference():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(7, 5, 3), dtype=np.uint8)
    uv = torch.rand(500, 2, generator=torch.Generator().manual_seed(1))
    out = bilinear_sample(torch.from_numpy(img), uv).numpy()
    h, w = img.shape[:2]
    for k in range(0, 500, 37):
        x = float(uv[k, 0]) * w - 0.5
        y = float(uv[k, 1]) * h - 0.5
        x0, y0 = math.floor(x), math.floor(y)
        fx, fy = x - x0, y - y0
        acc = np.zeros(3)
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                yy, xx = min(max(y0 + dy, 0), h - 1), min(max(x0 + dx, 0), w - 1)
                acc += wy * wx * img[yy, xx].astype(np.float64)
        assert np.allclose(out[k], acc, atol=1e-3)


# --- image IO -----------------------------------------------------------------------------------


def test_read_exr_half_keeps_half(tmp_path):
    rng = np.random.default_rng(0)
    h, w = 6, 9
    chans = {name: rng.random((h, w)).astype(np.float16) * (k + 1) for k, name in enumerate("RGBA")}
    path = tmp_path / "half.exr"
    write_exr_file(path, chans)
    img = read_image(path)
    assert img.pixels.dtype == np.float16 and img.pixels.shape == (h, w, 4)
    assert img.linear and img.has_alpha
    for k, name in enumerate("RGBA"):
        assert np.array_equal(img.pixels[..., k], chans[name])
    assert np.array_equal(img.rgb(), img.pixels[..., :3])


def test_read_exr_float_is_stored_as_half(tmp_path):
    chans = {name: np.full((4, 5), v, dtype=np.float32) for name, v in zip("RGB", (0.25, 0.5, 2.0))}
    path = tmp_path / "float.exr"
    write_exr_file(path, chans)
    img = read_image(path)
    assert img.pixels.dtype == np.float16 and img.pixels.shape == (4, 5, 3)
    assert np.allclose(img.pixels[0, 0].astype(np.float32), [0.25, 0.5, 2.0])


def test_write_exr_round_trip(tmp_path):
    rgb = np.random.default_rng(2).random((5, 4, 3)).astype(np.float32)
    path = write_exr(tmp_path / "out.exr", rgb)
    assert np.allclose(read_image(path).pixels.astype(np.float32), rgb, atol=1e-3)
    assert not list(tmp_path.glob(".*tmp*"))


def test_read_png_variants(tmp_path):
    rgb = synthetic_rgb(16)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    img = read_image(tmp_path / "rgb.png")
    assert img.pixels.dtype == np.uint8 and np.array_equal(img.pixels, rgb) and not img.linear
    Image.fromarray(rgb[..., 0]).save(tmp_path / "grey.png")
    grey = read_image(tmp_path / "grey.png")
    assert grey.channels == 1 and np.array_equal(grey.rgb()[..., 2], rgb[..., 0])
    deep = (np.arange(16 * 16, dtype=np.uint16).reshape(16, 16) * 200)
    Image.fromarray(deep).save(tmp_path / "deep.png")
    img16 = read_image(tmp_path / "deep.png")
    assert img16.pixels.dtype == np.float16
    assert np.allclose(img16.pixels[..., 0].astype(np.float32), deep / 65535.0, atol=1e-3)


def test_unreadable_images_name_the_file(tmp_path):
    bad_png = tmp_path / "broken.png"
    bad_png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    with pytest.raises(DatasetError, match="broken.png"):
        read_image(bad_png)
    bad_exr = tmp_path / "broken.exr"
    bad_exr.write_bytes(b"not an exr file at all")
    with pytest.raises(DatasetError, match="broken.exr"):
        read_image(bad_exr)
    with pytest.raises(DatasetError, match="missing.png"):
        read_image(tmp_path / "missing.png")
    other = tmp_path / "image.xyz"
    other.write_bytes(b"1234")
    with pytest.raises(DatasetError, match="image.xyz"):
        read_image(other)
    depth_only = tmp_path / "depth.exr"
    write_exr_file(depth_only, {"Z": np.ones((3, 3), dtype=np.float32)})
    with pytest.raises(DatasetError, match="depth.exr"):
        read_image(depth_only)


def test_display_mapping():
    assert np.allclose(srgb_encode(np.array([0.0, 1.0, 0.002])), [0.0, 1.0, 0.002 * 12.92])
    assert np.isclose(srgb_encode(np.array([0.5]))[0], 1.055 * 0.5 ** (1 / 2.4) - 0.055)
    out = to_display(np.array([[[-1.0, 0.5, 2.0]]]), linear=False)
    assert out.tolist() == [[[0, 128, 255]]]


# --- fitting ------------------------------------------------------------------------------------

TINY = dict(n_levels=4, log2_T=12, n_min=4, hidden=32, batch=4096, precision="fp32")


def tiny_config(**loop):
    config = build_config(get_method("image"), overrides=TINY)
    for key, value in loop.items():
        setattr(config.loop, key, value)
    return config


def test_fit_reduces_loss_and_raises_psnr(tmp_path):
    rgb = synthetic_rgb(64)
    img = StoredImage(rgb, tmp_path / "synthetic.png", linear=False)
    config = tiny_config(steps=150, val_every=0, checkpoint_every=0, progress=False, tensorboard=False)
    task = ImageTask(config, img)
    psnr_start = task.psnr()
    gen = torch.Generator().manual_seed(0)
    loss_start = float(task.train_step(0, gen).loss.detach())
    summary = Trainer(task, config.loop, config.optim, tmp_path / "run").fit()
    loss_end = float(task.train_step(0, gen).loss.detach())
    assert loss_end < 0.2 * loss_start
    assert summary["psnr"] > psnr_start + 10
    assert summary["psnr"] > 25
    # The reported PSNR is the PSNR of the rendering at the pixel centres against the image.
    pred = task.predict(pixel_centres(64, 64)).clamp(0, 1).numpy().reshape(64, 64, 3)
    mse = float(np.mean((pred - rgb / 255.0) ** 2))
    assert summary["psnr"] == pytest.approx(mse_to_psnr(mse), abs=1e-3)


def test_psnr_metrics_of_a_linear_image():
    rng = np.random.default_rng(3)
    linear = (rng.random((20, 24, 3)) ** 2 * 1.2).astype(np.float16)  # some values above 1
    task = ImageTask(tiny_config(), StoredImage(linear, None, linear=True))
    metrics = task.psnr_metrics()
    pred = task.predict(pixel_centres(24, 20)).clamp(0, 1).numpy().reshape(20, 24, 3)
    target = np.clip(linear.astype(np.float32), 0, 1)
    assert metrics["psnr"] == pytest.approx(mse_to_psnr(float(np.mean((pred - target) ** 2))), abs=1e-3)
    display = float(np.mean((srgb_encode(pred) - srgb_encode(target)) ** 2))
    assert metrics["psnr_display"] == pytest.approx(mse_to_psnr(display), abs=1e-3)


def test_cli_fit_and_render(tmp_path, capsys):
    src = tmp_path / "tiny.png"
    Image.fromarray(synthetic_rgb(32)).save(src)
    run = tmp_path / "run"
    argv = ["image", "fit", str(src), "--out", str(run), "--steps", "40", "--model.n-levels", "4", "--log2-T", "12",
            "--model.n-min", "4", "--sampler.batch", "2048", "--no-progress", "--val-every", "20",
            "--model.precision", "fp32"]
    assert main(argv) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    rgb = synthetic_rgb(32) / 255.0
    constant = mse_to_psnr(float(np.mean((rgb - rgb.mean((0, 1))) ** 2)))  # the best single colour
    assert metrics["final"]["psnr"] > constant + 1.0 and metrics["final"]["samples_per_s"] > 0
    assert len(metrics["history"]) >= 2 and metrics["history"][-1]["psnr"] == pytest.approx(metrics["final"]["psnr"])
    config = json.loads((run / "config.json").read_text())
    assert config["method"] == "image" and config["config"]["model"]["log2_T"] == 12
    assert config["config"]["loop"]["steps"] == 40 and config["config"]["data"]["path"] == str(src.resolve())
    assert Image.open(run / "reconstruction.png").size == (32, 32)
    crop = Image.open(run / "crop_comparison.png")
    assert crop.size[0] > 2 * crop.size[1]
    out = tmp_path / "big.png"
    assert main(["image", "render", str(run), "--scale", "2.5", "--out", str(out)]) == 0
    assert Image.open(out).size == (80, 80)
    exr = tmp_path / "small.exr"
    assert main(["image", "render", str(run), "--scale", "0.5", "--out", str(exr)]) == 0
    assert read_image(exr).pixels.shape == (16, 16, 3)


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "corrupt.jpg"
    bad.write_bytes(b"\xff\xd8\xff" + b"\x00" * 16)
    assert main(["image", "fit", str(bad), "--out", str(tmp_path / "r"), "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "corrupt.jpg" in err and err.count("\n") == 1
    assert main(["image", "render", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.png")]) == 2


def test_image_fit_resumes_exactly(tmp_path):
    src = tmp_path / "tiny.png"
    Image.fromarray(synthetic_rgb(32)).save(src)
    common = ["--model.n-levels", "4", "--log2-T", "12", "--model.n-min", "4", "--sampler.batch", "1024",
              "--no-progress", "--val-every", "0", "--model.precision", "fp32", "--optim.decay-final", "1.0"]
    assert main(["image", "fit", str(src), "--out", str(tmp_path / "a"), "--steps", "30", *common]) == 0
    assert main(["image", "fit", str(src), "--out", str(tmp_path / "b"), "--steps", "15", *common]) == 0
    assert main(["image", "fit", "--resume", str(tmp_path / "b"), "--steps", "30", "--no-progress"]) == 0
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    assert a["step"] == b["step"] == 30
    for key, value in a["task"]["field"].items():
        assert torch.equal(value, b["task"]["field"][key]), key
