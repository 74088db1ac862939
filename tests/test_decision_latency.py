"""benchmarks/decision_latency.py: one bin on one core, every decision timed, the JSON and the
table; a policy that refuses the setting is one line and exit 2. Run as a subprocess (it pins
its process to one core)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "decision_latency.py"


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *argv], capture_output=True, text=True, cwd=ROOT)


def test_every_decision_is_timed_at_one_bin(tmp_path):
    out = tmp_path / "lat.json"
    proc = _run("--preset", "pct", "--support", "stable", "--policies", "grid-flat", "--episodes", "2",
                "--warmup", "0", "--out", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    (row,) = data["rows"]
    assert data["support_rule"] == "stable" and row["policy"] == "grid-flat" and row["episodes"] == 2
    # one act() per placement, and one more per episode where the item fitted nowhere
    assert row["placements"] <= row["decisions"] <= row["placements"] + 2
    assert 0 < row["decision_ms_median"] <= row["decision_ms_p95"] and row["placement_ms"] > 0
    assert 0 < row["utilization"] <= 100 and "| `grid-flat` |" in proc.stdout


def test_a_policy_that_refuses_the_setting_is_one_line(tmp_path):
    proc = _run("--preset", "pct", "--support", "stable", "--policies", "pretrained:zhao2021",
                "--episodes", "1", "--out", str(tmp_path / "lat.json"))  # fmt: skip
    assert proc.returncode == 2
    err = [line for line in proc.stderr.splitlines() if line.startswith("decision_latency.py")]
    assert len(err) == 1 and "was trained for support_rule drl2021, not stable" in err[0]
    assert not (tmp_path / "lat.json").exists()
