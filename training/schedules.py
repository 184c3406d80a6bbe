"""Learning-rate schedules (paper, implementation details): linear warm-up, then cosine decay to a floor."""

from __future__ import annotations

import math

__all__ = ["warmup_cosine"]


def warmup_cosine(step: int, *, total_steps: int, warmup_steps: int, peak: float, floor_ratio: float = 0.1) -> float:
    """Learning rate at optimiser step ``step`` (0-based).

    Linear warm-up from peak/warmup_steps to ``peak`` over ``warmup_steps`` steps, then cosine decay from ``peak``
    to ``floor_ratio · peak`` at the last step (``total_steps − 1``).
    """
    if total_steps <= 0 or warmup_steps < 0 or not peak > 0 or not 0 <= floor_ratio <= 1:
        raise ValueError(f"warmup_cosine: bad schedule (total={total_steps}, warmup={warmup_steps}, peak={peak}, "
                         f"floor_ratio={floor_ratio}; the floor must lie in [0, 1] so the rate stays ≥ 0)")
    if step < warmup_steps:
        return peak * (step + 1) / warmup_steps
    decay = max(1, total_steps - 1 - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay)
    floor = floor_ratio * peak
    return floor + 0.5 * (peak - floor) * (1.0 + math.cos(math.pi * progress))
