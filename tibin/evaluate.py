"""Run episodes on parallel bins and summarise them like the paper's Tables 3 and 4.

:func:`run_episodes` packs episodes ``0 .. episodes - 1`` of an item source (episode ``k`` packs
sequence ``k``, whatever the number of bins) with a policy that maps the batched observation to
actions; :func:`summary` gives highest / top 5 % / average / bottom 5 % / lowest.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def priority_policy(obs) -> np.ndarray:
    """The paper's heuristic alone (extreme point priority sorting, ties by DBLF score).

    The best candidate over *all* extreme points and orientations is always one of the 6
    actions (front, right or the best other point), so it is the feasible action of rank 0.
    """
    feats = obs["action_features"]
    from .env import FEATURE_NAMES

    rank = feats[..., FEATURE_NAMES.index("rank")].copy()
    rank[obs["action_mask"] == 0] = np.inf
    return np.argmin(rank, axis=-1)


POLICIES: dict[str, Callable] = {"ep-priority": priority_policy}


@dataclass
class EpisodeResult:
    index: int
    utilization: float
    num_items: int


def run_episodes(env, policy: Callable, episodes: int, seed: int = 0, progress=None) -> list[EpisodeResult]:
    """Pack ``episodes`` episodes with ``policy`` on a :class:`~tibin.env.BinPackVectorEnv`.

    Bins that finish start the next episode index; episodes past ``episodes`` are dropped.
    ``progress`` (optional) is called with the number of finished episodes.
    """
    obs, _ = env.reset(seed=seed)
    results: dict[int, EpisodeResult] = {}
    steps = 0
    t0 = time.perf_counter()
    while len(results) < episodes:
        obs, _, terminated, _, info = env.step(policy(obs))
        steps += int(env.num_envs)
        if terminated.any():
            ep = info["episode"]
            for b in np.flatnonzero(terminated):
                k = int(ep["index"][b])
                if k < episodes and k not in results:
                    results[k] = EpisodeResult(k, float(ep["utilization"][b]), int(ep["num_items"][b]))
                    if progress is not None:
                        progress(len(results))
    run_episodes.last_seconds_per_step = (time.perf_counter() - t0) / max(steps, 1)
    return [results[k] for k in sorted(results)]


def summary(values) -> dict[str, float]:
    """Highest, mean of the top 5 %, average, mean of the bottom 5 %, lowest (paper Tables 3, 4)."""
    v = np.sort(np.asarray(values, dtype=np.float64))[::-1]
    k = max(1, int(round(0.05 * len(v))))
    return {
        "highest": float(v[0]),
        "top 5%": float(v[:k].mean()),
        "average": float(v.mean()),
        "bottom 5%": float(v[-k:].mean()),
        "lowest": float(v[-1]),
        "std": float(v.std()),
    }
