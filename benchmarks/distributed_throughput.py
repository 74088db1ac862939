"""Data-parallel training throughput: ``scripts/train_taichi.py`` in 1 process and under
``torchrun`` in N, and what the gradient all-reduce costs.

Rows (``config``):

``1 proc x T threads``
    a plain ``python scripts/train_taichi.py`` run (torch and Taichi limited to T threads each),
    on ``--num-bins`` bins and on N times as many (the same bins as the torchrun row).
``N procs x 1 thread``
    ``torchrun --nproc_per_node N`` of the same command line, ``--num-bins`` bins per process
    (N times the bins in all), torch and Taichi at 1 thread per process.

``steps/s`` is the median over the timed updates (the first ``--warmup`` dropped: Taichi
compiles then) of ``progress.csv``'s ``steps_per_s``: env steps of *all* processes per update
over rank 0's wall time of that update (rollout, all-reduces, optimisation; no evaluation).
``kB/update`` and ``ms/update`` are the gradient all-reduces of rank 0 per update (from the
run's ``summary.json``): their bytes and the wall time rank 0 spent in them, which includes
waiting for the slower process. ``pure`` rows time the same all-reduce alone, ``--reps`` times
between two barriers in a throwaway 2-process gloo group: the transfer itself.

    python benchmarks/distributed_throughput.py                  # ~2-4 min on 2 cores
    python benchmarks/distributed_throughput.py --updates 4 --warmup 1 --num-bins 16   # smoke

It prints a Markdown table and writes JSON to ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# _machine is beside this script and sets up the checkout
from _machine import REPO_ROOT, add_outputs, args_record, check_outputs, load_average, machine_info

from tibin._io import write_json_atomic

SCRIPT = REPO_ROOT / "scripts" / "train_taichi.py"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_config(args, procs: int, threads: int, bins: int, out_dir: Path) -> dict:
    """One training run (``bins`` bins per process); its steps/s and all-reduce costs."""
    per_update = procs * bins * args.num_steps
    flags = [
        *("--preset", args.preset, "--num-bins", str(bins), "--num-steps", str(args.num_steps)),
        *("--total-timesteps", str(per_update * (args.updates + args.warmup))),
        *("--hidden", str(args.hidden), "--torch-threads", str(threads)),
        *("--eval-interval", "0", "--final-eval-episodes", "0", "--save-interval", "1000"),
        *("--out-dir", str(out_dir), "--quiet"),
    ]
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "TI_CPU_MAX_NUM_THREADS": str(threads)}
    env["OMP_NUM_THREADS"] = str(threads)
    if procs == 1:
        cmd = [sys.executable, str(SCRIPT), *flags]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(procs)]
        cmd += ["--master_addr", "127.0.0.1", "--master_port", str(free_port()), str(SCRIPT), *flags]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    run_dir = out_dir / "ppo-1"
    with open(run_dir / "progress.csv", newline="") as f:
        sps = [float(r["steps_per_s"]) for r in csv.DictReader(f)][args.warmup :]
    comm = json.loads((run_dir / "summary.json").read_text()).get("distributed", {})
    return {
        "config": f"{procs} proc{'s' * (procs > 1)} x {threads} thread{'s' * (threads > 1)}",
        "processes": procs,
        "threads_per_process": threads,
        "bins_per_process": bins,
        "steps_per_update": per_update,
        "steps_per_s": statistics.median(sps),
        "steps_per_s_all": sps,
        "allreduces_per_update": comm.get("allreduces_per_update"),
        "allreduce_kb_per_update": comm.get("allreduce_bytes_per_update", 0) / 1e3 if comm else None,
        "allreduce_ms_per_update": comm.get("allreduce_ms_per_update"),
        "wall_s": wall,
        "command": " ".join(["torchrun", *cmd[3:]] if procs > 1 else ["python", *cmd[1:]]),
    }


def _pure_worker(rank: int, port: int, numel: int, reps: int, out: str) -> None:
    import torch
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    buf = torch.randn(numel)
    times = []
    for _ in range(reps + 3):
        dist.barrier()
        t0 = time.perf_counter()
        dist.all_reduce(buf)
        times.append(time.perf_counter() - t0)
    if rank == 0:
        Path(out).write_text(json.dumps(times[3:]))
    dist.destroy_process_group()


def pure_allreduce(kb_per_call: float, reps: int) -> dict:
    """The gloo all-reduce of one minibatch's gradient alone, 2 processes on this machine."""
    import torch.multiprocessing as mp

    numel = max(1, round(kb_per_call * 1e3 / 4))
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "times.json")
        mp.spawn(_pure_worker, args=(free_port(), numel, reps, out), nprocs=2, join=True)
        times = json.loads(Path(out).read_text())
    return {"kb_per_call": 4 * numel / 1e3, "ms_median": 1000 * statistics.median(times), "reps": reps}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_outputs(p, REPO_ROOT / "benchmarks" / "results" / "distributed_throughput.json")
    p.add_argument("--preset", default="paper-m1")
    p.add_argument("--num-bins", type=int, default=64, help="bins per process")
    p.add_argument("--num-steps", type=int, default=32)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--updates", type=int, default=8, help="timed updates")
    p.add_argument("--warmup", type=int, default=2, help="untimed first updates (compilation)")
    p.add_argument("--procs", type=int, default=2, help="processes of the torchrun row")
    p.add_argument("--reps", type=int, default=200, help="repetitions of the pure all-reduce")
    args = p.parse_args(argv)
    check_outputs(args, p)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load_before = load_average()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        B, N = args.num_bins, args.procs
        # (processes, threads each, bins each): all cores on B and on N x B bins, one thread, N procs
        configs = [(1, cores, B), (1, cores, N * B), (1, 1, B), (N, max(1, cores // N), B)]
        for i, (procs, threads, bins) in enumerate(configs):
            rows.append(run_config(args, procs, threads, bins, Path(tmp) / f"run{i}"))
            print(f"  {rows[-1]['config']}: {rows[-1]['steps_per_s']:.0f} steps/s", file=sys.stderr)
    dist_row = rows[-1]
    per_call = dist_row["allreduce_kb_per_update"] / dist_row["allreduces_per_update"]
    pure = pure_allreduce(per_call, args.reps)
    base = rows[0]["steps_per_s"]
    head = ["config", "bins in all", "steps/update", "steps/s", "vs 1 proc", "all-reduces/update"]
    print("| " + " | ".join([*head, "kB/update", "ms/update"]) + " |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        comm = (
            [
                f"{r['allreduces_per_update']:.0f}",
                f"{r['allreduce_kb_per_update']:.1f}",
                f"{r['allreduce_ms_per_update']:.1f}",
            ]
            if r["allreduces_per_update"] is not None
            else ["-", "-", "-"]
        )
        print(
            f"| {r['config']} | {r['processes'] * r['bins_per_process']} | {r['steps_per_update']} | "
            f"{r['steps_per_s']:.0f} | {r['steps_per_s'] / base:.2f}x | {' | '.join(comm)} |"
        )
    print(
        f"\npure gloo all-reduce of {pure['kb_per_call']:.1f} kB (one minibatch's gradient), 2 processes: "
        f"{pure['ms_median']:.3f} ms median of {pure['reps']}"
    )
    result = {
        "machine": machine_info(),
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "args": args_record(args),
        "rows": rows,
        "pure_allreduce": pure,
    }
    path = write_json_atomic(args.out, result)
    print(f"results: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
