"""Action features: what every candidate placement looks like to a policy.

One ``(B, A, num_features)`` float32 tensor per step (the first ``num_features`` of
:data:`FEATURE_NAMES`, :data:`DEFAULT_NUM_FEATURES` unless asked), for the 6 HHPPO actions
(:func:`action_features`) or the ``K`` grid actions (:func:`grid_action_features`), from the
engine's candidate records and one launch of ``kernels.footprint_measures`` (the surface change,
the ``stable`` rule's safe area and the room for large boxes). The env's observation, the
heuristics that score candidates (``grid-flat``, ``grid-safe``, ``grid-room``), the agent's
model and prior, and the robot all use these, so they all see the same numbers.
:func:`linear_score` is the weighted sum those heuristics and the agent's prior take;
:data:`FLAT_WEIGHTS` are ``grid-flat``'s tuned weights, :data:`SAFE_WEIGHTS` ``grid-safe``'s.
"""

from __future__ import annotations

import torch

from . import kernels
from .types import NUM_ACTIONS, TICKS_PER_CELL

FEATURE_NAMES = (
    "feasible",
    "x",  # / L
    "y",  # / W
    "z",  # / H (resting height)
    "size_x",  # oriented size a / L
    "size_y",  # b / W
    "size_z",  # c / H
    "waste",  # wasted cells under the item / item volume
    "residual_class",  # 0 = no residual, 0.5 = available, 1 = wasted (priority sorting)
    "residual_waste",  # wasted residual volume / container volume
    "score",  # S_score / (item volume * (L + W + H + 3))
    "rank",  # feasible candidates ranked before / feasible candidates (0 = ep-priority choice)
    "gap_change",  # change of the 1-cell-wide gap volume next to the item / item volume
    "bump_change",  # change of the height map's bumpiness around the item / (side sum * H)
    "safe_share",  # the stable rule's safe load rectangle of the placed item / its footprint
    "room_share",  # room for large boxes left by the placement (tibin.reference.room_share)
)
NUM_FEATURES = len(FEATURE_NAMES)
#: the features the env observes, new agents read and the heuristics compute unless more are
#: asked for: all but ``room_share``, whose measure visits every cell of the bin for every box
#: size up to half the bin (measured in session 18: ``grid-room`` decides in 1.2-2 times
#: ``grid-flat``'s time on ``pct``, 10-16 times on ``paper-m1``'s 40 x 30 bin)
DEFAULT_NUM_FEATURES = NUM_FEATURES - 1
#: the features of agents trained before ``safe_share`` existed: they read the first 14
#: (:class:`tibin.policy.model.ActorCritic`'s ``num_features``)
LEGACY_NUM_FEATURES = 14
_SAFE = FEATURE_NAMES.index("safe_share")  # the last two features, computed only when asked for
_ROOM = FEATURE_NAMES.index("room_share")


def action_features(
    engine, idx: torch.Tensor | None = None, num_features: int = DEFAULT_NUM_FEATURES
) -> torch.Tensor:
    """``(B, 6, num_features)`` float32 features of the 6 HHPPO actions after ``engine.show``
    (the first ``num_features`` of :data:`FEATURE_NAMES`: a model that reads fewer does not pay
    for the rest), for the bins ``idx`` only when given. The env's observation and the trained
    policy (:mod:`tibin.policy`) both use it."""
    eng = engine
    rows = torch.arange(engine.num_bins, device=engine.device) if idx is None else idx
    slot = eng.action_slot[rows].long().clamp(min=0)  # (n, 6)
    ori = (torch.arange(NUM_ACTIONS, device=engine.device) % 2).expand(len(rows), NUM_ACTIONS)
    cand = eng.cand[rows[:, None], slot, ori]  # (n, 6, 5)
    feas = eng.action_feasible[rows].bool()
    pos = eng.state.ep_pos[rows[:, None], slot][..., :2]  # (n, 6, 2)
    rank, count = eng.action_rank[rows], eng.num_feasible[rows]
    return _candidate_features(eng, rows, feas, pos, ori, cand, rank, count, num_features)


def grid_action_features(
    engine, idx: torch.Tensor | None = None, num_features: int = DEFAULT_NUM_FEATURES
) -> torch.Tensor:
    """``(B, K, num_features)`` float32 features of the ``K`` grid actions after
    ``engine.show`` and ``engine.show_grid`` (the first ``num_features`` of the same
    :data:`FEATURE_NAMES`; ``rank`` is the priority sorting over the grid candidates), for the
    bins ``idx`` only when given."""
    eng = engine
    rows = torch.arange(engine.num_bins, device=engine.device) if idx is None else idx
    pos = eng.grid_pos[rows]
    cand = eng.grid_cand[rows]
    feas = cand[..., kernels.CAND_FEASIBLE].bool()
    ori = pos[..., 2].long().clamp(min=0)
    return _candidate_features(
        eng,
        rows,
        feas,
        pos[..., :2].clamp(min=0),
        ori,
        cand,
        eng.grid_rank[rows],
        eng.grid_count[rows],
        num_features,
    )


def grid_room_share(engine) -> torch.Tensor:
    """``(B, K)`` float32: the ``room_share`` feature of the grid actions alone (0 where
    infeasible), without the other features (``grid-room`` weighs no ``safe_share``)."""
    pos, cand = engine.grid_pos, engine.grid_cand
    feas = cand[..., kernels.CAND_FEASIBLE].bool()
    rows = torch.arange(engine.num_bins, device=engine.device)
    x, y, a, b, c = _footprints(engine, rows, pos[..., :2].clamp(min=0), pos[..., 2].long().clamp(min=0))
    m = engine.footprint_measures(_records(engine, x, y, a, b, c, cand, feas), kernels.MEASURE_ROOM, rows)
    return m[..., kernels.MS_ROOM].contiguous()


def _footprints(eng, rows, pos, ori):
    """``(x, y, a, b, c)`` of candidates at ``pos`` ``(n, A, 2)`` in orientation ``ori``
    ``(n, A)`` for the items of bins ``rows``: int32 corners, float32 oriented sides."""
    pos_cells = pos.to(torch.int32)
    items = eng.items[rows].to(torch.float32)
    l, w, h = items[:, 0:1], items[:, 1:2], items[:, 2:3]
    a = torch.where(ori == 0, l, w)
    b = torch.where(ori == 0, w, l)
    return pos_cells[..., 0], pos_cells[..., 1], a, b, h.expand_as(a)


def _records(eng, x, y, a, b, c, cand, feas) -> torch.Tensor:
    """The footprint records (``kernels.FP_*``) of :func:`_footprints`' candidates resting at
    ``cand[..., CAND_Z]``, valid where ``feas`` (:meth:`~tibin.engine.PackingEngine.footprint_records`)."""
    z = cand[..., kernels.CAND_Z]
    return eng.footprint_records(x, y, a, b, z, z + c.to(torch.int32), feas)


def _candidate_features(eng, rows, feas, pos, ori, cand, rank, num_feasible, num_features) -> torch.Tensor:
    """The first ``num_features`` :data:`FEATURE_NAMES` of ``A`` candidates per bin of ``rows``:
    ``feas`` ``(n, A)``, ``pos`` ``(n, A, 2)`` footprint corners, ``ori`` ``(n, A)``, ``cand``
    ``(n, A, 5)`` records (``kernels.CAND_*``), ``rank`` ``(n, A)``, ``num_feasible`` ``(n,)``.
    ``safe_share`` and ``room_share`` (the last two) are measured only when asked for (the
    room visits the whole bin for each candidate); all the measures come from one launch."""
    if not 1 <= num_features <= NUM_FEATURES:
        raise ValueError(f"num_features must be in 1..{NUM_FEATURES}, got {num_features}")
    spec = eng.spec
    L, W, H = spec.container_dims
    x, y, a, b, c = _footprints(eng, rows, pos, ori)
    pos = pos.to(torch.float32)
    vol = (a * b * c).clamp(min=1.0)
    key = cand[..., kernels.CAND_KEY].to(torch.float32)
    num_feasible = num_feasible.clamp(min=1).to(torch.float32)
    f = torch.stack(
        [
            feas.to(torch.float32),
            pos[..., 0] / L,
            pos[..., 1] / W,
            cand[..., kernels.CAND_Z].to(torch.float32) / H,
            a / L,
            b / W,
            c / H,
            cand[..., kernels.CAND_WASTE].to(torch.float32) / vol,
            torch.where(key > 1, 1.0, key * 0.5),
            (key - 1).clamp(min=0) / spec.volume,
            cand[..., kernels.CAND_SCORE].to(torch.float32) / (vol * (L + W + H + 3)),
            rank.to(torch.float32) / num_feasible[:, None],
        ],
        dim=-1,
    )
    which = kernels.MEASURE_SURFACE
    which |= kernels.MEASURE_SAFE if num_features > _SAFE else 0
    which |= kernels.MEASURE_ROOM if num_features > _ROOM else 0
    m = eng.footprint_measures(_records(eng, x, y, a, b, c, cand, feas), which, rows)  # one launch
    parts = [f, m[..., kernels.MS_GAP] / vol, m[..., kernels.MS_BUMP] / ((a + b) * H)]
    if num_features > _SAFE:
        parts.append(m[..., kernels.MS_SAFE_AREA] / (a * b * TICKS_PER_CELL**2).clamp(min=1.0))
    if num_features > _ROOM:
        parts.append(m[..., kernels.MS_ROOM])
    f = torch.cat([parts[0], torch.stack(parts[1:], dim=-1)], dim=-1)[..., :num_features]
    mask = feas[..., None]
    f = torch.where(mask, f, 0.0)
    r = FEATURE_NAMES.index("rank")
    if num_features > r:
        f[..., r] = torch.where(feas, f[..., r], 1.0)
    return f


#: ``grid-flat``'s weights over :data:`FEATURE_NAMES` (the score of a grid candidate
#: is the weighted sum of its features; the lowest wins; features not named weigh 0). Found by
#: a cross-entropy search over these ten weights (24 samples x 12 rounds, the mean
#: utilization of 300 sequences of the ``zhao2021-cut1`` generator with random ties, seed 0,
#: ``corners`` selection), rounded to 2 decimals: ``python benchmarks/tune_grid_score.py
#: --cut-order height``. They keep the
#: surface flat (``bump_change``, ``gap_change``) and waste little; they carry over to
#: ``paper-m1`` and ``paper-m2`` (benchmarks/README.md, "Measured here: heuristics"), less to ``pct`` and RS.
FLAT_WEIGHTS = {
    "x": 0.05,
    "y": -3.02,
    "z": 30.31,
    "waste": 51.29,
    "residual_class": 10.55,
    "residual_waste": -16.64,
    "score": -18.99,
    "rank": 8.08,
    "gap_change": 71.2,
    "bump_change": 164.76,
}


def weight_vector(weights: dict[str, float]) -> torch.Tensor:
    """``(NUM_FEATURES,)`` float32 vector of named feature weights (ValueError on a bad name)."""
    unknown = sorted(set(weights) - set(FEATURE_NAMES))
    if unknown:
        raise ValueError(f"unknown feature(s) {', '.join(unknown)}; features: {', '.join(FEATURE_NAMES)}")
    return torch.tensor([float(weights.get(n, 0.0)) for n in FEATURE_NAMES], dtype=torch.float32)


def linear_score(features: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``(..., F) -> (...)``: the features' weighted sum, taken term by term in feature order
    (float32), so that the heuristic, the agent's prior and the weight search all compute the
    same numbers (a matrix product may round differently and break near-ties otherwise)."""
    score = torch.zeros(features.shape[:-1], dtype=features.dtype, device=features.device)
    for i in range(features.shape[-1]):
        score = score + weights[i] * features[..., i]
    return score


#: ``grid-safe``'s weights: :data:`FLAT_WEIGHTS` and a preference for placements whose top can
#: carry loads under the ``stable`` rule (``safe_share``, weighed 100 per whole footprint). The
#: one weight was chosen by a line search on ``paper-m1`` under ``stable`` (60 episodes of item
#: seed 1, not the held-out seed 10000; 128 ``bottom-left`` candidates): 0 / 50 / 75 / 100 /
#: 125 / 150 / 200 / 400 packed 86.2 / 86.9 / 87.2 / 87.4 / 86.9 / 86.2 / 86.1 / 84.6 %
#: (docs/experiments.md, "grid-safe").
SAFE_WEIGHTS = {**FLAT_WEIGHTS, "safe_share": -100.0}
