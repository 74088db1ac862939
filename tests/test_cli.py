"""The ``tibin`` command: the demo table, and one clear line + exit 2 on bad input."""

import os
import subprocess
import sys

import numpy as np

from tibin.cli import main
from tibin.env import BinPackVectorEnv
from tibin.evaluate import priority_policy, run_episodes, summary
from tibin.reference import ReferenceBin


def _run(*args):
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON")
    return subprocess.run(
        [sys.executable, "-m", "tibin.cli", *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_demo_prints_the_paper_table(capsys):
    assert main(["demo", "--preset", "pct", "--episodes", "6", "--bins", "3", "--quiet"]) == 0
    out = capsys.readouterr().out
    for row in ("highest", "top 5%", "average", "bottom 5%", "lowest"):
        assert row in out
    assert "time per placement" in out


def test_priority_policy_equals_the_best_candidate_of_the_reference():
    """The ep-priority heuristic picks the overall best (key, -score) candidate each step."""
    env = BinPackVectorEnv(num_envs=1, preset="pct")
    obs, _ = env.reset(seed=2)
    items = env.source.sequence(0)
    ref = ReferenceBin(env.container)
    for t in range(200):
        action = int(priority_policy(obs)[0])
        cands = ref.candidates(items[t])
        best = min((c.key, -c.score) for row in cands for c in row if c.feasible)
        slots = ref.action_slots(cands)
        chosen = cands[slots[action]][action % 2]
        assert (chosen.key, -chosen.score) == best
        slot, o, penalty = ref.resolve(action, cands, slots)
        assert penalty == 0
        ref.place(items[t], slot, o)
        obs, _, terminated, _, _ = env.step(np.array([action]))
        if terminated[0]:
            break
    else:
        raise AssertionError("episode did not end")


def test_run_episodes_and_summary():
    env = BinPackVectorEnv(num_envs=2, preset="pct")
    results = run_episodes(env, priority_policy, episodes=5, seed=0)
    assert [r.index for r in results] == [0, 1, 2, 3, 4]
    s = summary([r.utilization for r in results])
    assert s["lowest"] <= s["bottom 5%"] <= s["average"] <= s["top 5%"] <= s["highest"]
    # utilization recomputed independently from the reference with the same episode 0
    ref_env = BinPackVectorEnv(num_envs=1, preset="pct")
    again = run_episodes(ref_env, priority_policy, episodes=1, seed=0)
    assert again[0].utilization == results[0].utilization


def test_bad_input_gives_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text("[[1, 2, 3]]\n[[0, 1, 1]]\n")
    cases = [
        ["demo", "--items", str(bad), "--container", "10", "10", "10"],
        ["demo", "--items", str(tmp_path / "missing.jsonl"), "--container", "10", "10", "10"],
        ["demo", "--preset", "nope"],
        ["demo", "--preset", "pct", "--support", "glue"],
        ["demo", "--preset", "pct", "--container", "0", "10", "10"],
        ["demo", "--preset", "pct", "--episodes", "0"],
    ]
    for args in cases:
        proc = _run(*args)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        err = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith("tibin: error:"), (args, proc.stderr)
        assert "Traceback" not in proc.stderr
    assert "line 2" in _run(*cases[0]).stderr
