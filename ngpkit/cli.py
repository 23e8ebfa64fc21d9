"""The `ngp` command line: a thin layer over the Python API.

Each module in `ngpkit.commands` adds its subcommands through `register(subparsers)` and sets
`func` on its parser; user-facing errors (NgpError) print as one line and exit with status 2.

What every command shares (docs/reliability.md): Ctrl-C and SIGTERM stop it where it is (its
outputs are written whole or not at all), remove its temporaries, print one line and exit 130
(training stops at a step boundary and saves first: `ngpkit.train.signals`); a command that
writes into a run directory holds the run's lock (`ngpkit.runlock`) from its start to its end.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import signal
import sys
import threading
import warnings
from pathlib import Path

import ngpkit
from ngpkit import runlock, temporaries
from ngpkit.errors import NgpError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ngp",
        description="Neural graphics primitives: NeRF, Instant-NGP, image and SDF fitting, mesh export.",
    )
    parser.add_argument("--version", action="version", version=f"ngpkit {ngpkit.__version__}")
    import ngpkit.commands as commands
    from ngpkit.commands.common import ArgumentParser

    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=ArgumentParser)  # defaults in --help

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"ngpkit.commands.{info.name}")
        if hasattr(module, "register"):
            module.register(subparsers)
    return parser


# Commands whose options come from a method's config tree: their arguments go to tyro.
TREE_COMMANDS = {("train",): ("ngp train", None), ("image", "fit"): ("ngp image fit", "image"),
                 ("sdf", "fit"): ("ngp sdf fit", "sdf")}


def _tree_command(argv: list[str]) -> tuple[tuple[str, ...], str, str | None] | None:
    for words, (prog, method) in TREE_COMMANDS.items():
        if tuple(argv[: len(words)]) == words:
            return words, prog, method
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    tree = _tree_command(argv)
    if tree is not None:
        from ngpkit.commands.train import main as train_main

        words, prog, method = tree
        return _run(lambda: train_main(argv[len(words):], prog, method))
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    return _run(lambda: args.func(args), args)


SIGNAL_NAMES = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}


class StopOnSignals:
    """While entered in the main thread, SIGINT and SIGTERM raise KeyboardInterrupt (SIGTERM would
    otherwise end the process on the spot, leaving its temporaries) and `name` says which came.
    Training installs its own handlers inside (it stops at a step boundary and saves)."""

    def __init__(self) -> None:
        self.name: str | None = None
        self._previous: dict = {}

    def _handle(self, signum: int, frame) -> None:
        self.name = SIGNAL_NAMES[signum]
        raise KeyboardInterrupt

    def __enter__(self) -> StopOnSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in SIGNAL_NAMES}
        return self

    def quiet(self) -> None:
        """Ignore further signals (while the interrupted command's temporaries are removed)."""
        for s in self._previous:
            signal.signal(s, signal.SIG_IGN)

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        self._previous = {}


# Commands that write into the run they are given (`args.run`): always, or when --out is left out
# (then their outputs go into the run). Any other command writing into a run does so by an --out
# inside it.
WRITES_INTO_RUN = {"eval": "always", "render": "by default"}


def lock_run_outputs(args: argparse.Namespace | None) -> None:
    """Take the run's lock for a command that writes into the run directory it was given."""
    import os

    from ngpkit.distributed import in_worker

    run = getattr(args, "run", None)
    if run is None or args.command in ("view", "bench") or not Path(run).is_dir():
        return
    if (getattr(args, "nproc", 1) > 1 and not in_worker()) or (in_worker() and os.environ.get("RANK") != "0"):
        return  # the launcher of --nproc workers, or a worker other than rank 0: rank 0 writes
    out = getattr(args, "out", None)
    rule = WRITES_INTO_RUN.get(args.command)
    if rule == "always" or (out is None and rule == "by default") or (out is not None and runlock.inside(out, run)):
        runlock.acquire(Path(run), f"ngp {args.command}")


def _one_line(message, category, filename, lineno, line=None) -> str:
    """A warning as the command line prints it: one line, the kind named unless it is the usual one."""
    kind = "" if category is UserWarning else f" ({category.__name__})"
    return f"ngp: warning{kind}: {message}\n"


@contextlib.contextmanager
def one_line_warnings():
    """While a command runs, warnings print as one line each (not Python's file:line and source)."""
    previous = warnings.formatwarning
    warnings.formatwarning = _one_line
    try:
        yield
    finally:
        warnings.formatwarning = previous


def _run(command, args: argparse.Namespace | None = None) -> int:
    """Run a command; user-facing errors print as one line (exit 2), and so do system errors the
    command did not name itself (a full disk, a permission, a missing file: OSError), with the
    file; Ctrl-C and SIGTERM exit 130 with one line, the command's temporaries removed (an
    interrupted training run saves its checkpoint first)."""
    from ngpkit.heap import retain_freed_memory

    retain_freed_memory()  # training steps and render chunks reuse their memory instead of page-faulting it
    temporaries.forget_cleaned()  # each command removes the stale temporaries where it writes
    with StopOnSignals() as stop, runlock.command_scope(), one_line_warnings():
        try:
            lock_run_outputs(args)
            result = command()
        except NgpError as exc:
            print(f"ngp: error: {exc}", file=sys.stderr)
            from ngpkit.distributed import exit_now_if_broken

            exit_now_if_broken(exc, 2)
            return 2
        except KeyboardInterrupt:
            stop.quiet()
            removed = temporaries.remove_live()
            left = f"; removed its {len(removed)} {'temporary' if len(removed) == 1 else 'temporaries'}" if removed else ""
            print(f"ngp: interrupted ({stop.name or 'Ctrl-C'}): stopped{left}; the files it wrote are complete",
                  file=sys.stderr)
            return 130
        except OSError as exc:
            print(f"ngp: error: {os_error_line(exc)}", file=sys.stderr)
            return 2
    from ngpkit.distributed import shutdown

    code = int(result or 0)
    shutdown(code)  # a worker of --nproc / torchrun leaves its process group before exiting
    return code


def os_error_line(exc: OSError) -> str:
    """'PATH: No space left on device' (or the message alone when no file is named)."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    files = [str(f) for f in (exc.filename, exc.filename2) if f is not None]
    return f"{' -> '.join(files)}: {reason}" if files else reason


if __name__ == "__main__":
    sys.exit(main())
