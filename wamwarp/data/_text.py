"""Small text-parsing helpers shared by the KITTI readers: every error names the file and the line."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np


def require_file(path, what: str) -> Path:
    """``path`` as a Path; FileNotFoundError naming ``what`` if it is not a file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what}: file not found: {p}")
    return p


def read_lines(path, what: str) -> list[str]:
    """All lines of a text file, newline stripped (a clear error if missing or not UTF-8/ASCII)."""
    p = require_file(path, what)
    try:
        return p.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p}: not a text file ({exc})") from None


def parse_floats(tokens, path, line_no: int, what: str = "value") -> np.ndarray:
    """Tokens → float64 array; ValueError naming ``path:line`` when one is not a number."""
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise ValueError(f"{path}:{line_no}: {what}: {bad!r} is not a number") from None


def parse_int(token: str, path, line_no: int, what: str) -> int:
    """An integer field (``"12"``, or a float spelling of an integer such as ``"12.0"``) → int; ValueError naming
    ``path:line`` for anything else (``nan``, ``inf``, ``1.5``, or a magnitude beyond int64 such as ``1e20``)."""
    try:
        value = int(token)
    except ValueError:
        try:
            f = float(token)
        except ValueError:
            raise ValueError(f"{path}:{line_no}: {what}: {token!r} is not an integer") from None
        if not math.isfinite(f) or f != math.floor(f):
            raise ValueError(f"{path}:{line_no}: {what}: {token!r} is not an integer") from None
        value = int(f)
    if not _INT64_MIN <= value <= _INT64_MAX:
        raise ValueError(f"{path}:{line_no}: {what}: {token!r} is out of range (beyond 64-bit integers)")
    return value


_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def numbered_files(folder: Path, suffix: str) -> dict[int, Path]:
    """``{frame index: path}`` for files named ``<digits><suffix>`` in ``folder`` (empty if missing)."""
    out: dict[int, Path] = {}
    if not folder.is_dir():
        return out
    with os.scandir(folder) as it:
        for entry in it:
            name = entry.name
            if name.endswith(suffix) and name[: -len(suffix)].isdigit():
                out[int(name[: -len(suffix)])] = Path(entry.path)
    return dict(sorted(out.items()))
