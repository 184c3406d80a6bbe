"""The ``wamwarp`` command.

Each subcommand lives next to the code it drives and exposes ``add_arguments(parser)`` and ``run(args) -> int``;
this module only dispatches, importing the subcommand's module lazily so ``wamwarp --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import UsageError  # re-exported: `from wamwarp.cli import UsageError` keeps working

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("wamwarp.demo", "the main job: lift a scene, predict with the policy, step, render, log to rerun"),
    "inspect": ("wamwarp.data.inspect", "what a KITTI folder (tracking or raw) holds"),
    "synth": ("wamwarp.data.synthetic", "generate synthetic KITTI-layout driving sequences with Newton"),
    "train-policy": ("training.train_policy", "train the actor policy on KITTI tracking trajectories"),
    "eval-policy": ("training.eval_policy", "evaluate the policy against zero / CV / CA baselines"),
    "reconstruct": ("wamwarp.reconstruction.command", "past 4DGS reconstruction of observed frames (KITTI raw / "
                                                      "tracking / odometry / synth), batch or streaming"),
    "eval-future": ("wamwarp.evaluation.future", "future prediction end to end: stream frames, predict at t + h, "
                    "score against baselines"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wamwarp", description="4DGS world action model engine")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # subcommand not built yet in this checkout
            p.set_defaults(_missing=str(exc))
            continue
        mod.add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"wamwarp {args.command}: not available ({args._missing})", file=sys.stderr)
        return 2
    mod = importlib.import_module(args._module)
    try:
        return int(mod.run(args) or 0)
    except (UsageError, FileNotFoundError, ValueError) as exc:
        print(f"wamwarp {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
