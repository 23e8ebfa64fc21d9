"""The `ngp` command line: a thin layer over the Python API.

Each module in `ngpkit.commands` adds its subcommands through `register(subparsers)` and sets
`func` on its parser; user-facing errors (NgpError) print as one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import ngpkit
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
    return _run(lambda: args.func(args))


def _run(command) -> int:
    """Run a command; user-facing errors print as one line (exit 2), and so do system errors the
    command did not name itself (a full disk, a permission, a missing file: OSError), with the
    file; Ctrl-C exits 130 (an interrupted training run saves its checkpoint first)."""
    from ngpkit.heap import retain_freed_memory

    retain_freed_memory()  # training steps and render chunks reuse their memory instead of page-faulting it
    try:
        result = command()
    except NgpError as exc:
        print(f"ngp: error: {exc}", file=sys.stderr)
        from ngpkit.distributed import exit_now_if_broken

        exit_now_if_broken(exc, 2)
        return 2
    except KeyboardInterrupt:
        print("ngp: interrupted", file=sys.stderr)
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
