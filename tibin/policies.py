"""Every policy by name: the heuristics and the trained agents, above both.

``make_policy(name, spec)`` returns a :class:`~tibin.decision.Policy`: a heuristic of
:data:`~tibin.heuristics.HEURISTICS` (``ep-priority``, ``grid-flat``, ...), ``checkpoint:PATH``
(a checkpoint written by ``scripts/train_taichi.py``) or ``pretrained:NAME`` (a shipped agent),
checked against ``spec`` when given. The heuristics know nothing of the agent and the agent
nothing of the heuristics; only this module knows both.
"""

from __future__ import annotations

from .decision import Policy
from .heuristics import HEURISTICS

__all__ = ["POLICY_HELP", "is_policy_name", "make_policy"]

POLICY_HELP = f"{', '.join(HEURISTICS)}, checkpoint:PATH or pretrained:NAME"
"""The names :func:`make_policy` takes, for help texts and errors."""


def is_policy_name(name: str) -> bool:
    """Whether ``name`` has the form of a policy name (a checkpoint may still be missing)."""
    return name in HEURISTICS or name.startswith(("checkpoint:", "pretrained:"))


def make_policy(name: str, spec=None) -> Policy:
    """A policy by name (see the module docstring); ``ValueError`` (one line) otherwise."""
    if name in HEURISTICS:
        return HEURISTICS[name]()
    if name.startswith(("checkpoint:", "pretrained:")):
        from .policy.agent import PPOPolicy

        return PPOPolicy.from_checkpoint(name, spec)
    raise ValueError(f"unknown policy {name!r}; choose one of {POLICY_HELP}")
