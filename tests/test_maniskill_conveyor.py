"""BinPackSuction-v1 with boxes arriving on a moving belt (realism ``conveyor_speed_m_s``,
:mod:`tibin.maniskill_task.conveyor`).

The speed is checked without the simulator; with it: each box arrives moving with the belt, is
measured on the move and picked on the move (the cup on the box's top centre, far downstream of
where the camera saw it), every box is placed as planned; the belt is part of the state; the
scripted low-level controller picks from the belt too, and the observed box pose follows it.
CPU simulation; skipped without SAPIEN / ManiSkill.
"""

from __future__ import annotations

import numpy as np
import pytest

from tibin.maniskill_task.realism import MAX_CONVEYOR_SPEED_M_S, SWITCHES, Realism, parse_realism


def test_the_conveyor_switch_and_its_speed_range():
    assert parse_realism("conveyor") == SWITCHES["conveyor"]
    assert SWITCHES["conveyor"].conveyor_speed_m_s == 0.1
    assert parse_realism("all").conveyor_speed_m_s == 0.1
    for bad in (-0.1, MAX_CONVEYOR_SPEED_M_S + 0.01, float("nan"), True):
        with pytest.raises(ValueError, match=r"conveyor_speed_m_s must be a speed in \[0, 0.12\] m/s") as err:
            Realism(conveyor_speed_m_s=bad)
        assert "\n" not in str(err.value)


pytest.importorskip("sapien")
pytest.importorskip("mani_skill")

import gymnasium as gym  # noqa: E402

import tibin.maniskill_task  # noqa: E402,F401
from tibin.maniskill_task.conveyor import BELT_TRAVEL_M  # noqa: E402
from tibin.maniskill_task.scripted import ScriptedPickPlace  # noqa: E402
from tibin.policies import make_policy  # noqa: E402

ITEMS = [[4, 3, 3], [3, 2, 2], [2, 2, 4], [5, 4, 2], [3, 3, 2], [4, 4, 4]]
KW = dict(sim_backend="cpu", render_backend="cpu", obs_mode="state_dict", support_rule="stable")


def _env(**kw):
    return gym.make("BinPackSuction-v1", items=ITEMS, realism="conveyor", **KW, **kw)


def _run(env, policy) -> dict:
    u = env.unwrapped
    info = None
    while True:
        action = u.policy_action(policy)
        if action is None:
            break
        _, _, term, _, info = env.step(action)
        if bool(term[0]):
            break
    return info


def test_boxes_arrive_moving_and_are_picked_on_the_move():
    e = _env(num_boxes=6)  # the camera measures each box on the move
    try:
        u = e.unwrapped
        e.reset(seed=0)
        v = u._current["actor"].linear_velocity[0].numpy()
        assert np.allclose(v, [0.1, 0.0, 0.0], atol=0.005)  # it arrives moving with the belt
        assert "pick_pad" not in u.scene.actors and "conveyor_belt" in u.scene.actors
        picks = []
        attach = u.suction.attach

        def spy(box, half_size):
            picks.append(box.pose.p[0].numpy().astype(np.float64).copy())
            attach(box, half_size)

        u.suction.attach = spy
        info = _run(e, make_policy("grid-flat"))
        assert bool(info["success"][0]), u.end_reason
        assert len(u.records) == 6 and all(r["as_planned"] for r in u.records)
        for k, rec in enumerate(u.records):
            seen = np.asarray(u._measured[k]["top_center_m"])
            # picked far downstream of the picture: without tracking the cup misses the box
            assert 0.1 < picks[k][0] - seen[0] < BELT_TRAVEL_M and abs(picks[k][1] - seen[1]) < 1e-3
            # on the box's top centre: tracked with the drive's lag (0.3-3 mm off without it)
            assert np.linalg.norm(rec["grip_offset_m"]) < 1e-3, (k, rec["grip_offset_m"])
            assert rec["error_xy_m"] < 1e-3
    finally:
        e.close()


def test_a_conveyor_state_round_trips():
    e = _env(num_boxes=5, perception="ground_truth")
    try:
        u = e.unwrapped
        e.reset(seed=1)
        policy = make_policy("grid-flat")
        for _ in range(2):
            e.step(u.policy_action(policy))
        state = u.get_state_dict()
        belt = u.conveyor.actor.pose.p[0].numpy().copy()
        top = u.tracked_top_m().copy()
        _run(e, policy)
        first = [r["actor"].pose.p[0].numpy().copy() for r in u.records]
        assert len(first) == 5 and all(r["as_planned"] for r in u.records)
        u.set_state_dict(state)
        assert np.allclose(u.conveyor.actor.pose.p[0].numpy(), belt) and np.allclose(u.tracked_top_m(), top)
        info = _run(e, policy)
        assert bool(info["success"][0]), u.end_reason
        again = [r["actor"].pose.p[0].numpy() for r in u.records]
        assert np.allclose(np.stack(again), np.stack(first), atol=1e-5)
    finally:
        e.close()


def test_the_scripted_low_level_controller_picks_from_the_belt():
    e = _env(num_boxes=3, perception="ground_truth", high_level=False, control_mode="pd_ee_pose")
    try:
        u = e.unwrapped
        obs, _ = e.reset(seed=2)
        ctl = ScriptedPickPlace(e)
        committed, steps = [], 0
        while True:
            obs, _, term, _, info = e.step(ctl.act())
            steps += 1
            if steps == 5:  # the observed box pose follows the belt (its encoder), as the box does
                box = u._current["actor"]
                true_top = box.pose.p[0].numpy() + [0.0, 0.0, u._current["true_size_m"][2] / 2]
                seen = np.asarray(u._current["top_center_m"])
                observed = obs["extra"]["box_pose"][0, :3].numpy()
                assert observed[0] - seen[0] > 0.02  # 5 control steps at 0.1 m/s, and the settling
                assert np.allclose(observed, true_top, atol=1e-3)
            if bool(info["box_committed"][0]):
                committed.append(bool(info["placed_as_planned"][0]))
            if bool(term[0]) or steps > 1500:
                break
        assert bool(info["success"][0]), u.end_reason
        assert committed == [True] * 3
    finally:
        e.close()


def test_the_null_space_pull_keeps_the_arm_near_its_home_joints():
    """Picks that follow the belt drift the Panda's redundant joint box by box unless the pose
    controller's IK pulls it home in the null space (``MotionConfig.null_space_gain``)."""
    from tibin.maniskill_task.motion import MotionConfig

    drift = {}
    for gain in (0.0, None):  # None: the conveyor's default pull
        e = gym.make(
            "BinPackSuction-v1",
            items="paper-m1",
            num_boxes=8,
            realism="conveyor",
            perception="ground_truth",
            motion=MotionConfig(null_space_gain=gain),
            **KW,
        )
        try:
            u = e.unwrapped
            e.reset(seed=1, options={"sequence": 1})
            home = float(u._home_qpos[0, 0])
            policy, base = make_policy("grid-flat"), []
            for _ in range(8):
                e.step(u.policy_action(policy))
                base.append(abs(float(u.agent.robot.get_qpos()[0, 0]) - home))
            assert all(r["as_planned"] for r in u.records)
            drift[gain] = max(base)
        finally:
            e.close()
    assert drift[None] < 0.6 < 1.0 < drift[0.0], drift  # measured: 0.39 and 1.95 rad
