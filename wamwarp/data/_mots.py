"""KITTI-MOTS masks: ``instances_txt`` (COCO compressed RLE) and ``instances/*.png`` (class·1000 + instance).

Public names are re-exported by :mod:`wamwarp.data.kitti`.

Encodings (KITTI-MOTS devkit):

* txt line: ``frame obj_id class_id height width rle``; ``obj_id = class_id·1000 + instance``; class 1 car,
  2 pedestrian, 10 "ignore region" (obj_id 10000).  The track id is ``obj_id % 1000``.
* COCO RLE: run lengths of a column-major (Fortran order) H×W binary mask, starting with a run of zeros;
  counts stored as 5-bit groups with a continuation bit (0x20) and a sign bit (0x10) on the last group, each
  count after the second stored as the difference to the count two before, every group offset by 48 (ASCII).
* png: uint16, pixel = class_id·1000 + instance; 0 background; 10000 ignore.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._text import numbered_files, parse_int, read_lines, require_file

IGNORE_CLASS = 10


def rle_counts(rle: str) -> np.ndarray:
    """COCO compressed RLE string → run lengths ``[R] int64`` (vectorised decoding of the 5-bit groups)."""
    v = np.frombuffer(rle.encode("ascii"), dtype=np.uint8).astype(np.int64) - 48
    if v.size == 0:
        return np.zeros(0, dtype=np.int64)
    if (v < 0).any() or (v > 63).any():
        raise ValueError("RLE string holds characters outside the COCO alphabet ('0'..'o')")
    last = (v & 0x20) == 0  # a group without the continuation bit ends a count
    if not last[-1]:
        raise ValueError("RLE string is truncated (its last group has the continuation bit set)")
    group = np.concatenate([[0], np.cumsum(last)[:-1]])
    starts = np.concatenate([[0], np.nonzero(last)[0][:-1] + 1])
    k = np.arange(v.size) - starts[group]  # position of each group within its count
    if k.max() > 12:
        raise ValueError("RLE string holds a count longer than 12 groups")
    x = np.add.reduceat((v & 0x1F) << (5 * k), starts)
    ends = np.nonzero(last)[0]
    neg = (v[ends] & 0x10) != 0
    x = x - np.where(neg, np.left_shift(1, 5 * (k[ends] + 1)), 0)
    # counts after the second are stored as differences to the count two before: two interleaved cumsums
    counts = x.copy()
    counts[1::2] = np.cumsum(x[1::2])
    if counts.size > 2:
        counts[2::2] = np.cumsum(x[2::2])
    if (counts < 0).any():
        raise ValueError("RLE string decodes to a negative run length")
    return counts


def decode_rle(rle: str, height: int, width: int) -> np.ndarray:
    """COCO compressed RLE → bool mask ``[height, width]``; ValueError when the runs do not cover H·W."""
    counts = rle_counts(rle)
    total = int(counts.sum())
    if total != height * width:
        raise ValueError(f"RLE covers {total} pixels but the mask is {height}×{width} = {height * width}")
    values = (np.arange(counts.size) % 2).astype(bool)
    return np.repeat(values, counts).reshape(width, height).T


def encode_rle(mask: np.ndarray) -> str:
    """Bool mask ``[H, W]`` → COCO compressed RLE string (inverse of :func:`decode_rle`)."""
    flat = np.asarray(mask, dtype=bool).T.reshape(-1)
    change = np.nonzero(np.diff(flat.astype(np.int8)))[0] + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0] + counts
    out = []
    for i, c in enumerate(counts):
        x = c - counts[i - 2] if i > 2 else c
        more = True
        while more:
            g = x & 0x1F
            x >>= 5
            more = (x != -1) if (g & 0x10) else (x != 0)
            if more:
                g |= 0x20
            out.append(chr(g + 48))
    return "".join(out)


@dataclass(frozen=True)
class MotsMasks:
    """All KITTI-MOTS masks of one sequence (K rows), decoded lazily.

    Attributes:
        frame ``[K] int64``; obj_id ``[K] int64`` (class·1000 + instance); class_id ``[K] int64`` (1 car,
        2 pedestrian, 10 ignore); height, width ``[K] int64``; rle: K COCO strings; line ``[K]`` source line
        (0 for masks read from png); path: the file or folder read.
    """

    frame: np.ndarray
    obj_id: np.ndarray
    class_id: np.ndarray
    height: np.ndarray
    width: np.ndarray
    rle: list
    line: np.ndarray
    path: Path | None = None

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def track_id(self) -> np.ndarray:
        """``[K]`` instance ids (``obj_id % 1000``), matching label_02 track ids in KITTI-MOTS."""
        return self.obj_id % 1000

    @property
    def is_ignore(self) -> np.ndarray:
        return self.class_id == IGNORE_CLASS

    def rows_at(self, frame: int) -> np.ndarray:
        return np.nonzero(self.frame == frame)[0]

    def mask(self, row: int) -> np.ndarray:
        """Bool ``[H, W]`` mask of row ``row``; a mis-sized RLE raises naming file and line."""
        h, w = int(self.height[row]), int(self.width[row])
        try:
            return decode_rle(self.rle[row], h, w)
        except ValueError as exc:
            raise ValueError(f"{self.path}:{int(self.line[row])}: {exc}") from None

    def masks_at(self, frame: int, *, include_ignore: bool = False) -> dict[int, np.ndarray]:
        """``{obj_id: bool [H, W]}`` for one frame."""
        return {int(self.obj_id[r]): self.mask(r) for r in self.rows_at(frame)
                if include_ignore or not self.is_ignore[r]}

    def check_size(self, height: int, width: int) -> None:
        """Raise ValueError (file, line) if any row's mask size differs from the image size."""
        bad = np.nonzero((self.height != height) | (self.width != width))[0]
        if bad.size:
            r = int(bad[0])
            raise ValueError(f"{self.path}:{int(self.line[r])}: RLE size {int(self.height[r])}×{int(self.width[r])} "
                             f"disagrees with the image size {height}×{width}")

    def validate(self) -> None:
        """Decode every row's run lengths and check they cover H·W (errors name file and line)."""
        for r in range(len(self)):
            try:
                total = int(rle_counts(self.rle[r]).sum())
            except ValueError as exc:
                raise ValueError(f"{self.path}:{int(self.line[r])}: {exc}") from None
            if total != int(self.height[r]) * int(self.width[r]):
                raise ValueError(f"{self.path}:{int(self.line[r])}: RLE covers {total} pixels but the row says "
                                 f"{int(self.height[r])}×{int(self.width[r])}")


def read_mots_txt(path) -> MotsMasks:
    """Read ``instances_txt/SSSS.txt`` (6 fields a line; errors name file and line)."""
    lines = read_lines(path, "KITTI-MOTS instances_txt")
    rows, rles, nos = [], [], []
    for no, line in enumerate(lines, 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 6:
            raise ValueError(f"{path}:{no}: expected 6 fields (frame obj_id class_id h w rle), got {len(tok)}")
        vals = [parse_int(t, path, no, name) for t, name in zip(tok[:5], ("frame", "obj_id", "class_id", "height",
                                                                           "width"))]
        if vals[3] <= 0 or vals[4] <= 0:
            raise ValueError(f"{path}:{no}: mask size {vals[3]}×{vals[4]} is not positive")
        rows.append(vals)
        rles.append(tok[5])
        nos.append(no)
    a = np.array(rows, dtype=np.int64).reshape(-1, 5)
    return MotsMasks(frame=a[:, 0], obj_id=a[:, 1], class_id=a[:, 2], height=a[:, 3], width=a[:, 4], rle=rles,
                     line=np.array(nos, dtype=np.int64), path=Path(path))


def read_mots_png(path) -> np.ndarray:
    """``instances/SSSS/NNNNNN.png`` → int64 ``[H, W]`` object ids (class·1000 + instance; 0 background)."""
    import cv2

    p = require_file(path, "KITTI-MOTS instance png")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{p}: cannot decode png")
    if img.ndim != 2:
        raise ValueError(f"{p}: expected a single-channel uint16 png, got shape {img.shape}")
    return img.astype(np.int64)


def read_mots_png_folder(folder) -> MotsMasks:
    """All ``NNNNNN.png`` of ``instances/SSSS`` → MotsMasks (each instance re-encoded as COCO RLE)."""
    folder = Path(folder)
    files = numbered_files(folder, ".png")
    rows, rles = [], []
    for frame, f in files.items():
        ids = read_mots_png(f)
        h, w = ids.shape
        for oid in np.unique(ids):
            if oid == 0:
                continue
            rows.append((frame, int(oid), int(oid) // 1000, h, w))
            rles.append(encode_rle(ids == oid))
    a = np.array(rows, dtype=np.int64).reshape(-1, 5)
    return MotsMasks(frame=a[:, 0], obj_id=a[:, 1], class_id=a[:, 2], height=a[:, 3], width=a[:, 4], rle=rles,
                     line=np.zeros(len(rows), dtype=np.int64), path=folder)
