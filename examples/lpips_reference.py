"""LPIPS against the reference repository's example (richzhang/PerceptualSimilarity, test_network.py).

    python examples/lpips_reference.py IMGS_DIR      # the folder holding ex_ref.png, ex_p0.png, ex_p1.png

The reference prints ``Distances: (0.722, 0.138)`` for AlexNet-LPIPS v0.1. The images are not part of this
repository; take them from a checkout of the reference.
"""

import sys
from pathlib import Path

import cv2
import numpy as np

from wamwarp.metrics import lpips


def load(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        sys.exit(f"{path}: not a readable image")
    return img[..., ::-1].astype(np.float32) / 255.0


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    root = Path(sys.argv[1])
    ref, p0, p1 = (load(root / f"ex_{n}.png") for n in ("ref", "p0", "p1"))
    print(f"Distances: ({lpips(ref, p0):.3f}, {lpips(ref, p1):.3f})   [reference: (0.722, 0.138)]")
    print(f"           ({lpips(ref, p0):.6f}, {lpips(ref, p1):.6f})")


if __name__ == "__main__":
    main()
