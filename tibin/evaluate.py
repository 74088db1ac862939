"""Evaluate a policy on item sequences with many bins in parallel, and summarise like the paper.

:func:`evaluate` packs the sequences ``indices`` of an :class:`~tibin.items.ItemSource` (episode
``k`` packs sequence ``k`` whatever the number of bins) with a :class:`~tibin.heuristics.Policy`
and records every placement. Utilization is recomputed from the recorded placements and
checked against the engine's counter. :func:`summary` gives the rows of the paper's Tables 3
and 4 (highest, top 5 %, average, bottom 5 %, lowest); :func:`results_dict` the JSON schema of
``tibin eval --out``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from . import kernels
from .decision import apply_decision
from .types import ContainerSpec


@dataclass
class EpisodeRecord:
    index: int
    utilization: float
    num_items: int
    placements: list[dict] = field(default_factory=list)
    unplaced_item: list[int] | None = None


@dataclass
class EvalResult:
    policy: str
    episodes: list[EpisodeRecord]
    seconds: float
    num_placements: int

    @property
    def ms_per_placement(self) -> float:
        """Wall time per placement with all bins working together, in ms."""
        return 1e3 * self.seconds / max(self.num_placements, 1)


def evaluate(
    spec: ContainerSpec,
    source,
    policy,
    indices: Sequence[int],
    num_bins: int = 64,
    seed: int = 0,
    taichi_arch: str = "cpu",
    device: str = "cpu",
    progress: Callable[[int], None] | None = None,
) -> EvalResult:
    """Pack the sequences ``indices`` of ``source`` with ``policy``; one episode per sequence.

    An episode ends when the current item fits nowhere (for this policy) or the sequence ends;
    its bin then starts the next pending sequence. ``progress(n)`` is called as episodes end.
    ``indices`` may be a ``range`` (it is not copied into a list then).

    Placement ``j`` of an episode is item ``j`` of its sequence (an episode places a prefix of
    it, in order); when ``source.masses(k)`` gives masses (an item file with masses), each
    placement records its item's ``mass_kg`` too. The engine never sees masses.
    """
    from .engine import PackingEngine

    indices = indices if isinstance(indices, range) else list(indices)
    if not indices:
        raise ValueError("no episodes to evaluate")
    B = max(1, min(int(num_bins), len(indices)))
    engine = PackingEngine(spec, B, device=device, taichi_arch=taichi_arch)
    policy.reset(B, seed)
    started = [0]  # episodes indices[: started[0]] have been started
    seqs: list[np.ndarray | None] = [None] * B
    masses_of = getattr(source, "masses", None)  # sources outside tibin.items may lack it
    masses: list[np.ndarray | None] = [None] * B  # kg, parallel to ``seqs``; None: uniform density
    ptr = [0] * B
    episode_of = [-1] * B
    records: dict[int, EpisodeRecord] = {}
    live = np.zeros(B, dtype=bool)
    volume = spec.volume
    t0 = time.perf_counter()
    num_placements = 0
    finished = [0]

    def start(bins: list[int]) -> None:
        engine.reset(torch.as_tensor(np.isin(np.arange(B), bins)))
        for b in bins:
            k = indices[started[0]]
            started[0] += 1
            seqs[b] = source.sequence(k)
            masses[b] = None if masses_of is None else masses_of(k)
            if masses[b] is not None and np.shape(masses[b]) != (len(seqs[b]),):
                raise ValueError(
                    f"{getattr(source, 'name', 'source')}: sequence {k}: {np.shape(masses[b])} masses "
                    f"for {len(seqs[b])} items"
                )
            ptr[b] = 0
            episode_of[b] = k
            records[k] = EpisodeRecord(k, 0.0, 0)
            live[b] = True

    def finish(b: int, unplaced) -> None:
        rec = records[episode_of[b]]
        placed = sum(int(np.prod(p["size"])) for p in rec.placements)
        if placed != int(engine.placed_volume[b]):
            raise RuntimeError(
                f"episode {rec.index}: recorded volume {placed} != engine {engine.placed_volume[b]}"
            )
        rec.num_items = len(rec.placements)
        rec.utilization = placed / volume
        rec.unplaced_item = None if unplaced is None else [int(v) for v in unplaced]
        live[b] = False
        finished[0] += 1
        if progress is not None:
            progress(finished[0])

    start(list(range(B)))
    while live.any():
        # sequences that ran out end their episodes without an unplaced item
        for b in np.flatnonzero(live):
            if ptr[b] >= len(seqs[b]):
                finish(b, None)
        if live.any():
            items = np.zeros((B, 3), dtype=np.int32)
            for b in np.flatnonzero(live):
                items[b] = seqs[b][ptr[b]]
            mask = torch.as_tensor(live)
            engine.show(torch.as_tensor(items), mask)
            decision = policy.act(engine, mask)
            closed = decision.closed.cpu().numpy() & live
            for b in np.flatnonzero(closed):
                finish(b, items[b])
            live_t = torch.as_tensor(live)
            if bool(live_t.any()):
                apply_decision(engine, decision, live_t)
                rows = engine.placed.cpu().numpy()
                for b in np.flatnonzero(live):
                    r = rows[b]
                    ori = int(r[kernels.PL_ORI])
                    placement = {
                        "item": [int(v) for v in items[b]],
                        "orientation": ori,
                        "position": [int(r[kernels.PL_X]), int(r[kernels.PL_Y]), int(r[kernels.PL_Z])],
                        "size": [int(r[kernels.PL_A]), int(r[kernels.PL_B]), int(r[kernels.PL_C])],
                    }
                    if masses[b] is not None:  # item ptr[b] of the sequence is the one placed
                        placement["mass_kg"] = float(masses[b][ptr[b]])
                    records[episode_of[b]].placements.append(placement)
                    ptr[b] += 1
                    num_placements += 1
        idle = [int(b) for b in np.flatnonzero(~live)]
        pending = len(indices) - started[0]
        if idle and pending:
            start(idle[:pending])
    seconds = time.perf_counter() - t0
    return EvalResult(policy.name, [records[k] for k in indices], seconds, num_placements)


SUMMARY_ROWS = ("highest", "top 5%", "average", "bottom 5%", "lowest")


def summary(values) -> dict[str, float]:
    """Highest, mean of the top 5 %, average, mean of the bottom 5 %, lowest (paper Tables 3,
    4), plus ``std``. The 5 % groups hold at least one episode."""
    v = np.sort(np.asarray(values, dtype=np.float64))[::-1]
    if v.size == 0:
        raise ValueError("no values to summarise")
    k = max(1, int(round(0.05 * len(v))))
    return {
        "highest": float(v[0]),
        "top 5%": float(v[:k].mean()),
        "average": float(v.mean()),
        "bottom 5%": float(v[-k:].mean()),
        "lowest": float(v[-1]),
        "std": float(v.std()),
    }


def format_table(title: str, unit: str, main: dict, main_name: str, other=None, other_name="") -> str:
    """The paper's Table 3 / 4 layout; with ``other``, its column and "Increase x" / "Decrease x"
    (``main - other``)."""
    w = max(16, len(main_name) + 2, len(other_name) + 2)  # names never run together
    head = f"{title:12s}{main_name:>{w}s}"
    if other is not None:
        head = f"{title:12s}{other_name:>{w}s}{main_name:>{w}s}{'Comparison':>18s}"
    lines = [head]
    for row in (*SUMMARY_ROWS, "std"):
        if other is None:
            lines.append(f"{row:12s}{main[row]:{w}.1f}")
        elif row == "std":
            lines.append(f"{row:12s}{other[row]:{w}.1f}{main[row]:{w}.1f}")
        else:
            d = main[row] - other[row]
            word = "Increase" if d >= 0 else "Decrease"
            lines.append(f"{row:12s}{other[row]:{w}.1f}{main[row]:{w}.1f}{word + f' {abs(d):.1f}':>18s}")
    return "\n".join(lines) + f"\n({unit})"


def paired_difference(result: EvalResult, other: EvalResult) -> tuple[float, float]:
    """Mean and standard error of ``result``'s utilization minus ``other``'s, in percentage
    points, paired episode by episode (both must hold the same episode indices). The standard
    error of the paired difference is what says whether one policy beats another on these
    episodes; it is ``nan`` for one episode."""
    mine = {r.index: r.utilization for r in result.episodes}
    theirs = {r.index: r.utilization for r in other.episodes}
    if set(mine) != set(theirs) or not mine:
        raise ValueError("paired_difference needs two evaluations of the same episodes")
    return mean_and_se(100.0 * np.array([mine[k] - theirs[k] for k in sorted(mine)]))


def mean_and_se(values) -> tuple[float, float]:
    """The mean of ``values`` (e.g. paired per-episode differences) and its standard error
    (``nan`` for one value)."""
    values = np.asarray(values, dtype=np.float64)
    se = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")
    return float(values.mean()), se


def results_dict(spec: ContainerSpec, source_name: str, result: EvalResult, seed: int) -> dict:
    """The ``tibin eval --out`` schema (see docs/usage.md). Placements carry ``mass_kg`` when
    :func:`evaluate` recorded it (a source with masses); nothing to pass for it here."""
    return {
        "container": list(spec.container_dims),
        "support_rule": spec.support_rule,
        "stable_margin_ticks": spec.stable_margin_ticks,
        "allow_rotation": spec.allow_rotation,
        "policy": result.policy,
        "source": source_name,
        "seed": seed,
        "ms_per_placement": result.ms_per_placement,
        "episodes": [
            {
                "index": r.index,
                "utilization": r.utilization,
                "num_items": r.num_items,
                "placements": r.placements,
                "unplaced_item": r.unplaced_item,
            }
            for r in result.episodes
        ],
    }


#: bytes of memory per recorded placement (its dict of 4 keys, 3 lists of 3 ints: measured
#: about 520 with positions above 256, which Python does not share), and per episode (its
#: :class:`EpisodeRecord`, its dict in :func:`results_dict`, the summaries' values)
BYTES_PER_PLACEMENT = 560
BYTES_PER_EPISODE = 1024

#: sequences sampled by :func:`estimate_result_bytes`
_SAMPLED_SEQUENCES = 16


def placements_bound(source, index: int, volume: int) -> int:
    """Most items of sequence ``index`` of ``source`` an episode can place: its longest prefix
    whose volume fits the container's ``volume`` (placed items are a prefix of the sequence,
    and disjoint). Draws only the prefix it needs (1024 items, then twice as many, ...)."""
    n = 1024
    while True:
        items = np.asarray(source.prefix(index, n), dtype=np.int64).reshape(-1, 3)
        fit = int(np.searchsorted(np.cumsum(np.prod(items, axis=1)), volume, side="right"))
        if fit < len(items) or len(items) < n:  # the prefix overflows, or the sequence ended
            return fit
        n *= 2


def estimate_result_bytes(spec: ContainerSpec, source, indices: Sequence[int], evaluations: int = 1) -> int:
    """Memory that :func:`evaluate` of ``indices`` keeps for its results, ``evaluations``
    times (``--compare``: 2), estimated without running it: the episodes times the most
    placements of up to 16 of their sequences (:func:`placements_bound`, sampled evenly)
    times :data:`BYTES_PER_PLACEMENT`, plus :data:`BYTES_PER_EPISODE` per episode."""
    n = len(indices)
    if n == 0:
        return 0
    picks = sorted({int(i * (n - 1) / max(1, _SAMPLED_SEQUENCES - 1)) for i in range(_SAMPLED_SEQUENCES)})
    per_episode = 0
    for i in picks:
        k = indices[i]
        per_episode = max(per_episode, placements_bound(source, k, spec.volume))
    return evaluations * n * (per_episode * BYTES_PER_PLACEMENT + BYTES_PER_EPISODE)
