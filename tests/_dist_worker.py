"""One process of ``tests/test_distributed.py``'s torchrun launch: joins the process group once,
then runs ``scripts/train_taichi.py``'s ``main`` for each scenario in turn (every rank the same
ones, in the same order), and writes what each returned to ``<base>/rank<r>.json``.

    python -m torch.distributed.run --nproc_per_node 2 --master_port P tests/_dist_worker.py BASE

Rank 1 gets an ``--out-dir`` that must never be created and a ``--resume`` path that does not
exist: only rank 0 may touch the run directory and read checkpoints.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
from datetime import timedelta
from pathlib import Path

import torch.distributed as dist

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _train_script import train_mod  # noqa: E402

from tibin.distributed import TRACE_ENV  # noqa: E402
from tibin.policy.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402

#: the toy setting: 8 bins x 8 steps per process, 2 processes: 128 env steps per update
TOY = [
    *("--preset", "pct", "--num-bins", "8", "--num-steps", "8", "--hidden", "16", "--channels", "4"),
    *("--eval-interval", "0", "--final-eval-episodes", "0", "--save-interval", "2", "--quiet"),
]
UPDATES = 6


def run(base: Path, rank: int, name: str, *extra: str, trace: bool = True) -> dict:
    out_dir = base / "runs" / name if rank == 0 else base / "rank1-never" / name
    os.environ.pop(TRACE_ENV, None)
    if trace:
        os.environ[TRACE_ENV] = str(base / "trace" / name)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = train_mod.main([*TOY, "--out-dir", str(out_dir), *extra])
    return {"rc": rc, "stderr": err.getvalue()}


def main() -> None:
    base = Path(sys.argv[1])
    dist.init_process_group("gloo", timeout=timedelta(seconds=60))
    rank = dist.get_rank()
    total = ["--total-timesteps", str(128 * UPDATES)]
    latest = base / "runs" / "stop" / "ppo-1" / "latest.pt"
    out = {}
    out["full"] = run(base, rank, "full", *total)
    out["stop"] = run(base, rank, "stop", *total, "--stop-after-updates", "3")  # saved at 2
    # a resume continues in the saved run's directory (runs/stop), whatever --out-dir says
    out["resume"] = run(
        base, rank, "resume", *total, "--resume", str(latest if rank == 0 else base / "nowhere.pt")
    )
    # the first update alone, as one minibatch of one epoch: one all-reduce, checked by hand
    out["first"] = run(base, rank, "first", "--total-timesteps", "128", "--num-minibatches", "1",
                       "--update-epochs", "1")  # fmt: skip
    # rank 1 alone refuses its arguments: both stop, rank 0 says why
    out["bad_rank"] = run(base, rank, "bad", *(["--num-steps", "0"] if rank == 1 else []), trace=False)
    # a plain run's checkpoint (the 2-process one without its other rank) cannot resume here
    plain = base / "plain-latest.pt"
    if rank == 0:
        data = load_checkpoint(latest)  # the resumed run's, at the last update
        for key in ("world_size", "rank_states"):
            data.pop(key)
        save_checkpoint(plain, data)
    dist.barrier()
    out["world_size"] = run(base, rank, "ws", *total, "--resume", str(plain), trace=False)
    (base / f"rank{rank}.json").write_text(json.dumps(out, indent=1))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
