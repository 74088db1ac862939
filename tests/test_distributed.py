"""Data-parallel training (``torchrun``, ``tibin/distributed.py``): real 2-process runs on gloo.

One torchrun launch of ``tests/_dist_worker.py`` (2 processes, toy setting: ``pct``, 8 bins x
8 steps per process, hidden 16) runs every scenario in turn; the tests read what it left:

* the ranks' weights are identical after every update (each rank's SHA-256 per update);
* the first update is one Adam step on the mean of the two ranks' gradients, which is the
  gradient a single process computes on the 16 bins of both ranks (per-rank advantage
  normalisation), recomputed here from the ranks' rollouts;
* a killed (``--stop-after-updates``) and resumed 2-process run ends with the same weights as an
  uninterrupted one, every rank continuing its own bins and random stream;
* a rank that refuses its arguments, a resume with another number of processes, and processes
  started with different arguments each end every rank with exit status 2 and one line on rank
  0; rank 1 never creates the run directory nor reads ``--resume``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _train_script import ROOT, train_mod

from tibin.policy.checkpoint import build_model, load_checkpoint
from tibin.policy.ppo import ppo_loss

UPDATES = 6  # of the full run (tests/_dist_worker.py)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env(**extra) -> dict:
    e = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "TIBIN_DIST_TIMEOUT": "60", **extra}
    e.pop("TIBIN_DIST_TRACE", None)
    return e


@pytest.fixture(scope="module")
def dist_runs(tmp_path_factory) -> Path:
    """The worker's base folder, after one 2-process torchrun launch of every scenario."""
    base = tmp_path_factory.mktemp("dist")
    cmd = [
        *(sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"),
        *("--master_addr", "127.0.0.1", "--master_port", str(free_port())),
        str(ROOT / "tests" / "_dist_worker.py"),
        str(base),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env(), capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return base


def outcome(base: Path, rank: int, scenario: str) -> dict:
    return json.loads((base / f"rank{rank}.json").read_text())[scenario]


def hashes(base: Path, run: str, rank: int) -> dict[int, str]:
    lines = (base / "trace" / run / f"rank{rank}.jsonl").read_text().splitlines()
    return {(d := json.loads(line))["update"]: d["params_sha256"] for line in lines}


def test_ranks_hold_identical_weights_after_every_update(dist_runs):
    for run in ("full", "stop", "resume", "first"):
        for rank in (0, 1):
            assert outcome(dist_runs, rank, run) == {"rc": 0, "stderr": ""}, (run, rank)
        h0, h1 = hashes(dist_runs, run, 0), hashes(dist_runs, run, 1)
        assert h0 == h1, run
    full = hashes(dist_runs, "full", 0)
    assert sorted(full) == list(range(1, UPDATES + 1))
    assert len(set(full.values())) == UPDATES  # every update changed the weights


def flat_grad(model) -> torch.Tensor:
    return torch.cat([p.grad.reshape(-1) for p in model.parameters() if p.grad is not None])


def batch_loss(model, b: dict, args, adv: torch.Tensor, norm_adv: bool):
    """The training loop's minibatch loss (tibin's ppo_loss) on batch ``b`` with advantages ``adv``."""
    logits, value = model(b["heights"], b["item"], b["feat"], b["mask"], args.invalid_action == "mask")
    dist = torch.distributions.Categorical(logits=logits)
    loss, _ = ppo_loss(
        dist.log_prob(b["action"]), b["logprob"], adv, value, b["val"], b["ret"], dist.entropy(),
        args.clip_coef, args.clip_vloss, args.ent_coef, args.vf_coef, norm_adv,
    )  # fmt: skip
    return loss


def test_first_update_equals_one_process_on_both_ranks_bins(dist_runs):
    """Why not a 1-process run on 16 bins itself: its actions would be drawn from one generator
    instead of the ranks' two, and its reward normaliser would see all 16 bins, so its
    episodes and rewards differ. What holds, from the ranks' own rollouts (one minibatch of one
    epoch): each rank's gradient is the plain loss's on its 8 bins; the all-reduced gradient is
    their exact mean, the same on both ranks; it equals the gradient of one process's loss on
    all 16 bins with the advantages normalised per rank (not with global normalisation); and
    one clipped Adam step on it gives both ranks' weights after the update."""
    first = [torch.load(dist_runs / "trace" / "first" / f"rank{r}-first.pt") for r in (0, 1)]
    ckpt = load_checkpoint(dist_runs / "runs" / "first" / "ppo-1" / "final.pt")
    args = train_mod.Args(**ckpt["args"])
    assert args.num_minibatches == 1 and args.update_epochs == 1 and args.norm_adv
    for k, v in first[0]["weights_before"].items():
        assert torch.equal(v, first[1]["weights_before"][k]), k  # rank 0's, broadcast
    for k, v in first[0]["weights_after"].items():
        assert torch.equal(v, first[1]["weights_after"][k]), k
        assert torch.equal(v, ckpt["model"][k]), k
    g0, g1 = first[0]["grad_local"], first[1]["grad_local"]
    assert torch.equal(first[0]["grad_mean"], first[1]["grad_mean"])
    assert torch.equal(first[0]["grad_mean"], (g0 + g1) / 2)
    assert not torch.allclose(g0, g1, atol=1e-4)  # the ranks saw different bins
    batches = [f["batch"] for f in first]
    assert not torch.equal(batches[0]["item"], batches[1]["item"])  # item seeds seed, seed + 1

    model = build_model(ckpt["args"], ckpt["setting"]["container_dims"])
    model.load_state_dict(first[0]["weights_before"])

    def grad_of(loss) -> torch.Tensor:
        model.zero_grad()
        loss.backward()
        return flat_grad(model)

    for b, local in zip(batches, (g0, g1), strict=True):  # each rank: the plain run's loss
        assert torch.allclose(grad_of(batch_loss(model, b, args, b["adv"], True)), local, atol=1e-6)
    # one process on both ranks' 16 bins: the loss over all samples, advantages normalised per rank
    both = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
    per_rank = torch.cat([(b["adv"] - b["adv"].mean()) / (b["adv"].std() + 1e-8) for b in batches])
    mean = first[0]["grad_mean"]
    assert torch.allclose(grad_of(batch_loss(model, both, args, per_rank, False)), mean, atol=1e-6)
    global_norm = grad_of(batch_loss(model, both, args, both["adv"], True))
    assert not torch.allclose(global_norm, mean, atol=1e-5)  # the choice shows
    # the update: clip the mean gradient, one Adam step (lr of update 1)
    grad_of(batch_loss(model, both, args, per_rank, False))
    offset = 0
    for p in model.parameters():
        if p.grad is None:  # a layer this setting does not use (as in the all-reduce)
            continue
        n = p.numel()
        p.grad.copy_(mean[offset : offset + n].view_as(p))
        offset += n
    opt = torch.optim.Adam(model.parameters(), lr=first[0]["lr"], eps=1e-5)
    torch.nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
    opt.step()
    for k, v in model.state_dict().items():
        assert torch.allclose(v, first[0]["weights_after"][k], atol=1e-7), k


def test_kill_and_resume_continues_exactly_like_an_uninterrupted_run(dist_runs):
    runs = dist_runs / "runs"  # the resumed run went on in the stopped one's directory
    latest = load_checkpoint(runs / "stop" / "ppo-1" / "latest.pt")
    assert latest["update"] == UPDATES and latest["world_size"] == 2 and len(latest["rank_states"]) == 1
    other = latest["rank_states"][0]
    assert not torch.equal(latest["env"]["episode_index"], other["env"]["episode_index"])
    assert not torch.equal(latest["torch_rng"], other["torch_rng"])
    a = load_checkpoint(runs / "full" / "ppo-1" / "final.pt")["model"]
    b = load_checkpoint(runs / "stop" / "ppo-1" / "final.pt")["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    full, resumed = hashes(dist_runs, "full", 1), hashes(dist_runs, "resume", 1)
    assert sorted(resumed) == list(range(3, UPDATES + 1))
    assert all(resumed[u] == full[u] for u in resumed)  # rank 1 too, update by update
    csv_full = (runs / "full" / "ppo-1" / "progress.csv").read_text().splitlines()
    csv_resumed = (runs / "stop" / "ppo-1" / "progress.csv").read_text().splitlines()
    assert len(csv_full) == len(csv_resumed) == UPDATES + 1
    assert csv_full[-1].split(",")[-6:] == csv_resumed[-1].split(",")[-6:]  # losses, KL, ...
    assert csv_full[-1].split(",")[1] == str(128 * UPDATES)  # global_step counts both ranks
    assert not (dist_runs / "rank1-never").exists()  # rank 1 never touched a run directory


def test_a_rank_that_refuses_its_arguments_stops_every_rank(dist_runs):
    r0, r1 = outcome(dist_runs, 0, "bad_rank"), outcome(dist_runs, 1, "bad_rank")
    assert r0["rc"] == r1["rc"] == 2
    assert r1["stderr"] == ""
    assert r0["stderr"].splitlines() == [
        "train_taichi: error: rank 1: --num-steps must be an integer >= 1, got 0"
    ]
    assert not (dist_runs / "runs" / "bad").exists()


def test_a_resume_needs_the_same_number_of_processes(dist_runs, capsys):
    r0, r1 = outcome(dist_runs, 0, "world_size"), outcome(dist_runs, 1, "world_size")
    assert r0["rc"] == r1["rc"] == 2 and r1["stderr"] == ""
    [line] = r0["stderr"].splitlines()
    assert "was saved by a run of 1 process, this run has 2: resume it with a plain python run" in line
    # and the 2-process checkpoint in one process
    latest = dist_runs / "runs" / "stop" / "ppo-1" / "latest.pt"
    assert train_mod.main(["--resume", str(latest), "--quiet"]) == 2
    [line] = capsys.readouterr().err.splitlines()
    assert line.startswith("train_taichi: error: ")
    assert "was saved by a run of 2 processes, this run has 1: resume it with torchrun" in line


def test_processes_started_with_different_arguments_exit_with_one_line(tmp_path):
    """The real script, its two processes started by hand the way torchrun starts them."""
    common = [sys.executable, str(ROOT / "scripts" / "train_taichi.py"), "--preset", "pct"]
    common += ["--num-steps", "8", "--eval-interval", "0", "--out-dir", str(tmp_path), "--quiet"]
    rdv = {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()), "WORLD_SIZE": "2"}
    procs = [
        subprocess.Popen(
            [*common, "--num-bins", str(8 * (r + 1))],
            env=env(**rdv, RANK=str(r), LOCAL_RANK=str(r)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for r in (0, 1)
    ]
    errs = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [2, 2]
    assert errs[1] == ""
    assert errs[0].splitlines() == [
        "train_taichi: error: the processes disagree on --num-bins (rank 0: 8, rank 1: 16): "
        "every process must be started with the same arguments and code"
    ]
    assert list(tmp_path.iterdir()) == []
