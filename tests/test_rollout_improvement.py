"""``benchmarks/rollout_improvement.py``: ``--top-k 1`` is the greedy agent itself (the same
utilizations as ``tibin.evaluate``), the rollout policy's bin is one the NumPy reference builds
under ``stable``, the same run gives the same placements (over one process or two), and bad
input is one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_benchmark_outputs import _load

from tibin.evaluate import evaluate
from tibin.policies import make_policy
from tibin.setting import resolve_setting


@pytest.fixture()
def rollout(monkeypatch):
    return _load("rollout_improvement", monkeypatch)


def test_top_one_is_the_greedy_agent(rollout, tmp_path):
    out = tmp_path / "r.json"
    assert (
        rollout.main(
            ["--top-k", "1", "--futures", "1", "--episodes", "3", "--seed", "123", "--out", str(out)]
        )
        == 0
    )
    data = json.loads(out.read_text())
    setting = resolve_setting(preset="pct", support_rule="stable", seed=123)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    res = evaluate(setting.spec, setting.source, agent, range(3), num_bins=3)
    expected = [100 * e.utilization for e in res.episodes]
    np.testing.assert_allclose(data["utilization"], expected)
    np.testing.assert_allclose(data["agent_utilization"], expected)
    assert data["paired"] == 0 and data["changed_share"] == 0


def test_the_rollout_bin_is_one_the_reference_builds(rollout):
    """Top 3 x 4 futures on two episodes: every placement is feasible in the reference (its
    ``place_at`` raises otherwise), they are the sequence's first items, the next item fits nowhere,
    the rollouts did move some choices, and a second run places every item the same way."""
    from tibin.engine import PackingEngine
    from tibin.reference import ReferenceBin

    setting = resolve_setting(preset="pct", support_rule="stable", seed=9)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    engines = []
    for bins in (1, 12):
        engines.append(PackingEngine(setting.spec, bins))
        engines[-1].enable_grid(*agent.grid_options)
    futures = setting.source.reseeded(5)
    moved = 0
    for e in range(2):
        seq = np.asarray(setting.source.sequence(e))
        placed, changed = rollout.rollout_episode(*engines, agent, seq, futures, e, 3, 4)
        again, _ = rollout.rollout_episode(*engines, agent, seq, futures, e, 3, 4)
        assert np.array_equal(placed, again)
        ref = ReferenceBin(setting.spec)
        for item, (x, y, o) in zip(seq, placed):
            ref.place_at(item, int(x), int(y), int(o))
        n = len(placed)
        assert 1 <= n < len(seq) and ref.best_grid_position(seq[n]) is None
        moved += changed
    assert moved > 0


def test_each_candidate_is_valued_on_every_future(rollout, monkeypatch):
    """The batched rollouts (bin ``k * futures + j``: candidate ``k``, future ``j``) against each
    candidate rolled out alone, one future at a time, by the greedy agent (``PPOPolicy.act``) in
    a 1-bin engine: the same mean volumes, and the candidate with the best one is placed. The
    batched futures are drawn 3 items at first, then more as the rollouts need them (the whole
    sequence in the single-bin rollouts): the same items."""
    from tibin.engine import PackingEngine

    monkeypatch.setattr(rollout, "FUTURE_BLOCK", 3)

    setting = resolve_setting(preset="pct", support_rule="stable", seed=11)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    main, roll, alone = (PackingEngine(setting.spec, n) for n in (1, 6, 1))
    for engine in (main, roll, alone):
        engine.enable_grid(*agent.grid_options)
    futures = setting.source.reseeded(3)
    seq = np.asarray(setting.source.sequence(0))
    record: list = []
    placed, _ = rollout.rollout_episode(main, roll, agent, seq, futures, 0, 3, 2, record=record)
    # a decision whose candidates all differ (the first ones may be mirror images: equal values)
    t, cands, means = next(r for r in record if len(r[1]) == 3 and len(set(r[2])) == 3)

    def show(item):
        alone.show(torch.as_tensor(item[None]), None, candidates=False)
        return int(alone.show_grid()[0])

    def at_decision():  # the bin as the decision found it, its item shown
        alone.reset()
        for item, target in zip(seq[:t], placed[:t]):
            show(item)
            alone.place_at(torch.as_tensor(target[None]))
        show(seq[t])

    for k, cand in enumerate(cands):
        total = 0.0
        for j in range(2):
            at_decision()
            alone.place_at(alone.grid_targets(torch.tensor([cand]))[0])
            for item in futures.sequence((0 * rollout.STRIDE + t) * 2 + j)[: len(seq) - t - 1]:
                if show(item) == 0:
                    break
                alone.place_at(agent.act(alone, torch.ones(1, dtype=torch.bool)).targets)
                total += float(np.prod(item))
        assert total / 2 == pytest.approx(means[k]), (k, cand)
    at_decision()
    best = cands[int(np.argmax(means))]
    assert alone.grid_targets(torch.tensor([best]))[0][0].tolist() == placed[t].tolist()


def test_two_workers_give_the_same_run(tmp_path):
    """The script as run from the command line (its workers are spawned processes)."""
    runs = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}.json"
        argv = ["--top-k", "2", "--futures", "2", "--episodes", "2", "--workers", workers, "--out", str(out)]
        script = str(Path(__file__).resolve().parents[1] / "benchmarks" / "rollout_improvement.py")
        subprocess.run([sys.executable, script, *argv], check=True, capture_output=True)
        runs.append(
            [{k: v for k, v in r.items() if k != "seconds"} for r in json.loads(out.read_text())["episodes"]]
        )
    assert runs[0] == runs[1] and [r["episode"] for r in runs[0]] == [0, 1]


def test_bad_input_is_one_line(rollout, capsys):
    for argv, message in (
        (["--policy", "grid-flat"], "grid-flat is not a grid-action agent"),
        (["--policy", "pretrained:pct"], "not stable"),  # trained under partial
        (["--top-k", "0"], "--top-k must be >= 1"),
        (["--futures", "0"], "--futures must be >= 1"),
        (["--first", "-1"], "--first must be >= 0"),
        (["--seed", "5", "--future-seed", "5"], "--future-seed must differ from --seed"),
    ):
        with pytest.raises(SystemExit) as exc:
            rollout.main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err and "Traceback" not in err, (argv, err)
    # an episode longer than the futures' stride: one line, not a traceback from the worker
    rollout.STRIDE = 3
    with pytest.raises(SystemExit) as exc:
        rollout.main(["--top-k", "2", "--futures", "1", "--episodes", "1"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "episode 0 placed 3 items" in err and "Traceback" not in err, err


def test_a_sequence_packed_to_its_end(rollout):
    """A sequence short enough to fit whole: the decision at its last item has no future to
    roll out (every candidate is worth 0), so the agent's choice stands; nothing raises."""
    from tibin.engine import PackingEngine

    setting = resolve_setting(preset="pct", support_rule="stable", seed=9)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    main, roll = PackingEngine(setting.spec, 1), PackingEngine(setting.spec, 4)
    for engine in (main, roll):
        engine.enable_grid(*agent.grid_options)
    seq = np.asarray(setting.source.sequence(0))[:4]
    record: list = []
    placed, _ = rollout.rollout_episode(main, roll, agent, seq, setting.source.reseeded(5), 0, 2, 2, record)
    assert len(placed) == 4 and record[-1][0] == 3 and record[-1][2] == [0.0] * len(record[-1][1])


def test_following_a_run_values_its_decisions_on_other_futures(rollout, tmp_path, capsys):
    """``--follow``: the followed run's placements, the same decisions (item, candidates) valued
    on this run's futures, and how alike the two searches choose; a run compared with itself
    chooses alike everywhere, with no noise. A followed file made otherwise is one line."""
    first = tmp_path / "a.json"
    argv = ["--top-k", "2", "--futures", "2", "--episodes", "1", "--seed", "123"]
    assert rollout.main([*argv, "--out", str(first)]) == 0
    again = tmp_path / "b.json"
    assert rollout.main([*argv, "--future-seed", "778", "--follow", str(first), "--out", str(again)]) == 0
    a, b = (json.loads(p.read_text()) for p in (first, again))
    assert b["episodes"][0]["placements"] == a["episodes"][0]["placements"]
    ours, theirs = b["episodes"][0]["decisions"], a["episodes"][0]["decisions"]
    assert [d[:2] for d in ours] == [d[:2] for d in theirs] and len(ours) == b["follow"]["decisions"] > 0
    assert [d[2] for d in ours] != [d[2] for d in theirs]  # other futures, other values
    same = np.mean([np.argmax(x[2]) == np.argmax(y[2]) for x, y in zip(ours, theirs)])
    assert b["follow"]["same_choice"] == pytest.approx(same)
    followed = {r["episode"]: r for r in a["episodes"]}
    itself = rollout.label_agreement(a["episodes"], followed, 1000)
    assert itself["same_choice"] == 1 and itself["noise_sd_points"] == 0
    capsys.readouterr()
    for extra, message in (
        (["--follow", str(first)], "the same --future-seed 777"),
        (["--future-seed", "5", "--follow", str(first), "--top-k", "3"], "made with --top-k 2, not 3"),
        (["--future-seed", "5", "--follow", str(first), "--first", "4"], "none of episodes 4..4"),
        (["--future-seed", "5", "--follow", str(tmp_path / "none.json")], "not a readable"),
    ):
        with pytest.raises(SystemExit) as exc:
            rollout.main([*argv, *extra, "--out", str(tmp_path / "c.json")])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err and "Traceback" not in err, (extra, err)


def test_label_agreement_separates_signal_from_noise(rollout):
    """Two value estimates of the same gaps with independent noise (here uncorrelated with each
    other and with the gaps): their covariance is the gaps' variance, half their difference's
    variance the noise variance of one estimate."""
    gaps = np.array([1.0, -1.0, 1.0, -1.0])  # points; variance 4 / 3
    noise_a = np.array([0.5, 0.5, -0.5, -0.5])  # variance 1 / 3 each
    noise_b = np.array([0.5, -0.5, -0.5, 0.5])
    rows, followed = [], {}
    for e in range(4):
        rows.append({"episode": e, "decisions": [[0, [3, 7], [100.0, 100.0 + 10 * (gaps[e] + noise_a[e])]]]})
        followed[e] = {"decisions": [[0, [3, 7], [100.0, 100.0 + 10 * (gaps[e] + noise_b[e])]]]}
    out = rollout.label_agreement(rows, followed, 1000)
    assert out["decisions"] == 4 and out["same_choice"] == 1
    assert out["signal_sd_points"] == pytest.approx(np.sqrt(4 / 3))
    assert out["noise_sd_points"] == pytest.approx(np.sqrt(1 / 3))
    # the followed run changed the decisions of gaps + noise_b > 0 (episodes 0 and 2): it saw
    # +1.5 and +0.5 points, these futures +1.5 and +0.5 too
    assert out["changed"] == 2 and out["claimed_gain_points"] == pytest.approx(1.0)
    assert out["confirmed_gain_points"] == pytest.approx(1.0) and out["confirmed_gain_se"] == pytest.approx(
        0.5
    )


def test_min_gain_keeps_the_agents_choice_unless_the_rollouts_beat_it_by_that_much(rollout):
    """``min_gain`` (cells): a decision leaves the agent's first choice only where the best mean
    beats the first's by more than it (so the changes are counted from the record), and a gain
    no rollout reaches gives the greedy agent's placements."""
    from tibin.engine import PackingEngine

    setting = resolve_setting(preset="pct", support_rule="stable", seed=21)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    main, roll = PackingEngine(setting.spec, 1), PackingEngine(setting.spec, 6)
    for engine in (main, roll):
        engine.enable_grid(*agent.grid_options)
    seq = np.asarray(setting.source.sequence(0))
    futures = setting.source.reseeded(4)
    runs, records = {}, {}
    for gain in (0.0, None, 1e9):
        if gain is None:  # between: the median gain of the changes made at 0
            gain = float(np.median([max(v) - v[0] for _, _, v in records[0.0] if max(v) > v[0]]))
        record: list = []
        placed, changed = rollout.rollout_episode(
            main, roll, agent, seq, futures, 0, 3, 2, record, None, gain
        )
        assert changed == sum(int(max(v) - v[0] > gain) for _, _, v in record), gain
        runs[gain], records[gain] = (placed, changed), record
    gain = sorted(runs)[1]
    between = [max(v) - v[0] for _, _, v in records[gain]]
    assert any(0 < g <= gain for g in between) and any(g > gain for g in between)  # kept, changed
    assert runs[0.0][1] > 0 and runs[1e9][1] == 0
    one = PackingEngine(setting.spec, 1)  # top 1: the greedy agent (checked against tibin.evaluate above)
    one.enable_grid(*agent.grid_options)
    greedy, _ = rollout.rollout_episode(main, one, agent, seq, futures, 0, 1, 1)
    assert np.array_equal(runs[1e9][0], greedy) and not np.array_equal(runs[0.0][0], greedy)
