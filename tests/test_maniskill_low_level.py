"""BinPackSuction-v1 with ``high_level=False``: a low-level mode an RL user can learn from.

Suction is the action's last value, the planned target pose is in the observation, the dense
reward is staged and normalized to [0, 1], a released box at rest off the pad is placed and the
next one spawned, and the scripted controller (the high-level script through ``step()``)
reaches what high-level mode reaches on a 10-box episode, with the same plan.

CPU simulation, ground-truth perception. Skipped without SAPIEN / ManiSkill.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("sapien")
pytest.importorskip("mani_skill")

import gymnasium as gym  # noqa: E402

import tibin.maniskill_task  # noqa: E402,F401
from tibin.maniskill_task.bin_pack_suction import LOW_LEVEL_STAGES  # noqa: E402
from tibin.maniskill_task.scripted import ScriptedPickPlace  # noqa: E402
from tibin.policies import make_policy  # noqa: E402

ITEMS = [
    [4, 3, 3],
    [3, 2, 2],
    [2, 2, 4],
    [5, 4, 2],
    [3, 3, 2],
    [4, 4, 4],
    [2, 3, 5],
    [5, 5, 3],
    [3, 4, 2],
    [2, 2, 2],
]
KW = dict(sim_backend="cpu", render_backend="cpu", perception="ground_truth", obs_mode="state_dict")


def _low(num_boxes: int, **kw):
    return gym.make(
        "BinPackSuction-v1",
        items=ITEMS,
        num_boxes=num_boxes,
        high_level=False,
        control_mode="pd_ee_pose",
        **KW,
        **kw,
    )


def test_the_scripted_controller_reaches_high_level_success_with_the_same_plan():
    low = _low(10, reward_mode="normalized_dense")
    high = gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=10, **KW)
    try:
        ul, uh = low.unwrapped, high.unwrapped
        _, info = low.reset(seed=1)
        ctl = ScriptedPickPlace(low)
        rewards, committed, steps = [], [], 0
        while True:
            _, r, term, _, info = low.step(ctl.act())
            steps += 1
            rewards.append(float(r[0]))
            if bool(info["box_committed"][0]):
                committed.append(bool(info["placed_as_planned"][0]))
                assert rewards[-1] == 1.0  # the full reward, normalized, for a box placed as planned
            if bool(term[0]) or steps > 2000:
                break
        high.reset(seed=1)
        policy = make_policy("grid-flat")
        while True:
            _, _, term, _, hinfo = high.step(uh.policy_action(policy))
            if bool(term[0]):
                break
        assert bool(info["success"][0]) and bool(hinfo["success"][0]), ul.end_reason
        assert committed == [True] * 10
        assert [(r["position"], r["orientation"]) for r in ul.records] == [
            (r["position"], r["orientation"]) for r in uh.records
        ]
        assert float(info["executed_utilization"][0]) == float(hinfo["executed_utilization"][0]) > 0
        assert all(0.0 <= v <= 1.0 for v in rewards)
        # a control step per env step: about as many as the high-level run's internal ones
        assert 0.9 * uh.motion.control_steps <= steps <= 1.2 * uh.motion.control_steps
    finally:
        low.close()
        high.close()


def test_the_target_pose_reward_stages_and_suction():
    e = _low(2, reward_mode="dense")
    try:
        u = e.unwrapped
        obs, _ = e.reset(seed=0)
        target = obs["extra"]["target_pose"][0].numpy()
        row = u._low["row"]
        ori, x, y, z, a, b, _ = (int(v) for v in row)
        cell, o = u.cell_size_m, u.container_origin_m
        assert np.allclose(target[:2], o[:2] + [(x + a / 2) * cell, (y + b / 2) * cell], atol=1e-6)
        assert target[2] == pytest.approx(o[2] + z * cell + u._current["measured_size_m"][2] / 2, abs=1e-6)
        assert row.tolist() == u._planned_row(u._low["target"]).tolist()
        ctl = ScriptedPickPlace(e)
        rewards, holding = [], []
        for _ in range(400):
            _, r, _, _, info = e.step(ctl.act())
            rewards.append(float(r[0]))
            holding.append(u.suction.holding)
            if bool(info["box_committed"][0]):
                break
        assert bool(info["placed_as_planned"][0]) and rewards[-1] == LOW_LEVEL_STAGES
        first_hold = holding.index(True)
        reach = rewards[:first_hold]
        assert reach[-1] > reach[0] and max(reach) <= 1.0  # reach only, rising as the cup gets there
        carried = rewards[first_hold : first_hold + holding[first_hold:].index(False)]
        assert min(carried) >= 2.0 and max(carried) <= 4.0  # attached + carry (+ at the target)
        assert max(carried) > 3.5  # at the target before the release
        assert all(0.0 <= v <= LOW_LEVEL_STAGES for v in rewards)
        # the next box is on the pad, planned, and its target in the observation
        assert u._current["index"] == 1 and u._low is not None and len(u.records) == 1
        obs = e.unwrapped.get_obs()
        assert np.allclose(obs["extra"]["target_pose"][0].numpy(), u._low["target_pose"])
    finally:
        e.close()


def test_a_low_level_state_round_trips_mid_carry():
    e = _low(3)
    try:
        u = e.unwrapped
        e.reset(seed=0)
        ctl = ScriptedPickPlace(e)
        for _ in range(60):
            e.step(ctl.act())
            if u.suction.holding and u.motion.cmd_p[2] > 0.2:
                break
        assert u.suction.holding
        state = u.get_state_dict()
        low = {k: u._low[k] for k in ("target", "row")}
        picked = u._low["rec"]["picked"]
        u.set_state_dict(state)
        assert u.suction.holding and u._low["rec"]["picked"] == picked
        assert all(np.array_equal(u._low[k], low[k]) for k in low)
        assert torch.equal(u.get_state_dict()["task"]["low_plan"], state["task"]["low_plan"])
    finally:
        e.close()


def test_bad_low_level_actions_are_one_line():
    e = _low(2)
    try:
        u = e.unwrapped
        e.reset(seed=0)
        for bad in (
            np.zeros(6, dtype=np.float32),
            np.zeros((2, 7), dtype=np.float32),
            np.zeros(7, dtype=np.int64),
        ):
            with pytest.raises(ValueError, match="a low-level action is") as err:
                e.step(bad)
            assert "\n" not in str(err.value)
        assert u.records == [] and not u.suction.holding
    finally:
        e.close()
