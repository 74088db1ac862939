"""The gymnasium envs: checker, spaces, determinism, rewards against the reference, autoreset."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import tibin.env  # noqa: F401  (registers tibin/BinPack-v0)
from tibin import kernels as K
from tibin.env import BinPackEnv, BinPackVectorEnv
from tibin.features import DEFAULT_NUM_FEATURES, FEATURE_NAMES
from tibin.items import ItemError
from tibin.reference import ReferenceBin
from tibin.reward import RewardFn
from tibin.types import ContainerSpec


def test_gymnasium_env_checker_passes():
    env = gym.make("tibin/BinPack-v0", preset="pct")
    check_env(env.unwrapped, skip_render_check=True)


def test_make_vec_builds_the_native_vector_env():
    envs = gym.make_vec("tibin/BinPack-v0", num_envs=3, preset="pct")
    assert isinstance(envs.unwrapped, BinPackVectorEnv)
    obs, info = envs.reset(seed=0)
    assert obs["grid"].shape == (3, 10, 10, 10)
    assert obs["action_features"].shape == (3, 6, DEFAULT_NUM_FEATURES)
    assert envs.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = envs.step(np.zeros(3, dtype=np.int64))
    assert reward.shape == (3,) and reward.dtype == np.float64
    assert envs.observation_space.contains(obs)
    envs.close()


def test_the_env_observes_room_share_when_asked():
    """``num_features=16`` adds ``room_share`` (the same numbers as the 15-feature observation
    before it); more than there are, or none, is refused in one line."""
    kw = dict(num_envs=3, preset="pct", action_mode="grid", grid_actions=16, include_grid=False, seed=1)
    small, big = BinPackVectorEnv(**kw), BinPackVectorEnv(**kw, num_features=len(FEATURE_NAMES))
    o1, _ = small.reset(seed=1)
    o2, _ = big.reset(seed=1)
    for _ in range(5):
        assert o2["action_features"].shape == (3, 16, len(FEATURE_NAMES))
        assert np.array_equal(o2["action_features"][..., :DEFAULT_NUM_FEATURES], o1["action_features"])
        room = o2["action_features"][..., FEATURE_NAMES.index("room_share")]
        assert ((room > 0) == (o2["action_mask"] > 0)).all() and (room <= 1).all()
        assert big.observation_space.contains(o2)
        o1, *_ = small.step(np.zeros(3, dtype=np.int64))
        o2, *_ = big.step(np.zeros(3, dtype=np.int64))
    for bad in (0, len(FEATURE_NAMES) + 1):
        with pytest.raises(ValueError, match="num_features must be"):
            BinPackVectorEnv(**kw, num_features=bad)


def _greedy_episode(env, seed):
    obs, _ = env.reset(seed=seed)
    trace = []
    terminated = False
    while not terminated:
        action = int(np.argmax(obs["action_mask"]))
        obs, reward, terminated, _, info = env.step(action)
        trace.append((action, reward, tuple(info["placement"].tolist())))
    return trace, info


def test_same_seed_same_episode_and_different_seed_differs():
    env = BinPackEnv(preset="pct")
    a, info_a = _greedy_episode(env, 5)
    b, _ = _greedy_episode(env, 5)
    c, _ = _greedy_episode(env, 6)
    assert a == b
    assert a != c
    assert info_a["episode"]["index"] == 0


def test_rewards_match_a_reference_episode():
    """Eq. 6/7 per step and Eq. 4 at the end, recomputed with the NumPy reference bin."""
    for eq4 in ("penalise", "literal"):
        reward_fn = RewardFn(eq4_signs=eq4)
        env = BinPackEnv(preset="pct", reward_fn=reward_fn)
        obs, _ = env.reset(seed=1)
        items = env._vec.source.sequence(0)
        ref = ReferenceBin(env.container)
        rng = np.random.default_rng(0)
        prev_s, sum_s, t = 0.0, 0.0, 0
        terminated = False
        while not terminated:
            action = int(rng.integers(0, 6))
            obs, reward, terminated, _, info = env.step(action)
            pl, closed = ref.step(items[t], action)
            assert not closed
            s_i = reward_fn.step(
                np.float64(pl.score), np.float64(pl.waste), np.int32(pl.kind), np.float64(pl.penalty), prev_s
            )
            prev_s = s_i
            sum_s += s_i
            t += 1
            expected = s_i
            if terminated:
                _, closed = ref.step(items[t], 0)
                assert closed
                L, W, _ = env.container.container_dims
                floor_pct = np.float64(ref.floor_free_cells()) * (100.0 / (L * W))
                ratio_pct = np.float64(ref.placed_volume) / env.container.volume * 100.0
                expected = s_i + reward_fn.episode(sum_s, np.float64(ref.num_items), floor_pct, ratio_pct)
            assert reward == expected, (t, reward, expected)
        assert info["utilization"] == ref.utilization
        assert info["num_items"] == ref.num_items


def test_penalised_eq4_is_lower_than_literal_when_floor_is_empty():
    fn_p, fn_l = RewardFn(), RewardFn(eq4_signs="literal")
    assert fn_p.episode(0.0, 1, 50.0, 40.0) < fn_l.episode(0.0, 1, 50.0, 40.0)
    with pytest.raises(ValueError):
        RewardFn(eq4_signs="plus")


def test_episodes_do_not_depend_on_num_envs():
    """Episode k packs sequence k: utilization per episode index is the same with 1 or 4 bins."""

    def run(num_envs, episodes):
        envs = BinPackVectorEnv(num_envs=num_envs, preset="pct")
        obs, _ = envs.reset(seed=3)
        out = {}
        while len(out) < episodes:
            actions = np.argmax(obs["action_mask"], axis=1)
            obs, _, terminated, _, info = envs.step(actions)
            if terminated.any():
                for b in np.flatnonzero(terminated):
                    out[int(info["episode"]["index"][b])] = float(info["episode"]["utilization"][b])
        return out

    one = run(1, 6)
    four = run(4, 6)
    common = sorted(set(one) & set(four))
    assert len(common) >= 4
    assert [one[k] for k in common] == [four[k] for k in common]


def test_autoreset_same_step_reports_final_obs_and_episode():
    envs = BinPackVectorEnv(num_envs=2, preset="pct")
    lean = BinPackVectorEnv(num_envs=2, preset="pct", final_obs=False)
    obs, _ = envs.reset(seed=0)
    lean.reset(seed=0)
    for _ in range(500):
        obs, reward, terminated, truncated, info = envs.step(np.array([4, 4]))
        obs_l, reward_l, terminated_l, _, info_l = lean.step(np.array([4, 4]))
        np.testing.assert_array_equal(reward, reward_l)
        assert not truncated.any()
        if terminated.any():
            b = int(np.flatnonzero(terminated)[0])
            # the new episode starts empty; the final observation shows the packed bin
            assert obs["heights"][b].sum() == 0
            assert info["final_obs"]["heights"][0].sum() > 0
            assert info["episode"]["num_items"][b] > 0
            assert 0 < info["episode"]["utilization"][b] <= 1
            # final_obs=False: the same episode, without the closing observation
            assert "final_obs" not in info_l and "_final_obs" not in info_l
            np.testing.assert_array_equal(info_l["episode"]["utilization"], info["episode"]["utilization"])
            return
    pytest.fail("no bin terminated in 500 steps")


def test_invalid_actions_are_reported_and_penalised_or_masked():
    """Both modes run the same fallback; "penalty" subtracts Eq. 7's 5 or 10, "mask" does not."""
    pen = BinPackEnv(preset="pct", invalid_action="penalty")
    msk = BinPackEnv(preset="pct", invalid_action="mask")
    obs, _ = pen.reset(seed=0)
    obs_m, _ = msk.reset(seed=0)
    checked = 0
    for _ in range(200):
        np.testing.assert_array_equal(obs["action_mask"], obs_m["action_mask"])
        bad = np.flatnonzero(obs["action_mask"] == 0)
        action = int(bad[0]) if len(bad) else int(np.argmax(obs["action_mask"]))
        obs, r_pen, term, _, info = pen.step(action)
        obs_m, r_msk, term_m, _, info_m = msk.step(action)
        assert term == term_m
        assert info["placement"].tolist() == info_m["placement"].tolist()
        assert info["invalid_action"] == info_m["invalid_action"] == (len(bad) > 0)
        if len(bad):
            assert info["penalty"] in (5, 10)
            assert info["placement"][K.PL_PENALTY] == info["penalty"]
            assert r_pen == r_msk - info["penalty"]
            checked += 1
            # the rewards diverge through S_{i-1} (Eq. 6) from here on: restart both
            term = True
        if term:
            obs, _ = pen.reset()
            obs_m, _ = msk.reset()
    assert checked > 5


def test_file_items_end_the_episode_when_the_sequence_ends(tmp_path):
    path = tmp_path / "seq.jsonl"
    path.write_text(json.dumps([[2, 2, 2]] * 3) + "\n" + json.dumps([[3, 3, 3]]) + "\n")
    env = BinPackEnv(preset=None, items=str(path), container_dims=(10, 10, 10), support_rule="full")
    obs, _ = env.reset(seed=0)
    n = 0
    terminated = False
    while not terminated:
        obs, _, terminated, _, info = env.step(4)
        n += 1
    assert n == 3
    assert info["episode"]["index"] == 0
    assert obs["item"].tolist() == [0, 0, 0]  # no item left
    obs, _ = env.reset()
    assert obs["item"].tolist() == [3, 3, 3]  # the next line of the file


def test_long_episodes_see_their_whole_sequence():
    """Items past the first PREFETCH ones are loaded when reached, in order."""
    from tibin.env import PREFETCH

    env = BinPackEnv(preset="paper-m1")
    obs, _ = env.reset(seed=4)
    expected = env._vec.source.sequence(0)
    shown = []
    terminated = False
    while not terminated:
        shown.append(obs["item"].tolist())
        obs, _, terminated, _, info = env.step(int(np.argmax(obs["action_mask"])))
    assert len(shown) > 3 * PREFETCH
    assert shown == expected[: len(shown)].tolist()
    assert obs["item"].tolist() == expected[len(shown)].tolist()  # the item that closed the bin


def test_file_sequence_longer_than_the_prefetch(tmp_path):
    path = tmp_path / "ones.jsonl"
    path.write_text(json.dumps([[1, 1, 1]] * 150) + "\n" + json.dumps([[2, 2, 2]] * 2) + "\n")
    env = BinPackEnv(preset=None, items=str(path), container_dims=(10, 10, 10))
    obs, _ = env.reset(seed=0)
    n, terminated = 0, False
    while not terminated:
        obs, _, terminated, _, info = env.step(4)
        n += 1
    assert n == 150 and info["num_items"] == 150
    obs, _ = env.reset()
    n, terminated = 0, False
    while not terminated:
        obs, _, terminated, _, info = env.step(4)
        n += 1
    assert n == 2  # the short second line: nothing left over from the first


def test_state_dict_continues_the_episodes_exactly():
    rng = np.random.default_rng(0)
    a = BinPackVectorEnv(num_envs=5, preset="pct", seed=2)
    a.reset(seed=2)
    for _ in range(23):
        a.step(rng.integers(0, 6, 5))
    sd = a.state_dict()
    b = BinPackVectorEnv(num_envs=5, preset="pct", seed=2)
    b.load_state_dict(sd)
    for k, v in a.observation().items():
        np.testing.assert_array_equal(v, b.observation()[k], err_msg=k)
    for _ in range(40):
        actions = rng.integers(0, 6, 5)
        out_a, out_b = a.step(actions), b.step(actions)
        for k in out_a[0]:
            np.testing.assert_array_equal(out_a[0][k], out_b[0][k], err_msg=k)
        np.testing.assert_array_equal(out_a[1], out_b[1])
        np.testing.assert_array_equal(out_a[2], out_b[2])
    for name in ("grid", "heights", "score", "colsum", "ep_pos", "ep_valid", "min_h", "stats"):
        assert torch.equal(getattr(a.engine.state, name), getattr(b.engine.state, name)), name
    with pytest.raises(ValueError, match="env state is for 5 bins"):
        BinPackVectorEnv(num_envs=4, preset="pct").load_state_dict(sd)


def test_bad_input_is_a_clear_error(tmp_path):
    with pytest.raises(ItemError, match="larger than the container"):
        path = tmp_path / "big.jsonl"
        path.write_text("[[11, 1, 1]]\n")
        BinPackEnv(preset=None, items=str(path), container_dims=(10, 10, 10))
    with pytest.raises(ItemError, match="unknown preset"):
        BinPackEnv(preset="nope")
    with pytest.raises(ValueError, match="invalid_action"):
        BinPackEnv(preset="pct", invalid_action="ignore")
    env = BinPackEnv(preset="pct")
    env.reset(seed=0)
    for bad in (6, -1, 2.5):
        with pytest.raises(ValueError, match="action must be"):
            env.step(bad)
    envs = BinPackVectorEnv(num_envs=2, preset="pct")
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="actions must be"):
        envs.step(np.array([0, 9]))


def test_surface_change_kernel_matches_the_reference():
    """The engine's kernel against the whole-map definition, random maps and footprints
    (walls, footprints along the walls, tops below the current heights)."""
    from tibin.engine import PackingEngine
    from tibin.reference import surface_change

    rng = np.random.default_rng(3)
    for _ in range(25):
        L, W, H = (int(v) for v in rng.integers(1, 9, 3))
        n, k = 3, 5
        eng = PackingEngine(ContainerSpec((L, W, H)), n)
        h = rng.integers(0, H + 1, (n, L, W))
        eng.state.heights.copy_(torch.as_tensor(h, dtype=torch.int32))
        a, b = rng.integers(1, L + 1, (n, k)), rng.integers(1, W + 1, (n, k))
        x, y = rng.integers(0, L - a + 1), rng.integers(0, W - b + 1)
        top = rng.integers(0, H + 1, (n, k))
        gap, bump = eng.surface_change(*(torch.as_tensor(t) for t in (x, y, a, b, top)))
        for i in range(n):
            for j in range(k):
                want = surface_change(h[i], x[i, j], y[i, j], a[i, j], b[i, j], top[i, j], H)
                assert (int(gap[i, j]), int(bump[i, j])) == want
        # rows of other bins: row r describes bin bins[r]
        bins = torch.tensor([2, 0])
        sub = [torch.as_tensor(t[[2, 0]]) for t in (x, y, a, b, top)]
        g2, b2 = eng.surface_change(*sub, bins=bins)
        assert torch.equal(g2, gap[[2, 0]]) and torch.equal(b2, bump[[2, 0]])


def test_surface_change_sees_a_one_cell_trench():
    # a 2 x 4 box resting on an empty 6 x 4 floor with its top at 3 (H = 5): against the wall
    # (x = 0) it leaves no trench; at x = 1 the row x = 0 lies between the wall and the box,
    # 4 cells deep min(5, 3) - 0 = 3 each
    from tibin.engine import PackingEngine

    eng = PackingEngine(ContainerSpec((6, 4, 5)), 1)
    t = torch.tensor
    gap, bump = eng.surface_change(t([[0, 1]]), t([[0, 0]]), t([[2, 2]]), t([[4, 4]]), t([[3, 3]]))
    assert gap.tolist() == [[0, 12]]
    assert bump.tolist() == [[12, 24]]  # one edge of 4 cells 3 high; two edges


def test_action_features_of_some_bins_equal_those_of_all_bins():
    env = BinPackVectorEnv(num_envs=6, preset="pct", torch_obs=True, seed=2)
    env.reset(seed=2)
    for _ in range(15):
        env.step(torch.zeros(6, dtype=torch.long))
    idx = torch.tensor([4, 1])
    assert torch.equal(env.action_features(idx), env.action_features()[idx])


def test_a_preset_mix_alternates_its_item_sets_over_the_bins():
    from tibin.items import get_preset

    envs = BinPackVectorEnv(num_envs=4, preset="zhao2021-cut1+zhao2021-cut2", include_grid=False)
    obs, _ = envs.reset(seed=5)
    assert envs.container.support_rule == "drl2021" and not envs.container.allow_rotation
    src = get_preset("zhao2021-cut1+zhao2021-cut2").make_source(5)
    parts = [get_preset(f"zhao2021-cut{k}").make_source(src.parts[k - 1].seed) for k in (1, 2)]
    for b in range(4):  # bin b starts episode b: part b % 2, its sequence b // 2
        assert np.array_equal(obs["item"][b], parts[b % 2].sequence(b // 2)[0])
