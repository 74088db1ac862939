"""benchmarks/heuristics.py: ``--support`` packs a setting under another rule, recorded in the
JSON and the Markdown title (a subprocess, as a user runs it)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "heuristics.py"


def _run(tmp_path, name: str, *argv: str) -> dict:
    out, md = tmp_path / f"{name}.json", tmp_path / f"{name}.md"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--settings", "pct", "--policies", "grid-flat",
         "--out", str(out), "--markdown", str(md), *argv],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return {"json": json.loads(out.read_text()), "md": md.read_text()}


def test_support_packs_every_setting_under_that_rule(tmp_path):
    own, stable = _run(tmp_path, "own"), _run(tmp_path, "stable", "--support", "stable")
    assert own["json"]["settings"]["pct"]["support_rule"] == "partial"
    assert stable["json"]["settings"]["pct"]["support_rule"] == "stable"
    assert "under `stable`" in stable["md"] and "under `" not in own["md"]
    per = [
        [e["utilization"] for e in r["json"]["results"]["pct"]["grid-flat"]["per_episode"]]
        for r in (own, stable)
    ]
    assert per[0] != per[1]  # the rule changed the packing, not only the label
