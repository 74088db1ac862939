"""A scripted low-level controller for ``BinPackSuction-v1`` with ``high_level=False``.

:class:`ScriptedPickPlace` drives the low-level env through ``env.step(action)``, one control
step at a time, with the high-level mode's own pick-and-place script
(:meth:`BinPackSuctionEnv.pick_place_script`: the same waypoints, speeds, settling and suction
switches): ``action = (pd_ee_pose target (6,), suction)`` with suction 1 between the script's
attach and release, -1 otherwise. A baseline and a check that the low-level mode can be learned
from: it reaches the success of high-level mode (``tests/test_maniskill_low_level.py``).

Between boxes (its script done, the env still waiting for the released box to come to rest, or
the episode over) it holds the last commanded pose. It finishes a box's script (out of the gap,
back up) before it starts the next box's, even when the env has already placed the released
box and put the next one on the pad. Needs ``control_mode="pd_ee_pose"``.
"""

from __future__ import annotations

import torch


class ScriptedPickPlace:
    """``act()`` -> the next low-level action ``(1, 7)`` for ``env`` (see the module docstring)."""

    def __init__(self, env):
        u = env.unwrapped
        if u.high_level:
            raise ValueError("ScriptedPickPlace drives high_level=False (high-level steps run the script)")
        if u.agent.control_mode != "pd_ee_pose":
            raise ValueError(
                f"ScriptedPickPlace needs control_mode='pd_ee_pose', got {u.agent.control_mode!r}"
            )
        self.env = u
        self._script = None
        self._box = None  # index of the box the script is for
        self._suction = False

    def reset(self) -> None:
        """Forget the current script (after ``env.reset()``)."""
        self._script, self._box, self._suction = None, None, False

    def _action(self, p, yaw) -> torch.Tensor:
        a = self.env.motion.action(p, yaw)
        return torch.cat([a, torch.tensor([[1.0 if self._suction else -1.0]])], dim=1)

    def act(self) -> torch.Tensor:
        u = self.env
        if self._script is None and u._low is not None and u._current is not None:
            if u._current["index"] != self._box:
                self._box = u._current["index"]
                waypoints, _ = u._waypoints(u._low["row"])
                self._script = u.pick_place_script(waypoints)
        while self._script is not None:
            event = next(self._script, None)
            if event is None:
                self._script = None
                return self.act()  # the next box, if it is there already
            if event[0] == "attach":
                self._suction = True
            elif event[0] == "release":
                self._suction = False
            else:
                return self._action(event[1], event[2])
        if u.motion.cmd_p is None:
            u.motion.sync()
        return self._action(u.motion.cmd_p, u.motion.cmd_yaw)
