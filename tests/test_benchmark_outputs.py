"""Every benchmark script checks its ``--out`` (and ``--markdown``) before any work: a path it
could not write is one line and exit 2 at once, not a traceback after a long run whose results
are then lost (``benchmarks/_machine.check_outputs``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
SCRIPTS = sorted(p.stem for p in BENCH.glob("*.py") if not p.stem.startswith("_"))
WITH_MARKDOWN = ("heuristics", "robot_realism", "stability_sweep")
#: each script's smallest run, so that a script that checked its outputs only at the end fails
#: this test soon (with a traceback after the work) instead of running a whole benchmark
QUICK = {
    "clairvoyant_beam": ["--widths", "1", "--episodes", "1"],
    "cut_orders": ["--quick"],
    "decision_latency": ["--policies", "grid-flat", "--episodes", "1", "--warmup", "0"],
    "distributed_throughput": ["--num-bins", "2", "--num-steps", "2", "--updates", "1", "--warmup", "0"],
    "env_throughput": ["--quick", "--bins", "1", "--presets", "pct"],
    "heuristics": ["--quick", "--settings", "pct", "--policies", "grid-flat"],
    "rollout_improvement": ["--top-k", "2", "--futures", "2", "--episodes", "1"],
    "robot_realism": ["--switches", "none", "--rules", "full", "--seeds", "0", "--boxes", "1"],
    "stability_sweep": ["--quick", "--settings", "pct", "--rules", "full", "--policies", "grid-flat"],
    "tune_grid_score": ["--quick"],
}


def _load(name: str, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))  # they import _machine from beside themselves
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _exit_code(mod, argv) -> int:
    try:
        return mod.main(argv)
    except SystemExit as exc:  # argparse's error
        return exc.code


def test_every_benchmark_script_writes_through_the_checked_outputs():
    """No script adds its own ``--out``: each takes ``add_outputs`` (so the check below covers
    every one of them)."""
    assert SCRIPTS == sorted(QUICK), "a new benchmark script: add its smallest run to QUICK"
    for name in SCRIPTS:
        text = (BENCH / f"{name}.py").read_text()
        assert "add_outputs(" in text and "check_outputs(" in text, name
        assert "--markdown" not in text or name in WITH_MARKDOWN, name


@pytest.mark.parametrize("flag", ["--out", "--markdown"])
@pytest.mark.parametrize("name", SCRIPTS)
def test_an_output_that_cannot_be_written_is_refused_before_any_work(
    name, flag, tmp_path, monkeypatch, capsys
):
    if flag == "--markdown" and name not in WITH_MARKDOWN:
        pytest.skip("no --markdown")
    mod = _load(name, monkeypatch)
    ok = {"--out": tmp_path / "r.json", "--markdown": tmp_path / "r.md"}
    argv = list(QUICK[name])
    for other in ["--out"] + ["--markdown"] * (name in WITH_MARKDOWN):
        if other != flag:  # the other outputs are fine
            argv += [other, str(ok[other])]
    (tmp_path / "file.txt").write_text("x")
    for bad in (tmp_path, tmp_path / "file.txt" / "r.json"):  # a folder; below a file
        assert _exit_code(mod, [*argv, flag, str(bad)]) == 2, (name, bad)
        err = capsys.readouterr().err.strip().splitlines()
        assert err and err[-1].count(flag) >= 1 and str(bad) in err[-1], (name, err)
        assert "Traceback" not in "\n".join(err)
    assert not ok["--out"].exists() and not ok["--markdown"].exists()


def test_the_results_record_the_arguments_as_json(tmp_path, monkeypatch):
    """``benchmarks/env_throughput.py --quick``: a JSON whose ``args`` hold the paths as strings
    (``_machine.args_record``; a ``Path`` there once failed the write after the work)."""
    import json

    out = tmp_path / "e.json"
    mod = _load("env_throughput", monkeypatch)
    assert mod.main(["--quick", "--bins", "1", "--presets", "pct", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["args"]["out"] == str(out) and data["args"]["presets"] == ["pct"]
