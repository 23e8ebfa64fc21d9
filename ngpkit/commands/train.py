"""`ngp train`: train any method (Instant-NGP by default, NeRF, image or SDF fitting).

Options: the general ones, then every field of the method's config tree with its default (the
defaults include --preset; `ngp train --method M --help` shows method M's). `--set KEY=VALUE` sets
any field by its dotted or bare name, for scripts. `ngp image fit` and `ngp sdf fit` are this
command with the method fixed.

The options are generated from the config dataclasses by tyro.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from ngpkit.commands.common import DEVICE_HELP, check_device, default_device
from ngpkit.errors import NgpError
from ngpkit.tasks import METHOD_NAMES, Method, build_config, get_method
from ngpkit.tasks.config import apply_overrides, copy_config, field_paths, parse_set, to_dict

# Fields a resumed run may change: its limits and how it reports.
RESUMABLE = ("loop.steps", "loop.max_minutes", "loop.val_every", "loop.val_minutes", "loop.checkpoint_every",
             "loop.log_every", "loop.progress", "loop.tensorboard", "data.path")
UNLIMITED_STEPS = 10**9  # --max-minutes without --steps: time is the only limit


def register(subparsers) -> None:
    # Listed in `ngp --help`; `cli.main` hands the arguments to `main` (tyro parses them).
    subparsers.add_parser("train", help="train a radiance field (or fit an image / SDF) on your data", add_help=False)


def _pre_parse(argv: list[str]) -> argparse.Namespace:
    """The options that decide the config tree's type and defaults, read before tyro parses."""
    p = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    p.add_argument("--method")
    p.add_argument("--preset")
    p.add_argument("--ablation", action="append", default=[])
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--resume")
    known, _ = p.parse_known_args(argv)
    return known


def _command_type(config_cls: type, default: Any, fixed_method: str | None) -> type:
    """The dataclass tyro parses: the general options, then the method's config tree (flattened)."""
    fields: list = [
        ("data", Annotated[str | None, tyro.conf.Positional, tyro.conf.arg(
            metavar="DATA", help="dataset folder (Blender, instant-ngp, LLFF, COLMAP); an image for --method "
                                 "image; a mesh for --method sdf")], None),
    ]
    if fixed_method is None:
        fields.append(("method", Annotated[Literal[METHOD_NAMES], tyro.conf.arg(  # type: ignore[valid-type]
            help="what to train (its options are listed after --method M --help)")], "ngp"))
    fields += [
        ("preset", Annotated[str | None, tyro.conf.arg(
            help="a named configuration of the method (ngp: paper, cpu, gpu, frequency, dense; nerf: paper, "
                 "cpu-small); the defaults shown below include it")], None),
        ("ablation", Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(
            help="NeRF Table 2 switches, repeatable or comma-separated: no-pe, no-viewdirs, no-hierarchical, L5, "
                 "L15, 25-images, 50-images")], ()),
        ("set", Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(
            metavar="KEY=VALUE", help="set any config field by dotted or bare name (JSON value), e.g. "
                                      "--set model.log2_T=17; repeatable")], ()),
        ("out", Annotated[str | None, tyro.conf.arg(
            help="run directory (default runs/<data>-<method>-<time>)")], None),
        ("force", Annotated[bool, tyro.conf.arg(
            help="--out holds a run (or anything): move it aside to OUT.replaced-<time> (nothing is deleted) "
                 "and start a new run there; without it such an --out is refused")], False),
        ("resume", Annotated[str | None, tyro.conf.arg(
            metavar="RUN", help="continue RUN exactly where it stopped (only loop limits may change)")], None),
        ("backend", Annotated[Literal["auto", "torch", "native"], tyro.conf.arg(
            help="kernel backend: native C++ where it builds, the PyTorch reference, or auto")], "auto"),
        ("device", Annotated[str, tyro.conf.arg(help=DEVICE_HELP)], default_device()),
        ("nproc", Annotated[int, tyro.conf.arg(
            metavar="N", help="data-parallel workers on this machine (torch.distributed, radiance fields): each "
                              "trains on 1/N of every global batch; across hosts use torchrun instead")], 1),
        ("view", Annotated[bool, tyro.conf.arg(help="serve a live viewer of the model while it trains "
                                                    "(radiance fields)")], False),
        ("port", Annotated[int, tyro.conf.arg(help="viewer port (0 picks a free one)")], 8000),
        ("host", Annotated[str, tyro.conf.arg(help="viewer address (127.0.0.1: this machine only)")], "127.0.0.1"),
        ("config", Annotated[config_cls, tyro.conf.arg(name="")], dataclasses.field(default_factory=lambda: default)),
    ]
    return dataclasses.make_dataclass("TrainCommand", fields)


def _explicit(argv: list[str], *names: str) -> bool:
    return any(a in names or any(a.startswith(n + "=") for n in names) for a in argv)


def _changed(before: Any, after: Any) -> list[str]:
    """Dotted paths whose values differ between two config trees of one method (a tagged-union
    section of another variant differs at its `strategy`)."""
    def leaves(node: Any, prefix: str = "") -> dict[str, Any]:
        if not isinstance(node, dict):
            return {prefix[:-1]: node}
        return {path: value for key, child in node.items() for path, value in leaves(child, f"{prefix}{key}.").items()}

    a, b = leaves(to_dict(before)), leaves(to_dict(after))
    return [p for p in dict.fromkeys([*a, *b]) if a.get(p) != b.get(p)]


@dataclasses.dataclass
class TrainRequest:
    method: Method
    config: Any
    args: Any  # the parsed general options
    resume: Path | None
    preset: str | None
    ablations: list[str]


def parse(argv: list[str], prog: str = "ngp train", fixed_method: str | None = None) -> TrainRequest:
    """Parse `ngp train` arguments into the method and its complete config tree."""
    pre = _pre_parse(argv)
    ablations = [a.strip() for item in pre.ablation for a in item.split(",") if a.strip()]
    if pre.resume is not None:
        from ngpkit.runs import read_run

        info = read_run(Path(pre.resume))
        if pre.method is not None or pre.preset is not None or ablations or pre.set:
            raise NgpError("--resume continues a run as it was configured: --method, --preset, --ablation and "
                           "--set do not apply (change its limits with --steps / --max-minutes)")
        method, default = info.method, info.config
    else:
        method = get_method(fixed_method or pre.method or "ngp")
        default = build_config(method, pre.preset, ablations, parse_set(pre.set))
    command = _command_type(method.config_cls, copy_config(default), fixed_method)
    description = f"{method.summary}. " + (__doc__ or "").split("\n\n")[1].replace("\n", " ")
    # CascadeSubcommandArgs: options may follow a subcommand (`sampler:grid --sampler.compact --steps 500`)
    args = tyro.cli(command, args=argv, prog=prog, description=description,
                    config=(tyro.conf.CascadeSubcommandArgs,))
    config = args.config
    if args.data is not None:
        config = apply_overrides(config, {"data.path": str(Path(args.data).resolve())})
    if _explicit(argv, "--max-minutes", "--loop.max-minutes") and not _explicit(argv, "--steps", "--loop.steps") \
            and pre.resume is None:
        config = apply_overrides(config, {"loop.steps": UNLIMITED_STEPS})
    if pre.resume is not None:
        bad = [p for p in _changed(default, config) if p not in RESUMABLE]
        if bad:
            raise NgpError(f"--resume: {', '.join(bad)} cannot change in a resumed run (only its limits: "
                           f"{', '.join(p for p in RESUMABLE if p.startswith('loop.'))})")
    elif not config.data.path:
        raise NgpError(f"{prog} needs DATA (a dataset folder, image or mesh), or --resume RUN")
    return TrainRequest(method, config, args, Path(pre.resume) if pre.resume else None, pre.preset, ablations)


def main(argv: list[str], prog: str = "ngp train", fixed_method: str | None = None) -> int:
    from ngpkit import distributed
    from ngpkit.heap import retain_freed_memory
    from ngpkit.ops import set_backend
    from ngpkit.runs import new_run_dir, resume_session, start_session

    request = parse(argv, prog, fixed_method)
    args, method = request.args, request.method
    check_device(args.device)
    if args.nproc != 1 or distributed.in_worker():
        check_distributed(args, method)
    if args.nproc > 1:
        return launch_workers(argv, request, prog)
    comm = distributed.init_from_env(args.device)  # a worker of torchrun or --nproc joins the others
    if not args.view and _explicit(argv, "--port", "--host"):
        raise NgpError("--port, --host: they set the live viewer's address; add --view (or use `ngp view RUN`)")
    if args.view and method.family != "radiance":
        raise NgpError(f"--view shows radiance fields; method '{method.name}' has no viewer")
    set_backend(args.backend)
    retain_freed_memory()  # steps reuse their activation memory instead of page-faulting it
    lock = None
    if args.view:
        from ngpkit.viewer.lock import FairLock

        lock = FairLock()  # the viewer renders between steps
    if request.resume is not None:
        if args.out is not None or args.force:
            raise NgpError("--resume writes into RUN itself; --out and --force do not apply")
        overrides = {p: v for p, v in _leaf_values(request.config).items() if p in RESUMABLE}
        check_resume_limits(request.resume, request.config.loop)  # before the data is loaded
        session = resume_session(request.resume, args.device, overrides, step_lock=lock, comm=comm)
    else:
        run_dir = Path(args.out) if args.out else comm.broadcast_object(new_run_dir(request.config.data.path,
                                                                                   method.name))
        session = start_session(method, request.config, run_dir, args.device, request.preset, request.ablations,
                                step_lock=lock, comm=comm, force=args.force)
    server = None
    if args.view:
        from ngpkit.commands.view import start_viewer

        server = start_viewer(session.task, session.scene, args.host, args.port, session.run_dir, lock,
                              session.trainer, session.run_dir.resolve().name, method.name)
    train_views = f"  views: {len(session.scene.train_indices())} train" if session.scene is not None else ""
    print(f"run: {session.run_dir}  method: {method.name}{train_views}", flush=True)
    summary = session.fit()
    if summary and comm.is_main:
        shown = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items())
        print(f"done: {shown}")
        from ngpkit.report import write_report

        print(f"report: {write_report(session.run_dir)}")
    if server is not None:
        from ngpkit.commands.view import wait_until_interrupted

        wait_until_interrupted(server, "finished" if summary else "interrupted")  # keeps serving the model
    return 0 if summary else 130  # an interrupted run exits 130, after its checkpoint is saved


def check_distributed(args: Any, method: Method) -> None:
    """Data-parallel training applies to radiance fields without a viewer."""
    if args.nproc < 1:
        raise NgpError(f"--nproc must be at least 1, got {args.nproc}")
    if method.family != "radiance":
        raise NgpError(f"--nproc / torchrun: data-parallel training is for radiance fields (ngp, nerf); method "
                       f"'{method.name}' trains in one process")
    if args.view:
        raise NgpError("--view: the live viewer shows a one-process run; leave out --nproc (or torchrun), or "
                       "watch the run with `ngp view RUN` afterwards")


def launch_workers(argv: list[str], request: TrainRequest, prog: str) -> int:
    """`--nproc N`: the same command as N workers (ngpkit.distributed.launch), all writing into one
    run directory, chosen here."""
    from ngpkit import distributed
    from ngpkit.runs import new_run_dir

    workers = distributed.strip_nproc(argv)
    if request.resume is None and request.args.out is None:
        workers += ["--out", str(new_run_dir(request.config.data.path, request.method.name))]
    return distributed.launch(request.args.nproc, prog.split()[1:], workers)


def check_resume_limits(run: Path, loop: Any) -> None:
    """--resume trains on only up to a limit beyond what the run has done: more steps, or more of
    the time budget (the run clock, `ngpkit.clock`, over every session so far)."""
    from ngpkit.clock import RunClock, TimeBudget, checkpoint_seconds
    from ngpkit.runio import load_checkpoint

    state = load_checkpoint(run)
    step = int(state["step"])
    if step >= loop.steps:
        raise NgpError(f"{run}: already at step {step:,} (--steps {loop.steps:,}); give --steps above {step:,} to "
                       "train on")
    budget = TimeBudget(loop.max_minutes, RunClock(carried=checkpoint_seconds(state)))
    if budget.spent():
        minutes = budget.elapsed() / 60.0
        raise NgpError(f"{run}: already ran {minutes:.2f} minutes (--max-minutes {loop.max_minutes:g}, the wall "
                       f"clock of the whole run); give --max-minutes above {minutes:.2f} to train on")


def _leaf_values(config: Any) -> dict[str, Any]:
    return {p: getattr(section, f.name) for p, (section, f) in field_paths(config).items()}


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
