"""Helpers shared by the commands: one spelling and meaning per option (the device, --json), help
that shows every default, reopening a radiance run."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from ngpkit.errors import NgpError

DEVICE_HELP = "torch device: cpu, cuda, cuda:1 (cuda when there is a GPU, else cpu)"
JSON_HELP = "print the result as JSON on stdout instead of text (progress and notes go to stderr)"


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, with "(default: X)" added to every option whose help does not say it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS, [], ()) or \
                isinstance(action, (argparse._HelpAction, argparse._VersionAction)) or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class ArgumentParser(argparse.ArgumentParser):
    """The parser of every `ngp` subcommand (its sub-parsers inherit it): help with defaults."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1, with a one-line error otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


def add_device(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=default_device(), help=DEVICE_HELP)


def check_device(device: str) -> str:
    """`device` if torch can use it here; else an NgpError saying why (no GPU, no such GPU, a typo)."""
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError):
        raise NgpError(f"--device {device}: not a torch device (cpu, cuda, cuda:1)") from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise NgpError(f"--device {device}: no CUDA GPU is available here (use --device cpu)")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise NgpError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    elif parsed.type != "cpu":
        raise NgpError(f"--device {device}: ngpkit runs on cpu or cuda")
    return device


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help=JSON_HELP)


@contextlib.contextmanager
def json_or_text(as_json: bool) -> Iterator[None]:
    """While the body runs, what it prints goes to stderr when the command prints JSON, so stdout
    holds nothing but the JSON (`print_json` afterwards)."""
    if not as_json:
        yield
        return
    with contextlib.redirect_stdout(sys.stderr):
        yield


def print_json(value: Any) -> None:
    print(json.dumps(value, indent=2))


def reject(args: argparse.Namespace, names: list[str], why: str) -> None:
    """An NgpError when any option in `names` (dest names) was given: the command would ignore it."""
    given = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n, None) is not None
             and getattr(args, n) is not False]
    if given:
        raise NgpError(f"{', '.join(given)}: {why}")


def add_render_settings(p: argparse.ArgumentParser) -> None:
    """--set for the config fields that only rendering reads (`ngpkit.runs.open.RENDER_SETTINGS`)."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a render-time setting of the run's config (sampler.render.*), e.g. --set "
                        "sampler.render.field_samples=16 for a faster, coarser render of a proposal run; "
                        "repeatable")


def render_settings(args: argparse.Namespace) -> dict[str, Any]:
    from ngpkit.tasks.config import parse_set

    return parse_set(args.set)


def open_radiance_run(run: Path, data: Path | None, device: str, command: str,
                      settings: dict[str, Any] | None = None, images: bool = False):
    """(task, scene in the method's frame) of a NeRF / Instant-NGP run, with render-time `settings`
    (`add_render_settings`); a clear error for other methods. Without `images` (and `data`) the
    cameras come from RUN/scene.json and the scene has no pixels; with it the run's dataset is read."""
    from ngpkit.runs import open_run

    check_device(device)
    opened = open_run(run, data, device, images=images, render_settings=settings)
    if opened.info.method.family != "radiance":
        name = opened.info.method.name
        raise NgpError(f"{run}: `ngp {command}` works on radiance fields; this is a {name} run (see `ngp {name} --help`)")
    return opened.task, opened.scene
