"""``scripts/distill_rollouts.py``: the labelled states replay where the labels were made (the
agent's first choice there is the labels' first candidate), training moves the agent to the
labels, the student loads and refuses another setting, a rollout_improvement.py record is read,
and bad labels or options are one line with exit code 2."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import sys

import numpy as np
import pytest
import torch
from _train_script import ROOT

from tibin.engine import PackingEngine
from tibin.items import get_preset
from tibin.policies import make_policy
from tibin.policy.agent import grid_logits
from tibin.policy.checkpoint import CheckpointError
from tibin.setting import resolve_setting


def _load():
    spec = importlib.util.spec_from_file_location(
        "distill_rollouts", ROOT / "scripts" / "distill_rollouts.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["distill_rollouts"] = mod
    spec.loader.exec_module(mod)
    return mod


dr = _load()
SEED = 123


def fake_labels(path, episodes, pick, seed=SEED, items=None):
    """A labels file as rollout_improvement.py writes it, made without rollouts: at each item the
    greedy agent's 3 most likely feasible candidates, the value ``pick(t, n)``-th of them highest
    (``n`` candidates), that one placed (``items``: cut each episode there)."""
    setting = resolve_setting(preset="pct", support_rule="stable", seed=seed)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    engine = PackingEngine(setting.spec, 1)
    engine.enable_grid(*agent.grid_options)
    rows = []
    for e in episodes:
        engine.reset()
        placements, decisions = [], []
        for t, item in enumerate(np.asarray(setting.source.sequence(e), dtype=np.int32)[:items]):
            engine.show(torch.as_tensor(item[None]), None, candidates=False)
            count = int(engine.show_grid()[0])
            if count == 0:
                break
            logits, _, feasible = grid_logits(agent.model, engine)
            ok = (feasible[0] > 0) & (torch.arange(logits.shape[1]) < count)
            order = torch.argsort(torch.where(ok, logits[0], -torch.inf), descending=True, stable=True)
            cands = order[: min(3, int(ok.sum()))].tolist()
            choice = cands[0]
            if len(cands) > 1:
                values = [10.0 * (3 - i) for i in range(len(cands))]
                k = pick(t, len(cands))
                values[k] = 100.0
                decisions.append([t, cands, values])
                choice = cands[k]
            target, _ = engine.grid_targets(torch.tensor([choice]))
            engine.place_at(target)
            placements.append(target[0].tolist())
        rows.append({"episode": e, "placements": placements, "decisions": decisions})
    data = {"args": {"preset": "pct", "support": "stable", "seed": seed}, "episodes": rows}
    path.write_text(json.dumps(data))
    return data


def _argv(labels, out, *extra):
    return ["--labels", *map(str, labels), "--out-dir", str(out), "--eval-episodes", "0", *extra]


def test_the_states_replay_where_the_labels_were_made(tmp_path):
    """With the labels' own agent and nothing learned (learning rate 0), its first choice is the
    labels' first candidate at every labelled state: the agreement is exactly the share of
    decisions labelled with it, on the trained and the kept-out episodes, and the student packs
    as the start."""
    rng = np.random.default_rng(0)
    data = fake_labels(tmp_path / "l.json", range(4), lambda t, n: int(rng.integers(n)))
    out = tmp_path / "o"
    argv = _argv(
        [tmp_path / "l.json"], out, "--learning-rate", "0", "--epochs", "1", "--validation-share", "0.5"
    )
    assert dr.main(argv + ["--eval-episodes", "3"]) == 0
    share = []
    for row in data["episodes"]:
        share.append([int(np.argmax(v)) == 0 for _, _, v in row["decisions"]])
    train, held = sum(share[:2], []), sum(share[2:], [])
    rows = list(csv.DictReader(open(out / "progress.csv")))
    assert [r["epoch"] for r in rows] == ["0", "1"]
    for r in rows:
        assert float(r["train_agreement"]) == pytest.approx(np.mean(train))
        assert float(r["validation_agreement"]) == pytest.approx(np.mean(held))
    assert 0 < np.mean(train + held) < 1  # some labels are not the agent's first choice
    summary = json.loads((out / "summary.json").read_text())
    assert summary["states"] == sum(len(s) for s in share) and summary["paired"] == 0


def test_soft_targets_spread_over_the_candidates_by_value(tmp_path):
    """The replayed target: one-hot on the best candidate when hard, a softmax of the values in
    utilization points over the candidates when soft (the same one-hot at a tiny temperature)."""
    data = fake_labels(tmp_path / "l.json", [0], lambda t, n: n - 1, items=12)
    setting = resolve_setting(preset="pct", support_rule="stable", seed=SEED)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    seq = [np.asarray(setting.source.sequence(0))]
    states = {}
    for temperature in (None, 1e-6, 2.0):
        engine = PackingEngine(setting.spec, 1)
        engine.enable_grid(*agent.grid_options)
        states[temperature] = dr.replay(
            engine, agent.model, seq, data["episodes"], setting.spec.volume, temperature
        )
    decisions = data["episodes"][0]["decisions"]
    assert len(states[None]["label"]) == len(decisions) > 3
    for i, (_, cands, values) in enumerate(decisions):
        hard = torch.zeros(states[None]["target"].shape[1])
        hard[cands[-1]] = 1
        assert torch.equal(states[None]["target"][i], hard) and int(states[None]["label"][i]) == cands[-1]
        torch.testing.assert_close(states[1e-6]["target"][i], hard)
        points = 100 * torch.tensor(values, dtype=torch.float64) / setting.spec.volume
        soft = torch.softmax(points / 2.0, dim=0).float()
        torch.testing.assert_close(states[2.0]["target"][i][cands], soft)
        assert float(states[2.0]["target"][i].sum()) == pytest.approx(1)


def test_training_moves_the_agent_to_the_labels_and_the_student_loads(tmp_path):
    """Labels that always take the agent's second candidate: the agent starts agreeing with none
    of them and learns to take them (fails if the loss or the targets are wrong); the student
    loads as a checkpoint and refuses another support rule."""
    fake_labels(tmp_path / "l.json", range(3), lambda t, n: 1)
    out = tmp_path / "o"
    argv = _argv([tmp_path / "l.json"], out, "--learning-rate", "0.003", "--epochs", "30")
    assert dr.main(argv + ["--minibatch-size", "32", "--validation-share", "0"]) == 0
    rows = list(csv.DictReader(open(out / "progress.csv")))
    assert float(rows[0]["train_agreement"]) == 0 and float(rows[-1]["train_agreement"]) > 0.8
    assert float(rows[-1]["loss"]) < float(rows[1]["loss"])
    spec = dataclasses.replace(get_preset("pct").spec(), support_rule="stable")
    make_policy(f"checkpoint:{out / 'final.pt'}", spec)
    with pytest.raises(CheckpointError, match="trained for support_rule stable, not partial"):
        make_policy(f"checkpoint:{out / 'final.pt'}", get_preset("pct").spec())


def test_a_rollout_improvement_record_is_read(tmp_path, monkeypatch):
    """Labels as the rollout search writes them replay (each placement is its decision's best
    candidate), one state per recorded decision."""
    from test_benchmark_outputs import _load as load_benchmark

    rollout = load_benchmark("rollout_improvement", monkeypatch)
    labels = tmp_path / "r.json"
    argv = ["--top-k", "2", "--futures", "1", "--episodes", "1", "--seed", str(SEED), "--out", str(labels)]
    assert rollout.main(argv) == 0
    decisions = sum(len(r["decisions"]) for r in json.loads(labels.read_text())["episodes"])
    out = tmp_path / "o"
    assert (
        dr.main(_argv([labels], out, "--learning-rate", "0", "--epochs", "1", "--validation-share", "0")) == 0
    )
    assert json.loads((out / "summary.json").read_text())["states"] == decisions > 0


def _fails(argv, capsys, match):
    assert dr.main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_bad_labels_and_options_are_one_line(tmp_path, capsys):
    data = fake_labels(tmp_path / "l.json", [0, 1], lambda t, n: 1, items=8)
    good = tmp_path / "l.json"
    out = tmp_path / "o"
    # a placement that is not its decision's candidate (labels of other items, or edited)
    bad = json.loads(json.dumps(data))
    t = bad["episodes"][1]["decisions"][0][0]
    bad["episodes"][1]["placements"][t] = bad["episodes"][1]["placements"][t][:2] + [
        1 - bad["episodes"][1]["placements"][t][2]
    ]
    (tmp_path / "tampered.json").write_text(json.dumps(bad))
    _fails(_argv([tmp_path / "tampered.json"], out), capsys, f"episode 1, item {t}: the recorded placement")
    other = json.loads(json.dumps(data))
    other["args"]["seed"] = SEED + 1
    (tmp_path / "seed.json").write_text(json.dumps(other))
    _fails(_argv([tmp_path / "seed.json"], out), capsys, "episode 0, item 0: the recorded placement")
    off = json.loads(json.dumps(data))  # an unlabelled placement outside the container
    t = off["episodes"][0]["decisions"].pop(1)[0]
    off["episodes"][0]["placements"][t] = [99, 99, 0]
    (tmp_path / "off.json").write_text(json.dumps(off))
    _fails(_argv([tmp_path / "off.json"], out), capsys, f"item {t} of episodes [0, 1]: a recorded placement")
    _fails(_argv([good, tmp_path / "seed.json"], out), capsys, "the first file's are of")
    _fails(_argv([good, good], out), capsys, "episode 0 is in")
    _fails(_argv([tmp_path / "none.json"], out), capsys, "no such file")
    (tmp_path / "t.txt").write_text("{not json")
    _fails(_argv([tmp_path / "t.txt"], out), capsys, "not a readable JSON file")
    (tmp_path / "x.json").write_text(json.dumps({"args": {}, "episodes": []}))
    _fails(_argv([tmp_path / "x.json"], out), capsys, "not a rollout_improvement.py record")
    for bad_row in (
        {"episode": 0, "placements": [[1, 2]], "decisions": []},  # not (n, 3)
        {
            "episode": 0,
            "placements": [[1, 2, 0]],
            "decisions": [[0, [1], [1.0, 2.0]]],
        },  # 1 candidate, 2 values
        {"episode": 0, "placements": [[1, 2, 0]], "decisions": [[1, [1, 2], [1.0, 2.0]]]},  # item not placed
        {"episode": 0, "placements": [[1, 2, 0]], "decisions": [[0, ["a", 2], [1.0, 2.0]]]},
        {"episode": -1, "placements": [], "decisions": []},
    ):
        (tmp_path / "row.json").write_text(json.dumps({**data, "episodes": [bad_row]}))
        _fails(_argv([tmp_path / "row.json"], out), capsys, "not a rollout_improvement.py record")
    flat = json.loads(json.dumps(data))
    for row in flat["episodes"]:
        row["decisions"] = []
    (tmp_path / "flat.json").write_text(json.dumps(flat))
    _fails(_argv([tmp_path / "flat.json"], out), capsys, "hold no decisions")
    _fails(
        _argv([good], out, "--eval-episodes", "2", "--eval-seed", str(SEED)), capsys, "the labels' item seed"
    )
    _fails(_argv([good], out, "--temperature", "0"), capsys, "--temperature must be")
    _fails(_argv([good], out, "--validation-share", "1"), capsys, "--validation-share must be")
    _fails(_argv([good], out, "--epochs", "0"), capsys, "--epochs must be >= 1")
    _fails(_argv([good], out, "--init-from", "pretrained:paper-m1"), capsys, "container")
    _fails(_argv([good], out, "--validation-share", "0.9"), capsys, "leaves no labelled episode")
    assert not out.exists()
    assert dr.main(_argv([good], out, "--learning-rate", "0", "--epochs", "1")) == 0
    _fails(_argv([good], out), capsys, "holds a previous run")
    # an episode that placed nothing (its first item fit nowhere) replays beside the others
    empty = json.loads(json.dumps(data))
    empty["episodes"].append({"episode": 5, "placements": [], "decisions": []})
    (tmp_path / "empty.json").write_text(json.dumps(empty))
    argv = _argv([tmp_path / "empty.json"], tmp_path / "o2", "--learning-rate", "0", "--epochs", "1")
    assert dr.main(argv + ["--validation-share", "0"]) == 0
