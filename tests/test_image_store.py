"""The on-disk image cache: same pixels, same batches and the same training as images in memory;
decoded once and reused; nothing of it stays mapped into memory while training; clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_run import TINY_NERF, build_task

from ngpkit.cli import main as ngp
from ngpkit.data import images as images_module
from ngpkit.data import load_scene
from ngpkit.data.image_store import PIXELS, CachedImages, image_storage
from ngpkit.data.pixels import PixelSampler
from ngpkit.data.synthetic import generate
from ngpkit.errors import DatasetError
from ngpkit.runio import load_checkpoint


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("store") / "scene", res=24, views=10)


def cached(scene_dir: Path, cache: Path, downscale: int = 1):
    with image_storage(cache_dir=cache):
        return load_scene(scene_dir, downscale=downscale)


def mapped(path: Path) -> bool:
    """Whether any part of `path` is mapped into this process."""
    return str(path) in Path("/proc/self/maps").read_text()


def test_cache_holds_the_same_pixels(scene_dir: Path, tmp_path: Path) -> None:
    with image_storage(in_memory=True):
        memory = load_scene(scene_dir, downscale=2)
    scene = cached(scene_dir, tmp_path / "cache", downscale=2)
    assert isinstance(scene.images, CachedImages) and isinstance(memory.images, list)
    assert len(scene.images) == len(memory.images) == len(scene)
    for a, b in zip(scene.images, memory.images):
        assert a.dtype == np.uint8 and a.shape == b.shape == (12, 12, 4)
        np.testing.assert_array_equal(a, b)
    assert scene.images.nbytes == memory.memory_bytes()
    assert scene.background == memory.background and scene.kind == memory.kind and scene.has_alpha
    np.testing.assert_array_equal(scene.image_float(3), memory.image_float(3))
    assert [np.asarray(a).sum() for a in scene.images[2:4]] == [b.sum() for b in memory.images[2:4]]


def test_decoded_once_then_reused_and_keyed_by_the_files(scene_dir: Path, tmp_path: Path, monkeypatch) -> None:
    calls = []
    decode = images_module._load_one
    monkeypatch.setattr(images_module, "_load_one", lambda p, f: calls.append(p) or decode(p, f))
    cache = tmp_path / "cache"
    first = cached(scene_dir, cache)
    n = len(calls)
    assert n == len(first)
    again = cached(scene_dir, cache)
    assert len(calls) == n and again.images.folder == first.images.folder  # no decoding the second time
    cached(scene_dir, cache, downscale=2)  # another factor: another cache
    assert len(calls) == 2 * n and len(list(cache.iterdir())) == 2
    assert not any(p.name.startswith(".") for p in cache.iterdir())  # no half-written folders left


def test_changed_file_gets_a_new_cache(tmp_path: Path) -> None:
    data = generate(tmp_path / "scene", res=8, views=4)
    cache = tmp_path / "cache"
    before = cached(data, cache).images.folder
    png = sorted((data / "train").glob("*.png"))[0]
    img = np.zeros((8, 8, 4), np.uint8)
    img[..., 0], img[..., 3] = 200, 255
    from PIL import Image

    Image.fromarray(img).save(png)
    after = cached(data, cache)
    assert after.images.folder != before
    index = [i for i, name in enumerate(after.names) if name.endswith(png.stem)][0]
    assert after.images[index][..., 0].min() == 200


def test_batches_are_those_of_the_images_in_memory(scene_dir: Path, tmp_path: Path) -> None:
    with image_storage(in_memory=True):
        memory = load_scene(scene_dir)
    scene = cached(scene_dir, tmp_path / "cache")
    a, b = PixelSampler(memory), PixelSampler(scene)
    assert b.images is None and b.store is scene.images
    for seed in range(3):
        x = a.sample(777, torch.Generator().manual_seed(seed))
        y = b.sample(777, torch.Generator().manual_seed(seed))
        for name in ("origins", "directions", "rgba", "view", "px", "py", "near", "far"):
            torch.testing.assert_close(getattr(x, name), getattr(y, name), rtol=0, atol=0)
    torch.testing.assert_close(a.view_rays(2).rgba, b.view_rays(2).rgba, rtol=0, atol=0)


def test_training_reads_the_cache_without_mapping_it(scene_dir: Path, tmp_path: Path) -> None:
    scene = cached(scene_dir, tmp_path / "cache")
    sampler = PixelSampler(scene)
    pixels = scene.images.folder / PIXELS
    for seed in range(5):
        sampler.sample(4096, torch.Generator().manual_seed(seed))
    assert not mapped(pixels)
    view = scene.images[0]
    assert view.sum() > 0 and mapped(pixels)  # a whole image is a mapped view while it is used ...
    del view
    assert not mapped(pixels)  # ... and unmapped when dropped


def test_options_choose_and_training_matches(scene_dir: Path, tmp_path: Path) -> None:
    """`ngp train --cache-dir` trains on the cache to exactly the weights of `--in-memory`."""
    common = [str(scene_dir), "--method", "nerf", "--steps", "6", "--no-progress", "--set=tensorboard=false",
              "--set=val_every=0"]
    common += [f"--set={k}={json.dumps(v)}" for k, v in TINY_NERF.items()]
    cache = tmp_path / "cache"
    assert ngp(["train", *common, "--out", str(tmp_path / "cached"), "--cache-dir", str(cache)]) == 0
    assert ngp(["train", *common, "--out", str(tmp_path / "memory"), "--in-memory"]) == 0
    assert len(list(cache.iterdir())) == 1
    a = load_checkpoint(tmp_path / "cached")["task"]["coarse"]
    b = load_checkpoint(tmp_path / "memory")["task"]["coarse"]
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    config = json.loads((tmp_path / "cached" / "config.json").read_text())
    assert config["config"]["data"]["cache_dir"] == str(cache)
    task, _ = build_task("nerf", scene_dir, cache_dir=str(cache), **{k.split(".")[-1]: v for k, v in TINY_NERF.items()})
    assert isinstance(task.scene.images, CachedImages)


def test_errors(scene_dir: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    with pytest.raises(DatasetError, match="--cache-dir and --in-memory"):
        with image_storage(cache_dir=tmp_path, in_memory=True):
            pass
    assert ngp(["train", str(scene_dir), "--cache-dir", str(tmp_path / "c"), "--in-memory"]) != 0
    assert "--cache-dir and --in-memory" in capsys.readouterr().err
    scene = cached(scene_dir, tmp_path / "cache")
    with pytest.raises(TypeError, match="read-only"):
        scene.images[0] = np.zeros((24, 24, 4), np.uint8)
    folder = scene.images.folder
    (folder / PIXELS).write_bytes(b"short")
    with pytest.raises(DatasetError, match="incomplete"):
        cached(scene_dir, tmp_path / "cache")

    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10, 10, 100))
    with pytest.raises(DatasetError, match="not enough disk.*GiB"):
        cached(scene_dir, tmp_path / "other")


def test_auto_caches_only_large_captures(scene_dir: Path, tmp_path: Path, monkeypatch) -> None:
    from ngpkit.data import image_store

    monkeypatch.setenv("NGP_CACHE_DIR", str(tmp_path / "default"))
    assert isinstance(load_scene(scene_dir).images, list)  # 10 tiny views: in memory
    monkeypatch.setattr(image_store, "AUTO_CACHE_BYTES", 1000)
    scene = load_scene(scene_dir)
    assert isinstance(scene.images, CachedImages) and scene.images.folder.parent == tmp_path / "default"
    with image_storage(in_memory=True):
        assert isinstance(load_scene(scene_dir).images, list)
