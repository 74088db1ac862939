"""BinPackSuction-v1's realism switches (tibin.maniskill_task.realism) and named failures.

Switch parsing and validation without the simulator; with it: the box properties are the
box's own (the same in every env of a sequence) and within their ranges, noisy or
depth-segmented perception still measures the right cells, an overloaded cup drops the box
(failure ``dropped``), pose noise moves the placements by about its size, each failure reason
is named, and the runner reports them. CPU simulation. The simulator tests are skipped without
SAPIEN / ManiSkill.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _runner_script import load_runner

from tibin.maniskill_task.realism import FAILURES, SWITCHES, Realism, parse_realism

ROOT = Path(__file__).resolve().parents[1]


def test_switches_parse_and_combine():
    assert parse_realism(None) == Realism() and not Realism().any
    assert parse_realism("mass") == SWITCHES["mass"] and parse_realism("mass").any
    both = parse_realism("depth-noise+pose-noise")
    assert both.depth_noise_m == SWITCHES["depth-noise"].depth_noise_m
    assert both.place_noise_m == SWITCHES["pose-noise"].place_noise_m and not both.segmentation_from_depth
    every = parse_realism("all")
    for name, sw in SWITCHES.items():
        for field, value in sw.__dict__.items():
            if value != getattr(Realism(), field):
                assert getattr(every, field) == value, (name, field)
    with pytest.raises(ValueError, match="unknown realism switch 'lidar': choose from depth-noise"):
        parse_realism("lidar")
    with pytest.raises(ValueError, match="realism must be"):
        parse_realism(3)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(depth_noise_m=-1.0), "depth_noise_m must be a number >= 0"),
        (dict(depth_dropout=1.0), r"depth_dropout must be in \[0, 1\)"),
        (dict(mass_scale=(2.0, 1.0)), "mass_scale must be"),
        (dict(friction=(-0.1, 0.5)), "friction must be"),
        (dict(suction_max_n=0.0), "suction_max_n must be a force > 0"),
        (dict(pick_noise_deg=math.nan), "pick_noise_deg must be a number"),
        (dict(com_offset=2.0), r"com_offset must be in \[0, 1\]"),
    ],
)
def test_bad_switch_values_are_one_line(kw, match):
    with pytest.raises(ValueError, match=match) as err:
        Realism(**kw)
    assert "\n" not in str(err.value)


pytest.importorskip("sapien")
pytest.importorskip("mani_skill")

import gymnasium as gym  # noqa: E402

import tibin.maniskill_task  # noqa: E402,F401
from tibin.policies import make_policy  # noqa: E402

ITEMS = [[4, 3, 3], [3, 2, 2], [2, 2, 4], [5, 4, 2], [3, 3, 2], [4, 4, 4]]
KW = dict(sim_backend="cpu", render_backend="cpu", obs_mode="state_dict")


def _make(num_boxes=3, **kw):
    return gym.make("BinPackSuction-v1", items=ITEMS, num_boxes=num_boxes, **{**KW, **kw})


def _run(env, seed=0):
    u = env.unwrapped
    env.reset(seed=seed)
    policy = make_policy("grid-flat")
    info = None
    while not u._done:
        _, _, term, _, info = env.step(u.policy_action(policy))
        if bool(term[0]):
            break
    return info


def test_box_properties_are_each_boxs_own_and_in_range():
    import sapien

    kw = dict(perception="ground_truth", realism="off-grid+mass")
    a, b, ideal = _make(**kw), _make(**kw), _make(perception="ground_truth")
    try:
        ua, ub, ui = a.unwrapped, b.unwrapped, ideal.unwrapped
        assert np.array_equal(ua._pool_size_m, ub._pool_size_m)  # the same boxes in every env
        short = ui._pool_size_m - ua._pool_size_m
        assert (short >= 0).all() and (short <= 0.002 + 1e-12).all() and short.max() > 0.001
        for k, actor in enumerate(ua._pool):
            body = actor._bodies[0]
            half = ua._pool_size_m[k] / 2
            density = body.mass / np.prod(2 * half)
            assert 0.5 * 200 * 0.999 <= density <= 2.0 * 200 * 1.001
            com = np.asarray(body.cmass_local_pose.p)
            assert (np.abs(com) <= 0.3 * half + 1e-9).all() and np.abs(com).max() > 0
            (shape,) = body.collision_shapes
            assert 0.4 <= shape.physical_material.static_friction <= 0.8
        assert isinstance(ui._pool[0]._bodies[0].cmass_local_pose, sapien.Pose)
        assert np.allclose(ui._pool[0]._bodies[0].cmass_local_pose.p, 0)
        # off the grid, the camera's rounding still gives the cells that contain the box
        info = _run(_make(realism="off-grid"))
        assert bool(info["success"][0])
    finally:
        for e in (a, b, ideal):
            e.close()


@pytest.mark.parametrize("switch", ["depth-noise", "seg-from-depth"])
def test_noisy_or_depth_segmented_perception_measures_the_right_cells(switch, monkeypatch):
    e = _make(num_boxes=4, realism=switch)
    ideal = _make(num_boxes=4)
    try:
        u = e.unwrapped
        if switch == "seg-from-depth":  # the simulator's actor ids are not used: blank them
            real = u._realistic_picture
            monkeypatch.setattr(
                u, "_realistic_picture", lambda pos, seg, *a: real(pos, np.zeros_like(seg), *a)
            )
        info = _run(e, seed=1)
        _run(ideal, seed=1)
        if switch == "depth-noise":  # 2 % holes: fewer top-face points than the ideal camera sees
            noisy = [m["num_points"] for m in u._measured]
            clean = [m["num_points"] for m in ideal.unwrapped._measured]
            assert all(n < c for n, c in zip(noisy, clean)), (noisy, clean)
        assert all(
            r["measured_cells"] in (r["true_cells"], [*r["true_cells"][1::-1], r["true_cells"][2]])
            for r in u.records
        )
        assert bool(info["success"][0]) and int(info["failure_code"][0]) == 0
        sizes = [
            np.abs(np.subtract(sorted(r["measured_size_m"][:2]), sorted(r["true_size_m"][:2]))).max()
            for r in u.records
        ]
        assert max(sizes) < 0.003
    finally:
        e.close()
        ideal.close()


def test_an_overloaded_cup_drops_the_box_and_says_so():
    e = _make(perception="ground_truth", realism=Realism(suction_max_n=1e-3))
    try:
        info = _run(e)
        u = e.unwrapped
        rec = u.records[0]
        assert rec["picked"] and rec["failure"] == "dropped" and not rec["as_planned"]
        assert bool(info["fail"][0]) and int(info["failure_code"][0]) == 1 + FAILURES.index("dropped")
        assert "0 (dropped)" in u.end_reason and u.failure_of(rec) == "dropped"
        state = u.get_state_dict()
        u.set_state_dict(state)
        assert u.records[0]["failure"] == "dropped" and 0 in u._dropped
    finally:
        e.close()


def test_pose_noise_moves_placements_by_about_its_size():
    errs = {}
    for name, r in (("none", None), ("noisy", Realism(place_noise_m=0.002))):
        e = _make(num_boxes=3, perception="ground_truth", realism=r)
        try:
            _run(e, seed=2)
            errs[name] = [rec["error_xy_m"] for rec in e.unwrapped.records]
        finally:
            e.close()
    assert max(errs["none"]) < 3e-4
    assert 5e-4 < float(np.mean(errs["noisy"])) < 6e-3


def test_every_failure_reason_is_named():
    e = _make(num_boxes=2, perception="ground_truth")
    try:
        _run(e)
        u = e.unwrapped
        rec = dict(u.records[0])
        assert u.failure_of(rec) is None
        err = dict(u._box_error(rec))
        bad = {**err, "ok": False}
        assert u.failure_of({**rec, "measured_cells": [9, 9, 9]}, bad) == "mis-measured"
        assert u.failure_of(rec, {**bad, "tilt_deg": 30.0}) == "toppled"
        assert u.failure_of({**rec, "ok": True}, bad) == "moved after release"
        assert u.failure_of({**rec, "ok": False}, bad) == "misplaced"
        assert u.failure_of({**rec, "picked": False}) == "not picked"
        assert u.failure_of({**rec, "failure": "dropped"}) == "dropped"
        assert set(FAILURES) >= {"mis-measured", "dropped", "unreachable", "moved after release", "toppled"}
    finally:
        e.close()


_runner = load_runner


def test_the_runner_takes_switches_and_counts_failures(tmp_path, capsys):
    run = _runner()
    assert run.main(["--realism", "lidar", "--boxes", "1", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "unknown realism switch 'lidar'" in err and len(err.strip().splitlines()) == 1
    code = run.main(
        [
            "--realism",
            "pose-noise",
            "--boxes",
            "2",
            "--no-video",
            "--no-storyboard",
            "--quiet",
            "--out",
            str(tmp_path / "b"),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0 and "boxes out of tolerance, why" in out
    import json

    s = json.loads((tmp_path / "b" / "results.json").read_text())["summary"]
    assert s["realism"] == "pose-noise" and s["failures"] == {} and s["success"]


def test_the_realism_benchmark_runs_and_tables(tmp_path, monkeypatch, capsys):
    """benchmarks/robot_realism.py: one episode per switch x rule x seed in its own runner
    process, every summary in the JSON, the table's counts from them; bad switches exit 2."""
    import importlib.util
    import json

    bench = ROOT / "benchmarks"
    monkeypatch.syspath_prepend(str(bench))  # it imports _machine from beside itself
    spec = importlib.util.spec_from_file_location("robot_realism", bench / "robot_realism.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, md = tmp_path / "r.json", tmp_path / "r.md"
    assert mod.main(["--switches", "lidar", "--out", str(out), "--markdown", str(md)]) == 2
    assert "unknown realism switch 'lidar'" in capsys.readouterr().err
    argv = ["--switches", "none", "suction-limit+mass", "--rules", "stable", "--seeds", "0", "--boxes", "2"]
    assert mod.main([*argv, "--out", str(out), "--markdown", str(md)]) == 0
    data = json.loads(out.read_text())
    assert data["finished"] and [(r["switch"], r["rule"], r["seed"]) for r in data["rows"]] == [
        ("none", "stable", 0),
        ("suction-limit+mass", "stable", 0),
    ]
    assert all(r["boxes"] >= 1 and "executed_utilization" in r for r in data["rows"])
    table = md.read_text()
    assert "| `none` | 1 / 1," in table and "| `suction-limit+mass` |" in table
    rows = [
        {"switch": "x", "rule": "full", "boxes": 3, "success": False, "executed_utilization": 0.1,
         "planned_utilization": 0.2, "failures": {"dropped": 2}},
        {"switch": "x", "rule": "full", "boxes": 3, "success": True, "executed_utilization": 0.3,
         "planned_utilization": 0.2, "failures": {}},
    ]  # fmt: skip
    assert "| `x` | 1 / 2, 20.0 / 20.0 %, dropped 2 |" in mod._table(rows, ["x"], ["full"], [0, 1])
