"""Per-round schedules of the exploration rate ε and the local learning rate (pure python).

The global server computes ε for its explorers and each cluster head the learning rate of its
round's local updates, both from the round index alone, so a resumed run continues them exactly.
"""

from __future__ import annotations

import math

from fedhub.rl.policy import linear_epsilon

EPS_SCHEDULES = ("linear", "exponential")
LR_SCHEDULES = ("constant", "linear", "cosine")


def epsilon_at(round: int, start: float = 1.0, end: float = 0.05, decay_rounds: int = 100,
               schedule: str = "linear") -> float:
    """ε of a round: "linear" (`policy.linear_epsilon`: straight from ``start`` to ``end`` at
    ``decay_rounds``, then held) or "exponential": ε = end + (start - end) · 100^(-round /
    decay_rounds), the gap to ``end`` shrinking by a constant factor per round to 1 % of itself
    at ``decay_rounds`` (earlier exploitation, a long tail of exploration)."""
    if schedule == "linear":
        return linear_epsilon(round, start, end, decay_rounds)
    if schedule != "exponential":
        raise ValueError(f"explore.eps_schedule {schedule!r} unknown; allowed: {EPS_SCHEDULES}")
    if decay_rounds <= 0:
        return float(end)
    return float(end + (start - end) * 100.0 ** (-max(round, 0) / decay_rounds))


def lr_at(round: int, rounds: int, lr: float, lr_end: float, schedule: str = "constant") -> float:
    """The local learning rate of a round: "constant" (``lr``), or annealed from ``lr`` at round
    0 to ``lr_end`` at the last round, "linear" or "cosine" (half a cosine period)."""
    if schedule == "constant":
        return float(lr)
    if schedule not in LR_SCHEDULES:
        raise ValueError(f"dqn.lr_schedule {schedule!r} unknown; allowed: {LR_SCHEDULES}")
    frac = min(max(round / max(rounds - 1, 1), 0.0), 1.0)
    if schedule == "cosine":
        frac = 0.5 * (1.0 - math.cos(math.pi * frac))
    return float(lr + frac * (lr_end - lr))
