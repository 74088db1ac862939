"""BinPackSuction-v1, high-level mode: the action space is what ``step()`` accepts, the action mask
agrees with the engine and the reference, infeasible actions get the penalty and the fallback
(or a ``ValueError`` with ``strict=True``), every reward mode equals its ``compute_*_reward``,
the docstring's facts hold, the boxes are in ``segmentation_id_map``.

CPU simulation; ground-truth perception (the camera is tested in ``test_maniskill_task.py``);
one module-scoped env (and a small strict one without rotation). Skipped without SAPIEN /
ManiSkill (``pip install 'tibin[robot]'``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("sapien")
pytest.importorskip("mani_skill")

import gymnasium as gym  # noqa: E402

import tibin.maniskill_task  # noqa: E402,F401
from tibin import kernels  # noqa: E402
from tibin.decision import Decision, Policy  # noqa: E402
from tibin.engine import PackingEngine  # noqa: E402
from tibin.policies import make_policy  # noqa: E402
from tibin.reference import ReferenceBin  # noqa: E402
from tibin.types import PENALTY_OTHER_POINT  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ITEMS = [[4, 3, 3], [3, 2, 2], [2, 2, 4], [5, 4, 2], [3, 3, 2]]
KW = dict(sim_backend="cpu", render_backend="cpu", perception="ground_truth", obs_mode="state_dict")
NUM_BOXES = 4


@pytest.fixture(scope="module")
def env():
    e = gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=NUM_BOXES, reward_mode="dense", **KW)
    e.reset(seed=0)  # whichever test a worker runs first, the env has been reset (gymnasium checks)
    yield e
    e.close()


# ---------------------------------------------------------------------------- helpers
def _replayed_reference(u) -> ReferenceBin:
    """The pure-Python reference bin with the env's placements (the measured cells the engine
    was shown), independent of the Taichi kernels."""
    ref = ReferenceBin(u.container_spec)
    for r in u.records:
        ref.see_item(r["measured_cells"])
        ref.place_at(r["measured_cells"], r["position"][0], r["position"][1], r["orientation"])
    return ref


def _reference_mask(u) -> np.ndarray:
    ref = _replayed_reference(u)
    item = u._current["cells"].tolist()
    L, W, _ = u.container_spec.container_dims
    return np.array(
        [
            [[ref.target_candidate(item, x, y, o).feasible for o in range(2)] for y in range(W)]
            for x in range(L)
        ]
    )


def _engine_accepts(u, targets: np.ndarray, chunk: int = 256) -> np.ndarray:
    """``(n,)`` bool: would ``PackingEngine.place_at`` take each ``(x, y, orientation)`` for the
    box on the pad, after the env's placements? One bin per target, replayed on a fresh engine;
    ``place_at`` marks the infeasible ones (slot -2) and changes nothing when there are any."""
    out = []
    eng = PackingEngine(u.container_spec, chunk)
    box = torch.as_tensor(np.asarray(u._current["cells"], dtype=np.int32))
    for i in range(0, len(targets), chunk):
        t = torch.as_tensor(targets[i : i + chunk].astype(np.int32))
        n = len(t)
        mask = torch.arange(chunk) < n
        eng.reset()
        for r in u.records:
            eng.show(torch.as_tensor(np.asarray(r["measured_cells"], dtype=np.int32)).expand(chunk, 3), mask)
            pos = [r["position"][0], r["position"][1], r["orientation"]]
            eng.place_at(torch.tensor([pos] * chunk, dtype=torch.int32), mask)
        eng.show(box.expand(chunk, 3).contiguous(), mask)
        full = torch.zeros((chunk, 3), dtype=torch.int32)
        full[:n] = t
        try:
            eng.place_at(full, mask)
        except ValueError:
            pass
        out.append((eng.placed[:n, kernels.PL_SLOT] != -2).numpy())
    return np.concatenate(out)


def _mask_of(info) -> np.ndarray:
    m = info["action_mask"]
    assert m.dtype == torch.bool and tuple(m.shape) == (1, 40, 30, 2)
    return m[0].numpy()


def _step_ok(env, action):
    """A step with a feasible action: placed exactly there, no penalty."""
    u = env.unwrapped
    out = env.step(action)
    info = out[4]
    rec = u.records[-1]
    assert not bool(info["invalid_action"][0]) and float(info["penalty"][0]) == 0.0
    assert [*rec["position"][:2], rec["orientation"]] == [int(v) for v in np.asarray(action).reshape(3)]
    return out


# ---------------------------------------------------------------------------- action space
def test_action_space_samples_are_accepted(env):
    """Whatever ``action_space.sample()`` gives, ``step()`` takes (feasible or not); batched
    ``(1, 3)`` tensors and lists too."""
    u = env.unwrapped
    _, info = env.reset(seed=0)
    L, W, _ = u.container_spec.container_dims
    space = env.action_space
    assert isinstance(space, gym.spaces.MultiDiscrete) and space.nvec.tolist() == [L, W, 2]
    assert u.single_action_space == space
    space.seed(3)
    forms = [lambda a: a, lambda a: torch.as_tensor(a)[None], lambda a: a.tolist()]
    for k in range(NUM_BOXES):
        a = space.sample()
        assert space.contains(a)
        feasible = bool(_mask_of(info)[tuple(a)])
        _, reward, terminated, _, info = env.step(forms[k % 3](a))
        rec = u.records[-1]
        assert rec["requested"] == a.tolist() and rec["invalid_action"] == (not feasible)
        assert bool(info["invalid_action"][0]) == (not feasible)
        if feasible:
            assert [*rec["position"][:2], rec["orientation"]] == a.tolist()
        assert rec["as_planned"], rec
    assert bool(terminated[0]) and bool(info["success"][0]) and int(info["num_placed"][0]) == NUM_BOXES
    assert not _mask_of(info).any()  # nothing waits on the pad
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(space.sample())


@pytest.mark.parametrize(
    "bad, match",
    [
        (0, "HHPPO"),
        (7, "HHPPO"),
        (np.int64(3), "HHPPO"),
        (torch.tensor(2), "HHPPO"),
        ([1, 2], "shape"),
        ([1.0, 2.5, 0.0], "integers"),  # whole numbers as floats are fine (test_maniskill_replay.py)
        (np.array([1.0, np.nan, 0.0], dtype=np.float32), "integers"),
        (np.array([1.5, 2, 0]), "integers"),
        (np.array([1, 2, 0], dtype=np.uint64), "integers"),
        ("abc", "shape"),
        ([[1, 2, 0], [3, 4, 1]], "shape"),
        ([1, [2], 0], "shape"),
        ([40, 0, 0], "outside the action space"),
        ([0, 30, 0], "outside the action space"),
        ([0, 0, 2], "outside the action space"),
        ([-1, 0, 0], "outside the action space"),
    ],
)
def test_what_is_not_in_the_space_is_refused_and_changes_nothing(env, bad, match):
    u = env.unwrapped
    if u._done or u.records:
        env.reset(seed=0)
    mask = u._action_mask.copy()
    with pytest.raises(ValueError, match=match) as err:
        env.step(bad)
    assert "\n" not in str(err.value)
    assert u.records == [] and float(u.engine.utilization[0]) == 0.0 and u._current is not None
    assert np.array_equal(u._action_mask, mask)
    try:
        member = env.action_space.contains(bad if isinstance(bad, np.ndarray) else np.asarray(bad))
    except ValueError:  # numpy refuses the ragged list
        member = False
    assert not member  # what step() refuses is not in the space either


# ---------------------------------------------------------------------------- action mask
def test_mask_agrees_with_the_reference_the_engine_and_step(env):
    """For each box: ``info["action_mask"]`` (also in the observation) is the reference bin's
    feasibility of every (x, y, orientation); the engine's ``place_at`` takes every masked-True
    one and refuses every masked-False one; a masked-True step is placed there."""
    u = env.unwrapped
    obs, info = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for k in range(3):
        mask = _mask_of(info)
        assert np.array_equal(obs["extra"]["action_mask"][0].numpy(), mask)
        want = _reference_mask(u)
        assert np.array_equal(mask, want), np.argwhere(mask != want)[:5]
        assert 0 < mask.sum() < mask.size
        every = np.argwhere(np.ones_like(mask))
        accepted = _engine_accepts(u, every)
        assert np.array_equal(accepted, mask[tuple(every.T)]), every[accepted != mask[tuple(every.T)]][:5]
        true = np.argwhere(mask)
        a = true[rng.integers(len(true))]
        if k == 1:  # a placement on top of the first box
            first = u.records[0]
            a = np.array([first["position"][0], first["position"][1], 0])
            assert mask[tuple(a)]
        obs, _, _, _, info = _step_ok(env, a)
        ref = _replayed_reference(u)
        assert u.records[-1]["position"][2] == int(ref.heights[a[0], a[1]]) - u.records[-1]["size"][2]


def test_mask_without_rotation_and_strict_mode():
    """``allow_rotation=False``: orientation 1 is never feasible; ``strict=True``: an infeasible
    action is a ``ValueError`` that changes nothing (and a feasible one is placed)."""
    e = gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=2, allow_rotation=False, strict=True, **KW)
    try:
        u = e.unwrapped
        assert u.strict and not u.container_spec.allow_rotation
        _, info = e.reset(seed=0)
        mask = _mask_of(info)
        assert mask[..., 0].any() and not mask[..., 1].any()
        assert np.array_equal(mask, _reference_mask(u))
        for bad, match in (([5, 5, 1], "cannot be placed"), ([38, 0, 0], "cannot be placed")):
            with pytest.raises(ValueError, match=match):
                e.step(bad)
            assert u.records == [] and float(u.engine.utilization[0]) == 0.0
        _step_ok(e, [5, 5, 0])
        assert u.records[-1]["as_planned"]
    finally:
        e.close()


# ---------------------------------------------------------------------------- infeasible actions
def test_an_infeasible_action_gets_the_penalty_and_the_fallback(env):
    """As BinPackVectorEnv in grid mode with invalid_action="penalty": the best grid candidate
    by priority sorting (``grid-priority``'s choice, here on top of the first box, not the
    deepest-bottom-left floor cell) is placed, the penalty is 10; ``strict`` (switched on the
    same env) refuses the action instead."""
    u = env.unwrapped
    env.reset(seed=0)
    _, _, _, _, info = _step_ok(env, [0, 0, 0])
    assert u._current["cells"].tolist() == [3, 2, 2]
    bad = [38, 0, 0]  # 3 cells long at x = 38 of 40: sticks out
    assert not _mask_of(info)[tuple(bad)]
    u.strict = True
    try:
        with pytest.raises(ValueError, match="cannot be placed.*action_mask"):
            env.step(bad)
    finally:
        u.strict = False
    assert len(u.records) == 1 and int(u.engine.num_items[0]) == 1
    expected = make_policy("grid-priority").act(u.engine, u._mask).targets[0].tolist()
    assert expected == [0, 0, 0] != u.engine.best_grid_positions(u._mask)[0].tolist()
    assert _mask_of(info)[tuple(expected)]
    _, reward, terminated, _, info = env.step(np.array(bad))
    rec = u.records[-1]
    assert [*rec["position"][:2], rec["orientation"]] == expected and rec["position"][2] == 3
    assert rec["invalid_action"] and rec["requested"] == bad and rec["as_planned"]
    assert bool(info["invalid_action"][0]) and float(info["penalty"][0]) == PENALTY_OTHER_POINT == 10
    assert float(info["executed_utilization_change"][0]) == pytest.approx(12 / 24000)
    assert float(reward[0]) == pytest.approx(100 * 12 / 24000 - 10)
    assert not bool(terminated[0])
    # the next step is judged on its own: no penalty left over
    a = np.argwhere(_mask_of(info))[0]
    _, reward, _, _, info = _step_ok(env, a)
    assert float(reward[0]) == pytest.approx(100 * 16 / 24000)


# ---------------------------------------------------------------------------- rewards
def _rewards(u, info, action):
    return {
        "dense": u.compute_dense_reward(None, action, info),
        "normalized_dense": u.compute_normalized_dense_reward(None, action, info),
        "sparse": u.compute_sparse_reward(None, action, info),
    }


def test_every_reward_mode_is_its_compute_function(env):
    """Each step under another reward mode: the reward ``step()`` returns is exactly the mode's
    ``compute_*_reward`` of the step's info; dense = 100 x the change in executed utilization
    - penalty, normalized = dense / 100, sparse = 1 at success only; the dense return is 100 x
    the final executed utilization - 10 per infeasible action."""
    u = env.unwrapped
    _, info = env.reset(seed=2)
    modes = ["dense", "normalized_dense", "sparse", "sparse"]
    feasible = [True, False, True, True]
    dense_sum = 0.0
    try:
        for mode, ok in zip(modes, feasible, strict=True):
            u._reward_mode = mode
            mask = _mask_of(info)
            a = np.argwhere(mask)[-1] if ok else np.argwhere(~mask)[0]
            _, reward, terminated, _, info = env.step(a)
            assert reward.dtype == torch.float32 and tuple(reward.shape) == (1,)
            r = _rewards(u, info, a)
            assert torch.equal(reward, r[mode]), (mode, reward, r)
            gain = float(info["executed_utilization_change"][0])
            penalty = float(info["penalty"][0])
            assert penalty == (0.0 if ok else 10.0) and gain > 0
            assert float(r["dense"][0]) == pytest.approx(100 * gain - penalty)
            assert float(r["normalized_dense"][0]) == pytest.approx(float(r["dense"][0]) / 100)
            assert float(r["normalized_dense"][0]) <= 1.0
            assert float(r["sparse"][0]) == float(bool(info["success"][0]))
            dense_sum += float(r["dense"][0])
        assert bool(terminated[0]) and bool(info["success"][0]) and float(reward[0]) == 1.0
        final = float(info["executed_utilization"][0])
        assert dense_sum == pytest.approx(100 * final - 10 * feasible.count(False))
        u._reward_mode = "none"
        env.reset(seed=2)
        _, reward, _, _, _ = env.step(np.argwhere(u._action_mask)[0])
        assert torch.equal(reward, torch.zeros(1))
    finally:
        u._reward_mode = "dense"


def test_a_knocked_box_takes_its_share_back(env):
    """The executed utilization counts boxes within tolerance: a box pushed out of place makes
    the next step's dense reward negative (and the episode fail)."""
    u = env.unwrapped
    _, info = env.reset(seed=0)
    _, _, _, _, info = _step_ok(env, [0, 0, 0])
    first = u.records[-1]["actor"]
    pose = first.pose.sp
    pose.set_p(pose.p + [0.02, 0.0, 0.0])
    first.set_pose(pose)
    _, reward, terminated, _, info = _step_ok(env, [20, 15, 0])
    assert bool(info["fail"][0]) and bool(terminated[0])
    assert float(info["executed_utilization_change"][0]) == pytest.approx((12 - 36) / 24000)
    assert float(reward[0]) == pytest.approx(100 * (12 - 36) / 24000)
    assert torch.equal(reward, u.compute_dense_reward(None, None, info))


# ---------------------------------------------------------------------------- policies, closing
class _HHPPO(Policy):
    """Always the same HHPPO action (the trained agents decide this way)."""

    def __init__(self, action: int):
        self.action = action

    def act(self, engine, mask):
        return Decision(
            closed=engine.any_feasible == 0, actions=torch.tensor([self.action], dtype=torch.int32)
        )


class _Closer(Policy):
    def act(self, engine, mask):
        return Decision(
            closed=torch.ones(1, dtype=torch.bool), targets=torch.zeros((1, 3), dtype=torch.int32)
        )


def test_policy_action_is_an_action_of_the_space(env):
    """A target policy's choice is returned as it is; an HHPPO action is resolved as the
    reference resolves it (the Eq. 7 fallback included) without touching the env's engine; a
    closing policy gives None, which close_bin() (or the deprecated step(None)) handles."""
    u = env.unwrapped
    env.reset(seed=0)
    _step_ok(env, [0, 0, 0])
    _step_ok(env, [36, 28, 0])  # the 3 x 2 box: no front point, its right point at x = 39
    space = env.action_space
    policy = make_policy("ep-priority")
    a = u.policy_action(policy)
    assert isinstance(a, np.ndarray) and a.dtype == np.int64 and space.contains(a)
    assert a.tolist() == policy.act(u.engine, u._mask).targets[0].tolist()
    ref = _replayed_reference(u)
    item = u._current["cells"].tolist()
    cands = ref.candidates(item)
    slots = ref.action_slots(cands)
    heights = u.engine.state.heights.clone()
    penalties = set()
    for k in range(6):
        a = u.policy_action(_HHPPO(k))
        assert space.contains(a) and u._action_mask[tuple(a)]
        slot, o, pen = ref.resolve(k, cands, slots)
        penalties.add(pen)
        assert a.tolist() == [*ref.ep_pos[slot][:2].tolist(), o], k
    assert penalties != {0}  # some of the six needed the fallback
    assert torch.equal(u.engine.state.heights, heights) and int(u.engine.num_items[0]) == 2
    assert u.policy_action(_Closer()) is None
    _, reward, terminated, _, info = u.close_bin()
    assert bool(terminated[0]) and bool(info["success"][0]) and u.end_reason == "closed by the policy"
    assert float(reward[0]) == 0.0 and int(info["num_placed"][0]) == 2
    assert u.policy_action(policy) is None  # nothing waits
    env.reset(seed=0)
    with pytest.warns(DeprecationWarning, match="close_bin"):
        env.step(None)
    assert u._done and u.end_reason == "closed by the policy"


# ---------------------------------------------------------------------------- docs, segmentation
def test_the_docstring_says_what_the_env_does(env):
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    doc = type(u).__doc__
    L, W, H = u.container_spec.container_dims
    assert u.control_mode == "pd_ee_pose" and "straight Cartesian lines on ``pd_ee_pose``" in doc
    # high_level=False without control_mode: ManiSkill takes the agent's first mode
    assert u.agent.supported_control_modes[0] == "pd_joint_delta_pos"
    assert "default ``pd_joint_delta_pos``: ``(8,)``, 7" in doc and len(u.agent.robot.active_joints) == 7
    assert "``pd_ee_pose``: ``(7,)``, position + XYZ Euler angles" in doc  # and suction last
    for key in ("qpos", "qvel"):
        assert tuple(obs["agent"][key].shape) == (1, 7) and f"``{key} (1, 7)``" in doc
    assert "(1, 9)" not in doc
    assert tuple(obs["extra"]["action_mask"].shape) == (1, L, W, 2) and "``action_mask (1, L, W, 2)``" in doc
    assert "``action_space = MultiDiscrete([L, W, 2])``" in doc
    said = re.search(r"PENALTY_OTHER_POINT`\s*\((\d+)\)", doc)
    assert said and int(said.group(1)) == PENALTY_OTHER_POINT
    # every file the motion module cites exists
    motion = (ROOT / "tibin" / "maniskill_task" / "motion.py").read_text()
    cited = re.findall(r"``([\w./-]+\.md)``", motion)
    assert cited and all((ROOT / c).is_file() for c in cited), cited


def test_the_boxes_are_in_the_segmentation_id_map(env):
    """Every box of the pool, from the start: built in _load_scene, the same actors (and ids)
    after a reset of the same sequence."""
    u = env.unwrapped

    def sid(obj):  # as ManiSkill's segmentation_id_map reads actors and links
        o = obj._objs[0]
        return o.per_scene_id if hasattr(o, "per_scene_id") else o.entity.per_scene_id

    env.reset(seed=0)
    old = u._current["actor"]
    assert u.segmentation_id_map[sid(old)].name == old.name == "box_0"
    assert u.segmentation_id_map[sid(u.agent.robot.links[0])].name == u.agent.robot.links[0].name
    ids = {k: v.name for k, v in u.segmentation_id_map.items()}
    assert all(ids[sid(a)] == f"box_{k}" for k, a in enumerate(u._pool)) and u.pool_size == NUM_BOXES
    _step_ok(env, [0, 0, 0])
    new = u._current["actor"]
    assert ids[sid(new)] == "box_1" and new is u._pool[1]
    env.reset(seed=0)
    assert {k: v.name for k, v in u.segmentation_id_map.items()} == ids
    assert u._current["actor"] is old
