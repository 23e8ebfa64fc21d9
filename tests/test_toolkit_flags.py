"""One spelling and one meaning per flag across subcommands; options a command would ignore, and
devices that are not there, are one-line errors before anything is loaded."""

from __future__ import annotations

import argparse
import json

import pytest
import torch
from tiny_run import make_tiny_run

from ngpkit.cli import build_parser, main
from ngpkit.commands.common import JSON_HELP, HelpFormatter


def subcommands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(words, parser) for every subcommand below `parser` that takes options of its own."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from subcommands(sub, prefix + (name,))
    if prefix and not any(isinstance(a, argparse._SubParsersAction) for a in parser._actions):
        yield prefix, parser


@pytest.fixture(scope="module")
def commands() -> dict[tuple[str, ...], argparse.ArgumentParser]:
    found = dict(subcommands(build_parser()))
    # `train`, `image fit` and `sdf fit` are placeholders here: tyro parses them (tested below)
    return {words: p for words, p in found.items() if words not in (("train",), ("image", "fit"), ("sdf", "fit"))}


def options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in parser._actions for s in a.option_strings if s not in ("-h", "--help")}


def test_every_option_is_described_with_its_default(commands):
    assert {("eval",), ("render",), ("export", "mesh"), ("runs",), ("build-kernels",), ("sdf", "eval")} <= set(commands)
    for words, parser in commands.items():
        assert parser.formatter_class is HelpFormatter, words
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"ngp {' '.join(words)}: {action.dest} has no help"
            shown = formatter._get_help_string(action) % {"default": action.default}
            if action.option_strings and action.default not in (None, False, [], ()):
                assert "default" in shown, f"ngp {' '.join(words)} {action.option_strings[0]}: default not shown"
        text = parser.format_help()
        assert "--help" in text


def test_help_shows_the_value_of_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["export", "pointcloud", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--device DEVICE torch device: cpu, cuda, cuda:1 (cuda when there is a GPU, else cpu) (default: " in text
    for tree in (["train"], ["image", "fit"], ["sdf", "fit"]):
        with pytest.raises(SystemExit):
            main([*tree, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "--max-minutes" in text and "--log2-T INT" in text and "--log-every FLOAT" in text
        assert "--out {None}|STR" in text or "--out STR" in text


def test_one_meaning_and_spelling_per_flag(commands):
    with_json = [words for words, p in commands.items() if "--json" in options(p)]
    assert {("eval",), ("runs",), ("data", "info"), ("sdf", "eval"), ("bench", "ngp"), ("bench", "frames"),
            ("build-kernels",),
            ("process", "images"), ("process", "video"), ("process", "colmap")} <= set(with_json)
    for words in with_json:
        action = options(commands[words])["--json"]
        assert isinstance(action, argparse._StoreTrueAction), f"ngp {' '.join(words)} --json takes a file"
        assert words[0] == "process" or action.help == JSON_HELP
    for words, parser in commands.items():
        flags = options(parser)
        assert "--minutes" not in flags and "--resolution" not in flags, words  # --max-minutes, --res
        assert not any("log2_t" in f.lower().replace("-", "_") and f != "--log2-T" for f in flags), words
        if "--out" in flags:
            assert flags["--out"].help and len(flags["--out"].help) > 10, words
    for words in (("demo",), ("bench", "ngp")):
        assert "--max-minutes" in options(commands[words])
    for words in (("render",), ("export", "mesh"), ("sdf", "eval"), ("sdf", "mesh"), ("sdf", "render"),
                  ("data", "synth"), ("demo",)):
        assert "--res" in options(commands[words]), words


def cli_error(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ngp: error: ") and "\n" not in err and "Traceback" not in err
    return err[len("ngp: error: "):]


@pytest.mark.parametrize("argv, message", [
    (["--res", "20"], "--res: camera-path options: they apply only with --path"),
    (["--fps", "24", "--frames", "3"], "--frames, --fps: camera-path options: they apply only with --path"),
    (["--camera-path", "p.json"], "--camera-path: camera-path options: they apply only with --path"),
    (["--path", "orbit", "--camera-path", "p.json"], "--camera-path: is read only with --path file, not --path orbit"),
    (["--path", "orbit", "--split", "val"], "--split: choose views of a split; with --path orbit the cameras come"),
    (["--path", "interp", "--every", "2"], "--every: choose views of a split; with --path interp"),
    (["--path", "spiral", "--views", "0,1"], "--views: picks the training views of --path interp"),
    (["--every", "0"], "--every must be at least 1, got 0"),
])
def test_render_options_it_would_ignore_are_errors(tmp_path, capsys, argv, message):
    # checked before the run is opened: the run directory need not even exist
    assert cli_error(["render", str(tmp_path / "no-run"), *argv], capsys).startswith(message)


def test_other_ignored_options_are_errors(tmp_path, capsys):
    assert cli_error(["eval", str(tmp_path), "--split", "test", "--strict"], capsys).startswith(
        "--strict: only applies to --split auto")
    data = tmp_path / "scene"
    data.mkdir()
    assert cli_error(["train", str(data), "--port", "9000"], capsys).startswith(
        "--port, --host: they set the live viewer's address; add --view")
    assert cli_error(["train", str(data), "--preset", "fast"], capsys) == \
        "method 'ngp' has no preset 'fast' (have: paper, cpu, gpu, frequency, dense)"
    assert cli_error(["train", str(data), "--method", "nerf", "--preset", "cpu"], capsys) == \
        "method 'nerf' has no preset 'cpu' (have: paper, cpu-small)"
    assert cli_error(["image", "fit", str(tmp_path / "a.png"), "--preset", "cpu"], capsys) == \
        "method 'image' has no preset 'cpu' (have: none)"


def test_resume_needs_a_limit_beyond_what_was_done(tmp_path, capsys):
    run = make_tiny_run(tmp_path, steps=6)
    capsys.readouterr()
    for steps in ("6", "3"):
        assert cli_error(["train", "--resume", str(run), "--steps", steps], capsys) == \
            f"{run}: already at step 6 (--steps {steps}); give --steps above 6 to train on"
    err = cli_error(["train", "--resume", str(run), "--steps", "100", "--max-minutes", "0.00001"], capsys)
    assert err.startswith(f"{run}: already ran ") and "the wall clock of the whole run" in err
    assert "give --max-minutes above" in err


def absent_device() -> tuple[str, str]:
    """A CUDA device this machine lacks, and the error it gets."""
    if not torch.cuda.is_available():
        return "cuda", "--device cuda: no CUDA GPU is available here (use --device cpu)"
    n = torch.cuda.device_count()
    return f"cuda:{n}", f"--device cuda:{n}: this machine has {n} CUDA GPU(s)"


def test_a_device_that_is_not_there_is_a_clear_error(tmp_path, capsys):
    run = make_tiny_run(tmp_path, steps=2)
    capsys.readouterr()
    device, message = absent_device()
    for argv in (["eval", str(run)], ["render", str(run)], ["view", str(run)], ["export", "mesh", str(run), "--out",
                 str(tmp_path / "m.ply")], ["export", "pointcloud", str(run), "--out", str(tmp_path / "p.ply")],
                 ["sdf", "mesh", str(run), "--out", str(tmp_path / "m.ply")],
                 ["image", "render", str(run), "--out", str(tmp_path / "i.png")],
                 ["train", str(run.parent / "scene"), "--method", "nerf"]):
        assert cli_error([*argv, "--device", device], capsys) == message, argv
    assert cli_error(["eval", str(run), "--device", "gpu"], capsys) == "--device gpu: not a torch device (cpu, cuda, " \
                                                                       "cuda:1)"


def test_json_means_json_on_stdout(tmp_path, capsys):
    run = make_tiny_run(tmp_path, steps=2)
    capsys.readouterr()
    assert main(["eval", str(run), "--no-lpips", "--json"]) == 0
    out = capsys.readouterr()
    result = json.loads(out.out)  # nothing but the JSON on stdout
    assert result["split"] == "test" and set(result["mean"]) == {"psnr", "ssim", "lpips", "near_weight"}
    assert "mean over 1 views (test)" in out.err  # the text went to stderr
    assert main(["runs", str(tmp_path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["run"] and rows[0]["eval_psnr"] == pytest.approx(result["mean"]["psnr"])
