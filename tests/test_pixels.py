"""PixelSampler on a tiny hand-made scene with views of different sizes, with and without alpha."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ngpkit.cameras import Cameras, generate_rays
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.scene import Scene
from ngpkit.errors import DatasetError

SIZES = [(6, 4), (5, 3), (2, 2), (3, 3)]  # (width, height) per view


def coded_image(view: int, width: int, height: int, alpha: bool) -> np.ndarray:
    """Pixel (row, col) of view v holds (40 v + 1, row, col[, 200 - col])."""
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    chans = [np.full_like(rows, 40 * view + 1), rows, cols] + ([200 - cols] if alpha else [])
    return np.stack(chans, -1).astype(np.uint8)


def tiny_scene(alpha_views=(0,), sizes=SIZES) -> Scene:
    n = len(sizes)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, 3] = np.arange(n)[:, None] * np.array([1.0, 0.0, 0.0])
    widths = np.array([w for w, _ in sizes])
    heights = np.array([h for _, h in sizes])
    cameras = Cameras.create(c2w, 3.0 + np.arange(n), 3.0, widths / 2, heights / 2, widths, heights)
    images = [coded_image(v, w, h, v in alpha_views) for v, (w, h) in enumerate(sizes)]
    return Scene(
        format="test",
        root=Path("tiny"),
        names=[f"v{v}" for v in range(n)],
        images=images,
        cameras=cameras,
        splits={"train": np.array([0, 1, 2]), "test": np.array([3])},
        aabb=np.array([[-1.0, -1, -1], [1, 1, 1]]),
        near=np.linspace(0.5, 0.8, n),
        far=np.linspace(5.0, 6.0, n),
    )


def expected_rgba(scene: Scene, view: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    out = []
    for v, x, y in zip(view.tolist(), px.tolist(), py.tolist()):
        pix = scene.images[v][int(y - 0.5), int(x - 0.5)].astype(np.float32) / 255.0
        out.append(np.concatenate([pix, [1.0]]) if pix.shape[0] == 3 else pix)
    return torch.from_numpy(np.stack(out)).float()


def test_sample_returns_the_right_pixels_and_rays() -> None:
    scene = tiny_scene()
    sampler = PixelSampler(scene, "train")
    assert sampler.images.dtype == torch.uint8 and tuple(sampler.images.shape) == (3, 4, 6, 4)
    batch = sampler.sample(500, torch.Generator().manual_seed(0))
    assert len(batch) == 500 and batch.rgba.dtype == torch.float32 and batch.rgba.shape == (500, 4)
    assert set(batch.view.unique().tolist()) == {0, 1, 2}  # only training views
    torch.testing.assert_close(batch.rgba, expected_rgba(scene, batch.view, batch.px, batch.py))
    # pixel centres inside each view's own size (never the padding)
    w = torch.tensor([s[0] for s in SIZES])[batch.view]
    h = torch.tensor([s[1] for s in SIZES])[batch.view]
    assert bool(((batch.px - 0.5) % 1 == 0).all() and (batch.px < w).all() and (batch.py < h).all())
    o, d = generate_rays(scene.cameras, batch.view, batch.px, batch.py)
    torch.testing.assert_close(batch.origins, o)
    torch.testing.assert_close(batch.directions, d)
    torch.testing.assert_close(batch.near, torch.from_numpy(scene.near).float()[batch.view])
    torch.testing.assert_close(batch.far, torch.from_numpy(scene.far).float()[batch.view])
    # the alpha-less views get alpha 1, the RGBA view its own alpha
    assert bool((batch.rgba[batch.view != 0, 3] == 1).all())
    assert bool((batch.rgba[batch.view == 0, 3] < 1).all())


def test_jittered_rays_pass_through_random_points_of_their_pixels() -> None:
    scene = tiny_scene()
    sampler = PixelSampler(scene, "train")
    centred = sampler.sample(2000, torch.Generator().manual_seed(4))
    jittered = sampler.sample(2000, torch.Generator().manual_seed(4), jitter=True)
    assert torch.equal(jittered.view, centred.view)  # the same pixels, and so the same colours
    torch.testing.assert_close(jittered.rgba, centred.rgba)
    offset = torch.stack([jittered.px - (centred.px - 0.5), jittered.py - (centred.py - 0.5)], 1)
    assert bool(((offset >= 0) & (offset < 1)).all())
    assert abs(float(offset.mean()) - 0.5) < 0.02 and float(offset.std()) > 0.25  # uniform over the pixel
    o, d = generate_rays(scene.cameras, jittered.view, jittered.px, jittered.py)
    torch.testing.assert_close(jittered.directions, d)


def test_sampling_is_uniform_over_pixels() -> None:
    """Every pixel is equally likely: per-view frequencies follow pixel counts, and each pixel's
    count stays within a few standard deviations of the mean."""
    sampler = PixelSampler(tiny_scene(), "train")
    n = 200_000
    batch = sampler.sample(n, torch.Generator().manual_seed(1))
    total = sum(w * h for w, h in SIZES[:3])
    key = batch.view * 1000 + (batch.py - 0.5).long() * 10 + (batch.px - 0.5).long()
    counts = torch.bincount(key)
    counts = counts[counts > 0].double()
    assert counts.numel() == total  # every pixel, and only real pixels
    mean = n / total
    assert float((counts - mean).abs().max()) < 5 * mean**0.5
    per_view = torch.bincount(batch.view, minlength=3)[:3].double() / n
    expect = torch.tensor([w * h / total for w, h in SIZES[:3]], dtype=torch.float64)
    torch.testing.assert_close(per_view, expect, atol=0.01, rtol=0)


def test_sampling_is_deterministic_per_generator() -> None:
    sampler = PixelSampler(tiny_scene(), "train")
    a = sampler.sample(64, torch.Generator().manual_seed(7))
    b = sampler.sample(64, torch.Generator().manual_seed(7))
    c = sampler.sample(64, torch.Generator().manual_seed(8))
    assert torch.equal(a.view, b.view) and torch.equal(a.px, b.px) and torch.equal(a.py, b.py)
    assert not (torch.equal(a.px, c.px) and torch.equal(a.py, c.py) and torch.equal(a.view, c.view))


def test_view_rays_cover_the_whole_image() -> None:
    scene = tiny_scene(alpha_views=(3,))
    sampler = PixelSampler(scene, "test")
    assert len(sampler) == 1 and sampler.has_alpha
    full = sampler.view_rays(0)
    assert full.shape == (3, 3)
    np.testing.assert_array_equal((full.rgba.numpy() * 255).round().astype(np.uint8), scene.images[3])
    assert bool((full.view == 3).all())
    torch.testing.assert_close(full.px[0], torch.tensor([0.5, 1.5, 2.5]))
    torch.testing.assert_close(full.py[:, 0], torch.tensor([0.5, 1.5, 2.5]))
    pieces = list(full.chunks(4))
    assert [len(p) for p in pieces] == [4, 4, 1]
    torch.testing.assert_close(torch.cat([p.directions for p in pieces]), full.flatten().directions)
    with pytest.raises(IndexError):
        sampler.view_rays(1)


def test_rgb_only_scene_has_opaque_alpha() -> None:
    scene = tiny_scene(alpha_views=())
    sampler = PixelSampler(scene, "train")
    assert not sampler.has_alpha and sampler.images.shape[-1] == 3
    batch = sampler.sample(100, torch.Generator().manual_seed(2))
    assert bool((batch.rgba[:, 3] == 1).all())
    torch.testing.assert_close(batch.rgba, expected_rgba(scene, batch.view, batch.px, batch.py))


def test_bad_input_names_the_view() -> None:
    scene = tiny_scene()
    scene.images[1] = scene.images[1][:, :-1]
    with pytest.raises(DatasetError, match="'v1'.*4x3.*5x3"):
        PixelSampler(scene, "train")
    with pytest.raises(DatasetError, match="no 'val' split"):
        PixelSampler(tiny_scene(), "val")
