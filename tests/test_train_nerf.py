"""The paper's NeRF method end to end on tiny synthetic scenes: training improves, resume is exact,
every Table 2 switch builds and runs, eval / render outputs, run-dir errors and Ctrl-C."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from polling import until
from tiny_run import build_task, trainer, validator

from ngpkit.cameras import Normalization
from ngpkit.cli import main as ngp
from ngpkit.data import load_scene
from ngpkit.data.splits import limit_train_views
from ngpkit.data.synthetic import CAMERA_ANGLE_X, generate, render_view
from ngpkit.errors import RunError
from ngpkit.fields.nerf import NeRFField
from ngpkit.lpips import lpips_alex, lpips_available
from ngpkit.metrics import psnr, ssim
from ngpkit.runio import load_checkpoint
from ngpkit.runs import open_run, read_run
from ngpkit.tasks import build_config, get_method
from ngpkit.tasks.nerf import ABLATIONS, PRESETS, NerfConfig
from ngpkit.train import Trainer

# A tiny network and sampling budget: a step takes milliseconds on a CPU.
TINY = dict(layers=3, width=48, skip_layer=0, n_coarse=12, n_fine=12, rays=192, val_views=2, pos_freqs=6)
TINY_SET = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]
FAST_LR = dict(lr=5e-3, lr_final=5e-4)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny tensors gain nothing from threads, and a busy shared CPU makes OpenMP barriers slow."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("nerf") / "scene", res=32, views=16)


@pytest.fixture(scope="module")
def trained_run(scene_dir, tmp_path_factory) -> Path:
    """A run trained through the CLI (used by the eval / render tests)."""
    run = tmp_path_factory.mktemp("runs") / "run"
    rc = ngp(["train", str(scene_dir), "--method", "nerf", *TINY_SET, "--set=lr=0.005", "--set=lr_final=0.0005",
              "--steps", "150", "--val-every", "75", "--out", str(run), "--no-progress", "--seed", "1"])
    assert rc == 0
    return run


def _task(scene_dir: Path, **overrides):
    """A tiny NeRF with the same initial weights for every build (lr 5e-3 -> 5e-4 unless given)."""
    return build_task("nerf", scene_dir, **{**TINY, **FAST_LR, **overrides})[0]


def _trainer(task, run_dir: Path, steps: int, **loop) -> Trainer:
    return trainer(task, run_dir, steps, log_every=1, **loop)


def _params(task) -> list[torch.Tensor]:
    return [p.detach().clone() for g in task.param_groups() for p in g["params"]]


# --- training --------------------------------------------------------------------------------


def test_training_lowers_loss_and_beats_constant_colour(scene_dir, tmp_path):
    task = _task(scene_dir)
    before = validator(task)(0, None)["psnr"]
    # the best constant colour for the validation views: a floor that any real fit must beat
    gts = [task.scene.image_float(i) for i in validator(task).views.indices]
    mean = np.mean(np.concatenate([g.reshape(-1, 3) for g in gts]), axis=0)
    constant = float(np.mean([psnr(np.full(g.shape, mean, np.float32), g) for g in gts]))
    summary = _trainer(task, tmp_path / "run", 250).fit()
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if r["kind"] == "train"]
    assert len(losses) == 250
    assert np.mean(losses[-25:]) < 0.4 * np.mean(losses[:10])
    assert summary["psnr"] > before + 5.0
    assert summary["psnr"] > constant + 3.0
    assert (tmp_path / "run" / "checkpoint.pt").is_file() and (tmp_path / "run" / "metrics.json").is_file()


def test_batch_split_into_passes_gives_the_same_update(scene_dir, tmp_path):
    """A batch rendered in passes (gradients accumulated) trains exactly like one pass."""
    fixed = dict(perturb=False, raw_noise_std=0.0, rays=100)
    whole = _task(scene_dir, **fixed, pass_samples=1 << 20)
    passes = _task(scene_dir, **fixed, pass_samples=37 * (2 * TINY["n_coarse"] + TINY["n_fine"]))
    assert whole.rays_per_pass() >= 100 and passes.rays_per_pass() == 37  # 37 + 37 + 26 rays
    for task in (whole, passes):
        _trainer(task, tmp_path / f"run{id(task)}", 3).fit()
    for a, b in zip(_params(whole), _params(passes)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    logs = [[r for line in (tmp_path / f"run{id(t)}" / "metrics.jsonl").read_text().splitlines()
             if (r := json.loads(line))["kind"] == "train"] for t in (whole, passes)]
    assert len(logs[0]) == len(logs[1]) == 3
    for r_whole, r_passes in zip(*logs):
        assert r_passes["loss"] == pytest.approx(r_whole["loss"], rel=1e-4)
        assert r_passes["psnr"] == pytest.approx(r_whole["psnr"], rel=1e-4)


def test_learning_rate_decays_exponentially_to_lr_final(scene_dir, tmp_path):
    task = _task(scene_dir, lr=5e-4, lr_final=5e-5)
    _trainer(task, tmp_path / "run", 20).fit()
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    lrs = [r["lr"] for r in records if r["kind"] == "train"]
    # step k (0-based) uses 5e-4 * 0.1^(k / 20)
    np.testing.assert_allclose(lrs, [5e-4 * 0.1 ** (k / 20) for k in range(20)], rtol=1e-9)


def test_train_command_uses_the_config_lr_and_records_tags(scene_dir, tmp_path):
    run = tmp_path / "run"
    sets = [s for s in TINY_SET if not s.startswith("--set=pos_freqs")]  # --set would win over L5
    assert ngp(["train", str(scene_dir), "--method", "nerf", "--preset", "cpu-small", *sets,
                "--ablation", "no-viewdirs,L5", "--steps", "2", "--out", str(run), "--no-progress"]) == 0
    info = read_run(run)
    assert info.config.optim.lr == PRESETS["cpu-small"]["optim.lr"]
    assert info.config.model.pos_freqs == 5 and not info.config.model.use_viewdirs
    assert info.preset == "cpu-small" and info.ablations == ["no-viewdirs", "L5"]
    first = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert first["lr"] == pytest.approx(PRESETS["cpu-small"]["optim.lr"])


def test_bf16_field_matches_fp32_and_trains_fp32_weights():
    torch.manual_seed(0)
    field = NeRFField(pos_freqs=6, dir_freqs=2, depth=4, width=64, skip=(1,))
    bf16 = NeRFField(pos_freqs=6, dir_freqs=2, depth=4, width=64, skip=(1,), compute_dtype=torch.bfloat16)
    bf16.load_state_dict(field.state_dict())
    x, d = torch.rand(512, 3) * 2 - 1, torch.randn(512, 3)
    s32, c32 = field(x, d)
    s16, c16 = bf16(x, d)
    assert s16.dtype == torch.float32 and c16.dtype == torch.float32
    assert (c16 - c32).abs().max() < 0.02 and (s16 - s32).abs().max() < 0.05 * (1 + s32.abs().max())
    (s16.sum() + c16.sum()).backward()
    grads = [p.grad for p in bf16.parameters()]
    assert all(g is not None and g.dtype == torch.float32 for g in grads)
    assert all(p.dtype == torch.float32 for p in bf16.parameters())


# --- resume ----------------------------------------------------------------------------------


def test_sigint_then_resume_equals_a_straight_run(scene_dir, tmp_path):
    """Ctrl-C at step 6 of 12 (SIGINT raised in-process), resume, finish == 12 steps straight."""
    straight = _task(scene_dir)
    _trainer(straight, tmp_path / "a", 12).fit()

    task = _task(scene_dir)
    original = task.after_step

    def after_step(step, generator):
        original(step, generator)
        if step == 6:
            signal.raise_signal(signal.SIGINT)

    task.after_step = after_step
    assert _trainer(task, tmp_path / "b", 12).fit() == {}
    assert load_checkpoint(tmp_path / "b")["step"] == 6
    assert not (tmp_path / "b" / "metrics.json").exists()  # interrupted runs are not "done"

    resumed = _task(scene_dir)
    again = _trainer(resumed, tmp_path / "b", 12)
    again.resume()
    assert again.step == 6
    again.fit()
    assert again.step == 12
    for a, b in zip(_params(straight), _params(resumed)):
        assert torch.equal(a, b)
    # the previous SIGINT handler is back in place
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_resume_command_continues_exactly(scene_dir, tmp_path):
    """`ngp train --steps 8` then `ngp train --resume RUN --steps 16` == 16 steps straight (with a
    fixed decay horizon, so the schedule does not depend on the first run's budget)."""
    common = ["--method", "nerf", *TINY_SET, "--set=decay_steps=16", "--no-progress", "--val-every", "0"]
    assert ngp(["train", str(scene_dir), *common, "--steps", "16", "--out", str(tmp_path / "a")]) == 0
    assert ngp(["train", str(scene_dir), *common, "--steps", "8", "--out", str(tmp_path / "b")]) == 0
    assert load_checkpoint(tmp_path / "b")["step"] == 8
    assert ngp(["train", "--resume", str(tmp_path / "b"), "--steps", "16", "--no-progress"]) == 0
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    assert a["step"] == b["step"] == 16
    for net in ("coarse", "fine"):
        for key, value in a["task"][net].items():
            assert torch.equal(value, b["task"][net][key]), f"{net}.{key}"
    for x, y in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert torch.equal(x["exp_avg_sq"], y["exp_avg_sq"])


# --- Table 2 switches ------------------------------------------------------------------------


@pytest.mark.parametrize("ablations", [[name] for name in ABLATIONS] + [["no-pe", "no-viewdirs", "no-hierarchical"]])
def test_every_ablation_builds_and_runs(ablations, scene_dir, tmp_path):
    method = get_method("nerf")
    small = {k: v for k, v in TINY.items() if k not in ("pos_freqs", "n_coarse", "n_fine")}
    config = build_config(method, "cpu-small", ablations, {**small, "data.path": str(scene_dir)})
    for name in ablations:
        for key, value in ABLATIONS[name].items():
            section, field = key.split(".")
            assert getattr(getattr(config, section), field) == value
    if "no-hierarchical" in ablations:
        config.sampler.n_coarse = 32  # keep the test fast; the switch itself sets 256 (checked above)
    scene = method.load_data(config)
    task = method.build(config, scene, method.data_record(config, scene), torch.device("cpu"))
    assert task.coarse.pos_encoding.n_freqs == config.model.pos_freqs
    assert task.coarse.use_viewdirs == config.model.use_viewdirs
    assert (task.fine is None) == (config.sampler.n_fine == 0)
    if config.data.train_views:
        full = load_scene(scene_dir)
        assert len(task.pixel_sampler) == min(config.data.train_views, len(full.splits["train"]))
    _trainer(task, tmp_path / "run", 2).fit()
    assert load_checkpoint(tmp_path / "run")["step"] == 2


def test_presets_and_fewer_images(scene_dir):
    assert build_config(get_method("nerf"), "paper") == NerfConfig()
    paper = NerfConfig()
    assert (paper.sampler.rays, paper.sampler.n_coarse, paper.sampler.n_fine) == (4096, 64, 128)
    assert (paper.model.layers, paper.model.width, paper.model.skip_layer) == (8, 256, 4)
    assert (paper.model.pos_freqs, paper.model.dir_freqs, paper.optim.lr, paper.optim.lr_final) == (10, 4, 5e-4, 5e-5)
    assert (paper.optim.betas, paper.optim.eps) == ((0.9, 0.999), 1e-7)
    scene = load_scene(scene_dir)
    fewer = limit_train_views(scene, 4)
    train = scene.splits["train"]
    assert len(fewer.splits["train"]) == 4 and set(fewer.splits["train"]) <= set(train)
    assert fewer.splits["train"][0] == train[0] and fewer.splits["train"][-1] == train[-1]
    assert fewer.splits["val"].tolist() == scene.splits["val"].tolist()


# --- eval / render ---------------------------------------------------------------------------


def test_eval_json_schema_and_values(trained_run, tmp_path):
    assert ngp(["eval", str(trained_run), "--split", "test"]) == 0
    result = json.loads((trained_run / "eval_test" / "metrics.json").read_text())
    assert set(result["mean"]) == {"psnr", "ssim", "lpips", "near_weight"}
    assert 0.0 <= result["mean"]["near_weight"] <= 1.0  # NeRF's rays end at their far bound: it cuts them there
    opened = open_run(trained_run)
    scene = opened.scene
    test = scene.splits["test"]
    assert [v["name"] for v in result["views"]] == [scene.names[i] for i in test]
    for view, index in zip(result["views"], test):
        assert set(view) == {"name", "psnr", "ssim", "lpips", "near_weight"}
        stem = view["name"].replace("/", "_")
        render = np.asarray(Image.open(trained_run / "eval_test" / f"{stem}.png"), np.float32) / 255
        gt = np.asarray(Image.open(trained_run / "eval_test" / f"{stem}_gt.png"), np.float32) / 255
        np.testing.assert_allclose(gt, scene.image_float(int(index)), atol=0.5 / 255 + 1e-6)  # over white
        assert view["psnr"] == pytest.approx(psnr(render, gt), abs=0.05)  # saved renders are 8-bit
        flat = np.full(gt.shape, gt.mean((0, 1)), np.float32)  # the best single colour: a floor to beat
        assert view["ssim"] == pytest.approx(ssim(render, gt), abs=0.01) and view["ssim"] > ssim(flat, gt) + 0.1
        assert (view["lpips"] is None) == (not lpips_available())
        assert view["lpips"] is None or view["lpips"] < lpips_alex(flat, gt) - 0.05
        assert (trained_run / "eval_test" / f"{stem}_depth.png").is_file()
    assert result["mean"]["psnr"] == pytest.approx(np.mean([v["psnr"] for v in result["views"]]))
    assert result["mean"]["ssim"] == pytest.approx(np.mean([v["ssim"] for v in result["views"]]))
    assert result["mean"]["psnr"] > 15.0  # far above an untrained network (about 8 dB here)
    every = tmp_path / "every"
    assert ngp(["eval", str(trained_run), "--split", "val", "--every", "2", "--no-lpips", "--out", str(every)]) == 0
    views = json.loads((every / "metrics.json").read_text())["views"]
    assert [v["name"] for v in views] == [scene.names[i] for i in scene.splits["val"][::2]]
    assert all(v["lpips"] is None for v in views)


def test_render_writes_rgb_depth_opacity(trained_run, tmp_path):
    out = tmp_path / "render"
    assert ngp(["render", str(trained_run), "--split", "test", "--out", str(out)]) == 0
    opened = open_run(trained_run)
    task, scene = opened.task, opened.scene
    for index in scene.splits["test"]:
        stem = scene.names[index].replace("/", "_")
        rgb = np.asarray(Image.open(out / f"{stem}.png"))
        depth = np.asarray(Image.open(out / f"{stem}_depth.png"))
        opacity = np.asarray(Image.open(out / f"{stem}_opacity.png")).astype(np.float32) / 255
        assert rgb.shape == (32, 32, 3) and depth.shape[:2] == (32, 32)
        view = task.render_view(scene, int(index))
        np.testing.assert_allclose(opacity, view["opacity"], atol=1 / 255)
        np.testing.assert_allclose(rgb / 255, view["rgb"], atol=1 / 255)
        # the objects are opaque and the background empty: opacity tells them apart
        hit = scene.images[int(index)][..., 3] > 250
        assert view["opacity"][hit].mean() > view["opacity"][~hit].mean() + 0.3


def test_render_selected_views_of_a_split(trained_run, tmp_path, capsys):
    out = tmp_path / "some"
    assert ngp(["render", str(trained_run), "--split", "test", "--views", "1", "--out", str(out), "--no-progress"]) == 0
    scene = open_run(trained_run).scene
    stem = scene.names[int(scene.splits["test"][1])].replace("/", "_")
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{stem}{s}.png" for s in ("", "_depth", "_opacity"))
    n_test = len(scene.splits["test"])
    assert ngp(["render", str(trained_run), "--split", "test", "--views", f"0,{n_test}", "--out", str(out)]) == 2
    assert f"outside the test split, which has {n_test} views" in capsys.readouterr().err


def test_render_chunks_match_one_pass(trained_run):
    opened = open_run(trained_run)
    task, scene = opened.task, opened.scene
    index = int(scene.splits["test"][0])
    whole = task.render_view(scene, index)
    task.chunk = 37  # does not divide the 1024 pixels
    pieces = task.render_view(scene, index)
    for key in ("rgb", "depth", "opacity"):
        np.testing.assert_allclose(pieces[key], whole[key], atol=1e-5)


def test_run_without_checkpoint_is_a_clear_error(trained_run, tmp_path, capsys):
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", "frame.json"):
        shutil.copy(trained_run / name, bare / name)
    with pytest.raises(RunError, match=r"no checkpoint\.pt"):
        open_run(bare)
    assert ngp(["eval", str(bare)]) == 2
    assert "no checkpoint.pt" in capsys.readouterr().err
    with pytest.raises(RunError, match="no such run directory"):
        open_run(tmp_path / "missing")


# --- forward-facing (NDC) scene and --data ---------------------------------------------------


def _llff_scene(root: Path, views: int = 10, res: int = 32) -> Path:
    """An LLFF capture of the synthetic objects: cameras on a small plane looking at them."""
    root.mkdir(parents=True)
    focal = 0.5 * res / math.tan(0.5 * CAMERA_ANGLE_X)
    rows = []
    for i in range(views):
        eye = np.array([-0.6 + 1.2 * i / (views - 1), -3.6, 0.4 + 0.3 * (i % 3)])
        back = eye / np.linalg.norm(eye)
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, back, eye
        rgba, _ = render_view(c2w, res, supersample=1)
        rgb = (rgba[..., :3].astype(np.float32) * (rgba[..., 3:] / 255.0)).round().astype(np.uint8)
        (root / "images").mkdir(exist_ok=True)
        Image.fromarray(rgb).save(root / "images" / f"IMG_{i:03d}.png")
        pose = np.stack([-up, right, back, eye], axis=1)  # LLFF columns: down, right, back, centre
        hwf = np.array([[res], [res], [focal]])
        rows.append(np.concatenate([np.concatenate([pose, hwf], 1).reshape(-1), [2.2, 6.0]]))
    np.save(root / "poses_bounds.npy", np.array(rows))
    return root


def test_ndc_scene_trains_and_eval_reuses_the_stored_normalisation(tmp_path):
    data = _llff_scene(tmp_path / "llff")
    run = tmp_path / "run"
    assert ngp(["train", str(data), "--method", "nerf", *TINY_SET, "--set=lr=0.005", "--set=lr_final=0.0005", "--steps", "250",
                "--val-every", "0", "--out", str(run), "--no-progress"]) == 0
    stored = Normalization.from_dict(read_run(run).data_record["normalization"])
    assert stored != Normalization()  # recentred and rescaled for NDC
    # a copy of the scene whose bounds differ: recomputing the normalisation would move the frame
    copy = tmp_path / "copy"
    shutil.copytree(data, copy)
    rows = np.load(copy / "poses_bounds.npy")
    rows[3, 15] = 1.5
    np.save(copy / "poses_bounds.npy", rows)
    method = get_method("nerf")
    copy_config = build_config(method, overrides={"data.path": str(copy)})
    recomputed = method.data_record(copy_config, method.load_data(copy_config))["normalization"]
    assert recomputed["scale"] != pytest.approx(stored.scale)
    a, b = run / "eval_test" / "metrics.json", tmp_path / "eval_copy" / "metrics.json"
    assert ngp(["eval", str(run), "--split", "test", "--no-lpips"]) == 0
    assert ngp(["eval", str(run), "--data", str(copy), "--split", "test", "--no-lpips",
                "--out", str(tmp_path / "eval_copy")]) == 0
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    assert [v["psnr"] for v in ra["views"]] == pytest.approx([v["psnr"] for v in rb["views"]], abs=1e-9)
    # and the NDC fit is a real one: the test views' objects are reproduced
    opened = open_run(run)
    task, scene = opened.task, opened.scene
    assert scene.kind == "forward-facing" and task.ndc
    view = task.render_view(scene, int(scene.splits["test"][0]))
    gt = scene.image_float(int(scene.splits["test"][0]))
    assert psnr(view["rgb"], gt) > psnr(np.zeros_like(gt), gt) + 3.0


# --- Ctrl-C in a real process ----------------------------------------------------------------


def test_sigint_to_ngp_train_leaves_a_loadable_checkpoint(scene_dir, tmp_path):
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "ngpkit.cli", "train", str(scene_dir), "--method", "nerf", *TINY_SET,
           "--steps", "1000000", "--out", str(run), "--no-progress", "--val-every", "0"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        until(lambda: (run / "metrics.jsonl").is_file() and len((run / "metrics.jsonl").read_text().splitlines()) >= 2,
              120, "training to start", process=proc)
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output  # interrupted (after saving), so scripts can tell
    assert "checkpoint saved" in output
    state = load_checkpoint(run)
    assert state["step"] >= 25
    assert open_run(run).info.method.name == "nerf"
    assert set(state["task"]) == {"coarse", "fine"}
