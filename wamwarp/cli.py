"""The ``wamwarp`` command.

Each subcommand lives next to the code it drives and exposes ``add_arguments(parser)`` and ``run(args) -> int``;
this module only dispatches.  ``wamwarp --help`` is built from the COMMANDS table alone; a subcommand's module is
imported (and its arguments registered) only when that subcommand is the one chosen, so help and typos stay fast.

Exit status: 0 success, 2 bad input (one line naming the file or argument, no traceback), 130 interrupted
(Ctrl-C: one line saying what was kept).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import Interrupted, UsageError  # UsageError re-exported: `from wamwarp.cli import UsageError` works

__all__ = ["COMMANDS", "build_parser", "main", "UsageError"]

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("wamwarp.demo", "the main job: lift a scene, predict with the policy, step, render, log to rerun"),
    "inspect": ("wamwarp.data.inspect", "what a KITTI folder (tracking or raw) holds"),
    "synth": ("wamwarp.data.synthetic", "generate synthetic KITTI-layout driving sequences with Newton"),
    "train-policy": ("training.train_policy", "train the actor policy on KITTI tracking trajectories"),
    "eval-policy": ("training.eval_policy", "evaluate the policy against zero / CV / CA baselines"),
    "train-world": ("training.train_world", "train the world model W on synthetic Newton sequences and real "
                                            "world-data folders"),
    "world-data": ("training.world_data_real", "world-model training examples from real frames: streamed "
                                               "reconstruction states, flow + depth correspondences"),
    "eval-world": ("training.eval_world", "evaluate W against rigid transport (splat EPE, mask PSNR) per category"),
    "reconstruct": ("wamwarp.reconstruction.command", "past 4DGS reconstruction of observed frames (KITTI raw / "
                                                      "tracking / odometry / synth), batch or streaming"),
    "eval-future": ("wamwarp.evaluation.future", "future prediction end to end: stream frames, predict at t + h, "
                    "score against baselines"),
}

# What Ctrl-C keeps when the subcommand does not say more (every output is written atomically, wamwarp._io).
_KEPT_DEFAULT = "files already written are complete and kept; the one being written was not left behind"


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only ``command``'s module (when given) is imported, to register its arguments.

    A module that cannot be imported (a subcommand not built in this checkout) is recorded as ``_missing``.
    """
    parser = argparse.ArgumentParser(prog="wamwarp", description="4DGS world action model engine")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if name != command:
            continue
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # subcommand not built yet in this checkout
            p.set_defaults(_missing=str(exc))
            continue
        mod.add_arguments(p)
    return parser


def _chosen_command(argv: list[str]) -> str | None:
    """The subcommand named on the command line: the first token that is not an option (the top level has
    only ``-h``)."""
    for tok in argv:
        if not tok.startswith("-"):
            return tok if tok in COMMANDS else None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = _chosen_command(argv)
    try:
        parser = build_parser(command)
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return 2
        if getattr(args, "_missing", None):
            print(f"wamwarp {args.command}: not available ({args._missing})", file=sys.stderr)
            return 2
        mod = importlib.import_module(args._module)
        return int(mod.run(args) or 0)
    except (UsageError, FileNotFoundError, ValueError) as exc:
        print(f"wamwarp {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        kept = str(exc) if isinstance(exc, Interrupted) and str(exc) else _KEPT_DEFAULT
        print(f"\nwamwarp {command or ''}: interrupted; {kept}".replace("  ", " "), file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
