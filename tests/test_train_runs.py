"""``scripts/train_taichi.py``'s run directory and arguments: an old run is never overwritten
unasked, one training at a time per directory, a resumed run logs each update once, stale
temporary files go, and bad arguments or checkpoints are one line (exit 2) before anything is
written."""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import os
import subprocess
import sys
import typing

import pytest
import torch
from _train_script import tiny_args, train_mod

from tibin.engine import TAICHI_ARCHS
from tibin.env import ACTION_MODES, INVALID_ACTION_MODES
from tibin.features import NUM_FEATURES
from tibin.policy.checkpoint import load_checkpoint, save_checkpoint
from tibin.policy.model import AFTER_STATE_BYTES_PER_CELL, ENCODERS, PRIOR_RULES
from tibin.reward import REWARDS
from tibin.types import GRID_SELECTIONS


def cli(out_dir, *extra) -> list[str]:
    """The command line of a tiny run (2 updates of 16 bins x 8 steps) into ``out_dir``."""
    return [
        *("--preset", "pct", "--num-bins", "16", "--num-steps", "8", "--total-timesteps", "256"),
        *("--eval-interval", "0", "--final-eval-episodes", "0", "--save-interval", "2"),
        *("--hidden", "32", "--channels", "4", "--out-dir", str(out_dir), "--quiet"),
        *extra,
    ]


def one_line_error(capsys) -> str:
    """The run's stderr, which must be a single ``train_taichi: error:`` line."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train_taichi: error: "), err
    assert "Traceback" not in err
    return lines[0]


def snapshot(folder) -> dict:
    """Every file under ``folder`` but the lock: its bytes and modification time."""
    return {
        str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def tfevents(run_dir) -> set[str]:
    return {p.name for p in run_dir.glob("events.out.tfevents.*")}


# 1. an old run is refused, or cleared with --overwrite


def test_a_fresh_run_over_an_old_one_is_refused_and_touches_nothing(tmp_path, capsys):
    assert train_mod.main(cli(tmp_path)) == 0
    run_dir = tmp_path / "ppo-1"
    assert {"progress.csv", "latest.pt", "final.pt"} <= {p.name for p in run_dir.iterdir()}
    assert tfevents(run_dir)
    capsys.readouterr()
    before = snapshot(tmp_path)
    assert train_mod.main(cli(tmp_path)) == 2
    err = one_line_error(capsys)
    assert str(run_dir) in err and f"--resume {run_dir}/latest.pt" in err and "--overwrite" in err
    assert snapshot(tmp_path) == before  # nothing written
    with pytest.raises(ValueError, match="--overwrite"):  # train() itself refuses too
        train_mod.train(tiny_args(tmp_path, total_timesteps=256))
    assert snapshot(tmp_path) == before


def test_overwrite_clears_only_the_old_runs_own_files(tmp_path):
    assert train_mod.main(cli(tmp_path, "--total-timesteps", "768")) == 0  # 6 updates
    run_dir = tmp_path / "ppo-1"
    old_events = tfevents(run_dir)
    train_mod.save_checkpoint(run_dir / "best.pt", {"args": {}, "setting": {}, "model": {}})
    (run_dir / "notes.txt").write_text("mine")
    (run_dir / "sub").mkdir()
    (run_dir / "sub" / "progress.csv").write_text("not the run's")
    assert len(rows(run_dir / "progress.csv")) == 6
    assert train_mod.main(cli(tmp_path, "--overwrite")) == 0  # 2 updates
    assert [r["update"] for r in rows(run_dir / "progress.csv")] == ["1", "2"]
    assert load_checkpoint(run_dir / "final.pt")["update"] == 2
    assert not (run_dir / "best.pt").exists()  # the old run's best agent went with it
    assert tfevents(run_dir) and not tfevents(run_dir) & old_events
    assert (run_dir / "notes.txt").read_text() == "mine"
    assert (run_dir / "sub" / "progress.csv").read_text() == "not the run's"


# 2. one training at a time in a run directory


LOCK_HOLDER = """
import fcntl, os, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o666)
fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
os.ftruncate(fd, 0)
os.write(fd, f"{os.getpid()}\\n".encode())
print("locked", flush=True)
sys.stdin.read()
"""


def test_a_second_training_in_a_locked_run_directory_fails_at_once(tmp_path, capsys):
    run_dir = tmp_path / "ppo-1"
    run_dir.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", LOCK_HOLDER, str(run_dir / ".lock")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert train_mod.main(cli(tmp_path)) == 2
        err = one_line_error(capsys)
        assert str(run_dir) in err and f"pid {holder.pid}" in err
        assert sorted(p.name for p in run_dir.iterdir()) == [".lock"]  # nothing written
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    assert train_mod.main(cli(tmp_path)) == 0  # the lock went with its process


def _locked(run_dir) -> bool:
    """Whether another open file description holds the flock of ``run_dir/.lock``."""
    fd = os.open(run_dir / ".lock", os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def test_the_lock_is_held_for_the_whole_run_and_released_on_errors(tmp_path, monkeypatch):
    run_dir = tmp_path / "ppo-1"
    seen = []
    save = train_mod.save_checkpoint

    def checking_save(path, payload):
        seen.append(_locked(run_dir))
        return save(path, payload)

    monkeypatch.setattr(train_mod, "save_checkpoint", checking_save)
    train_mod.train(tiny_args(tmp_path))
    assert seen == [True] * 4  # latest.pt at updates 2, 4, 6 and final.pt
    assert not _locked(run_dir)

    def failing_save(path, payload):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(train_mod, "save_checkpoint", failing_save)
    with pytest.raises(RuntimeError, match="disk on fire"):
        train_mod.train(tiny_args(tmp_path, overwrite=True))
    assert not _locked(run_dir)
    stopped = train_mod.train(tiny_args(tmp_path, overwrite=True, stop_after_updates=1))
    assert stopped["stopped"] and not _locked(run_dir)


# 3. a resumed run logs each update once


def test_a_resumed_run_logs_each_update_once_in_order(tmp_path):
    stopped = train_mod.train(tiny_args(tmp_path, stop_after_updates=3))  # killed after 3, saved at 2
    run_dir = tmp_path / "ppo-1"
    assert stopped["stopped"] and load_checkpoint(run_dir / "latest.pt")["update"] == 2
    before = rows(run_dir / "progress.csv")
    assert [r["update"] for r in before] == ["1", "2", "3"]
    with open(run_dir / "progress.csv", "a") as f:
        f.write("4,512,99")  # a row torn by the kill
    resumed = train_mod.train(tiny_args(tmp_path, resume=str(run_dir / "latest.pt")))
    after = rows(run_dir / "progress.csv")
    assert [r["update"] for r in after] == ["1", "2", "3", "4", "5", "6"]
    assert after[:2] == before[:2]  # the rows up to the checkpoint are kept as they were
    assert [h["update"] for h in resumed["history"]] == [3, 4, 5, 6]
    assert not list(run_dir.glob("*.tmp"))
    # TensorBoard too: the resumed run purges the stopped one's events after the checkpoint
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir))
    events.Reload()
    assert [e.step for e in events.Scalars("train/policy_loss")] == [128 * u for u in range(1, 7)]


# 4. stale temporary files of killed writes


def test_stale_temporary_files_of_the_run_are_removed_at_start(tmp_path):
    train_mod.train(tiny_args(tmp_path, stop_after_updates=3))
    run_dir = tmp_path / "ppo-1"
    stale = ["latest.pt.k1x9_a.tmp", "best.pt.zz.tmp", "final.pt.q.tmp", "summary.json.a.tmp"]
    stale += ["progress.csv.b.tmp"]
    other = ["notes.tmp", "other.pt.k.tmp", "latest.pt.bak", "latest.pt"]
    for name in stale + other[:-1]:
        (run_dir / name).write_bytes(b"partial")
    train_mod.train(tiny_args(tmp_path, resume=str(run_dir / "latest.pt"), stop_after_updates=0))
    names = {p.name for p in run_dir.iterdir()}
    assert not names & set(stale) and set(other) <= names
    # a fresh run's directory may hold nothing but such leftovers: it starts, and they go
    fresh = tmp_path / "fresh"
    (fresh / "ppo-1").mkdir(parents=True)
    (fresh / "ppo-1" / "latest.pt.x.tmp").write_bytes(b"partial")
    train_mod.train(tiny_args(fresh, stop_after_updates=0))
    assert not list((fresh / "ppo-1").glob("*.tmp"))


# 5. --resume of what is not a latest.pt


def test_resume_of_a_checkpoint_without_training_state_is_one_line(tmp_path, capsys):
    train_mod.train(tiny_args(tmp_path, total_timesteps=256))
    run_dir = tmp_path / "ppo-1"
    capsys.readouterr()
    assert train_mod.main(["--resume", str(run_dir / "final.pt")]) == 2
    err = one_line_error(capsys)
    assert f"{run_dir / 'final.pt'} is not a resumable checkpoint (it has no optimizer/env state)" in err
    assert "resume from latest.pt, or fine-tune with --init-from" in err
    latest = load_checkpoint(run_dir / "latest.pt")
    broken = {}
    for key in ("optimizer", "normalizer", "env", "next_done", "update", "global_step", "torch_rng"):
        broken[key] = {k: v for k, v in latest.items() if k != key}
    broken["env.history"] = {**latest, "env": {k: v for k, v in latest["env"].items() if k != "history"}}
    broken["normalizer.var"] = {
        **latest,
        "normalizer": {k: v for k, v in latest["normalizer"].items() if k != "var"},
    }
    broken["optimizer.state"] = {**latest, "optimizer": {"param_groups": []}}
    broken["args.bogus"] = {**latest, "args": {**latest["args"], "bogus": 1}}
    broken["args.gamma"] = {**latest, "args": {**latest["args"], "gamma": 2.0}}
    broken["update.str"] = {**latest, "update": "2"}
    for name, data in broken.items():
        path = tmp_path / f"{name}.pt"
        save_checkpoint(path, data)
        before = snapshot(run_dir)
        assert train_mod.main(["--resume", str(path)]) == 2, name
        err = one_line_error(capsys)
        assert str(path) in err, (name, err)
        assert snapshot(run_dir) == before, name
    # the resumed run's own arguments are checked like a fresh run's
    assert "--gamma" in _err_of(train_mod, ["--resume", str(tmp_path / "args.gamma.pt")], capsys)


def _err_of(mod, argv, capsys) -> str:
    assert mod.main(argv) == 2
    return one_line_error(capsys)


def test_resume_and_overwrite_exclude_each_other(tmp_path, capsys):
    train_mod.train(tiny_args(tmp_path, stop_after_updates=3))
    run_dir = tmp_path / "ppo-1"
    before = snapshot(run_dir)
    err = _err_of(train_mod, ["--resume", str(run_dir / "latest.pt"), "--overwrite"], capsys)
    assert "--overwrite" in err and "--resume" in err
    assert snapshot(run_dir) == before


# 6. bad values: one line, nothing written


BAD = [
    ("--gamma", "1.5"),
    ("--gamma", "-0.1"),
    ("--gamma", "nan"),
    ("--gae-lambda", "1.01"),
    ("--num-minibatches", "129"),  # the batch is 16 x 8 = 128
    ("--num-minibatches", "0"),
    ("--num-bins", "0"),
    ("--num-steps", "0"),
    ("--learning-rate", "-0.001"),
    ("--learning-rate", "nan"),
    ("--learning-rate", "inf"),
    ("--clip-coef", "0"),
    ("--update-epochs", "0"),
    ("--total-timesteps", "0"),
    ("--ent-coef", "-0.01"),
    ("--vf-coef", "nan"),
    ("--max-grad-norm", "-1"),
    ("--max-grad-norm", "inf"),
    ("--eval-episodes", "-1"),
    ("--final-eval-episodes", "-1"),
    ("--save-interval", "0"),
    ("--eval-interval", "-1"),
    ("--target-kl", "0"),
    ("--target-kl", "nan"),
    ("--bc-coef", "-1"),
    ("--bc-fraction", "0"),
    ("--bc-fraction", "1.5"),
    ("--hidden", "0"),
    ("--channels", "0"),
    ("--patch", "-1"),
    ("--torch-threads", "-1"),
    ("--grid-actions", "0"),
    ("--prior", "nan"),
    ("--compare", "nobody"),
    ("--device", "gpu"),
    ("--device", "meta"),
]


@pytest.mark.parametrize("flag,value", BAD, ids=[f"{f}={v}" for f, v in BAD])
def test_bad_values_are_one_line_before_anything_is_written(tmp_path, capsys, flag, value):
    # stop_after_updates=0: without the check the run would only build its env and buffers
    argv = [*cli(tmp_path / "out"), "--stop-after-updates", "0", flag, value]
    err = _err_of(train_mod, argv, capsys)
    assert flag in err, err
    assert not (tmp_path / "out").exists()


def test_train_checks_its_args_too(tmp_path):
    with pytest.raises(ValueError, match="--gamma"):
        train_mod.train(tiny_args(tmp_path, gamma=1.5))
    with pytest.raises(ValueError, match="--reward"):
        train_mod.train(tiny_args(tmp_path, reward="glory"))
    with pytest.raises(ValueError, match="--encoder"):
        train_mod.train(tiny_args(tmp_path, encoder="rnn"))
    assert not list(tmp_path.iterdir())


def test_eval_episodes_zero_needs_the_periodic_evaluation_off(tmp_path, capsys):
    err = _err_of(train_mod, [*cli(tmp_path), "--eval-interval", "1", "--eval-episodes", "0"], capsys)
    assert "--eval-episodes" in err
    # no periodic evaluation: 0 episodes are fine
    argv = [*cli(tmp_path), "--eval-episodes", "0", "--stop-after-updates", "0"]
    assert train_mod.main(argv) == 0


@pytest.mark.parametrize("flag", ["--device", "--taichi-arch"])
def test_cuda_without_a_gpu_is_one_line(tmp_path, capsys, monkeypatch, flag):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    err = _err_of(train_mod, [*cli(tmp_path), flag, "cuda"], capsys)
    assert f"{flag} cuda: no CUDA device is available (torch.cuda.is_available() is False)" in err
    assert not list(tmp_path.iterdir())


def test_a_cuda_index_past_the_gpus_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    err = _err_of(train_mod, [*cli(tmp_path), "--device", "cuda:1"], capsys)
    assert "--device cuda:1" in err and "1 CUDA device" in err
    assert not list(tmp_path.iterdir())


def test_choice_options_are_literals_of_the_librarys_choices(tmp_path, capsys):
    hints = typing.get_type_hints(train_mod.Args)
    expected = {
        "reward": tuple(REWARDS),
        "invalid_action": INVALID_ACTION_MODES,
        "action_mode": ACTION_MODES,
        "grid_selection": GRID_SELECTIONS,
        "encoder": ENCODERS,
        "prior_rule": PRIOR_RULES,
        "taichi_arch": TAICHI_ARCHS,
    }
    for name, choices in expected.items():
        assert typing.get_origin(hints[name]) is typing.Literal, name
        assert typing.get_args(hints[name]) == tuple(choices), name
    # tyro refuses another value (its own message), exit 2, nothing written
    for flag in ("--encoder", "--reward", "--grid-selection", "--taichi-arch"):
        assert train_mod.main([*cli(tmp_path), flag, "nope"]) == 2
        assert "nope" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


# 7. the rollout buffers' memory


def test_rollout_buffers_that_do_not_fit_are_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(50 * 2**20))
    argv = [*cli(tmp_path), "--num-bins", "4096", "--num-steps", "64", "--stop-after-updates", "0"]
    err = _err_of(train_mod, argv, capsys)
    assert "rollout buffers" in err and "--num-bins 4096" in err and "--num-steps 64" in err
    assert not list(tmp_path.iterdir())
    # the estimate: the buffers of the loop (4096 x 64 steps of pct's 10 x 10 heights, 6 actions)
    args = tiny_args(tmp_path, num_bins=4096, num_steps=64)
    per_step = 100 + 3 * 4 + 6 * NUM_FEATURES * 4 + 6 + 8 + 4 * 4 + 2 * 4
    assert train_mod.rollout_bytes(args, (10, 10, 10)) == 4096 * 64 * per_step
    # --afterstate adds a minibatch's after-state maps (4 minibatches: 65,536 steps x 6 x 100 cells)
    after = dataclasses.replace(args, afterstate=8)
    extra = train_mod.rollout_bytes(after, (10, 10, 10)) - 4096 * 64 * per_step
    assert extra == 4096 * 64 // 4 * 6 * 100 * AFTER_STATE_BYTES_PER_CELL
    # 1,024 x 64 steps fit in the 50 MiB (33 MB of buffers), not with a minibatch's 118 MB of maps
    assert train_mod.rollout_bytes(dataclasses.replace(args, num_bins=1024), (10, 10, 10)) < 50 * 2**20
    argv = [*cli(tmp_path), "--num-bins", "1024", "--num-steps", "64", "--stop-after-updates", "0"]
    err = _err_of(train_mod, [*argv, "--afterstate", "8"], capsys)
    assert "after-state maps, --afterstate 8" in err
    assert not list(tmp_path.iterdir())


def test_an_out_dir_that_is_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "runs").write_text("a file")
    err = _err_of(train_mod, cli(tmp_path / "runs"), capsys)
    assert str(tmp_path / "runs" / "ppo-1") in err
    assert (tmp_path / "runs").read_text() == "a file"
