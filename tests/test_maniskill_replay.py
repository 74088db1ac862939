"""BinPackSuction-v1 as a ManiSkill-native task: the box pool, states, trajectories and replay.

- Every box of the episode's sequence is built in ``_load_scene`` and parked (kinematic,
  invisible, under the ground) until its turn; a new sequence reconfigures the scene.
- ``get_state_dict`` / ``set_state_dict`` (and the flat ``get_state`` / ``set_state``) restore a
  bin mid-episode: the same state after setting it, the same plan when continued.
- ``RecordEpisode`` trajectories replay with ManiSkill's own tool (by actions and by states) to
  the same final poses; tibin's ``RecordEpisode`` puts the motion into the video.
- One scene on the CPU simulator: GPU backends and ``num_envs > 1`` are refused in one line.

CPU simulation, ground-truth perception. Skipped without SAPIEN / ManiSkill.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("sapien")
pytest.importorskip("mani_skill")

import gymnasium as gym  # noqa: E402
import h5py  # noqa: E402

import tibin.maniskill_task  # noqa: E402,F401
from tibin.maniskill_task import replay  # noqa: E402
from tibin.maniskill_task.record import RecordEpisode  # noqa: E402
from tibin.policies import make_policy  # noqa: E402

ITEMS = [[4, 3, 3], [3, 2, 2], [2, 2, 4], [5, 4, 2], [3, 3, 2]]
KW = dict(sim_backend="cpu", render_backend="cpu", perception="ground_truth", obs_mode="state_dict")


def _same(a, b, path="") -> None:
    """Nested state dicts equal leaf by leaf: the task part exactly; the simulator's to 1e-6 (an
    articulation's root pose reads back with float noise of 1e-8 from PhysX)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}/{k}")
    else:
        ta, tb = torch.as_tensor(np.asarray(a)), torch.as_tensor(np.asarray(b))
        assert ta.shape == tb.shape, path
        if path.startswith("/task"):
            tb = tb.to(ta.dtype)
            nan_ok = ta.is_floating_point() and torch.allclose(ta, tb, rtol=0, atol=0, equal_nan=True)
            assert torch.equal(ta, tb) or nan_ok, path
        else:
            assert torch.allclose(ta, tb.to(ta.dtype), atol=1e-6, rtol=0), path


def _play(env, policy, steps: int) -> None:
    u = env.unwrapped
    for _ in range(steps):
        env.step(u.policy_action(policy))


@pytest.fixture(scope="module")
def env():
    e = gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=4, **KW)
    e.reset(seed=0)
    yield e
    e.close()


def test_every_box_is_built_once_and_parked_until_its_turn(env):
    import sapien

    u = env.unwrapped
    env.reset(seed=0)
    assert u.pool_size == 4  # num_boxes; the sequence's first 4 boxes
    names = [a.name for a in u._pool]
    assert names == [f"box_{k}" for k in range(4)]
    assert set(names) <= set(u.get_state_dict()["actors"])  # the state always names them all
    ids = {v.name for v in u.segmentation_id_map.values()}
    assert set(names) <= ids
    pool = list(u._pool)

    def visible(a):
        return a._objs[0].find_component_by_type(sapien.render.RenderBodyComponent).visibility > 0

    assert u.boxes == pool[:1] and not pool[0]._bodies[0].kinematic and visible(pool[0])
    for a in pool[1:]:
        assert a._bodies[0].kinematic and not visible(a) and float(a.pose.p[0, 2]) < -0.5
    _play(env, make_policy("grid-flat"), 2)
    assert u.boxes == pool[:3] and not pool[2]._bodies[0].kinematic and pool[3]._bodies[0].kinematic
    env.reset(seed=0)
    assert list(u._pool) == pool, "a reset of the same sequence reuses the pool"
    assert all(a._bodies[0].kinematic for a in pool[1:]) and float(pool[1].pose.p[0, 2]) < -0.5


def test_a_new_sequence_builds_its_own_pool():
    e = gym.make("BinPackSuction-v1", items="paper-m1", num_boxes=3, **KW)
    try:
        u = e.unwrapped
        _, info = e.reset(seed=0)
        assert not info["reconfigure"]
        first = u._pool_cells.copy()
        _, info = e.reset(seed=0, options={"sequence": 1})
        assert info["reconfigure"] and u.pool_size == 3
        assert np.array_equal(u._pool_cells, u._source.sequence(1)[:3])
        assert not np.array_equal(u._pool_cells, first)
        _, info = e.reset(seed=1, options={"sequence": 1})
        assert not info["reconfigure"]
    finally:
        e.close()


def test_the_pool_holds_as_many_boxes_as_the_bin_can_take():
    """Without num_boxes: the longest prefix of the sequence that fits the bin by volume, and the
    box after it (the first that cannot be placed, spawned to end the episode)."""
    e = gym.make("BinPackSuction-v1", items="paper-m1", **KW)
    try:
        u = e.unwrapped
        seq = u._source.sequence(0)
        volume = np.cumsum(np.prod(seq, axis=1))
        n = u.pool_size
        assert volume[n - 2] <= 40 * 30 * 20 < volume[n - 1]
        assert 400 < n < 700
    finally:
        e.close()


def test_a_state_round_trips_and_continues_the_same_plan(env):
    u = env.unwrapped
    policy = make_policy("grid-flat")
    env.reset(seed=5)
    _play(env, policy, 2)
    state = u.get_state_dict()
    flat = u.get_state()
    _play(env, policy, 2)  # to the end (4 boxes)
    assert bool(u.evaluate()["done"][0])
    straight = [(r["position"], r["orientation"], r["error_xy_m"]) for r in u.records]
    poses = {k: v.clone() for k, v in u.get_state_dict()["actors"].items()}
    u.set_state_dict(state)
    _same(state, u.get_state_dict())
    assert len(u.records) == 2 and u._current["index"] == 2 and not bool(u.evaluate()["done"][0])
    assert u._pool[3]._bodies[0].kinematic and not u._pool[2]._bodies[0].kinematic
    _play(env, policy, 2)
    again = [(r["position"], r["orientation"], r["error_xy_m"]) for r in u.records]
    assert [r[:2] for r in again] == [r[:2] for r in straight]
    # PhysX's contact caches are not in any state: the same plan, poses equal to float noise
    assert max(abs(a[2] - b[2]) for a, b in zip(again, straight)) < 1e-5
    end = u.get_state_dict()["actors"]
    assert max(float((end[k] - poses[k]).abs().max()) for k in poses) < 1e-4
    # the flat vector: ManiSkill's own set_state would drop the task part
    u.set_state(flat)
    assert len(u.records) == 2 and u._current["index"] == 2
    assert u._action_mask.any() and np.array_equal(u._action_mask, u._feasible_placements())


def test_bad_states_are_refused_and_change_nothing(env):
    u = env.unwrapped
    env.reset(seed=0)
    state = u.get_state_dict()
    with pytest.raises(ValueError, match="'task' part"):
        u.set_state_dict({k: v for k, v in state.items() if k != "task"})
    other = gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=3, **KW)
    try:
        other.reset(seed=0)
        with pytest.raises(ValueError, match="pool of 3 boxes, this env's pool has 4"):
            u.set_state_dict(other.unwrapped.get_state_dict())
    finally:
        other.close()
    with pytest.raises(ValueError, match=r"a flat state of this env is \(1, "):
        u.set_state(u.get_state()[:, :-1])
    _same(state, u.get_state_dict())


def test_suction_is_part_of_the_state():
    e = gym.make("BinPackSuction-v1", items=ITEMS, high_level=False, control_mode="pd_ee_pose", **KW)
    try:
        u = e.unwrapped
        e.reset(seed=0)
        top = np.asarray(u._current["top_center_m"])
        for z in (top[2] + 0.1, top[2]):
            for _ in range(25):
                a = u.motion.action((top[0], top[1], z), u._current["yaw"])
                e.step(torch.cat([a, torch.tensor([[-1.0]])], 1))
        a = u.motion.action(top, u._current["yaw"])
        e.step(torch.cat([a, torch.tensor([[1.0]])], 1))  # suction on
        assert u.suction.holding
        held = u.get_state_dict()
        u.release()
        assert not u.suction.holding
        u.set_state_dict(held)
        assert u.suction.holding and u.suction.box is u._pool[0]
        assert np.allclose(u.suction.tcp_in_box.p, held["task"]["held_rel_pose"][0, :3].numpy())
    finally:
        e.close()


def test_gpu_and_many_scenes_are_refused_in_one_line():
    for kw in (dict(num_envs=2), dict(sim_backend="gpu"), dict(sim_backend="physx_cuda:0")):
        with pytest.raises(ValueError, match="one scene on the CPU simulator") as err:
            gym.make("BinPackSuction-v1", items=ITEMS, **{**KW, **kw})
        assert "\n" not in str(err.value)


def test_recorded_trajectories_replay_with_maniskills_tool(tmp_path):
    """RecordEpisode (tibin's: the motion in the video) writes an h5 that ManiSkill's replay tool
    replays, by actions and by states, to the recorded final poses."""
    e = gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=3, render_mode="rgb_array", **KW)
    e = RecordEpisode(e, str(tmp_path / "rec"), save_trajectory=True, save_video=True, trajectory_name="t")
    u = e.unwrapped
    e.reset(seed=3)
    policy = make_policy("grid-flat")
    _play(e, policy, 3)
    assert bool(u.evaluate()["success"][0])
    frames = len(e.render_images)
    e.close()
    assert frames > 3 * 10, f"{frames} frames for 3 boxes: one per box, not the motion"
    assert list((tmp_path / "rec").glob("*.mp4"))
    info = json.loads((tmp_path / "rec" / "t.json").read_text())
    assert info["env_info"]["env_id"] == "BinPackSuction-v1" and len(info["episodes"]) == 1
    with h5py.File(tmp_path / "rec" / "t.h5") as f:
        recorded = {k: v[-1] for k, v in f["traj_0/env_states/actors"].items()}
        assert f["traj_0/actions"].shape == (3, 3)
    for how in ([], ["--use-env-states"]):
        out = tmp_path / ("states" if how else "actions")
        out.mkdir()
        for name in ("t.h5", "t.json"):
            (out / name).write_bytes((tmp_path / "rec" / name).read_bytes())
        replay.main(["--traj-path", str(out / "t.h5"), "--save-traj", *how])
        (replayed_path,) = [p for p in out.glob("t.*.h5")]
        with h5py.File(replayed_path) as f:
            replayed = {k: v[-1] for k, v in f["traj_0/env_states/actors"].items()}
            assert bool(f["traj_0/success"][-1])
        assert replayed.keys() == recorded.keys()
        worst = max(float(np.abs(replayed[k] - recorded[k]).max()) for k in recorded)
        assert worst < 1e-6, f"replayed {how or 'by actions'}: final poses off by {worst}"
