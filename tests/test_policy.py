"""PPO pieces against plain loops, checkpoints, exact resume, determinism, and a tiny learning run."""

import csv
import dataclasses
import math

import numpy as np
import pytest
import torch
from _train_script import tiny_args, train_mod

from tibin import kernels as K
from tibin.cli import main as cli_main
from tibin.env import BinPackVectorEnv
from tibin.evaluate import evaluate
from tibin.features import FEATURE_NAMES, LEGACY_NUM_FEATURES, NUM_FEATURES
from tibin.items import get_preset
from tibin.policies import make_policy
from tibin.policy.agent import PPOPolicy
from tibin.policy.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint, save_checkpoint
from tibin.policy.model import ActorCritic, heuristic_order, widen_state
from tibin.policy.ppo import RewardNormalizer, compute_gae, ppo_loss, rng_state, set_rng_state
from tibin.reward import REWARDS
from tibin.types import ContainerSpec


def test_gae_matches_a_plain_python_loop():
    g = torch.Generator().manual_seed(0)
    T, B = 7, 3
    rewards = torch.randn(T, B, generator=g)
    values = torch.randn(T, B, generator=g)
    dones = (torch.rand(T, B, generator=g) < 0.3).float()
    next_value = torch.randn(B, generator=g)
    next_done = torch.tensor([0.0, 1.0, 0.0])
    gamma, lam = 0.9, 0.8
    adv, ret = compute_gae(rewards, values, dones, next_value, next_done, gamma, lam)
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            if t == T - 1:
                nv, nd = float(next_value[b]), float(next_done[b])
            else:
                nv, nd = float(values[t + 1, b]), float(dones[t + 1, b])
            delta = float(rewards[t, b]) + gamma * nv * (1 - nd) - float(values[t, b])
            running = delta + gamma * lam * (1 - nd) * running
            assert math.isclose(float(adv[t, b]), running, rel_tol=1e-5, abs_tol=1e-6)
            assert math.isclose(float(ret[t, b]), running + float(values[t, b]), rel_tol=1e-5, abs_tol=1e-6)


def test_ppo_loss_pieces_on_hand_made_tensors():
    adv = torch.tensor([1.0, -1.0])
    old = torch.log(torch.tensor([0.5, 0.5]))
    new = torch.log(torch.tensor([0.8, 0.8]))  # ratio 1.6 on both
    value = torch.tensor([1.0, 2.0])
    old_value = torch.tensor([0.0, 2.0])
    returns = torch.tensor([2.0, 2.0])
    ent = torch.tensor([0.5, 0.5])
    loss, info = ppo_loss(new, old, adv, value, old_value, returns, ent, 0.2, True, 0.0, 1.0, norm_adv=False)
    # policy: max(-A r, -A clip(r)) = max(-1.6, -1.2) = -1.2 for A=1; max(1.6, 1.2) = 1.6 for A=-1
    assert math.isclose(info.policy_loss, (-1.2 + 1.6) / 2, rel_tol=1e-6)
    # value: bin 0 unclipped (1-2)^2 = 1, clipped (0+0.2-2)^2 = 3.24 -> 3.24; bin 1: 0 -> 0.5*mean
    assert math.isclose(info.value_loss, 0.5 * (3.24 + 0.0) / 2, rel_tol=1e-6)
    assert math.isclose(info.clip_fraction, 1.0)
    assert math.isclose(float(loss), info.policy_loss + info.value_loss, rel_tol=1e-6)
    _, unclipped = ppo_loss(
        new, old, adv, value, old_value, returns, ent, 0.2, False, 0.0, 1.0, norm_adv=False
    )
    assert math.isclose(unclipped.value_loss, 0.5 * (1.0 + 0.0) / 2, rel_tol=1e-6)


def test_reward_normalizer_scales_by_return_std():
    n = RewardNormalizer(4, gamma=0.0)
    for _ in range(200):
        out = n(torch.full((4,), 10.0, dtype=torch.float64), torch.zeros(4, dtype=torch.bool))
    # gamma 0: the return is the reward itself (constant 10): var -> 0, mean -> 10
    assert float(n.mean) == pytest.approx(10.0)
    assert torch.isfinite(out).all()
    sd = n.state_dict()
    m = RewardNormalizer(4, gamma=0.0)
    m.load_state_dict(sd)
    assert torch.equal(m.var, n.var)


def test_model_shapes_and_masking():
    model = ActorCritic((10, 8, 6), hidden=32, channels=4)
    logits, value = model(
        torch.zeros(5, 10, 8),
        torch.ones(5, 3),
        torch.zeros(5, 6, NUM_FEATURES),
        torch.tensor([[1, 0, 1, 0, 0, 0]] * 5),
        True,
    )
    assert logits.shape == (5, 6) and value.shape == (5,)
    assert (torch.softmax(logits, 1)[:, [1, 3, 4, 5]] == 0).all()


@pytest.mark.parametrize("grid", [False, True])
def test_widened_model_computes_what_the_narrow_one_did_and_grows(grid):
    torch.manual_seed(0)
    kw = dict(num_actions=8, slot_embedding=False, patch=5) if grid else dict(prior=1.0)
    narrow = ActorCritic((10, 10, 10), hidden=8, channels=4, **kw)
    with torch.no_grad():  # no zero or symmetric weights left that could hide a misplaced block
        for p in narrow.parameters():
            p.add_(0.3 * torch.randn_like(p))
    wide = ActorCritic((10, 10, 10), hidden=24, channels=4, **kw)
    wide.load_state_dict(widen_state(narrow.state_dict(), wide))
    mode = dict(action_mode="grid", grid_actions=8, grid_selection="corners") if grid else {}
    env = BinPackVectorEnv(num_envs=16, preset="pct", torch_obs=True, include_grid=False, seed=4, **mode)
    obs, _ = env.reset(seed=4)
    for _ in range(6):
        args = (obs["heights"], obs["item"], obs["action_features"], obs["action_mask"], True)
        (l0, v0), (l1, v1) = narrow(*args), wide(*args)
        feasible = obs["action_mask"].bool()
        assert torch.allclose(l0[feasible], l1[feasible], atol=1e-5) and torch.allclose(v0, v1, atol=1e-5)
        obs, *_ = env.step(l0.argmax(1))
    # the new units learn: the zero weights out of them get gradients at once
    logits, value = wide(*args)
    (logits.logsumexp(1).sum() + value.sum()).backward()
    assert wide.logit.weight.grad[0, 8:].abs().sum() > 0 and wide.critic[2].weight.grad[0, 8:].abs().sum() > 0
    with pytest.raises(ValueError, match="cannot narrow"):
        widen_state(wide.state_dict(), narrow)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_rng_state_round_trips_and_holds_the_cuda_generator_on_cuda(monkeypatch):
    state = rng_state("cpu")
    assert set(state) == {"torch_rng"}
    first = torch.rand(3)
    set_rng_state(state, "cpu")
    assert torch.equal(torch.rand(3), first)
    # on --device cuda the samples and shuffles come from the CUDA generator: it must be saved too
    # (no GPU here: torch.cuda's two state functions are stood in for by a dict)
    cuda = {"state": torch.tensor([1, 2, 3], dtype=torch.uint8)}
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device: cuda["state"].clone())
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, device: cuda.update(state=s.clone()))
    saved = rng_state("cuda")
    assert torch.equal(saved["cuda_rng"], torch.tensor([1, 2, 3], dtype=torch.uint8))
    cuda["state"] = torch.tensor([9, 9, 9], dtype=torch.uint8)  # the run goes on, the state moves
    set_rng_state(saved, "cuda:0")
    assert torch.equal(cuda["state"], torch.tensor([1, 2, 3], dtype=torch.uint8))
    with pytest.raises(ValueError, match="no CUDA random state"):
        set_rng_state(state, "cuda")


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path):
    full = train_mod.train(tiny_args(tmp_path / "a"))
    run_b = tmp_path / "b"
    stopped = train_mod.train(tiny_args(run_b, stop_after_updates=3))  # dies after update 3, saved at 2
    assert stopped["stopped"]
    resumed = train_mod.train(tiny_args(run_b, resume=str(run_b / "ppo-1" / "latest.pt")))
    a = load_checkpoint(tmp_path / "a" / "ppo-1" / "final.pt")["model"]
    b = load_checkpoint(run_b / "ppo-1" / "final.pt")["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert full["global_step"] == resumed["global_step"]
    # the CSV of the resumed run repeats update 3 (it was lost with the "kill") and ends the same
    ra, rb = _rows(tmp_path / "a" / "ppo-1" / "progress.csv"), _rows(run_b / "ppo-1" / "progress.csv")
    assert ra[-1]["policy_loss"] == rb[-1]["policy_loss"]


def test_best_checkpoint_holds_the_best_evaluation_and_survives_resume(tmp_path):
    """best.pt is the agent of the best periodic evaluation (re-evaluating it gives that number),
    and a killed + resumed run ends with the same best.pt as an uninterrupted one."""
    kw = dict(eval_interval=1, eval_episodes=6, learning_rate=3e-3, seed=2)  # best at update 2 of 6
    full = train_mod.train(tiny_args(tmp_path / "a", **kw))
    evals = [h["eval_utilization"] for h in full["history"]]
    best = load_checkpoint(tmp_path / "a" / "ppo-2" / "best.pt")
    assert full["best_eval_utilization"] == best["eval_utilization"] == max(evals)
    assert best["update"] == evals.index(max(evals)) + 1
    assert best["update"] < len(evals), evals  # so best.pt is not simply the last agent
    spec = get_preset("pct").spec()
    held_out = get_preset("pct").make_source(0).reseeded(train_mod.Args.eval_seed)
    policy = make_policy(f"checkpoint:{tmp_path / 'a' / 'ppo-2' / 'best.pt'}", spec)
    res = evaluate(spec, held_out, policy, list(range(6)), num_bins=6)
    assert 100 * float(np.mean([e.utilization for e in res.episodes])) == pytest.approx(max(evals))

    run_b = tmp_path / "b"
    train_mod.train(tiny_args(run_b, stop_after_updates=3, **kw))
    resumed = train_mod.train(tiny_args(run_b, resume=str(run_b / "ppo-2" / "latest.pt"), **kw))
    again = load_checkpoint(run_b / "ppo-2" / "best.pt")
    assert resumed["best_eval_utilization"] == full["best_eval_utilization"]
    assert again["update"] == best["update"]
    for k in best["model"]:
        assert torch.equal(best["model"][k], again["model"][k]), k


def test_same_seed_same_first_updates(tmp_path):
    a = train_mod.train(tiny_args(tmp_path / "a", total_timesteps=16 * 8 * 2))
    b = train_mod.train(tiny_args(tmp_path / "b", total_timesteps=16 * 8 * 2))
    c = train_mod.train(tiny_args(tmp_path / "c", total_timesteps=16 * 8 * 2, seed=2))
    key = ("policy_loss", "value_loss", "entropy")
    assert [[h[k] for k in key] for h in a["history"]] == [[h[k] for k in key] for h in b["history"]]
    assert [[h[k] for k in key] for h in a["history"]] != [[h[k] for k in key] for h in c["history"]]


def test_tiny_run_improves_over_its_first_evaluation(tmp_path):
    """On `pct` (10 x 10 x 10) with the utilization reward, a short run beats its first evaluation."""
    args = tiny_args(
        tmp_path,
        preset="pct",
        reward="utilization",
        invalid_action="mask",
        num_bins=32,
        num_steps=16,
        total_timesteps=32 * 16 * 24,
        eval_interval=1,
        eval_episodes=16,
        learning_rate=1e-3,
        save_interval=100,
    )
    out = train_mod.train(args)
    evals = [h["eval_utilization"] for h in out["history"]]
    assert max(evals[-5:]) > evals[0] + 1.0, evals


def test_checkpoints_load_in_eval_and_refuse_other_settings(tmp_path, capsys):
    train_mod.train(tiny_args(tmp_path, total_timesteps=16 * 8 * 2))
    final = tmp_path / "ppo-1" / "final.pt"
    assert (
        cli_main(["eval", "--preset", "pct", "--policy", f"checkpoint:{final}", "--episodes", "4", "--quiet"])
        == 0
    )
    assert "checkpoint" in capsys.readouterr().out
    with pytest.raises(CheckpointError, match="trained for container_dims"):
        make_policy(f"checkpoint:{final}", ContainerSpec((40, 30, 20)))
    with pytest.raises(CheckpointError, match="does not exist"):
        make_policy(f"checkpoint:{tmp_path / 'nope.pt'}")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not readable"):
        make_policy(f"checkpoint:{junk}")
    save_checkpoint(tmp_path / "x.pt", {"model": {}})  # atomic write leaves no temp file
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(CheckpointError, match="no pretrained model"):
        make_policy("pretrained:nothing")
    for bare in (str(final), "model:x"):
        with pytest.raises(CheckpointError, match="checkpoint:PATH or pretrained:NAME"):
            resolve_checkpoint(bare)
    data = load_checkpoint(final)  # a checkpoint of another architecture: one clear error
    data["model"]["action_in.weight"] = data["model"]["action_in.weight"][:, :-1]
    save_checkpoint(tmp_path / "old.pt", data)
    with pytest.raises(CheckpointError, match="does not fit this tibin's model"):
        make_policy(f"checkpoint:{tmp_path / 'old.pt'}")


def test_init_from_starts_from_the_checkpoints_weights(tmp_path, capsys):
    train_mod.train(tiny_args(tmp_path / "a", total_timesteps=16 * 8 * 2))
    final = tmp_path / "a" / "ppo-1" / "final.pt"
    # learning rate 0: the fine-tuned model stays the weights it started from
    train_mod.train(
        tiny_args(tmp_path / "b", total_timesteps=16 * 8, learning_rate=0.0, init_from=str(final))
    )
    a = load_checkpoint(final)["model"]
    b = load_checkpoint(tmp_path / "b" / "ppo-1" / "final.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    fresh = train_mod.train(tiny_args(tmp_path / "c", total_timesteps=16 * 8, learning_rate=0.0))
    c = load_checkpoint(tmp_path / "c" / "ppo-1" / "final.pt")["model"]
    assert not all(torch.equal(a[k], c[k]) for k in a) and not fresh.get("stopped")
    # a run with the local view may start from a model without it: same policy at first
    train_mod.train(
        tiny_args(tmp_path / "p", total_timesteps=16 * 8, learning_rate=0.0, init_from=str(final), patch=4)
    )
    p = load_checkpoint(tmp_path / "p" / "ppo-1" / "final.pt")["model"]
    assert all(torch.equal(a[k], p[k]) for k in a) and not p["patch_in.weight"].any()
    # ... and a wider one (here with the local view too) from a narrower one: the same policy
    train_mod.train(
        tiny_args(
            tmp_path / "w",
            total_timesteps=16 * 8,
            learning_rate=0.0,
            init_from=str(final),
            hidden=48,
            patch=4,
        )
    )
    w = load_checkpoint(tmp_path / "w" / "ppo-1" / "final.pt")
    assert w["args"]["hidden"] == 48 and w["model"]["context_in.weight"].shape == (48, 48)
    assert torch.equal(w["model"]["context_in.weight"][:32, :32], a["context_in.weight"])
    spec = get_preset("pct").spec()
    held_out = get_preset("pct").make_source(0).reseeded(123)
    runs = [
        evaluate(spec, held_out, make_policy(f"checkpoint:{path}", spec), range(12), num_bins=12)
        for path in (final, tmp_path / "w" / "ppo-1" / "final.pt")
    ]
    assert [e.placements for e in runs[0].episodes] == [e.placements for e in runs[1].episodes]
    # fine-tuning may move an agent to another support rule (same container and rotation) ...
    train_mod.train(
        tiny_args(
            tmp_path / "s", total_timesteps=16 * 8, learning_rate=0.0, init_from=str(final), support="stable"
        )
    )
    s = load_checkpoint(tmp_path / "s" / "ppo-1" / "final.pt")
    assert s["setting"]["support_rule"] == "stable" and all(torch.equal(a[k], s["model"][k]) for k in a)
    # ... but evaluating it under the rule it was not trained for is still refused
    s_spec = get_preset("pct").spec()
    with pytest.raises(CheckpointError, match="trained for support_rule partial, not stable"):
        make_policy(f"checkpoint:{final}", dataclasses.replace(s_spec, support_rule="stable"))
    # another width, another container: one line, exit code 2
    base = [
        "--preset",
        "pct",
        "--out-dir",
        str(tmp_path / "d"),
        "--quiet",
        "--init-from",
        f"checkpoint:{final}",
    ]
    assert train_mod.main([*base, "--hidden", "16", "--channels", "4", "--total-timesteps", "64"]) == 2
    err = capsys.readouterr().err
    assert "--hidden 32, this run 16" in err and "Traceback" not in err
    assert train_mod.main([*base, "--preset", "zhao2021", "--hidden", "32", "--channels", "4"]) == 2
    assert "trained for" in capsys.readouterr().err


STABLE_GRID_KW = dict(
    support="stable", action_mode="grid", grid_actions=16, grid_selection="corners", invalid_action="mask"
)
"""the tiny ``pct`` grid runs of the ``--init-from`` tests below"""


def _stable_grid_argv(out_dir) -> list[str]:
    """The command line of :data:`STABLE_GRID_KW`'s run, for the refusals (``--hidden`` and the
    option under test come after it)."""
    argv = ["--preset", "pct", "--support", "stable", "--out-dir", str(out_dir), "--quiet"]
    argv += ["--action-mode", "grid", "--grid-actions", "16", "--grid-selection", "corners"]
    return argv + ["--invalid-action", "mask", "--channels", "4", "--total-timesteps", "64"]


def _start_from(old, out_dir, **option):
    """A tiny run of :data:`STABLE_GRID_KW` started from checkpoint ``old`` with ``option``
    changed, at learning rate 0: its ``final.pt`` holds the first policy."""
    train_mod.train(
        tiny_args(
            out_dir,
            total_timesteps=16 * 8,
            learning_rate=0.0,
            init_from=f"checkpoint:{old}",
            **option,
            **STABLE_GRID_KW,
        )
    )


def _placements(paths, item_seed: int) -> list:
    """Each checkpoint's placements on the same 8 held-out ``pct`` episodes under ``stable``."""
    spec = dataclasses.replace(get_preset("pct").spec(), support_rule="stable")
    held_out = get_preset("pct").make_source(0).reseeded(item_seed)
    runs = [
        evaluate(spec, held_out, make_policy(f"checkpoint:{p}", spec), range(8), num_bins=8) for p in paths
    ]
    return [[e.placements for e in r.episodes] for r in runs]


def test_init_from_a_model_that_reads_fewer_features(tmp_path, capsys):
    """A run that reads ``safe_share`` and ``room_share`` may start from a model trained without
    them (the agents shipped before them): the new input weights start at zero, so the first
    policy places every box where the old one does; the other way round is refused in one line."""
    old = tmp_path / "a" / "ppo-1" / "final.pt"
    train_mod.train(
        tiny_args(
            tmp_path / "a", total_timesteps=16 * 8 * 2, num_features=LEGACY_NUM_FEATURES, **STABLE_GRID_KW
        )
    )
    assert load_checkpoint(old)["model"]["action_in.weight"].shape[1] == LEGACY_NUM_FEATURES
    _start_from(old, tmp_path / "b", num_features=NUM_FEATURES)  # safe_share and room_share
    new = tmp_path / "b" / "ppo-1" / "final.pt"
    a, b = load_checkpoint(old)["model"], load_checkpoint(new)["model"]
    assert load_checkpoint(new)["args"]["num_features"] == NUM_FEATURES
    w = b["action_in.weight"]
    assert w.shape[1] == NUM_FEATURES and torch.equal(w[:, :LEGACY_NUM_FEATURES], a["action_in.weight"])
    assert not w[:, LEGACY_NUM_FEATURES:].any()
    assert all(torch.equal(a[k], b[k]) for k in a if k != "action_in.weight")
    first, then = _placements((old, new), 321)
    assert first == then
    # a model that reads safe_share cannot start one that does not
    argv = [*_stable_grid_argv(tmp_path / "c"), "--hidden", "32", "--init-from", f"checkpoint:{new}"]
    argv += ["--num-features", str(LEGACY_NUM_FEATURES)]
    assert train_mod.main(argv) == 2
    err = capsys.readouterr().err
    assert f"--num-features {NUM_FEATURES}, this run {LEGACY_NUM_FEATURES}" in err and "Traceback" not in err
    assert train_mod.main([*argv[:-2], "--num-features", "99"]) == 2
    assert f"--num-features must be an integer in 14..{NUM_FEATURES}" in capsys.readouterr().err


def test_candidate_attention_reads_only_the_feasible_candidates():
    """With ``attention``, a candidate's logit depends on the other feasible candidates (and
    on nothing of the infeasible ones); without it, only on its own features and the bin."""
    torch.manual_seed(0)
    B, A = 4, 8
    feasible_col = FEATURE_NAMES.index("feasible")
    f = torch.rand(B, A, NUM_FEATURES)
    f[..., feasible_col] = torch.tensor([1, 1, 0, 1, 0, 1, 1, 0], dtype=torch.float32)
    f[3, :, feasible_col] = 0  # a bin where nothing fits
    heights, item = torch.randint(0, 10, (B, 10, 10)), torch.randint(1, 6, (B, 3))
    feasible = f[..., feasible_col] > 0
    moved = f.clone()  # the infeasible candidates' features changed
    moved[~feasible] = torch.rand(int((~feasible).sum()), NUM_FEATURES)
    moved[..., feasible_col] = f[..., feasible_col]
    nudged = f.clone()  # one feasible candidate's features changed
    nudged[:, 0, feasible_col + 1 :] += 0.5
    for attention in (0, 1):
        m = ActorCritic((10, 10, 10), hidden=32, num_actions=A, slot_embedding=False, attention=attention)
        if attention:  # its output layer starts at zero: give it weights, as training would
            torch.nn.init.normal_(m.attention[0].out.weight, std=0.5)
        with torch.no_grad():
            logits, value = m(heights, item, f)
            logits_moved, value_moved = m(heights, item, moved)
            logits_nudged, _ = m(heights, item, nudged)
        assert torch.isfinite(logits).all() and torch.isfinite(value).all()
        assert torch.allclose(logits[feasible], logits_moved[feasible], atol=1e-6)
        assert torch.allclose(value, value_moved, atol=1e-6)
        others = feasible.clone()
        others[:, 0] = False
        assert torch.allclose(logits[others], logits_nudged[others], atol=1e-6) == (attention == 0)


def test_init_from_adds_candidate_attention(tmp_path, capsys):
    """``--attention`` may start from a checkpoint with fewer blocks: the new blocks start as the
    identity, so the first policy places every box where the old one does. Fewer blocks, or
    blocks and a wider model at once, are refused in one line."""
    old = tmp_path / "a" / "ppo-1" / "final.pt"
    train_mod.train(tiny_args(tmp_path / "a", total_timesteps=16 * 8 * 2, **STABLE_GRID_KW))
    paths = [old]
    for blocks in (1, 2):
        _start_from(paths[-1], tmp_path / f"b{blocks}", attention=blocks)
        paths.append(tmp_path / f"b{blocks}" / "ppo-1" / "final.pt")
    a, b = load_checkpoint(old)["model"], load_checkpoint(paths[-1])
    assert b["args"]["attention"] == 2 and all(torch.equal(a[k], b["model"][k]) for k in a)
    assert not b["model"]["attention.1.out.weight"].any()
    first, *then = _placements(paths, 654)
    assert all(p == first for p in then)
    argv = _stable_grid_argv(tmp_path / "c")
    assert train_mod.main([*argv, "--hidden", "32", "--init-from", f"checkpoint:{paths[1]}"]) == 2
    err = capsys.readouterr().err
    assert "--attention 1, this run 0" in err and "Traceback" not in err
    assert (
        train_mod.main([*argv, "--hidden", "48", "--attention", "1", "--init-from", f"checkpoint:{old}"]) == 2
    )
    assert "add attention blocks in two runs" in capsys.readouterr().err
    assert train_mod.main([*argv, "--hidden", "32", "--attention", "-1"]) == 2
    assert "--attention must be an integer >= 0" in capsys.readouterr().err


def test_init_from_adds_the_after_state_view(tmp_path, capsys):
    """``--afterstate`` may start from a checkpoint without the view: its output layer starts
    at zero, so the first policy places every box where the old one does, and the checkpoint
    keeps the view's width. Removing the view, or adding it while widening, is refused in one
    line."""
    old = tmp_path / "a" / "ppo-1" / "final.pt"
    new = tmp_path / "b" / "ppo-1" / "final.pt"
    train_mod.train(tiny_args(tmp_path / "a", total_timesteps=16 * 8 * 2, **STABLE_GRID_KW))
    _start_from(old, tmp_path / "b", afterstate=8)
    a, b = load_checkpoint(old)["model"], load_checkpoint(new)
    assert b["args"]["afterstate"] == 8 and all(torch.equal(a[k], b["model"][k]) for k in a)
    assert not b["model"]["after_in.2.weight"].any() and b["model"]["after_in.0.weight"].any()
    first, then = _placements((old, new), 655)
    assert first == then
    argv = _stable_grid_argv(tmp_path / "c")
    assert train_mod.main([*argv, "--hidden", "32", "--init-from", f"checkpoint:{new}"]) == 2
    err = capsys.readouterr().err
    assert "--afterstate 8, this run 0" in err and "Traceback" not in err
    argv_wide = [*argv, "--hidden", "48", "--afterstate", "8", "--init-from", f"checkpoint:{old}"]
    assert train_mod.main(argv_wide) == 2
    assert "add --afterstate in two runs" in capsys.readouterr().err
    assert train_mod.main([*argv, "--hidden", "32", "--afterstate", "-1"]) == 2
    assert "--afterstate must be an integer >= 0" in capsys.readouterr().err


def test_training_script_bad_input_is_one_line(tmp_path, capsys):
    assert train_mod.main(["--resume", str(tmp_path / "nope.pt"), "--out-dir", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert train_mod.main(["--reward", "glory", "--out-dir", str(tmp_path)]) == 2
    assert train_mod.main(["--preset", "nope", "--out-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown preset" in err and "Traceback" not in err


def test_heuristic_order_counts_better_feasible_actions():
    f = torch.zeros(1, 6, NUM_FEATURES)
    rank, feas = FEATURE_NAMES.index("rank"), FEATURE_NAMES.index("feasible")
    f[0, :, rank] = torch.tensor([0.5, 0.0, 0.25, 1.0, 0.25, 1.0])
    f[0, :, feas] = torch.tensor([1, 1, 1, 0, 1, 0], dtype=torch.float32)
    assert heuristic_order(f).tolist() == [[3, 0, 1, 4, 1, 4]]


def test_untrained_agent_with_the_prior_packs_like_ep_priority():
    """Rank 0 is ep-priority's choice, so a fresh actor with the heuristic prior (its own logits
    start near 0) places every item where ep-priority does; without the prior it does not."""
    spec = ContainerSpec((10, 10, 10))
    src = get_preset("pct").make_source(seed=5, spec=spec)

    def placements(policy):
        res = evaluate(spec, src, policy, list(range(6)), num_bins=6)
        return [[p["position"] + p["size"] for p in e.placements] for e in res.episodes]

    torch.manual_seed(0)
    with_prior = PPOPolicy(ActorCritic((10, 10, 10), hidden=16, prior=2.0), masked=True)
    without = PPOPolicy(ActorCritic((10, 10, 10), hidden=16), masked=True)
    expected = placements(make_policy("ep-priority"))
    assert placements(with_prior) == expected
    assert placements(without) != expected


def test_imitation_loss_teaches_the_ranked_choice(tmp_path):
    """With a large imitation weight and no prior, a short run learns to pick rank 0."""
    out = train_mod.train(
        tiny_args(
            tmp_path,
            num_bins=32,
            num_steps=16,
            total_timesteps=32 * 16 * 12,
            bc_coef=5.0,
            bc_fraction=1.0,
            learning_rate=3e-3,
            ent_coef=0.0,
            invalid_action="mask",
        )
    )
    data = load_checkpoint(tmp_path / "ppo-1" / "final.pt")
    model = ActorCritic((10, 10, 10), hidden=32, channels=4)
    model.load_state_dict(data["model"])
    env = BinPackVectorEnv(num_envs=64, preset="pct", torch_obs=True, include_grid=False, seed=123)
    obs, _ = env.reset(seed=123)
    agree = []
    for _ in range(10):
        with torch.no_grad():
            logits, _ = model(obs["heights"], obs["item"], obs["action_features"], obs["action_mask"], True)
        teacher = heuristic_order(obs["action_features"]).argmin(1)
        agree.append((logits.argmax(1) == teacher).float().mean().item())
        obs, *_ = env.step(teacher)
    assert out["global_step"] > 0 and np.mean(agree) > 0.9, agree


def test_space_reward_is_volume_minus_waste():
    env = BinPackVectorEnv(num_envs=8, preset="pct", reward_fn=REWARDS["space"](), seed=4)
    env.reset(seed=4)
    for _ in range(20):
        _, reward, term, _, info = env.step(np.zeros(8, dtype=np.int64))
        pl = info["placement"]
        vol = pl[:, K.PL_A] * pl[:, K.PL_B] * pl[:, K.PL_C]
        np.testing.assert_allclose(
            reward, 100.0 * (vol - pl[:, K.PL_WASTE]) / 1000.0 - 0.1 * pl[:, K.PL_PENALTY]
        )


# pretrained name -> (preset it was trained on, its support rule where not the preset's,
# held-out episodes the test packs: the short zhao2021 episodes, ~10 items, need many for a
# stable mean; the heuristic it must beat (its prior's rule, or the best tibin heuristic where
# it had none); the margin these episodes must show, well under the README's 100-episode gains)
SHIPPED = {
    "paper-m1": ("paper-m1", None, 8, "ep-priority", 0.04),
    "paper-m1-stable": ("paper-m1", "stable", 8, "grid-safe", 0.005),
    "paper-m2": ("paper-m2", None, 30, "ep-priority", 0.08),
    "zhao2021": ("zhao2021", None, 400, "ep-priority", 0.05),
    "zhao2021-cut1": ("zhao2021-cut1", None, 200, "ep-priority", 0.1),
    "zhao2021-cut2": ("zhao2021-cut2", None, 200, "ep-priority", 0.07),
    "pct": ("pct", None, 200, "grid-flat", 0.05),
    "pct-stable": ("pct", "stable", 200, "grid-flat", 0.05),
}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_pretrained_agents_load_and_match_their_table(name):
    """Each file in tibin/policy/pretrained/ loads for its setting, refuses another support
    rule, and on a few held-out episodes (the README's eval seed) packs better than its
    heuristic by the margin."""
    preset_name, rule, n, heuristic, margin = SHIPPED[name]
    preset = get_preset(preset_name)
    spec = preset.spec() if rule is None else dataclasses.replace(preset.spec(), support_rule=rule)
    other = dataclasses.replace(spec, support_rule="full" if spec.support_rule != "full" else "partial")
    with pytest.raises(CheckpointError, match="trained for support_rule"):
        make_policy(f"pretrained:{name}", other)
    src = preset.make_source(seed=10_000)
    mine = evaluate(spec, src, make_policy(f"pretrained:{name}", spec), list(range(n)), num_bins=min(n, 100))
    base = evaluate(spec, src, make_policy(heuristic), list(range(n)), num_bins=min(n, 100))
    u, ub = (np.mean([e.utilization for e in r.episodes]) for r in (mine, base))
    assert u >= ub + margin, (u, ub)


def test_every_pretrained_file_is_listed():
    from tibin.policy.checkpoint import PRETRAINED_DIR

    assert sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt")) == sorted(SHIPPED)
