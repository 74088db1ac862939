"""Grid actions (``action_mode="grid"``): the kernel against the NumPy oracle, their invariants,
the env's grid mode, the ``grid-priority`` heuristic and a grid-mode agent end to end."""

import numpy as np
import pytest
import torch
from _train_script import tiny_args, train_mod

from tibin import kernels as K
from tibin.engine import PackingEngine
from tibin.env import BinPackVectorEnv
from tibin.evaluate import evaluate, summary
from tibin.features import DEFAULT_NUM_FEATURES, grid_action_features
from tibin.items import UniformItemGenerator, get_preset
from tibin.policies import make_policy
from tibin.policy.agent import PPOPolicy
from tibin.policy.checkpoint import build_model, load_checkpoint
from tibin.policy.model import PATCH_CHANNELS, ActorCritic, after_states, local_patches
from tibin.reference import PENALTY_OTHER_POINT, ReferenceBin, surface_change
from tibin.types import GRID_SELECTIONS, ContainerSpec


def _run_both(spec, seqs, selection, max_candidates, steps, seed=0):
    """Pack ``seqs`` (one per bin) with random grid actions in the engine and in reference
    bins, checking every grid candidate record on the way. Returns the placements made."""
    B = len(seqs)
    eng = PackingEngine(spec, B, grid_actions=max_candidates, grid_selection=selection)
    refs = [ReferenceBin(spec) for _ in range(B)]
    rng = np.random.default_rng(seed)
    live = np.ones(B, dtype=bool)
    made = 0
    for t in range(steps):
        items = torch.tensor(np.stack([s[t] for s in seqs]), dtype=torch.int32)
        m = torch.tensor(live)
        eng.show(items, m)
        eng.show_grid(m)
        target = torch.full((B, 3), -1, dtype=torch.int32)
        for b in range(B):
            if not live[b]:
                continue
            kept, total = refs[b].grid_candidates(seqs[b][t], max_candidates, selection)
            ranks = ReferenceBin.grid_ranks(kept)
            n = int(eng.grid_count[b])
            assert n == len(kept) and int(eng.grid_total[b]) == total
            for k, g in enumerate(kept):
                c = g.cand
                assert eng.grid_pos[b, k].tolist() == [g.x, g.y, g.orientation]
                assert eng.grid_cand[b, k].tolist() == [1, c.z, c.waste, c.key, c.score]
                assert int(eng.grid_rank[b, k]) == ranks[k]
            assert (eng.grid_pos[b, n:] == -1).all() and (eng.grid_cand[b, n:] == 0).all()
            assert (eng.grid_rank[b, n:] == n).all()
            # the deepest-bottom-left position is a candidate whenever the item fits (not cut)
            best = refs[b].best_grid_position(seqs[b][t])
            assert (n == 0) == (best is None)
            if best is not None and total <= max_candidates:
                assert list(best) in eng.grid_pos[b, :n].tolist()
            if n == 0:
                live[b] = False
                continue
            g = kept[int(rng.integers(n))]
            refs[b].place_at(seqs[b][t], g.x, g.y, g.orientation)
            target[b] = torch.tensor([g.x, g.y, g.orientation])
            made += 1
        if not live.any():
            break
        eng.place_at(target, torch.tensor(live))
        for b in np.flatnonzero(live):
            assert np.array_equal(eng.state.heights[b].numpy(), refs[b].heights)
            assert np.array_equal(eng.state.top_id[b].numpy(), refs[b].top_id)
            assert np.array_equal(eng.state.top_safe[b].numpy(), refs[b].top_safe)
    return made


@pytest.mark.parametrize(
    "rule, rotation, selection, max_candidates, margin",
    [
        ("partial", True, "corners", 24, 2),
        ("drl2021", False, "all", 40, 2),
        ("full", True, "bottom-left", 16, 2),
        ("none", True, "corners", 6, 2),  # small K: the cut at K is exercised
        ("stable", True, "all", 40, 2),
        ("stable", False, "bottom-left", 16, 2),
        ("stable", True, "all", 40, 0),  # the stable rule's margin (ticks), a kernel argument
        ("stable", True, "corners", 24, 5),
    ],
)
def test_grid_candidates_match_the_reference(rule, rotation, selection, max_candidates, margin):
    spec = ContainerSpec(
        (7, 6, 6), support_rule=rule, allow_rotation=rotation, max_eps=32, stable_margin_ticks=margin
    )
    src = UniformItemGenerator((1, 2, 3, 4), (1, 2, 3), (1, 2, 3), seed=11, length=80)
    seqs = [src.sequence(i) for i in range(3)]
    assert _run_both(spec, seqs, selection, max_candidates, steps=40) > 20


def test_selections_nest_and_all_keeps_every_feasible_footprint():
    """bottom-left is a subset of corners, corners of all, and all is every feasible footprint."""
    spec = ContainerSpec((8, 6, 8), support_rule="partial", max_eps=32)
    src = UniformItemGenerator((1, 2, 3), (1, 2, 3), (1, 2), seed=3, length=60)
    ref = ReferenceBin(spec)
    rng = np.random.default_rng(1)
    for item in src.sequence(0)[:30]:
        sets = {}
        for sel in GRID_SELECTIONS:
            kept, total = ref.grid_candidates(item, 10**6, sel)
            assert total == len(kept)
            sets[sel] = {(g.x, g.y, g.orientation) for g in kept}
        feasible = {
            (x, y, o)
            for x in range(8)
            for y in range(6)
            for o in range(2)
            if ref.target_candidate(item, x, y, o).feasible
        }
        assert sets["bottom-left"] <= sets["corners"] <= sets["all"] == feasible
        if not feasible:
            break
        x, y, o = sorted(sets["all"])[int(rng.integers(len(sets["all"])))]
        ref.place_at(item, x, y, o)


def test_engine_grid_errors():
    spec = ContainerSpec((6, 6, 6))
    eng = PackingEngine(spec, 2)
    eng.show(torch.tensor([[2, 2, 2]] * 2))
    with pytest.raises(ValueError, match="no grid actions"):
        eng.show_grid()
    with pytest.raises(ValueError, match="grid_selection"):
        eng.enable_grid(8, "everywhere")
    with pytest.raises(ValueError, match="grid_actions"):
        eng.enable_grid(0)
    with pytest.raises(ValueError, match="action_mode"):
        BinPackVectorEnv(num_envs=1, preset="pct", action_mode="anywhere")


def _grid_env(**kw):
    base = dict(num_envs=4, preset="pct", action_mode="grid", grid_actions=32, torch_obs=True, seed=2)
    base.update(kw)
    return BinPackVectorEnv(**base)


def test_grid_env_observation_action_and_fallback():
    env = _grid_env(invalid_action="penalty")
    obs, info0 = env.reset(seed=2)
    eng = env.engine
    assert env.single_action_space.n == 32 and env.num_actions == 32
    assert obs["action_features"].shape == (4, 32, DEFAULT_NUM_FEATURES) and obs["action_mask"].shape == (
        4,
        32,
    )
    assert torch.equal(obs["action_mask"], eng.grid_cand[..., K.CAND_FEASIBLE].to(torch.int8))
    assert env.observation_space.contains({k: v.numpy() for k, v in obs.items()})
    assert torch.equal(info0["grid_candidates"], eng.grid_total) and (eng.grid_count <= 32).all()
    # features: position, resting height and the surface change of each candidate
    f = obs["action_features"]
    assert torch.allclose(f[..., 3] * 10, eng.grid_cand[..., K.CAND_Z].float() * f[..., 0])
    # a feasible action goes where its candidate says; an infeasible one falls back to rank 0
    count = eng.grid_count.clone()
    actions = torch.where(torch.arange(4) % 2 == 0, count - 1, torch.full_like(count, 31)).long()
    pos = eng.grid_pos.clone()
    best = eng.grid_rank.argmin(dim=1)
    heights_before = eng.state.heights.clone()
    items = eng.items.clone()
    _, reward, _, _, info = env.step(actions)
    for b in range(4):
        invalid = int(actions[b]) >= int(count[b])
        k = int(best[b]) if invalid else int(actions[b])
        x, y, o = pos[b, k].tolist()
        assert info["placement"][b, K.PL_X] == x and info["placement"][b, K.PL_Y] == y
        assert info["placement"][b, K.PL_ORI] == o
        assert bool(info["invalid_action"][b]) == invalid
        assert int(info["penalty"][b]) == (PENALTY_OTHER_POINT if invalid else 0)
        a, bb = (items[b, 0], items[b, 1]) if o == 0 else (items[b, 1], items[b, 0])
        assert int(info["placement"][b, K.PL_Z]) == int(heights_before[b, x : x + a, y : y + bb].max())


def test_grid_env_surface_features_match_the_reference():
    env = _grid_env(num_envs=2)
    obs, _ = env.reset(seed=0)
    for _ in range(6):
        obs, *_ = env.step(torch.zeros(2, dtype=torch.int64))
    eng = env.engine
    f = grid_action_features(eng)
    H = 10
    for b in range(2):
        heights = eng.state.heights[b].numpy()
        for k in range(int(eng.grid_count[b])):
            x, y, o = eng.grid_pos[b, k].tolist()
            item = eng.items[b].tolist()
            a, bb = (item[0], item[1]) if o == 0 else (item[1], item[0])
            top = int(eng.grid_cand[b, k, K.CAND_Z]) + item[2]
            gap, bump = surface_change(heights, x, y, a, bb, top, H)
            assert f[b, k, 12].item() == pytest.approx(gap / (a * bb * item[2]))
            assert f[b, k, 13].item() == pytest.approx(bump / ((a + bb) * H))


def test_grid_env_state_dict_round_trip():
    env = _grid_env()
    env.reset(seed=4)
    for t in range(15):  # the (t mod count)-th candidate: varied, always feasible
        env.step(torch.remainder(torch.full((4,), t), env.engine.grid_count.clamp(min=1)))
    sd = env.state_dict()
    other = _grid_env()
    other.load_state_dict(sd)
    a, b = env.observation(), other.observation()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_grid_mode_training_checkpoint_and_eval(tmp_path):
    """A tiny grid-mode run trains, resumes exactly, and its checkpoint evaluates as a policy
    that places only grid candidates."""
    kw = dict(
        preset="zhao2021",
        action_mode="grid",
        grid_actions=24,
        grid_selection="all",
        invalid_action="mask",
        reward="utilization",
        total_timesteps=16 * 8 * 4,
        hidden=16,
    )
    train_mod.train(tiny_args(tmp_path / "a", **kw))
    train_mod.train(tiny_args(tmp_path / "b", stop_after_updates=3, **kw))
    latest = tmp_path / "b" / "ppo-1" / "latest.pt"
    train_mod.train(tiny_args(tmp_path / "b", resume=str(latest), **kw))
    fa = load_checkpoint(tmp_path / "a" / "ppo-1" / "final.pt")
    fb = load_checkpoint(tmp_path / "b" / "ppo-1" / "final.pt")
    for k in fa["model"]:
        assert torch.equal(fa["model"][k], fb["model"][k]), k
    assert build_model(fa["args"], (10, 10, 10)).num_actions == 24
    spec = get_preset("zhao2021").spec()
    policy = make_policy(f"checkpoint:{tmp_path / 'a' / 'ppo-1' / 'final.pt'}", spec)
    assert isinstance(policy, PPOPolicy) and policy.grid_options == (24, "all")
    src = get_preset("zhao2021").make_source(seed=3, spec=spec)
    res = evaluate(spec, src, policy, list(range(4)), num_bins=4)
    assert 0 < summary([e.utilization for e in res.episodes])["average"] <= 1
    for ep in res.episodes:  # every placement is feasible in the reference
        ref = ReferenceBin(spec)
        for pl, item in zip(ep.placements, src.sequence(ep.index), strict=False):
            x, y, _ = pl["position"]
            ref.place_at(item, x, y, pl["orientation"])


@pytest.mark.parametrize("rule, heuristic", [("priority", "grid-priority"), ("flat", "grid-flat")])
def test_untrained_grid_agent_with_the_prior_packs_like_its_heuristic(rule, heuristic):
    """Order 0 is the rule's choice (grid rank 0 is grid-priority's; the lowest flat score is
    grid-flat's), so a fresh grid actor with the prior places every item where the heuristic
    does."""
    spec = get_preset("pct").spec()
    src = get_preset("pct").make_source(seed=5, spec=spec)

    def placements(policy):
        res = evaluate(spec, src, policy, list(range(6)), num_bins=6)
        return [[p["position"] + p["size"] for p in e.placements] for e in res.episodes]

    torch.manual_seed(0)
    args = dict(hidden=16, channels=4, prior=2.0, prior_rule=rule, action_mode="grid", grid_actions=40)
    args.update(grid_selection="bottom-left", invalid_action="mask")
    with_prior = PPOPolicy.for_args(build_model(args, (10, 10, 10)), args)
    without = PPOPolicy.for_args(build_model({**args, "prior": 0.0}, (10, 10, 10)), args)
    expected = placements(make_policy(heuristic))
    assert placements(with_prior) == expected
    assert placements(without) != expected


def _patch_by_loop(heights, x, y, z, a, bb, c, size, H):
    """:func:`local_patches` of one action, cell by cell."""
    L, W = heights.shape
    out = np.zeros((3, size, size), dtype=np.float32)
    for i in range(size):
        for j in range(size):
            cx, cy = x - 1 + i, y - 1 + j
            h = heights[cx, cy] if 0 <= cx < L and 0 <= cy < W else 3 * H
            out[0, i, j] = min(max((h - z) / H, -1.0), 1.0)
            out[1, i, j] = min(max((h - z - c) / H, -1.0), 1.0)
            out[2, i, j] = float(1 <= i <= a and 1 <= j <= bb)
    return out


def test_local_patches_match_a_plain_loop_and_feed_the_model():
    """The window of each grid candidate, read back from its features, equals a cell-by-cell
    loop over the height map (walls outside the bin), also for footprints at the far walls."""
    env = _grid_env(num_envs=3, preset="zhao2021")
    obs, _ = env.reset(seed=3)
    for t in range(8):
        obs, *_ = env.step(torch.remainder(torch.full((3,), t), env.engine.grid_count.clamp(min=1)))
    eng = env.engine
    size = 6
    got = local_patches(eng.state.heights, obs["action_features"], (10, 10, 10), size)
    assert got.shape == (3, 32, PATCH_CHANNELS, size, size)
    far = 0
    for b in range(3):
        heights = eng.state.heights[b].numpy()
        item = eng.items[b].tolist()
        for k in range(int(eng.grid_count[b])):
            x, y, o = eng.grid_pos[b, k].tolist()
            a, bb = (item[0], item[1]) if o == 0 else (item[1], item[0])
            z = int(eng.grid_cand[b, k, K.CAND_Z])
            want = _patch_by_loop(heights, x, y, z, a, bb, item[2], size, 10)
            np.testing.assert_allclose(got[b, k].numpy(), want, atol=1e-6)
            far += x + size - 1 > 10 or y + size - 1 > 10
    assert far > 0  # some windows reach past the far walls
    model = ActorCritic((10, 10, 10), hidden=16, num_actions=32, slot_embedding=False, patch=size)
    logits, value = model(eng.state.heights, eng.items, obs["action_features"], obs["action_mask"], True)
    assert logits.shape == (3, 32) and value.shape == (3,)
    with pytest.raises(ValueError, match="patch"):
        ActorCritic((10, 10, 10), patch=-1)


def test_after_states_match_a_plain_loop_and_feed_the_model():
    """Each grid candidate's after-state, read back from its features, is the height map with
    the footprint raised to the item's top (a cell-by-cell loop); infeasible slots leave the
    map as it is. A candidate's view changes when only a far row of the bin changes, which the
    local view cannot see."""
    env = _grid_env(num_envs=3, preset="zhao2021")
    obs, _ = env.reset(seed=5)
    for t in range(8):
        obs, *_ = env.step(torch.remainder(torch.full((3,), t), env.engine.grid_count.clamp(min=1)))
    eng = env.engine
    got = after_states(eng.state.heights, obs["action_features"], (10, 10, 10)).view(3, 32, 10, 10)
    for b in range(3):
        heights = eng.state.heights[b].numpy()
        item = eng.items[b].tolist()
        count = int(eng.grid_count[b])
        for k in range(32):
            want = heights / 10.0
            if k < count:
                x, y, o = eng.grid_pos[b, k].tolist()
                a, bb = (item[0], item[1]) if o == 0 else (item[1], item[0])
                z = int(eng.grid_cand[b, k, K.CAND_Z])
                want = want.copy()
                want[x : x + a, y : y + bb] = (z + item[2]) / 10.0
            np.testing.assert_allclose(got[b, k].numpy(), want, atol=1e-6)
    model = ActorCritic((10, 10, 10), hidden=16, num_actions=32, slot_embedding=False, afterstate=8)
    assert not model.after_in[2].weight.any()  # starts at zero: the view adds nothing yet
    torch.nn.init.normal_(model.after_in[2].weight, std=0.5)
    feats, mask = obs["action_features"], obs["action_mask"]
    logits, value = model(eng.state.heights, eng.items, feats, mask, True)
    assert logits.shape == (3, 32) and value.shape == (3,)
    x0 = int(round(float(feats[0, 0, 1]) * 10))
    far = 9 if x0 < 5 else 0  # a row of the bin away from candidate 0's footprint
    changed = eng.state.heights.clone()
    changed[0, far] = (changed[0, far] + 1).clamp(max=10)
    with torch.no_grad():  # the view's own share of candidate 0's embedding sees that row
        view = model.after_in(after_states(eng.state.heights, feats, (10, 10, 10)))
        view_moved = model.after_in(after_states(changed, feats, (10, 10, 10)))
    assert not torch.allclose(view[0, 0], view_moved[0, 0])
    with pytest.raises(ValueError, match="afterstate"):
        ActorCritic((10, 10, 10), afterstate=-1)
