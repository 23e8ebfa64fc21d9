"""`--nproc N` for the commands that shard their work (`ngp eval`, `ngp render`): the same command
as N local workers (`ngpkit.distributed.launch`); each renders its share of the views or frames and
rank 0 gathers them and writes the same files one process would."""

from __future__ import annotations

import argparse

from ngpkit import distributed
from ngpkit.errors import NgpError


def add_nproc(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--nproc", type=int, default=1, metavar="N",
                        help=f"local workers (torch.distributed) that share the {what}; rank 0 writes the results")
    parser.set_defaults(_parser=parser)


def worker_argv(args: argparse.Namespace) -> list[str]:
    """The command line that parses back to `args`, without --nproc (what each worker runs)."""
    parser: argparse.ArgumentParser = args._parser
    argv: list[str] = []
    for action in parser._actions:
        if action.dest in ("help", "nproc") or action.dest.startswith("_"):
            continue
        value = getattr(args, action.dest, None)
        if not action.option_strings:
            argv.append(str(value))
        elif isinstance(action, argparse._StoreTrueAction):
            if value:
                argv.append(action.option_strings[-1])
        elif isinstance(action, argparse._AppendAction):
            for item in value or ():
                argv += [action.option_strings[-1], str(item)]
        elif value is not None and value != action.default:
            argv += [action.option_strings[-1], str(value)]
    return argv


def start(args: argparse.Namespace, words: list[str]) -> tuple[int | None, distributed.Comm]:
    """With --nproc N > 1: run the command as N workers: (their exit status, this process's
    Comm); else join the workers this process belongs to (torchrun's, or --nproc's, or none):
    (None, the Comm to do this process's share with)."""
    if args.nproc < 1:
        raise NgpError(f"--nproc must be at least 1, got {args.nproc}")
    if args.nproc > 1:
        return distributed.launch(args.nproc, words, worker_argv(args)), distributed.Comm()
    return None, distributed.init_from_env(args.device)
