"""``tibin eval``: tables, the results file, file selection, and bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tibin.cli import main

ZHAO = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "benchmarks", "zhao2021")


def _run(*args):
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON")
    return subprocess.run(
        [sys.executable, "-m", "tibin.cli", *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_eval_prints_the_paper_table(capsys):
    assert main(["eval", "--preset", "pct", "--episodes", "6", "--bins", "3", "--quiet"]) == 0
    out = capsys.readouterr().out
    for row in ("highest", "top 5%", "average", "bottom 5%", "lowest"):
        assert row in out
    assert "ms per placement" in out


def test_there_is_no_demo_subcommand_beside_make_demo(capsys):
    """``make demo`` trains; ``tibin demo`` was ``tibin eval`` with its defaults, one name for
    two things: ``tibin eval`` alone is the heuristic's table."""
    assert main(["demo"]) == 2
    assert "invalid choice: 'demo'" in capsys.readouterr().err


def test_eval_compare_and_results_file(tmp_path, capsys):
    out = tmp_path / "r.json"
    args = ["eval", "--preset", "pct", "--episodes", "8", "--bins", "4", "--quiet"]
    assert main([*args, "--policy", "ep-priority", "--compare", "random", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Comparison" in text and ("Increase" in text or "Decrease" in text)
    data = json.loads(out.read_text())
    assert data["container"] == [10, 10, 10] and data["policy"] == "ep-priority"
    assert data["support_rule"] == "partial" and data["allow_rotation"] is True
    assert [e["index"] for e in data["episodes"]] == list(range(8))
    for ep in data["episodes"]:
        vol = sum(p["size"][0] * p["size"][1] * p["size"][2] for p in ep["placements"])
        assert ep["utilization"] == vol / 1000
        assert ep["num_items"] == len(ep["placements"])
        assert ep["unplaced_item"] is not None  # generator sequences end by a misfit
        for p in ep["placements"]:
            a, b, c = p["size"]
            l, w, h = p["item"]
            assert (a, b, c) == ((l, w, h) if p["orientation"] == 0 else (w, l, h))
    assert data["compare"]["policy"] == "random"
    assert not list(tmp_path.glob("*.tmp"))
    # the paired difference line: recomputed from the two episode lists of the file
    diff = [
        100 * (a["utilization"] - b["utilization"])
        for a, b in zip(data["episodes"], data["compare"]["episodes"])
    ]
    mean, se = np.mean(diff), np.std(diff, ddof=1) / np.sqrt(len(diff))
    assert np.std(diff) > 0
    line = next(t for t in text.splitlines() if t.startswith("difference:"))
    assert (
        line.startswith(f"difference: {mean:+.2f} +- {se:.2f} points") and "ep-priority minus random" in line
    )


@pytest.mark.skipif(not os.path.isdir(ZHAO), reason="shared/benchmarks not beside the repo")
def test_eval_file_range_keeps_line_numbers(tmp_path):
    out = tmp_path / "cut2.json"
    assert (
        main(
            [
                "eval",
                "--items",
                os.path.join(ZHAO, "cut_2.jsonl"),
                "--container",
                "10",
                "10",
                "10",
                "--support",
                "drl2021",
                "--no-rotation",
                "--first",
                "5",
                "--last",
                "9",
                "--quiet",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert [e["index"] for e in data["episodes"]] == [5, 6, 7, 8, 9]
    with open(os.path.join(ZHAO, "cut_2.jsonl")) as f:
        lines = f.read().splitlines()
    for ep in data["episodes"]:
        seq = json.loads(lines[ep["index"]])
        assert [p["item"] for p in ep["placements"]] == seq[: ep["num_items"]]


def test_bad_input_gives_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text("[[1, 2, 3]]\n[[0, 1, 1]]\n")
    cases = [
        ["eval", "--items", str(bad), "--container", "10", "10", "10"],
        ["eval", "--items", str(tmp_path / "missing.jsonl"), "--container", "10", "10", "10"],
        ["eval", "--items", str(bad)],
        ["eval", "--preset", "nope"],
        ["eval", "--preset", "pct", "--policy", "best-ever"],
        ["eval", "--preset", "pct", "--policy", "checkpoint:/nowhere.pt"],
        ["eval", "--preset", "pct", "--support", "glue"],
        ["eval", "--preset", "pct", "--container", "0", "10", "10"],
        ["eval", "--preset", "pct", "--episodes", "0"],
        ["eval", "--preset", "pct", "--first", "3"],
    ]
    for args in cases:
        proc = _run(*args)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        err = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith("tibin: error:"), (args, proc.stderr)
        assert "Traceback" not in proc.stderr
    assert "line 2" in _run(*cases[0]).stderr


def test_plot_and_view_from_an_eval_results_file(tmp_path, capsys):
    res = tmp_path / "r.json"
    assert main(["eval", "--preset", "pct", "--episodes", "5", "--quiet", "--out", str(res)]) == 0
    assert main(["plot", str(res), "--out", str(tmp_path / "plots")]) == 0
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert pngs == ["best_bin.png", "histograms.png", "items.png", "utilization.png", "worst_bin.png"]
    assert main(["view", str(res), "--episode", "3"]) == 0
    page = tmp_path / "r-episode3.html"
    assert page.exists() and "<canvas" in page.read_text()
    capsys.readouterr()
    assert main(["view", str(res), "--episode", "42"]) == 2
    assert "no episode with index 42" in capsys.readouterr().err
    (tmp_path / "broken.json").write_text('{"container": [10, 10]}')
    assert main(["plot", str(tmp_path / "broken.json")]) == 2
    assert (
        main(["eval", "--preset", "pct", "--episodes", "3", "--quiet", "--plot", str(tmp_path / "p2")]) == 0
    )
    assert len(list((tmp_path / "p2").glob("*.png"))) == 5


def test_audit_subcommand_is_wired(tmp_path, capsys):
    assert main(["audit", str(tmp_path / "missing.json")]) == 2
    assert "tibin audit: error:" in capsys.readouterr().err


def test_presets_lists_every_preset_aligned(capsys):
    from tibin.items import PRESETS

    assert main(["presets"]) == 0
    lines = capsys.readouterr().out.splitlines()
    table, footer = lines[: 2 * len(PRESETS)], lines[2 * len(PRESETS) :]
    names = [line.split()[0] for line in table[::2]]
    assert names == list(PRESETS)
    assert len({line.index(" x ") for line in table[::2]}) == 1  # the dims column lines up
    assert "--preset zhao2021-cut1+zhao2021-cut2" in footer[-1]  # how to mix presets


def test_paired_difference_of_two_evaluations():
    from tibin.evaluate import EpisodeRecord, EvalResult, paired_difference

    def result(utils, order):
        eps = [EpisodeRecord(index=k, utilization=utils[k], num_items=1) for k in order]
        return EvalResult(policy="p", episodes=eps, seconds=1.0, num_placements=1)

    a = result([0.5, 0.7, 0.6], [2, 0, 1])  # paired by index, whatever the order
    b = result([0.4, 0.7, 0.3], [0, 1, 2])
    mean, se = paired_difference(a, b)
    assert mean == pytest.approx(100 * (0.1 + 0.0 + 0.3) / 3)
    assert se == pytest.approx(np.std([10.0, 0.0, 30.0], ddof=1) / np.sqrt(3))
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference(a, result([0.4, 0.7], [0, 1]))


def test_write_json_atomic_is_the_one_writer(tmp_path):
    """``tibin._io.write_json_atomic(path, data)`` is the only JSON writer (the old
    ``tibin.evaluate.write_json_atomic(data, path)``, its arguments swapped, is gone)."""
    import tibin.evaluate
    from tibin._io import write_json_atomic

    assert not hasattr(tibin.evaluate, "write_json_atomic")
    data = {"a": [1, 2.5, None], "b": "x"}
    assert write_json_atomic(tmp_path / "new.json", data) == tmp_path / "new.json"
    assert (tmp_path / "new.json").read_text() == json.dumps(data)
    write_json_atomic(tmp_path / "indented.json", data, indent=1)
    assert (tmp_path / "indented.json").read_text() == json.dumps(data, indent=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["indented.json", "new.json"]


def test_results_memory_is_estimated_from_the_sequences_without_a_list_of_episodes(tmp_path):
    import argparse

    from tibin.cli import _setting
    from tibin.evaluate import BYTES_PER_EPISODE, BYTES_PER_PLACEMENT, estimate_result_bytes, placements_bound
    from tibin.items import FileItemSource, get_preset
    from tibin.types import ContainerSpec

    args = argparse.Namespace(
        items=None,
        preset="paper-m1",
        container=None,
        support=None,
        stable_margin=None,
        no_rotation=False,
        max_eps=256,
        first=None,
        last=None,
        seed=0,
        episodes=10**9,
    )
    spec, source, _, indices = _setting(args)
    assert isinstance(indices, range) and len(indices) == 10**9  # not a list of a billion ints
    # a paper-m1 bin holds at most 24000 / 42.9 ~ 560 items of the mean volume, less than 3001
    per = placements_bound(source, 0, spec.volume)
    assert 450 < per < 700 and per < get_preset("paper-m1").sequence_length
    need = estimate_result_bytes(spec, source, indices)
    assert (
        10**9 * (450 * BYTES_PER_PLACEMENT) < need < 10**9 * (700 * BYTES_PER_PLACEMENT + BYTES_PER_EPISODE)
    )
    assert estimate_result_bytes(spec, source, indices, evaluations=2) == 2 * need
    # a file: the exact prefix that fits the volume
    path = tmp_path / "s.jsonl"
    path.write_text("[[5, 5, 5], [5, 5, 5], [5, 5, 5], [5, 5, 5], [1, 1, 1]]\n[[1, 1, 1]]\n")
    small = ContainerSpec((10, 10, 10))
    src = FileItemSource(path, small)
    assert placements_bound(src, 0, small.volume) == 5 and placements_bound(src, 1, small.volume) == 1
    assert estimate_result_bytes(small, src, [0, 1]) == 2 * (5 * BYTES_PER_PLACEMENT + BYTES_PER_EPISODE)


def test_eval_episodes_limit_keeps_only_those_sequences_of_a_file(tmp_path, capsys):
    path = tmp_path / "s.jsonl"
    path.write_text("".join("[[1, 1, 1], [2, 2, 2]]\n" for _ in range(50)))
    out = tmp_path / "r.json"
    args = ["eval", "--items", str(path), "--container", "10", "10", "10", "--first", "7", "--episodes", "3"]
    assert main([*args, "--quiet", "--out", str(out)]) == 0
    assert [e["index"] for e in json.loads(out.read_text())["episodes"]] == [7, 8, 9]
    assert "3 episodes" in capsys.readouterr().out


def test_python_dash_m_tibin_is_the_command():
    out = _run_module("presets")
    assert out.returncode == 0 and "paper-m1" in out.stdout, out.stderr


def _run_module(*args):
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON")
    return subprocess.run(
        [sys.executable, "-m", "tibin", *args], capture_output=True, text=True, env=env, timeout=300
    )
