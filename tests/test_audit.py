"""The physics audit (tibin.audit): supported plans stand, unsupported ones fall.

The simulations need SAPIEN (``pip install 'tibin[robot]'``) and are skipped without it; the
command-line error handling is checked either way.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tibin.audit import audit_episode, audit_results, main_audit

ROOT = Path(__file__).resolve().parents[1]


def _plan(container, boxes, support_rule="none", extra_episodes=()):
    """A results dict with episode 0 holding ``boxes`` = [(position, size), ...]."""

    def episode(index, bxs):
        return {
            "index": index,
            "utilization": 0.0,
            "num_items": len(bxs),
            "placements": [
                {"item": list(size), "orientation": 0, "position": list(pos), "size": list(size)}
                for pos, size in bxs
            ],
            "unplaced_item": None,
        }

    eps = [episode(0, boxes)] + [episode(i + 1, b) for i, b in enumerate(extra_episodes)]
    return {
        "container": list(container),
        "support_rule": support_rule,
        "allow_rotation": True,
        "policy": "hand",
        "source": "test",
        "episodes": eps,
    }


SUPPORTED = [
    ((0, 0, 0), (5, 5, 2)),
    ((5, 0, 0), (5, 5, 2)),
    ((0, 5, 0), (5, 5, 2)),
    ((5, 5, 0), (5, 5, 2)),
    ((0, 0, 2), (5, 5, 2)),
]
UNSUPPORTED = [
    ((0, 0, 0), (2, 2, 2)),  # a small pillar ...
    ((0, 0, 2), (6, 2, 2)),  # ... carrying a long box by its end: centre of mass over empty space
    ((6, 6, 5), (2, 2, 2)),  # a box floating 5 cells above the floor
]


@pytest.fixture(scope="module")
def sapien():
    return pytest.importorskip("sapien")


def test_supported_plan_stands(sapien):
    r = audit_episode(_plan((10, 10, 10), SUPPORTED), 0)
    assert (r.num_boxes, r.moved, r.tilted, r.failed) == (5, 0, 0, 0)
    assert r.stable and r.first_failure is None and r.failed_after is None
    assert r.max_displacement_m < 1e-3 and r.max_rotation_deg < 1.0  # sim noise is sub-millimetre
    assert len(r.displacement_m) == len(r.rotation_deg) == 5


def test_unsupported_plan_is_flagged(sapien):
    r = audit_episode(_plan((10, 10, 10), UNSUPPORTED), 0, settle_s=0.5)
    assert not r.stable
    d, rot = r.displacement_m, r.rotation_deg
    assert d[1] > 0.01 or rot[1] > 5.0, (d, rot)  # the cantilever tips over
    assert rot[1] > 20.0, rot
    assert 0.045 < d[2] < 0.06 and rot[2] < 1.0, (d, rot)  # the floating box drops ~5 cm, upright
    assert r.first_failure == 1 and r.failed_after == 2  # seen right after the cantilever's spawn
    assert r.failed >= 2 and r.max_displacement_m == max(d)


def test_audit_is_deterministic(sapien):
    plan = _plan((10, 10, 10), UNSUPPORTED)
    a = audit_episode(plan, 0, settle_s=0.3)
    b = audit_episode(plan, 0, settle_s=0.3)
    assert a.physics() == b.physics()


def test_audit_results_selects_episodes_and_handles_empty_ones(sapien):
    plan = _plan((10, 10, 10), SUPPORTED, extra_episodes=([], [((0, 0, 0), (3, 3, 3))]))
    seen = []
    rs = audit_results(plan, settle_s=0.2, spawn_settle_s=0.05, progress=seen.append)
    assert [r.index for r in rs] == [0, 1, 2] and seen == rs
    assert rs[1].num_boxes == 0 and rs[1].stable and rs[1].max_displacement_m == 0.0
    rs = audit_results(plan, episodes=[2, 0], settle_s=0.2, spawn_settle_s=0.05)
    assert [r.index for r in rs] == [2, 0] and all(r.stable for r in rs)


def test_full_support_plans_from_evaluate_stand(sapien):
    """ep-priority plans under the `full` support rule (10^3 bin, PCT-like items) never collapse."""
    from tibin.evaluate import evaluate, results_dict
    from tibin.items import UniformItemGenerator
    from tibin.policies import make_policy
    from tibin.types import ContainerSpec

    spec = ContainerSpec((10, 10, 10), "full", True)
    sides = tuple(range(1, 6))
    source = UniformItemGenerator(sides, sides, sides, seed=3, length=200, spec=spec)
    result = evaluate(spec, source, make_policy("ep-priority"), [0, 1, 2, 3, 4], 5)
    plan = results_dict(spec, "pct-like", result, 3)
    rs = audit_results(plan, settle_s=0.5)
    assert sum(r.num_boxes for r in rs) > 30
    for r in rs:
        assert r.stable, (r.index, r.moved, r.tilted, r.max_displacement_m, r.first_failure)
        assert r.max_displacement_m < 2e-3, r  # a fraction of a millimetre of solver noise


def test_main_audit_table_summary_and_out(sapien, tmp_path, capsys):
    res = tmp_path / "results.json"
    res.write_text(json.dumps(_plan((10, 10, 10), UNSUPPORTED, extra_episodes=(SUPPORTED,))))
    out = tmp_path / "sub" / "audit.json"
    rc = main_audit(
        [str(res), "--episodes", "1", "0", "--settle", "0.3", "--gap", "0.003", "--out", str(out)]
    )
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert cap.err == ""
    assert "episode" in cap.out and "audited 2 episodes" in cap.out
    assert "1/2 episodes with a collapse" in cap.out
    data = json.loads(out.read_text())
    assert [e["index"] for e in data["episodes"]] == [1, 0]
    assert [e["stable"] for e in data["episodes"]] == [True, False]
    assert data["summary"]["collapsed_episodes"] == 1 and data["params"]["settle_s"] == 0.3
    assert data["params"]["gap_m"] == 0.003 and "gap 3 mm" in cap.out
    assert not list(out.parent.glob("*.tmp"))


def _bad(tmp_path):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_plan((10, 10, 10), SUPPORTED)))
    notjson = tmp_path / "notjson.json"
    notjson.write_text("{nope")
    schema = tmp_path / "schema.json"
    schema.write_text(json.dumps({"container": [10, 10], "episodes": []}))
    half = tmp_path / "half.json"
    half.write_text(json.dumps(_plan((10, 10.5, 10), SUPPORTED)))
    overlap = tmp_path / "overlap.json"
    overlap.write_text(json.dumps(_plan((10, 10, 10), [((0, 0, 0), (3, 3, 3)), ((2, 2, 2), (3, 3, 3))])))
    return {
        "missing": [str(tmp_path / "nope.json")],
        "not json": [str(notjson)],
        "schema": [str(schema)],
        "overlap": [str(overlap)],
        "no such episode": [str(good), "--episodes", "0", "7"],
        "bad cell size": [str(good), "--cell-size", "-1"],
        "bad settle": [str(good), "--settle", "nan"],
        "gap of half a cell": [str(good), "--gap", "0.005"],
        "negative gap": [str(good), "--gap", "-0.001"],
        "bad max episodes": [str(good), "--max-episodes", "0"],
        "both selections": [str(good), "--episodes", "0", "--max-episodes", "1"],
        "unknown flag": [str(good), "--frobnicate"],
        "no file": [],
        # --out is checked before the first simulation (it used to fail after all of them)
        "out is a folder": [str(good), "--out", str(tmp_path)],
        "out under a file": [str(good), "--out", str(good / "audit.json")],
        "out empty": [str(good), "--out", ""],
        "container 10.5": [str(half)],
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "not json",
        "schema",
        "overlap",
        "no such episode",
        "bad cell size",
        "bad settle",
        "gap of half a cell",
        "negative gap",
        "bad max episodes",
        "both selections",
        "unknown flag",
        "no file",
        "out is a folder",
        "out under a file",
        "out empty",
        "container 10.5",
    ],
)
def test_main_audit_bad_input_is_one_line_and_status_2(tmp_path, capsys, case):
    rc = main_audit(_bad(tmp_path)[case])
    cap = capsys.readouterr()
    assert rc == 2
    lines = cap.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("tibin audit: error: "), cap.err
    assert cap.out == ""


def test_audit_api_errors():
    plan = _plan((10, 10, 10), SUPPORTED)
    with pytest.raises(ValueError, match="no episode with index 5"):
        audit_episode(plan, 5)
    with pytest.raises(ValueError, match="cell_size_m"):
        audit_episode(plan, 0, cell_size_m=0)
    with pytest.raises(ValueError, match="no episodes"):
        audit_results(plan, episodes=[])
    with pytest.raises(TypeError, match="unknown audit parameter"):
        audit_results(plan, densty=3)
    with pytest.raises(ValueError, match="container"):
        audit_results({"container": [1, 2], "episodes": []})


def test_import_does_not_load_sapien():
    code = (
        "import sys, tibin.maniskill_task, tibin.audit\n"
        "print(sorted(m for m in ('sapien', 'mani_skill', 'torch', 'taichi') if m in sys.modules))\n"
    )
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"


def test_stability_sweep_benchmark_tiny_run(sapien, tmp_path, monkeypatch, capsys):
    """benchmarks/stability_sweep.py: a plan per rule x policy, built in physics per gap, one
    row each in the JSON and the markdown; a plan the physics sees fall is counted as failed."""
    import importlib.util

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    monkeypatch.syspath_prepend(str(bench))  # it imports _machine from beside itself
    spec = importlib.util.spec_from_file_location("stability_sweep", bench / "stability_sweep.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, md = tmp_path / "sweep.json", tmp_path / "sweep.md"
    argv = ["--settings", "pct", "--rules", "full", "none", "stable", "--stable-margins", "0", "4"]
    argv += ["--policies", "grid-flat", "--episodes", "2"]
    argv += ["--gaps-mm", "1", "--jobs", "1", "--solver-iterations", "20"]
    argv += ["--out", str(out), "--markdown", str(md)]
    assert mod.main(argv) == 0
    data = json.loads(out.read_text())
    assert data["finished"] is True and data["solver_iterations"] == 20
    rows = data["rows"]
    assert [(r["rule"], r["margin_ticks"], r["policy"], r["gap_mm"], r["episodes"]) for r in rows] == [
        ("full", None, "grid-flat", 1.0, 2),
        ("none", None, "grid-flat", 1.0, 2),
        ("stable", 0, "grid-flat", 1.0, 2),
        ("stable", 4, "grid-flat", 1.0, 2),
    ]
    full, none = rows[:2]
    assert full["failed_episodes"] == 0 and full["boxes"] == sum(a["num_boxes"] for a in full["audits"])
    assert 0 < full["utilization"] <= 100
    assert "| pct | `none` |  | `grid-flat` | 1 | 2 |" in md.read_text()
    assert "| pct | `stable` | 4 | `grid-flat` | 1 | 2 |" in md.read_text()
    assert mod.main([*argv[:-2], "--markdown", str(tmp_path)]) == 2  # a folder: refused first
    assert mod.main([*argv, "--solver-iterations", "0"]) == 2
    assert not list(tmp_path.glob("*.tmp"))


def test_tilt_and_yaw_split_a_rotation():
    """The audit's tilt (tipping) and yaw (turn about the vertical) of a pose's quaternion: a
    pure yaw has no tilt, a pure tip no yaw, and a tip after a yaw keeps both."""
    import math

    from tibin.audit import _rotation_deg, _tilt_deg, _yaw_deg

    def about(axis, deg):
        h = math.radians(deg) / 2
        return [math.cos(h), *(math.sin(h) * v for v in axis)]

    def mul(q, r):  # Hamilton product q * r (w, x, y, z)
        w1, x1, y1, z1 = q
        w2, x2, y2, z2 = r
        return [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]

    yaw = about((0, 0, 1), 15.5)
    assert _tilt_deg(yaw) == pytest.approx(0.0, abs=1e-9) and _yaw_deg(yaw) == pytest.approx(15.5)
    assert _rotation_deg(yaw) == pytest.approx(15.5)
    tip = about((1, 0, 0), 30.0)
    assert _tilt_deg(tip) == pytest.approx(30.0) and _yaw_deg(tip) == pytest.approx(0.0, abs=1e-9)
    both = mul(about((0, 1, 0), 20.0), about((0, 0, 1), 40.0))  # yaw 40 deg, then tip 20 deg
    assert _tilt_deg(both) == pytest.approx(20.0) and _yaw_deg(both) == pytest.approx(40.0)
    assert _tilt_deg([-w for w in both]) == pytest.approx(20.0)  # -q is the same rotation
    assert _yaw_deg([-w for w in both]) == pytest.approx(40.0)
    assert _tilt_deg(about((0, 1, 0), 180.0)) == pytest.approx(180.0)  # upside down
