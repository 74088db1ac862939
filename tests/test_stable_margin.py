"""The ``stable`` rule's margin as an option: ``tibin eval --stable-margin``, the results file,
checkpoints (trained for one margin, refused for another), the training script and the robot
task's constructor; bad margins are one line."""

import json

import pytest
from _train_script import tiny_args, train_mod

from tibin.cli import main
from tibin.policy.checkpoint import CheckpointError, check_setting, load_checkpoint, setting_of
from tibin.results import validate_results
from tibin.setting import resolve_spec
from tibin.types import MAX_STABLE_MARGIN_TICKS, STABLE_MARGIN_TICKS


def _eval(tmp_path, *extra):
    out = tmp_path / "r.json"
    argv = ["eval", "--preset", "pct", "--support", "stable", "--episodes", "3", "--bins", "3", "--quiet"]
    return main([*argv, "--out", str(out), *extra]), out


def test_eval_takes_the_margin_and_records_it(tmp_path, capsys):
    code, out = _eval(tmp_path, "--stable-margin", "7")
    assert code == 0
    assert "support stable (margin 7 ticks)" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["support_rule"] == "stable" and data["stable_margin_ticks"] == 7
    validate_results(data)
    code, out = _eval(tmp_path)  # the default margin
    assert code == 0 and json.loads(out.read_text())["stable_margin_ticks"] == STABLE_MARGIN_TICKS


def test_a_wider_margin_refuses_more(tmp_path):
    """The option reaches the engine: on the same streams the widest margin packs less than none."""
    utils = {}
    for m in (0, MAX_STABLE_MARGIN_TICKS):
        code, out = _eval(tmp_path, "--stable-margin", str(m), "--policy", "grid-flat")
        assert code == 0
        utils[m] = sum(e["utilization"] for e in json.loads(out.read_text())["episodes"])
    assert utils[MAX_STABLE_MARGIN_TICKS] < utils[0]


@pytest.mark.parametrize("bad", ["11", "-1", "2.5", "x"])
def test_a_bad_margin_is_one_line(tmp_path, capsys, bad):
    code, out = _eval(tmp_path, "--stable-margin", bad)
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tibin: error:") and "margin" in err[0]


@pytest.mark.parametrize("bad", [11, -1, 2.5, True, "2"])
def test_results_files_refuse_a_bad_margin(bad):
    data = {
        "container": [10, 10, 10],
        "stable_margin_ticks": bad,
        "episodes": [
            {
                "index": 0,
                "utilization": 0.008,
                "num_items": 1,
                "unplaced_item": None,
                "placements": [
                    {"item": [2, 2, 2], "orientation": 0, "position": [0, 0, 0], "size": [2, 2, 2]}
                ],
            }
        ],
    }
    with pytest.raises(ValueError, match="stable_margin_ticks"):
        validate_results(data, "r.json")
    data["stable_margin_ticks"] = 3
    validate_results(data, "r.json")


def test_a_checkpoint_is_for_its_margin_under_stable():
    spec4, _ = resolve_spec("pct", support_rule="stable", stable_margin_ticks=4)
    spec2, _ = resolve_spec("pct", support_rule="stable", stable_margin_ticks=2)
    data = {"setting": setting_of(spec4, "pct")}
    assert data["setting"]["stable_margin_ticks"] == 4
    check_setting(data, spec4, "a.pt")
    with pytest.raises(CheckpointError, match="margin 4 ticks, not 2"):
        check_setting(data, spec2, "a.pt")
    # written before the margin existed (no key): such checkpoints were never under stable
    partial, _ = resolve_spec("pct", support_rule="partial", stable_margin_ticks=9)
    old = {"setting": {k: v for k, v in setting_of(partial, "pct").items() if k != "stable_margin_ticks"}}
    check_setting(old, partial, "old.pt")  # the margin does not matter to another rule


def test_training_under_stable_records_the_margin(tmp_path):
    train_mod.train(tiny_args(tmp_path, support="stable", stable_margin=5, total_timesteps=16 * 8))
    data = load_checkpoint(tmp_path / "ppo-1" / "final.pt")
    assert data["setting"]["support_rule"] == "stable" and data["setting"]["stable_margin_ticks"] == 5
    spec5, _ = resolve_spec("pct", support_rule="stable", stable_margin_ticks=5)
    check_setting(data, spec5, "final.pt")
    with pytest.raises(CheckpointError, match="margin 5 ticks"):
        check_setting(data, resolve_spec("pct", support_rule="stable")[0], "final.pt")


def test_the_robot_task_plans_with_the_margin_it_is_given():
    pytest.importorskip("mani_skill")
    from tibin.maniskill_task.bin_pack_suction import _parse_items

    spec, _, _ = _parse_items("paper-m1", None, "stable", None, 6)
    assert spec.support_rule == "stable" and spec.stable_margin_ticks == 6
    spec, _, _ = _parse_items([[2, 2, 2]], (10, 10, 10), "stable", None, 1)
    assert spec.stable_margin_ticks == 1
