"""`ngp build-kernels`: compile the native CPU kernels now (the README's install line runs it), so
the first training run does not stop to compile them. Concurrent calls build once (file lock)."""

from __future__ import annotations

import argparse
import json

from ngpkit.commands.common import add_json


def register(subparsers) -> None:
    p = subparsers.add_parser("build-kernels", help="compile the native CPU kernels now instead of on first use",
                              description="Compile the native C++/OpenMP kernels into the kernel cache "
                                          "($NGPKIT_CACHE/extensions, default ~/.cache/ngpkit/extensions), or "
                                          "confirm that this exact build is already there. Without them ngpkit "
                                          "runs the PyTorch reference of every kernel.")
    p.add_argument("--force", action="store_true", help="compile again even if this build is cached")
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ngpkit.ops.native import KERNELS, build

    result = build(force=args.force)
    info = {"directory": str(result.directory), "built": result.built, "waited": result.waited,
            "seconds": round(result.seconds, 1), "kernels": list(KERNELS), "build": result.info}
    if args.json:
        print(json.dumps(info, indent=2))
    elif result.built:
        print(f"built the native kernels in {result.seconds:.0f} s: {result.directory}")
    else:
        print(f"the native kernels are already built ({'by another process' if result.waited else 'cached'}): "
              f"{result.directory}")
    return 0
