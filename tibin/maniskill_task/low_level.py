"""``BinPackSuction-v1`` with ``high_level=False``: the low-level mode, one control step per step.

The action is the controller's and suction as its last value (> 0 on: it holds the box on the
pad when the cup is within 1 cm of its top face, nothing otherwise; <= 0 off). The env's
``planner`` plans each box as it arrives; its target pose is ``obs["extra"]["target_pose"]``. A
box released off the pad that has been at rest for :data:`REST_STEPS` control steps is placed:
committed to the engine as planned, judged against its target (``info["box_committed"]``,
``info["placed_as_planned"]``), and the next box spawned. The dense reward is staged
(:meth:`LowLevelMode._low_level_reward`). :class:`LowLevelMode` holds these methods of
:class:`~tibin.maniskill_task.bin_pack_suction.BinPackSuctionEnv`;
:class:`~tibin.maniskill_task.scripted.ScriptedPickPlace` drives the mode with the high-level
script.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from .motion import SuctionError, quat_z, yaw_of

#: Low-level mode: a released box off the pad is placed once it has been at rest (linear speed
#: under 1 cm/s, angular under 0.1 rad/s: ManiSkill's ``Actor.is_static`` defaults) this many
#: control steps in a row (0.15 s at 20 Hz).
REST_STEPS = 3
REST_LIN_M_S = 0.01
REST_ANG_RAD_S = 0.1
#: Low-level mode: stages of the dense reward, each worth at most 1 (reach, attach, carry, at
#: the target, released there, at rest): the most a step earns, and the normalizer.
LOW_LEVEL_STAGES = 6.0


class LowLevelMode:
    """The low-level mode's methods of ``BinPackSuctionEnv`` (a mixin: it uses the env's engine,
    pool, suction and records)."""

    def _planned_row(self, target) -> np.ndarray:
        """The placement row (orientation, x, y, z, a, b, c) ``place_at(target)`` would make for
        the current box, without placing it (the engine's footprint heights)."""
        x, y, o = (int(v) for v in target)
        z = int(self.engine.footprint_heights()[0, o, x, y])
        l, w, h = (int(v) for v in self._current["cells"])
        a, b = (l, w) if o == 0 else (w, l)
        return np.array([o, x, y, z, a, b, h])

    def _plan_low_level(self, restored: dict | None = None) -> None:
        """Low-level mode: the planner's placement of the box just put on the pad (its target
        pose goes into the observation), and its record, closed when the box is placed."""
        if restored is None:
            target = self.policy_action(self._planner)
            if target is None:
                self._finish("closed by the planner")
                return
            target = np.asarray(target, dtype=np.int64).reshape(3)
            if not self._action_mask[tuple(target)]:
                target = self._fallback_target()
        else:
            target = np.asarray(restored["target"], dtype=np.int64)
        row = self._planned_row(target)
        _, x, y, z, a, b, _ = (int(v) for v in row)
        cell, o = self.cell_size_m, self.container_origin_m
        h = float(self._current["measured_size_m"][2])
        centre = o + np.array([(x + a / 2) * cell, (y + b / 2) * cell, z * cell + h / 2])
        yaw = 0.0 if row[0] == 0 else math.pi / 2
        rec = self._new_record(row)
        rec["requested"], rec["invalid_action"] = target.tolist(), False
        self._low = {
            "target": target,
            "row": row,
            "target_xy": centre[:2].copy(),
            "target_pose": np.concatenate([centre, quat_z(yaw)]).astype(np.float32),
            "rec": rec,
            "steps0": self.motion.control_steps,
            "t0": time.perf_counter(),
            "render0": self.render_seconds,
        }
        if restored is not None:
            for k in ("picked", "grip_offset_m", "grip_yaw_deg"):
                if restored.get(k) is not None:
                    rec[k] = restored[k]
            self._low["steps0"] = restored["steps0"]
        self._rest_steps = 0 if restored is None else restored["rest_steps"]

    def _step_action(self, action):
        """Low-level mode: suction from the action's last value (> 0: on; on with the cup off the
        box's top holds nothing), the controller's step with the rest, then the placement of a
        released box that has come to rest off the pad (committed to the engine as planned, its
        record closed, the next box spawned)."""
        if self.high_level or action is None or isinstance(action, dict):
            return super()._step_action(action)
        n = self.single_action_space.shape[0]
        a = action.detach().cpu() if isinstance(action, torch.Tensor) else torch.as_tensor(np.asarray(action))
        if tuple(a.shape) not in ((n,), (1, n)) or not a.dtype.is_floating_point:
            raise ValueError(
                f"a low-level action is ({n},) numbers: the controller's {n - 1} and suction last "
                f"(> 0 on); got shape {tuple(a.shape)} {a.dtype}"
            )
        a = a.reshape(1, n).to(torch.float32)
        on = bool(a[0, -1] > 0)
        cur = self._current
        if on and not self.suction.holding and cur is not None and not self._done:
            try:
                self.attach()
            except SuctionError:
                pass  # the cup is not on the box top: suction holds nothing
            else:
                rec = self._low["rec"]
                rec["picked"] = True
                rel = cur["actor"].pose.sp.inv() * self.agent.tcp.pose.sp
                rec["grip_offset_m"] = [float(v) for v in rel.p[:2]]
                rec["grip_yaw_deg"] = math.degrees(yaw_of(rel.q))
        elif not on and self.suction.holding:
            self.release()
        super()._step_action(a[:, :-1])
        self.motion.control_steps += 1
        self._check_suction_load()
        self._low_level_progress()
        return a

    def _on_pad(self, actor) -> bool:
        p = actor.pose.p[0].numpy()
        pad = self._pad_center
        return bool(
            np.all(np.abs(p[:2] - pad[:2]) <= self.PAD_HALF_M) and p[2] < pad[2] + self.pick_max_side_m
        )

    def _low_level_progress(self) -> None:
        cur = self._current
        if cur is None or self._done or self.suction.holding or self._on_pad(cur["actor"]):
            self._rest_steps = 0
            return
        actor = cur["actor"]
        lin = float(torch.linalg.norm(actor.linear_velocity[0]))
        ang = float(torch.linalg.norm(actor.angular_velocity[0]))
        self._rest_steps = self._rest_steps + 1 if lin < REST_LIN_M_S and ang < REST_ANG_RAD_S else 0
        if self._rest_steps < REST_STEPS:
            return
        low = self._low
        self._plan(low["target"])  # the box goes into the engine where it was planned
        rec = self._close_record(low["rec"], low["target_xy"], low["steps0"], low["t0"], low["render0"])
        self._step_committed = rec["as_planned"]
        self._low, self._rest_steps = None, 0
        self.spawn_next_box()
        self._note_failure(self.evaluate())

    def _low_level_reward(self) -> float:
        """The staged dense reward of low-level mode, 0..LOW_LEVEL_STAGES: reach (the cup to
        the box top, 1 - tanh(5 d)), attached (1), carry (the box to its target centre,
        1 - tanh(5 d)), at the target (within the tolerances: 1), released there (1), at rest
        there (1 - tanh(10 v)); the full 6 in the step a box is placed as planned, 0 if not."""
        if self._step_committed is not None:
            return LOW_LEVEL_STAGES if self._step_committed else 0.0
        cur, low = self._current, self._low
        if cur is None or low is None or self._done:
            return 0.0
        actor = cur["actor"]
        p = actor.pose.p[0].numpy().astype(np.float64)
        top = p + np.array([0.0, 0.0, cur["true_size_m"][2] / 2])
        tcp = self.agent.tcp.pose.p[0].numpy().astype(np.float64)
        holding = self.suction.holding
        rec = {**low["rec"], "actor": actor}
        rec["planned_center_m"] = [*low["target_xy"], float(low["target_pose"][2])]
        at_target = float(self._box_error(rec)["ok"])
        carry = 1.0 - math.tanh(5.0 * float(np.linalg.norm(p - np.asarray(rec["planned_center_m"]))))
        if holding:
            return 1.0 + 1.0 + carry + at_target
        if at_target and not self._on_pad(actor):
            speed = float(torch.linalg.norm(actor.linear_velocity[0]))
            return 1.0 + 1.0 + carry + 1.0 + 1.0 + (1.0 - math.tanh(10.0 * speed))
        return 1.0 - math.tanh(5.0 * float(np.linalg.norm(tcp - top)))
