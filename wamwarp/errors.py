"""Errors the project raises for bad user input.

``UsageError`` marks input refused before any long work starts (a bad argument, a missing or corrupt file); the
``wamwarp`` command prints it as one line naming the argument or file, with exit status 2, never a traceback.
"""

from __future__ import annotations

__all__ = ["UsageError", "Interrupted"]


class UsageError(Exception):
    """Bad user input detected before any long work starts; printed without a traceback."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, re-raised by long jobs with one line saying what they kept (the CLI prints it, exit 130)."""
