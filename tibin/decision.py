"""The policy interface: what every placement rule, heuristic or learned, returns.

A :class:`Policy` looks at a :class:`~tibin.engine.PackingEngine` after ``engine.show(items)``
and returns a :class:`Decision` for every bin: either HHPPO ``actions`` (``(B,)`` in 0..5,
placed with ``engine.place``) or ``targets`` (``(B, 3)`` = ``x, y, orientation``, placed with
``engine.place_at``), plus which bins are *closed* (their item fits nowhere for this policy).
The heuristics (:mod:`tibin.heuristics`) and the trained agent (:mod:`tibin.policy.agent`)
implement it; :func:`tibin.policies.make_policy` builds either by name; :func:`apply_decision`
places a decision (evaluation and the robot use it).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch


@dataclass
class Decision:
    """What a policy chose for each bin (rows of closed or masked-out bins are ignored)."""

    closed: torch.Tensor  # (B,) bool: the current item fits nowhere for this policy
    actions: torch.Tensor | None = None  # (B,) int32 HHPPO actions, or
    targets: torch.Tensor | None = None  # (B, 3) int32 (x, y, orientation)


class Policy(abc.ABC):
    """Chooses a placement for every bin of an engine (see the module docstring)."""

    name: str = "policy"

    def reset(self, num_bins: int, seed: int = 0) -> None:  # noqa: B027  (optional hook)
        """Called once before an evaluation with its number of bins and seed."""

    @abc.abstractmethod
    def act(self, engine, mask: torch.Tensor) -> Decision:
        """Decide for the bins in ``mask`` (``(B,)`` bool) after ``engine.show``."""


def apply_decision(engine, decision: Decision, mask: torch.Tensor) -> torch.Tensor:
    """Place ``decision`` for the bins of ``mask`` (``(B,)`` bool) that it does not close:
    ``engine.place(actions)`` or ``engine.place_at(targets)``. Returns the bins placed, ``(B,)``
    bool (the engine's placement records hold what was placed)."""
    go = mask & ~decision.closed.to(mask.device)
    if bool(go.any()):
        if decision.actions is not None:
            engine.place(decision.actions, go)
        else:
            engine.place_at(decision.targets, go)
    return go
