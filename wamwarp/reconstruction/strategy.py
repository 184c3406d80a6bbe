"""Densify / prune strategy of the fit (3DGS adaptive density control), as an object the loop calls.

The loop reports, after every backward pass, each Gaussian's screen-space positional gradient (approximated
from the world-space one: ``|∂L/∂μ| · z / f`` per pixel, exact for motion parallel to the image plane, × W/2 per
NDC unit as 3DGS measures it) through
:meth:`DensifyPrune.accumulate`; every ``every`` iterations inside ``[start, stop)`` :meth:`DensifyPrune.step`
returns what to do:

* **clone** Gaussians whose mean gradient exceeds ``grad_threshold`` and whose largest scale is at most
  ``dense_fraction`` · extent (under-reconstruction: duplicate in place, the optimiser pulls them apart);
* **split** those above the threshold but larger (over-reconstruction: two children sampled from the
  Gaussian, scales divided by 1.6);
* **prune** Gaussians with opacity below ``min_opacity`` or a world size above ``max_size_fraction`` · extent.

``max_count`` bounds the total: the largest gradients are served first.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["DensifyPrune", "DensifyDecision"]


@dataclass
class DensifyDecision:
    """Index tensors into the current Gaussians: ``clone`` and ``split`` (rows to duplicate / to split) and
    ``keep`` (boolean [N], False = prune; split parents are dropped too)."""

    clone: torch.Tensor
    split: torch.Tensor
    keep: torch.Tensor


class DensifyPrune:
    """Gradient-driven clone/split and opacity/size pruning (module docstring; 3DGS defaults where they apply:
    threshold 2e-4 per NDC unit, dense fraction 0.01, min opacity 0.005)."""

    def __init__(self, *, grad_threshold: float = 2e-4, dense_fraction: float = 0.01, min_opacity: float = 0.005,
                 max_size_fraction: float = 0.1, every: int = 100, start: int = 100, stop: int = 10 ** 9,
                 max_count: int = 400_000, split_factor: float = 1.6):
        if grad_threshold <= 0 or every < 1 or max_count < 1 or not 0 <= min_opacity < 1:
            raise ValueError("DensifyPrune: need grad_threshold > 0, every ≥ 1, max_count ≥ 1, 0 ≤ min_opacity < 1")
        self.grad_threshold, self.dense_fraction = float(grad_threshold), float(dense_fraction)
        self.min_opacity, self.max_size_fraction = float(min_opacity), float(max_size_fraction)
        self.every, self.start, self.stop, self.max_count = int(every), int(start), int(stop), int(max_count)
        self.split_factor = float(split_factor)
        self.grad_sum = torch.zeros(0)
        self.count = torch.zeros(0)

    def reset(self, n: int) -> None:
        self.grad_sum = torch.zeros(n, dtype=torch.float64)
        self.count = torch.zeros(n, dtype=torch.float64)

    def accumulate(self, screen_grad: torch.Tensor, visible: torch.Tensor) -> None:
        """Add one view's screen-space gradient norms ``[N]`` for the ``visible [N] bool`` Gaussians."""
        if self.grad_sum.shape[0] != screen_grad.shape[0]:
            self.reset(screen_grad.shape[0])
        self.grad_sum += torch.where(visible, screen_grad.double(), torch.zeros_like(self.grad_sum))
        self.count += visible.double()

    def due(self, iteration: int) -> bool:
        return self.start <= iteration < self.stop and iteration % self.every == 0

    def step(self, *, scales: torch.Tensor, opacity: torch.Tensor, extent: float,
             protect: torch.Tensor | None = None) -> DensifyDecision:
        """Decide on ``N`` Gaussians from their activated ``scales [N, 3]`` (m) and ``opacity [N]``.

        ``protect [N] bool`` marks Gaussians never pruned for size (e.g. the far field, large by design)."""
        n = scales.shape[0]
        if self.grad_sum.shape[0] != n:
            self.reset(n)
        mean_grad = self.grad_sum / self.count.clamp_min(1)
        big = scales.max(1).values > self.dense_fraction * extent
        hot = mean_grad > self.grad_threshold
        room = max(self.max_count - n, 0)
        cand = torch.nonzero(hot).flatten()
        if cand.numel() > room:
            cand = cand[torch.argsort(mean_grad[cand], descending=True)[:room]]
        clone = cand[~big[cand]]
        split = cand[big[cand]]
        keep = opacity >= self.min_opacity
        too_big = scales.max(1).values > self.max_size_fraction * extent
        if protect is not None:
            too_big &= ~protect
        keep &= ~too_big
        keep[split] = False
        self.reset(n)
        return DensifyDecision(clone=clone, split=split, keep=keep)
