"""Heuristic baselines behind one :class:`Policy` interface, batched over many bins.

A policy looks at a :class:`~tibin.engine.PackingEngine` after ``engine.show(items)`` and
returns a :class:`Decision` for every bin: either HHPPO ``actions`` (``(B,)`` in 0..5, placed
with ``engine.place``) or ``targets`` (``(B, 3)`` = ``x, y, orientation``, placed with
``engine.place_at``), plus which bins are *closed* (their item fits nowhere for this policy).
The trained PPO agent implements the same interface.

=================  ==========================================================================
``ep-priority``    the paper's heuristic alone: every extreme point x orientation ranked by
                   the priority sorting of Algorithm 1 (key), ties by the DBLF score
                   (higher first), then slot, then orientation.
``dblf``           the highest DBLF score ``S_score`` over every feasible EP candidate.
``first-fit``      Crainic's extreme points in insertion order (``ep_birth``): the oldest
                   point that takes the item, orientation 0 before 1.
``heightmap-min``  Wang & Hauser's height-map minimisation: the candidate that leaves the lowest
                   height-map sum. That sum grows by ``volume + waste``, and the volume is the
                   same in both orientations, so this is the least waste, ties by lowest
                   ``z``, then ``x``, then ``y``.
``dbl-grid``       deepest-bottom-left over *every* footprint position of the grid, not only
                   extreme points: lowest ``z``, then ``x``, then ``y``. Closes a bin only when
                   no grid position takes the item.
``grid-priority``  the priority sorting of ``ep-priority`` over the *grid actions* (every
                   bottom-left footprint of the grid, :data:`~tibin.types.GRID_SELECTIONS`)
                   instead of the extreme points: lowest key, then highest DBLF score, then
                   lowest ``x, y``, orientation. Not in the paper; the fixed rule of grid mode.
``grid-flat``      the grid candidate (bottom-left footprints) with the lowest weighted sum of
                   its action features (:data:`FLAT_WEIGHTS`: flat surface, little waste,
                   low), a tuned linear rule. Not in the paper.
``grid-safe``      ``grid-flat`` that also prefers placements whose top can carry loads under
                   the ``stable`` rule (:data:`SAFE_WEIGHTS`: ``safe_share``); for robots,
                   which plan with ``stable``. Not in the paper.
``grid-room``      ``grid-flat`` that first keeps room for large boxes: the candidate that
                   leaves the largest :func:`~tibin.reference.room_share` (the
                   volume-weighted share of boxes up to half the container that still fit
                   on a flat spot), ties by ``grid-flat``'s score. For settings whose items
                   reach half the bin (``pct``), where the episode ends at the first large
                   item that fits nowhere. Not in the paper.
``random``         uniform among the feasible EP candidates (seeded; unlike the others its
                   choices depend on the number of bins, which share one generator).
=================  ==========================================================================
"""

from __future__ import annotations

import torch

from . import kernels
from .decision import Decision, Policy
from .features import (
    FLAT_WEIGHTS,
    SAFE_WEIGHTS,
    grid_action_features,
    grid_room_share,
    linear_score,
    weight_vector,
)
from .setting import DEFAULT_GRID_ACTIONS

_INF = torch.iinfo(torch.int64).max


class CandidatePolicy(Policy):
    """Picks, per bin, the feasible (EP slot, orientation) candidate with the lowest ``rank``."""

    def rank(self, engine) -> torch.Tensor:
        """``(B, E, 2)`` int64 ranking of every candidate (lower is better)."""
        raise NotImplementedError

    def act(self, engine, mask: torch.Tensor) -> Decision:
        cand = engine.cand
        feasible = cand[..., kernels.CAND_FEASIBLE].bool()
        r = torch.where(feasible, self.rank(engine), _INF)
        B, E, _ = r.shape
        best = torch.argmin(r.reshape(B, E * 2), dim=1)  # first minimum: lowest slot, then ori
        slot = best // 2
        ori = best % 2
        pos = engine.state.ep_pos[torch.arange(B, device=r.device), slot]
        targets = torch.stack([pos[:, 0], pos[:, 1], ori.to(torch.int32)], dim=1).to(torch.int32)
        return Decision(closed=engine.any_feasible == 0, targets=targets)


class EPPriority(CandidatePolicy):
    name = "ep-priority"

    def rank(self, engine):
        cand = engine.cand  # convert only the fields used: the whole tensor is ~10 MB
        return (cand[..., kernels.CAND_KEY].to(torch.int64) << 32) + (
            (1 << 31) - cand[..., kernels.CAND_SCORE].to(torch.int64)
        )


class DBLF(CandidatePolicy):
    name = "dblf"

    def rank(self, engine):
        return -engine.cand[..., kernels.CAND_SCORE].to(torch.int64)


class FirstFit(CandidatePolicy):
    name = "first-fit"

    def rank(self, engine):
        birth = engine.state.ep_birth.to(torch.int64)
        return (birth[:, :, None] * 2) + torch.arange(2, device=birth.device)


class HeightmapMin(CandidatePolicy):
    name = "heightmap-min"

    def rank(self, engine):
        cand = engine.cand.to(torch.int64)
        pos = engine.state.ep_pos.to(torch.int64)[:, :, None, :]
        return (
            (cand[..., kernels.CAND_WASTE] << 30)
            + (cand[..., kernels.CAND_Z] << 20)
            + (pos[..., 0] << 10)
            + pos[..., 1]
        )


class RandomPolicy(CandidatePolicy):
    name = "random"

    def __init__(self):
        self._gen = torch.Generator()
        self._gen.manual_seed(0)

    def reset(self, num_bins: int, seed: int = 0) -> None:
        self._gen.manual_seed(int(seed))

    def rank(self, engine):
        shape = engine.cand.shape[:3]
        return torch.randint(0, 1 << 62, shape, generator=self._gen, dtype=torch.int64).to(engine.device)


class DBLGrid(Policy):
    name = "dbl-grid"

    def act(self, engine, mask):
        targets = engine.best_grid_positions(mask)
        return Decision(closed=targets[:, 0] < 0, targets=targets)


class GridPriority(Policy):
    name = "grid-priority"

    def __init__(self, grid_actions: int = DEFAULT_GRID_ACTIONS, grid_selection: str = "bottom-left"):
        self.grid_actions = grid_actions
        self.grid_selection = grid_selection

    def act(self, engine, mask):
        engine.enable_grid(self.grid_actions, self.grid_selection)
        count = engine.show_grid(mask)
        targets, _ = engine.grid_targets()
        return Decision(closed=count == 0, targets=targets)


class GridScore(Policy):
    """The feasible grid candidate with the lowest :func:`linear_score` of its features (ties:
    the first in the candidates' x, y, orientation order); with ``room_first``, among those that
    leave the most room for large boxes only (the ``room_share`` feature). It computes the
    features up to the last it weighs, and ``room_share`` alone with ``room_first``."""

    name = "grid-score"

    def __init__(
        self,
        weights: dict[str, float],
        grid_actions: int = DEFAULT_GRID_ACTIONS,
        grid_selection: str = "bottom-left",
        room_first: bool = False,
    ):
        self.weights = weight_vector(weights)
        self.grid_actions = grid_actions
        self.grid_selection = grid_selection
        self.room_first = bool(room_first)
        weighed = torch.nonzero(self.weights).flatten()  # the features it reads: to the last weighed
        self.num_features = int(weighed.max()) + 1 if len(weighed) else 1

    def act(self, engine, mask):
        engine.enable_grid(self.grid_actions, self.grid_selection)
        count = engine.show_grid(mask)
        features = grid_action_features(engine, num_features=self.num_features)
        if self.weights.device != features.device:  # moved once, not every step
            self.weights = self.weights.to(features.device)
        score = linear_score(features, self.weights[: self.num_features])
        feasible = engine.grid_cand[..., kernels.CAND_FEASIBLE] > 0
        if self.room_first:
            room = grid_room_share(engine)
            most = torch.where(feasible, room, -1.0).amax(dim=1, keepdim=True)
            feasible = feasible & (room == most)  # one kernel computes each share: equal counts, equal floats
        best = torch.where(feasible, score, torch.inf).argmin(dim=1)
        targets = engine.grid_pos[torch.arange(engine.num_bins, device=engine.device), best]
        return Decision(closed=count == 0, targets=targets.contiguous())


class GridFlat(GridScore):
    name = "grid-flat"

    def __init__(self, grid_actions: int = DEFAULT_GRID_ACTIONS, grid_selection: str = "bottom-left"):
        super().__init__(FLAT_WEIGHTS, grid_actions, grid_selection)


class GridSafe(GridScore):
    name = "grid-safe"

    def __init__(self, grid_actions: int = DEFAULT_GRID_ACTIONS, grid_selection: str = "bottom-left"):
        super().__init__(SAFE_WEIGHTS, grid_actions, grid_selection)


class GridRoom(GridScore):
    name = "grid-room"

    def __init__(self, grid_actions: int = DEFAULT_GRID_ACTIONS, grid_selection: str = "bottom-left"):
        super().__init__(FLAT_WEIGHTS, grid_actions, grid_selection, room_first=True)


HEURISTICS = {
    p.name: p
    for p in (
        EPPriority,
        DBLF,
        FirstFit,
        HeightmapMin,
        DBLGrid,
        GridPriority,
        GridFlat,
        GridSafe,
        GridRoom,
        RandomPolicy,
    )
}
"""Name -> policy class of every heuristic baseline."""
