"""BinPackSuction-v1 (tibin.maniskill_task): perception, pick and place, episodes, bad input.

CPU simulation and CPU rendering; one module-scoped env (about 10 s to build, most of it the
first render). Skipped without SAPIEN / ManiSkill (``pip install 'tibin[robot]'``).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _runner_script import load_runner

ROOT = Path(__file__).resolve().parents[1]


def test_import_is_light():
    """``import tibin.maniskill_task`` registers the id without importing SAPIEN or ManiSkill."""
    code = (
        "import sys, tibin, tibin.maniskill_task, tibin.audit\n"
        "from gymnasium.envs.registration import registry\n"
        "assert 'BinPackSuction-v1' in registry\n"
        "print(sorted(m for m in ('mani_skill', 'sapien') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


pytest.importorskip("sapien")
pytest.importorskip("mani_skill")

import gymnasium as gym  # noqa: E402
import sapien  # noqa: E402

import tibin.maniskill_task  # noqa: E402,F401
from tibin.items import ItemError  # noqa: E402
from tibin.maniskill_task.bin_pack_suction import HOLD_STEPS  # noqa: E402
from tibin.maniskill_task.motion import UnreachableError  # noqa: E402
from tibin.policies import make_policy  # noqa: E402
from tibin.setting import ROBOT_SUPPORT_RULE  # noqa: E402

ITEMS = [[4, 3, 3], [3, 2, 2], [2, 2, 4], [5, 4, 2]]
KW = dict(sim_backend="cpu", render_backend="cpu")


@pytest.fixture(scope="module")
def env():
    e = gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=3, obs_mode="state_dict", **KW)
    yield e
    e.close()


def _box_yaw_deg(actor) -> float:
    from tibin.maniskill_task.motion import yaw_of

    return math.degrees(yaw_of(actor.pose.q[0].numpy()))


def test_registers_resets_and_observes(env):
    u = env.unwrapped
    obs, info = env.reset(seed=0)
    L, W, H = u.container_spec.container_dims
    assert (L, W, H) == (40, 30, 20)
    # the robot's default, stable: partial topples with robot clearances (README)
    assert u.container_spec.support_rule == ROBOT_SUPPORT_RULE == "stable"
    extra = obs["extra"]
    assert tuple(extra["heightmap"].shape) == (1, L, W) and float(extra["heightmap"].sum()) == 0
    assert tuple(extra["voxels"].shape) == (1, L, W, H)
    assert extra["box_size_cells"][0].tolist() == [4.0, 3.0, 3.0]
    assert info["next_box_true_cells"][0].tolist() == [4, 3, 3]
    assert not bool(info["done"][0]) and not bool(info["success"][0]) and not bool(info["fail"][0])
    assert len(u.boxes) == 1 and u.records == []
    assert env.action_space.shape == (3,) and env.action_space.nvec.tolist() == [40, 30, 2]


def test_box_is_measured_within_a_cell(env):
    u = env.unwrapped
    env.reset(seed=3)
    cur = u._current
    true_m = np.asarray(cur["true_size_m"])
    true_cells = cur["true_cells"].tolist()
    if cur["cells"].tolist() == true_cells[1::-1] + true_cells[2:]:  # seen turned by 90 deg
        true_m, true_cells = true_m[[1, 0, 2]], true_cells[1::-1] + true_cells[2:]
    err = np.abs(np.asarray(cur["measured_size_m"]) - true_m)
    assert np.all(err < 0.003), err  # millimetres, well inside a cell
    assert cur["cells"].tolist() == true_cells
    actor = cur["actor"]
    top_true = actor.pose.p[0].numpy() + [0, 0, true_m[2] / 2]
    assert np.linalg.norm(np.asarray(cur["top_center_m"]) - top_true) < 0.002
    d = (math.degrees(cur["yaw"]) - _box_yaw_deg(actor)) % 90.0  # a box looks the same every 90 deg
    assert min(d, 90.0 - d) < 2.0


def test_the_box_yaw_is_measured_from_pixel_rays_not_whole_millimetres(env):
    """The shader stores x, y in whole millimetres: the top face's yaw from those (a 4 x 3 x 3
    box, 30 random poses on the pad) errs by up to 1.3 deg (2.6 deg on a 3 x 2 face, which seed 3
    placed 5.5 deg off at 192 px); from each pixel's ray and depth it stays under 0.5 deg."""
    import sapien

    from tibin.maniskill_task.bin_pack_suction import PAD_TOP_M, PICK_CAMERA_FOV
    from tibin.maniskill_task.perception import estimate_box

    u = env.unwrapped
    env.reset(seed=0)
    actor = u._current["actor"]
    p0 = actor.pose.p[0].numpy().astype(np.float64)
    rng = np.random.default_rng(0)
    pitch = 2 * math.tan(PICK_CAMERA_FOV / 2) / u.pick_camera_px
    worst = {"rays": 0.0, "whole mm": 0.0}
    for _ in range(30):
        yaw = rng.uniform(-math.pi / 4, math.pi / 4)
        dx, dy = rng.uniform(-0.02, 0.02, size=2)
        q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        actor.set_pose(sapien.Pose(p=[p0[0] + dx, p0[1] + dy, p0[2]], q=q))
        u.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        rc = u._sensors["pick_camera"].camera._render_cameras[0]
        rc.take_picture()
        data = rc.get_picture("PositionSegmentation")
        pos = data[..., :3].astype(np.float64) / 1000.0
        for kind, points in (("rays", pos), ("whole mm", pos.reshape(-1, 3))):  # flat: used as stored
            est = estimate_box(
                points,
                data[..., 3],
                np.asarray(rc.get_model_matrix(), dtype=np.float64),
                int(actor._objs[0].per_scene_id),
                PAD_TOP_M,
                u.cell_size_m,
                pitch,
                clearance_m=u.clearance_m,
            )
            d = (math.degrees(est.yaw_rad - yaw) + 45.0) % 90.0 - 45.0
            worst[kind] = max(worst[kind], abs(d))
    env.reset(seed=0)
    assert worst["rays"] < 0.5 < 1.0 < worst["whole mm"], worst


def test_pick_place_release_at_the_planned_pose(env, monkeypatch):
    """Orientation 1 at a chosen cell: the arm turns the box 90 degrees and sets it down there,
    the last part of the descent slowly (from 1 cm above the neighbouring stacks), and leaves
    the same way."""
    u = env.unwrapped
    env.reset(seed=0)
    actor = u._current["actor"]
    moves, names = [], []
    targets, waypoints = u.motion.targets, u._waypoints

    def spy(p, yaw=None, settle=True, speed_m_s=None, frame=None):  # each move of the script
        moves.append((float(p[2]), speed_m_s))
        return targets(p, yaw, settle, speed_m_s, frame)

    def spy_waypoints(plan):
        out = waypoints(plan)
        names.extend(w[0] for w in out[0])
        return out

    labels, control_step = [], u.motion._control_step

    def spy_step(p, yaw, label):
        labels.append(label)
        control_step(p, yaw, label)

    monkeypatch.setattr(u.motion, "targets", spy)
    monkeypatch.setattr(u, "_waypoints", spy_waypoints)
    monkeypatch.setattr(u.motion, "_control_step", spy_step)
    _, reward, terminated, _, info = env.step([10, 12, 1])
    monkeypatch.undo()
    assert len(moves) == len(names) == 8  # one straight move per waypoint
    # the box held still after the attach and before the release, HOLD_STEPS control steps each
    assert labels.count("attach") == labels.count("before release") == HOLD_STEPS == 2
    assert names[-4:] == ["into the bin", "release", "out of the gap", "retreat"], names
    moves = [(name, *m) for name, m in zip(names, moves)]
    (_, z_in, v_in), (_, z_rel, v_rel), (_, z_out, v_out), (_, _, v_back) = moves[-4:]
    cfg = u.motion_config
    o_z, h = u.container_origin_m[2], u.records[-1]["measured_size_m"][2]  # the camera's height
    assert v_in is None and v_rel == cfg.final_speed_m_s < cfg.speed_m_s
    # out of the gap as slowly as into it (the tool knocked a neighbour leaving at full speed)
    assert z_out == z_in and v_out == cfg.final_speed_m_s and v_back is None
    # empty bin: the box's own top (3 cells) is the highest stack near it
    assert z_in == pytest.approx(o_z + 3 * u.cell_size_m + h + cfg.final_margin_m, abs=1e-6)
    assert z_rel == pytest.approx(o_z + h + 0.002, abs=1e-6)
    rec = u.records[-1]
    assert rec["picked"] and rec["as_planned"], rec
    assert rec["position"] == [10, 12, 0] and rec["size"] == [3, 4, 3] and rec["orientation"] == 1
    assert not u.suction.holding  # released
    assert not bool(terminated[0])
    cell, o = u.cell_size_m, u.container_origin_m
    want = o + [(10 + 1.5) * cell, (12 + 2) * cell, 1.5 * cell]
    p = actor.pose.p[0].numpy()
    assert np.linalg.norm(p[:2] - want[:2]) < 0.005 and abs(p[2] - want[2]) < 0.002, (p, want)
    d = (_box_yaw_deg(actor) - 90.0) % 180.0  # its long (4-cell) side now along y
    assert min(d, 180.0 - d) < 5.0
    assert float(info["placement_error_xy_m"][0]) < 0.005 and bool(info["placed_as_planned"][0])
    assert float(reward[0]) == pytest.approx(100 * 36 / 24000)  # dense: percentage points of the bin
    assert u.engine.state.heights[0, 10:13, 12:16].tolist() == [[3] * 4] * 3
    assert info["next_box_true_cells"][0].tolist() == [3, 2, 2]  # the next box is waiting


def test_a_box_is_judged_again_only_when_its_pose_changes(env, monkeypatch):
    """evaluate() (every control step in low-level mode) re-checks a placed box only when its
    pose differs from the one it was last judged at: boxes at rest are not re-checked, and a
    box moved in any way is, even one that has come to rest, asleep, since it was moved."""
    u = env.unwrapped
    env.reset(seed=1)
    policy = make_policy("grid-flat")
    for _ in range(2):
        env.step(u.policy_action(policy))
    for _ in range(40):  # the simulation alone, until the placed boxes rest
        u._step_action(None)
    judged, box_error = [], u._box_error
    monkeypatch.setattr(u, "_box_error", lambda rec: judged.append(rec["index"]) or box_error(rec))
    assert int(u.evaluate()["num_as_planned"][0]) == 2
    judged.clear()
    assert int(u.evaluate()["num_as_planned"][0]) == 2 and judged == []  # at rest: not re-checked
    second = u.records[1]["actor"]
    pose = second.pose.sp
    second.set_pose(sapien.Pose(p=pose.p + np.array([0.1, 0.0, 0.0]), q=pose.q))  # to a free spot
    for _ in range(40):  # it comes to rest there, unjudged (and falls asleep again)
        u._step_action(None)
    assert int(u.evaluate()["num_as_planned"][0]) == 1 and set(judged) == {1}  # (and its reason)


def test_three_box_episode_with_a_heuristic_succeeds(env):
    u = env.unwrapped
    env.reset(seed=1)
    policy = make_policy("ep-priority")
    policy.reset(1, 1)
    for _ in range(5):
        _, _, terminated, _, info = env.step(u.policy_action(policy))
        if bool(terminated[0]):
            break
    assert bool(info["success"][0]) and bool(info["done"][0]) and not bool(info["fail"][0])
    assert int(info["num_placed"][0]) == 3 == int(info["num_as_planned"][0])
    planned = float(info["planned_utilization"][0])
    assert planned == pytest.approx((36 + 12 + 16) / 24000)
    assert float(info["executed_utilization"][0]) == pytest.approx(planned)
    assert all(r["error_xy_m"] < 0.005 and r["tilt_deg"] < 5.0 for r in u.records)
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step([0, 0, 0])


def test_boxes_are_solved_with_enough_position_iterations(env):
    """At ManiSkill's default 15 TGS position iterations a box at rest on another creeps in yaw
    (paper-m1 seed 2, full support: box 68 turned 0.6 -> 5.15 deg over 68 placements, nothing
    touching it but the box below), and at 40 iterations and 100 Hz boxes on two supporters of a
    stable bin still did (seeds 1 and 2 failed); every box is solved with
    SOLVER_POSITION_ITERATIONS (80) at SIM_FREQ_HZ (200)."""
    from tibin.maniskill_task.bin_pack_suction import SIM_FREQ_HZ, SOLVER_POSITION_ITERATIONS

    u = env.unwrapped
    env.reset(seed=0)
    assert SOLVER_POSITION_ITERATIONS >= 80 and SIM_FREQ_HZ >= 200
    assert u.sim_config.scene_config.solver_position_iterations == SOLVER_POSITION_ITERATIONS
    assert u.sim_freq == SIM_FREQ_HZ
    env.step([0, 0, 0])
    bodies = [r["actor"]._bodies[0] for r in u.records] + [u._current["actor"]._bodies[0]]
    assert all(b.solver_position_iterations == SOLVER_POSITION_ITERATIONS for b in bodies)
    env.reset(seed=0)


def test_the_slow_descent_starts_above_the_wall_next_to_a_wall(env):
    """A box lowered fast past a wall's top edge, 1.5 mm from it, snagged on it (paper-m1 seed
    2 under stable, box 33 in a corner): the slow final descent of a footprint that touches a
    wall starts above the wall top, not only above the neighbouring stacks."""
    u = env.unwrapped
    env.reset(seed=0)
    L, W, _ = u.container_spec.container_dims
    h, margin = 0.03, u.motion_config.final_margin_m
    floor = float(u.container_origin_m[2])
    assert u._slow_descent_z(10, 10, 3, 3, h) == pytest.approx(floor + h + margin)  # empty bin
    for x, y, a, b in ((0, 10, 3, 3), (10, 0, 3, 3), (L - 3, 10, 3, 3), (10, W - 2, 3, 2), (0, 0, 4, 4)):
        assert u._slow_descent_z(x, y, a, b, h) == pytest.approx(u.wall_top_z + h + margin), (x, y)
    assert u.wall_top_z > floor + 0.1


def test_a_yaw_out_of_reach_turns_the_box_the_other_way(env, monkeypatch):
    """When the waypoints at yaw 0 are out of reach the arm places the box turned by 180 deg."""
    u = env.unwrapped
    env.reset(seed=0)
    check = u.motion.check_reachable
    yaws = []

    def picky(waypoints):
        yaw = waypoints[3][2]  # "above the target"
        yaws.append(yaw)
        if yaw == 0.0:
            raise UnreachableError("above the target: out of the arm's reach (test)")
        return check(waypoints)

    monkeypatch.setattr(u.motion, "check_reachable", picky)
    env.step([5, 5, 0])
    assert len(yaws) == 2 and abs(yaws[1]) == pytest.approx(math.pi)
    rec = u.records[-1]
    assert rec["as_planned"] and rec["error_xy_m"] < 0.005, rec
    monkeypatch.setattr(u.motion, "check_reachable", lambda w: picky([*w[:3], (w[3][0], w[3][1], 0.0)]))
    with pytest.raises(UnreachableError, match="either way round"):
        env.step([20, 5, 0])
    env.reset(seed=0)


def test_a_box_knocked_out_of_place_fails_the_episode_and_names_the_box(env):
    u = env.unwrapped
    env.reset(seed=0)
    env.step([0, 0, 0])
    first = u.records[-1]["actor"]
    pose = first.pose.sp
    pose.set_p(pose.p + [0.02, 0.0, 0.0])  # 2 cm off its planned place
    first.set_pose(pose)
    _, _, terminated, _, info = env.step([20, 15, 0])
    assert bool(info["fail"][0]) and bool(terminated[0]) and not bool(info["success"][0])
    assert u.failed_at == 1 and u.failed_boxes == [0]
    assert "box(es) 0 (moved after release) out of tolerance while box 1 was placed" == u.end_reason
    env.reset(seed=0)
    assert u.failed_at is None and u.failed_boxes == []


def test_bad_actions_are_refused_and_leave_the_env_usable(env):
    """Actions outside the action space are refused; an infeasible one inside it is refused
    with ``strict`` (by default it gets the fallback: tests/test_maniskill_high_level.py)."""
    u = env.unwrapped
    env.reset(seed=0)
    u.strict = True
    try:
        with pytest.raises(ValueError, match="cannot be placed"):
            env.step([38, 0, 0])  # a 4-long box at x = 38 sticks out of the 40-cell bin
    finally:
        u.strict = False
    with pytest.raises(ValueError, match="HHPPO actions"):
        env.step(7)  # an int: HHPPO actions go through policy_action
    with pytest.raises(ValueError, match="shape"):
        env.step([1, 2])
    with pytest.raises(ValueError, match="outside the action space"):
        env.step([40, 0, 0])
    assert u.records == [] and float(u.engine.utilization[0]) == 0.0
    env.step([0, 0, 0])  # still fine
    assert u.records[-1]["as_planned"]


def test_unreachable_motion_is_an_error_not_a_hang(env):
    u = env.unwrapped
    env.reset(seed=0)
    with pytest.raises(UnreachableError, match="out of the arm's reach"):
        u.motion.check_reachable([("far away", (1.5, 0.0, 0.3), 0.0)])
    t0 = time.perf_counter()
    with pytest.raises(UnreachableError, match="IK failed during the move"):
        u.motion.move_to((1.5, 0.0, 0.3), 0.0, "far away")  # the controller would hold silently
    assert time.perf_counter() - t0 < 30
    env.reset(seed=0)


def test_a_pose_one_ik_jump_misses_is_reached_along_the_line(env, monkeypatch):
    """Where one IK jump from the arm's configuration finds no solution (Pinocchio's solver is
    local), ``check_reachable`` follows the straight line in short steps, as the move does; a
    pose out of reach is still refused."""
    u = env.unwrapped
    env.reset(seed=0)
    real_ik, misses = u.motion.ik, []
    last = [u.motion.tcp_p()]

    def short_jumps_only(p, yaw, q0):  # a solver that fails on any jump longer than 10 cm
        p = np.asarray(p, dtype=np.float64)
        if np.linalg.norm(p - last[0]) > 0.1:
            misses.append(p)
            return None
        sol = real_ik(p, yaw, q0)
        if sol is not None:
            last[0] = p
        return sol

    monkeypatch.setattr(u.motion, "ik", short_jumps_only)
    target = np.asarray(u._pad_center, dtype=np.float64) + (0.0, 0.0, 0.12)
    assert np.linalg.norm(target - last[0]) > 0.2
    u.motion.check_reachable([("above the pad", tuple(target), 0.3)])
    assert misses and np.allclose(last[0], target)
    with pytest.raises(UnreachableError, match="far away"):
        u.motion.check_reachable([("far away", (1.5, 0.0, 0.3), 0.0)])


def test_bad_settings_give_clear_errors():
    with pytest.raises(ItemError, match="larger than the container"):
        gym.make("BinPackSuction-v1", items=[[50, 10, 10]], **KW)  # larger than the 40 x 30 x 20 bin
    with pytest.raises(ValueError, match="pick area"):
        gym.make("BinPackSuction-v1", items=[[15, 5, 5]], container_dims=(60, 30, 20), **KW)
    with pytest.raises(ValueError, match="perception"):
        gym.make("BinPackSuction-v1", perception="lidar", **KW)
    with pytest.raises(UnreachableError, match="container_origin_m"):
        gym.make("BinPackSuction-v1", items=ITEMS, container_origin_m=(1.2, 0.0, 0.01), **KW)


def test_low_level_control_and_suction():
    """high_level=False: pd_ee_pose steps with suction as the last action value; suction holds
    the box only with the cup on its top (attach() says why not), and lets it go when off."""
    import torch

    from tibin.maniskill_task.motion import SuctionError

    e = gym.make(
        "BinPackSuction-v1",
        items=ITEMS,
        high_level=False,
        control_mode="pd_ee_pose",
        perception="ground_truth",
        obs_mode="state",
        **KW,
    )
    try:
        u = e.unwrapped
        e.reset(seed=0)
        assert e.action_space.shape == (7,)  # pd_ee_pose's 6 and suction

        def act(p, on):
            return torch.cat(
                [u.motion.action(p, u._current["yaw"]), torch.tensor([[1.0 if on else -1.0]])], 1
            )

        with pytest.raises(SuctionError, match="not on the box top"):
            u.attach()
        top = np.asarray(u._current["top_center_m"])
        e.step(act((top[0], top[1], top[2] + 0.1), True))  # suction on, far above: holds nothing
        assert not u.suction.holding
        for z in (top[2] + 0.1, top[2]):
            for _ in range(25):
                e.step(act((top[0], top[1], z), False))
        box = u._current["actor"]
        z0 = float(box.pose.p[0, 2])
        for _ in range(25):
            e.step(act((top[0], top[1], top[2] + 0.1), True))
        assert u.suction.holding and float(box.pose.p[0, 2]) - z0 > 0.09  # lifted with the cup
        e.step(act((top[0], top[1], top[2] + 0.1), False))
        assert not u.suction.holding
        for _ in range(20):
            e.step(None)
        assert float(box.pose.p[0, 2]) - z0 < 0.01  # fell back onto the pad
        assert u.records == [], "a box back on the pad is not placed"
        with pytest.raises(ValueError, match=r"a low-level action is \(7,\) numbers"):
            e.step(u.motion.action(top, 0.0))  # 6 values: no suction
    finally:
        e.close()


_runner = load_runner


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--boxes", "0"], "--boxes"),
        (["--policy", "nope"], "unknown policy"),
        (["--items", "x.jsonl"], "--container"),
        (["--preset", "paper-m1", "--items", "x.jsonl"], "not allowed with"),
        (["--frobnicate"], "unrecognized"),
        (["--preset", "no-such-preset", "--boxes", "1"], "preset"),
        (["--support", "glue"], "invalid choice"),
        (["--clearance", "1.5"], "--clearance"),
        (["--clearance", "nan"], "--clearance"),
    ],
)
def test_runner_bad_input_is_one_line(argv, match, tmp_path, capsys):
    rc = _runner().main([*argv, "--out", str(tmp_path)])
    cap = capsys.readouterr()
    assert rc == 2
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("run_maniskill: error: ") and match in lines[0], cap.err


def test_runner_table_says_failed_and_where():
    s = {
        "success": False,
        "fail": True,
        "end_reason": "box(es) 3 (toppled) out of tolerance while box 5 was placed",
        "failed_at_box": 5,
        "support_rule": "partial",
        "clearance_mm": 3.0,
        "boxes": 6,
        "as_planned": 5,
    }
    s.update(dict.fromkeys(["planned_utilization", "executed_utilization", "mean_xy_error_mm"], 0.1))
    for k in (
        "max_xy_error_mm",
        "final_mean_xy_error_mm",
        "final_max_xy_error_mm",
        "final_max_yaw_error_deg",
        "max_xy_error_gain_after_release_mm",
        "max_yaw_error_gain_after_release_deg",
    ):
        s[k] = 0.1
    for k in ("mean_z_error_mm", "mean_yaw_error_deg", "max_tilt_deg"):
        s[k] = 0.1
    for k in ("mean_size_error_mm", "max_size_error_mm", "cells_measured_right", "wall_s_per_box"):
        s[k] = 0.1
    s.update(perception_s_per_box=0.01, control_steps_per_box=70, picture_s=0.0, failures={"toppled": 1})
    table = _runner()._table(s).splitlines()
    first = table[0]
    assert first.split()[0] == "episode" and "FAILED at box 5" in first and "3 (toppled)" in first
    assert any(
        line.startswith("boxes out of tolerance, why") and line.endswith("toppled 1") for line in table
    )


def test_runner_writes_results_and_storyboard(tmp_path, capsys):
    """Also: --support and --clearance reach the engine and the boxes; --trace writes every
    box's errors after every placement."""
    out = tmp_path / "run"
    argv = ["--boxes", "2", "--seed", "0", "--no-video", "--quiet", "--trace", "--out", str(out)]
    rc = _runner().main([*argv, "--support", "drl2021", "--clearance", "0.2"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "executed utilization" in cap.out and "wall time per box" in cap.out
    assert cap.out.splitlines()[0].split()[:2] == ["episode", "SUCCESS"]
    data = json.loads((out / "results.json").read_text())
    assert data["support_rule"] == "drl2021" and data["clearance_m"] == pytest.approx(0.002)
    assert data["boxes"][0]["true_size_m"][0] == pytest.approx(
        data["boxes"][0]["true_cells"][0] * 0.01 - 0.002
    )
    s = data["summary"]
    assert s["support_rule"] == "drl2021" and s["failed_at_box"] is None
    assert s["boxes"] == 2 and s["as_planned"] == 2 and s["success"]
    assert s["executed_utilization"] == pytest.approx(s["planned_utilization"]) and s["max_xy_error_mm"] < 5
    assert s["final_max_xy_error_mm"] < 5 and s["final_mean_xy_error_mm"] <= s["final_max_xy_error_mm"]
    assert all(b["final_error_xy_m"] < 0.005 for b in data["boxes"])
    assert "xy error at the end" in cap.out
    assert len(data["boxes"]) == 2 and "actor" not in data["boxes"][0]
    assert (out / "storyboard.png").stat().st_size > 10_000
    assert not list(out.glob("*.tmp"))
    assert 0 <= s["max_xy_error_gain_after_release_mm"] < 5 and "largest error gain after release" in cap.out
    with np.load(out / "trace.npz") as tr:
        xy, yaw = tr["xy_error_mm"], tr["yaw_error_deg"]
    assert xy.shape == yaw.shape == (2, 2) and np.isnan(xy[0, 1]) and not np.isnan(xy[1]).any()
    # row k: the errors after placement k; the box placed at k has its error at release there
    for k, b in enumerate(data["boxes"]):
        assert xy[k, k] == pytest.approx(1e3 * b["error_xy_m"]) and yaw[k, k] == pytest.approx(
            b["error_yaw_deg"]
        )
    assert xy[-1, 0] == pytest.approx(1e3 * data["boxes"][0]["final_error_xy_m"])
