"""Command-line arguments shared by the commands that read one sequence (``reconstruct``, ``eval-future``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .errors import UsageError

__all__ = ["add_sequence_arguments", "parse_frames"]


def add_sequence_arguments(p: argparse.ArgumentParser) -> None:
    """``--data ROOT (--drive NAME | --sequence ID) --frames A-B [--size WxH]``."""
    p.add_argument("--data", type=Path, required=True, help="KITTI raw date folder, tracking or odometry root, or "
                                                             "a `wamwarp synth` folder")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--drive", help="raw drive name, e.g. 2011_09_26_drive_sfnd_sync")
    which.add_argument("--sequence", help="tracking / synthetic sequence (0000) or odometry sequence (91)")
    p.add_argument("--frames", required=True, help="inclusive frame range A-B in the data's numbering")
    p.add_argument("--size", help="evaluation size WxH (default: the images' own)")


def parse_frames(text: str) -> tuple[int, int]:
    """``"A-B"`` → ``(A, B)`` with 0 ≤ A ≤ B; ``UsageError`` naming ``--frames`` otherwise."""
    try:
        a, b = (int(x) for x in str(text).split("-"))
    except ValueError:
        raise UsageError(f"--frames: expected A-B like 0-9, got {text!r}") from None
    if a < 0 or b < a:
        raise UsageError(f"--frames: need 0 ≤ A ≤ B, got {text!r}")
    return a, b


def add_streaming_arguments(p: argparse.ArgumentParser, *, point: str) -> None:
    """The streaming reconstruction's ``--iterations`` and ``--min-object-pixels`` (``eval-future``,
    ``world-data``); ``point`` names what each refinement precedes (e.g. "each prediction")."""
    p.add_argument("--iterations", type=int, default=None,
                   help=f"reconstruction: refinement iterations before {point} (default 150; docs/evaluation.md "
                        "measures 60 against 150 on the raw drive)")
    p.add_argument("--min-object-pixels", type=int, default=None,
                   help="reconstruction: an instance mask with fewer pixels stays in the static bank (default: "
                        "ReconstructionConfig.min_object_pixels, 150)")
