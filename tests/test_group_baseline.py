"""``scripts/group_baseline.py``: the group advantages, a tiny run whose checkpoints load like
``train_taichi.py``'s, and its bad input (one line, exit code 2)."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import sys

import numpy as np
import pytest
from _train_script import ROOT, tiny_args, train_mod

from tibin.items import get_preset
from tibin.policies import make_policy
from tibin.policy.checkpoint import CheckpointError, load_checkpoint


def _load():
    spec = importlib.util.spec_from_file_location("group_baseline", ROOT / "scripts" / "group_baseline.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["group_baseline"] = mod
    spec.loader.exec_module(mod)
    return mod


gb = _load()


def test_group_advantages_are_each_bins_utilization_minus_its_groups_mean():
    util = np.array([0.5, 0.7, 0.6, 0.6, 0.9, 0.3])
    np.testing.assert_allclose(gb.group_advantages(util, 2), [-0.1, 0.1, 0.0, 0.0, 0.3, -0.3])
    np.testing.assert_allclose(gb.group_advantages(util, 3), [-0.1, 0.1, 0.0, 0.0, 0.3, -0.3])


def test_a_tiny_run_writes_checkpoints_that_load_and_refuse_another_rule(tmp_path, capsys):
    kw = dict(support="stable", action_mode="grid", grid_actions=16, grid_selection="corners")
    train_mod.train(tiny_args(tmp_path / "a", invalid_action="mask", **kw))
    start = f"checkpoint:{tmp_path / 'a' / 'ppo-1' / 'final.pt'}"
    out = tmp_path / "g"
    argv = ["--init-from", start, "--support", "stable", "--groups", "2", "--group-size", "3"]
    argv += ["--iterations", "2", "--eval-interval", "1", "--eval-episodes", "2", "--out-dir", str(out)]
    assert gb.main(argv) == 0
    rows = list(csv.DictReader(open(out / "progress.csv")))
    assert [r["iteration"] for r in rows] == ["1", "2"] and all(r["eval_utilization"] for r in rows)
    assert all(0 <= float(r["utilization"]) <= 100 for r in rows)
    spec = dataclasses.replace(get_preset("pct").spec(), support_rule="stable")
    for name in ("best.pt", "final.pt"):
        assert load_checkpoint(out / name)["setting"]["support_rule"] == "stable"
        make_policy(f"checkpoint:{out / name}", spec)
    with pytest.raises(CheckpointError, match="trained for support_rule stable, not partial"):
        make_policy(f"checkpoint:{out / 'final.pt'}", get_preset("pct").spec())
    # collect: bin b packs sequence b // group_size, in order, while its items fit
    from tibin.engine import PackingEngine

    policy = make_policy(start, spec)
    source = get_preset("pct").make_source(0).reseeded(5)
    seqs = [np.asarray(source.sequence(k)) for k in range(2)]
    steps, util = gb.collect(PackingEngine(spec, 6), policy.model, seqs, 3, (16, "corners"), spec)
    for b in range(6):
        items = steps["item"][steps["bin"] == b].numpy()
        assert len(items) >= 1 and (items == seqs[b // 3][: len(items)]).all()
        assert util[b] == pytest.approx(np.prod(items, axis=1).sum() / spec.volume)
    capsys.readouterr()
    # bad input: one line each, exit code 2, and the run's files untouched
    before = (out / "final.pt").read_bytes()
    assert gb.main(argv) == 2
    assert "holds a previous run" in capsys.readouterr().err
    assert gb.main([*argv[:-1], str(out / "final.pt")]) == 2  # a file, not a folder
    err = capsys.readouterr().err
    assert f"--out-dir {out / 'final.pt'}" in err and "Traceback" not in err
    assert gb.main([*argv[:-1], str(tmp_path / "h"), "--group-size", "1"]) == 2
    assert "--group-size must be >= 2" in capsys.readouterr().err
    train_mod.train(tiny_args(tmp_path / "e", support="stable"))  # the paper's 6 actions
    ep_argv = ["--init-from", f"checkpoint:{tmp_path / 'e' / 'ppo-1' / 'final.pt'}", "--support", "stable"]
    assert gb.main([*ep_argv, "--out-dir", str(tmp_path / "i")]) == 2
    err = capsys.readouterr().err
    assert "is not a grid-action agent" in err and "Traceback" not in err
    assert gb.main([*argv[:-1], str(tmp_path / "j"), "--num-features", "17"]) == 2
    assert "--num-features must be in 14..16" in capsys.readouterr().err
    assert (out / "final.pt").read_bytes() == before


@pytest.mark.parametrize("option", [("--num-features", "16"), ("--afterstate", "8"), ("--hidden", "48")])
def test_a_reshaped_model_starts_as_the_checkpoint(tmp_path, option, capsys):
    """``--num-features 16`` (``room_share``) from a 15-feature agent, ``--afterstate 8`` (the
    after-state view) from one without it, or ``--hidden 48`` from a narrower one: the new
    weights start so that at learning rate 0 the run's ``final.pt`` places every box as its
    start. A narrower model is refused in one line."""
    kw = dict(support="stable", action_mode="grid", grid_actions=16, grid_selection="corners")
    train_mod.train(tiny_args(tmp_path / "a", invalid_action="mask", **kw))
    start = tmp_path / "a" / "ppo-1" / "final.pt"
    out = tmp_path / "g"
    argv = ["--init-from", f"checkpoint:{start}", "--support", "stable", "--groups", "2", "--group-size", "2"]
    argv += ["--iterations", "1", "--eval-interval", "0", "--learning-rate", "0", "--out-dir", str(out)]
    assert gb.main([*argv, *option]) == 0
    new, old = load_checkpoint(out / "final.pt"), load_checkpoint(start)
    if option[0] == "--num-features":
        assert new["args"]["num_features"] == 16 and old["args"]["num_features"] == 15
        w = new["model"]["action_in.weight"]
        assert w.shape[1] == 16 and not w[:, 15].any()
    elif option[0] == "--afterstate":
        assert new["args"]["afterstate"] == 8 and old["args"].get("afterstate", 0) == 0
        assert not new["model"]["after_in.2.weight"].any() and new["model"]["after_in.0.weight"].any()
    else:
        assert new["args"]["hidden"] == 48 > old["args"]["hidden"]
        assert new["model"]["action_in.weight"].shape[0] == 48
        narrow = ["--init-from", f"checkpoint:{out / 'final.pt'}", *argv[2:-1], str(tmp_path / "n")]
        assert gb.main([*narrow, "--hidden", str(old["args"]["hidden"])]) == 2
        err = capsys.readouterr().err
        assert "--hidden 48, this run" in err and "Traceback" not in err
    spec = dataclasses.replace(get_preset("pct").spec(), support_rule="stable")
    from tibin.evaluate import evaluate

    held_out = get_preset("pct").make_source(0).reseeded(77)
    runs = [
        evaluate(spec, held_out, make_policy(f"checkpoint:{p}", spec), range(6), num_bins=6)
        for p in (start, out / "final.pt")
    ]
    assert [e.placements for e in runs[0].episodes] == [e.placements for e in runs[1].episodes]


def test_grid_actions_changes_the_candidate_count_and_the_first_policy_is_the_checkpoints(tmp_path, capsys):
    """``--grid-actions 24`` from a 16-candidate agent: the same weights, 24 zero slot rows; on
    16 candidates padded with 8 infeasible ones it scores them as the checkpoint does. A grid
    checkpoint whose slot embedding is not zero is refused in one line."""
    import torch

    from tibin.policy.checkpoint import build_model, save_checkpoint

    kw = dict(support="stable", action_mode="grid", grid_actions=16, grid_selection="corners")
    train_mod.train(tiny_args(tmp_path / "a", invalid_action="mask", **kw))
    start = tmp_path / "a" / "ppo-1" / "final.pt"
    argv = ["--init-from", f"checkpoint:{start}", "--support", "stable", "--groups", "2", "--group-size", "2"]
    argv += ["--iterations", "1", "--eval-interval", "0", "--learning-rate", "0"]
    assert gb.main([*argv, "--grid-actions", "24", "--out-dir", str(tmp_path / "g")]) == 0
    old, new = load_checkpoint(start), load_checkpoint(tmp_path / "g" / "final.pt")
    assert new["args"]["grid_actions"] == 24
    assert new["model"]["slot_embedding"].shape[0] == 24 and not new["model"]["slot_embedding"].any()
    assert all(torch.equal(old["model"][k], new["model"][k]) for k in old["model"] if k != "slot_embedding")
    dims = old["setting"]["container_dims"]
    models = []
    for data in (old, new):
        m = build_model(data["args"], dims)
        m.load_state_dict(data["model"])
        models.append(m.eval())
    gen = torch.Generator().manual_seed(3)
    heights = torch.randint(0, 6, (4, *dims[:2]), generator=gen).to(torch.int32)
    items = torch.randint(1, 6, (4, 3), generator=gen).to(torch.int32)
    feats = torch.rand((4, 16, old["args"]["num_features"]), generator=gen)
    feats[..., 0] = (torch.rand((4, 16), generator=gen) < 0.7).float()  # feasible
    feasible = feats[..., 0]
    padded = torch.cat([feats, torch.zeros((4, 8, feats.shape[-1]))], dim=1)
    with torch.no_grad():
        a, _ = models[0](heights, items, feats, feasible, masked=True)
        b, _ = models[1](heights, items, padded, padded[..., 0], masked=True)
    live = feasible > 0
    torch.testing.assert_close(a[live], b[:, :16][live])
    assert (b[:, 16:] < -1e8).all()
    old["model"]["slot_embedding"] += 1.0
    save_checkpoint(tmp_path / "odd.pt", old)
    odd = ["--init-from", f"checkpoint:{tmp_path / 'odd.pt'}", *argv[2:], "--out-dir", str(tmp_path / "h")]
    assert gb.main([*odd, "--grid-actions", "24"]) == 2
    assert "nonzero slot embedding" in capsys.readouterr().err
    assert gb.main([*argv, "--grid-actions", "0", "--out-dir", str(tmp_path / "i")]) == 2
    assert "--grid-actions must be >= 1" in capsys.readouterr().err


def test_a_time_limit_stops_after_an_iteration_and_writes_final(tmp_path, capsys, monkeypatch):
    """``--time-limit-s`` ends the run after the first iteration past it, with ``final.pt``
    written as at the end; a limit that is not > 0, or CUDA on a machine without it, is one line
    and exit code 2 before any file is written."""
    kw = dict(support="stable", action_mode="grid", grid_actions=16, grid_selection="corners")
    train_mod.train(tiny_args(tmp_path / "a", invalid_action="mask", **kw))
    start = f"checkpoint:{tmp_path / 'a' / 'ppo-1' / 'final.pt'}"
    argv = ["--init-from", start, "--support", "stable", "--groups", "2", "--group-size", "2"]
    argv += ["--iterations", "5", "--eval-interval", "0"]
    assert gb.main([*argv, "--time-limit-s", "1e-6", "--out-dir", str(tmp_path / "g")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "g" / "progress.csv")))
    assert [r["iteration"] for r in rows] == ["1"]
    load_checkpoint(tmp_path / "g" / "final.pt")
    assert gb.main([*argv, "--out-dir", str(tmp_path / "h")]) == 0  # no limit: all 5
    assert len(list(csv.DictReader(open(tmp_path / "h" / "progress.csv")))) == 5
    capsys.readouterr()
    for bad, message in (
        (["--time-limit-s", "0"], "--time-limit-s must be a finite number > 0"),
        (["--time-limit-s", "nan"], "--time-limit-s must be a finite number > 0"),
        (["--device", "tpu"], "--device must be cpu, cuda or cuda:N"),
        (["--hidden", "0"], "--hidden must be >= 1, got 0"),
        (["--afterstate", "-1"], "--afterstate must be >= 0, got -1"),
    ):
        assert gb.main([*argv, *bad, "--out-dir", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    for flag in ("--device", "--taichi-arch"):
        assert gb.main([*argv, flag, "cuda", "--out-dir", str(tmp_path / "bad")]) == 2
        assert f"{flag} cuda: no CUDA device is available" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
