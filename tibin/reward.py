"""The HHPPO reward (paper 2.3.3): step reward Eq. 6 with the penalties of Eq. 7, episode Eq. 4.

All constants are those of the paper's Table 1. :class:`RewardFn` works on NumPy arrays and on
torch tensors alike (batched over bins), so the env and the reference use one implementation.

Eq. 6 (``S_score`` and ``waste`` from the engine; ``kind`` 0 = front, 1 = right, 2 = other)::

    S_i = rho * S_score - mu * waste_i          if kind in (0, 1)
    S_i = omega * S_{i-1} + tau * S_score       if kind == 2
    S_i = S_i - penalty                         (Eq. 7: 5 = other orientation, 10 = other point)

Eq. 4, given at the step that closes the bin (added to that step's ``S_i``)::

    R_total = gamma * mean(S_i) - beta * waste_first - beta * (sigma - S_ratio)     (default)
    R_total = gamma * mean(S_i) + beta * waste_first + beta * (sigma - S_ratio)     ("literal")

``waste_first`` is the share of the floor left unoccupied at the end, in percent, and ``S_ratio``
the utilization in percent (Eq. 5). The paper prints Eq. 4 with ``+`` signs, which *rewards*
an empty floor and a low utilization; tibin defaults to the signs that penalise them and keeps
the printed form as ``eq4_signs="literal"``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# paper Table 1
RHO = 0.7
"""Weight of the placement score for the front / right points (Eq. 6, Table 1)."""
MU = 0.3
"""Weight of the wasted cells for the front / right points (Eq. 6, Table 1)."""
TAU = 0.2
"""Weight of the placement score for the other points (Eq. 6, Table 1)."""
OMEGA = 0.8
"""Weight of the previous step's score for the other points (Eq. 6, Table 1)."""
BETA = 0.2
"""Weight of the floor waste and utilization terms (Eq. 4, Table 1)."""
GAMMA = 0.6
"""Weight of the mean step score (Eq. 4, Table 1; 2 * beta + gamma = 1)."""
SIGMA = 80.0
"""Standard for space utilization in percent (Eq. 4, Table 1)."""

EQ4_SIGNS = ("penalise", "literal")


def _where(cond, a, b):
    if isinstance(cond, np.ndarray) or np.isscalar(cond):
        return np.where(cond, a, b)
    import torch

    return torch.where(cond, a, b)


@dataclass(frozen=True)
class RewardFn:
    """Eq. 4, 6 and 7 with replaceable constants; subclass or replace to change the reward.

    ``score_scale`` multiplies ``S_score`` and ``waste`` before Eq. 6 (1.0 = the paper).
    """

    rho: float = RHO
    mu: float = MU
    tau: float = TAU
    omega: float = OMEGA
    beta: float = BETA
    gamma: float = GAMMA
    sigma: float = SIGMA
    eq4_signs: str = "penalise"
    score_scale: float = 1.0

    def __post_init__(self):
        if self.eq4_signs not in EQ4_SIGNS:
            raise ValueError(f"eq4_signs must be one of {EQ4_SIGNS}, got {self.eq4_signs!r}")

    def step(self, s_score, waste, kind, penalty, prev_s, volume_fraction=None, waste_fraction=None):
        """``S_i`` of Eq. 6 minus the Eq. 7 penalty (float64 arrays / tensors, batched).
        ``volume_fraction`` (the item's share of the container) and ``waste_fraction`` (the
        cells wasted under it, as a share of the container) are unused here."""
        s_score = s_score * self.score_scale
        waste = waste * self.score_scale
        near = self.rho * s_score - self.mu * waste
        other = self.omega * prev_s + self.tau * s_score
        return _where(kind == 2, other, near) - penalty

    def episode(self, sum_s, num_items, waste_first_pct, s_ratio_pct):
        """``R_total`` of Eq. 4 from the sum of ``S_i`` over ``num_items`` placements."""
        if isinstance(num_items, np.ndarray) or np.isscalar(num_items):
            n = np.maximum(num_items, 1)
        else:
            n = num_items.clamp(min=1)
        sign = -1.0 if self.eq4_signs == "penalise" else 1.0
        return (
            self.gamma * (sum_s / n)
            + sign * self.beta * waste_first_pct
            + sign * self.beta * (self.sigma - s_ratio_pct)
        )


@dataclass(frozen=True)
class UtilizationReward(RewardFn):
    """Not the paper's: each step earns the placed item's share of the container in percent
    (so an episode's return is its utilization, Eq. 5) minus the Eq. 7 penalty scaled by
    ``penalty_scale``; no episode bonus. A dense, well-scaled reward for PPO baselines."""

    penalty_scale: float = 0.1

    def step(self, s_score, waste, kind, penalty, prev_s, volume_fraction=None, waste_fraction=None):
        return 100.0 * volume_fraction - self.penalty_scale * penalty

    def episode(self, sum_s, num_items, waste_first_pct, s_ratio_pct):
        return 0.0 * sum_s


@dataclass(frozen=True)
class SpaceReward(UtilizationReward):
    """Not the paper's: :class:`UtilizationReward` less the cells the placement wastes under the
    item, both in percent of the container: ``100 * (volume - waste) / V`` per step. The item
    volume is the same whatever the action; the waste is what the action decides at once, and
    wasted cells are space no later item can use. The return is the utilization minus the
    share of the container wasted under items (so it still rewards long episodes); train it
    with a discount close to 1 (``--gamma 0.999``), since the end of the episode, the other
    thing an action decides, is hundreds of steps away."""

    def step(self, s_score, waste, kind, penalty, prev_s, volume_fraction=None, waste_fraction=None):
        return 100.0 * (volume_fraction - waste_fraction) - self.penalty_scale * penalty


REWARDS = {"paper": RewardFn, "utilization": UtilizationReward, "space": SpaceReward}
"""Reward functions by name (``--reward`` of the training script)."""
