"""How long a policy takes to decide where one item goes, at one bin on one core.

The online setting's latency: one bin, one item at a time, the process pinned to one CPU core
(``--core``), torch and Taichi on one thread. For each ``--policies`` entry (a heuristic, a
``pretrained:NAME`` or a ``checkpoint:PATH``) it packs ``--episodes`` held-out episodes of the
setting (``tibin eval``'s: ``--preset``, ``--support``, the item seed ``--seed``) with
:func:`tibin.evaluate.evaluate` at one bin and times every ``policy.act`` call (the decision:
candidates, features, the network), and the whole placement (the decision and the engine's
step). The first ``--warmup`` episodes are packed before, untimed (kernel compilation).

    python benchmarks/decision_latency.py --preset pct --support stable \\
        --policies grid-flat checkpoint:runs/pct-stable-1/best.pt

PCT (Zhao et al., ICLR 2022) publishes 9.5-17.7 ms per decision; issue 17 asks <= 2 ms. Writes
the JSON (``--out``, atomically) and prints a Markdown table. The machine's load is recorded
next to the numbers: timings on a loaded machine are upper bounds.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

# _machine is beside this script and sets up the checkout
from _machine import add_outputs, check_outputs, load_average, run_record

from tibin._io import write_json_atomic

DEFAULT_OUT = Path("benchmarks/results/decision_latency.json")


class _Timed:
    """``policy`` whose ``act`` calls are timed (seconds, in :attr:`seconds`)."""

    def __init__(self, policy):
        self.policy, self.seconds = policy, []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def reset(self, num_bins: int, seed: int = 0) -> None:
        self.policy.reset(num_bins, seed)

    def act(self, engine, mask):
        t0 = time.perf_counter()
        out = self.policy.act(engine, mask)
        self.seconds.append(time.perf_counter() - t0)
        return out


def _row(name: str, spec, source, episodes: int, warmup: int) -> dict:
    from tibin.evaluate import evaluate
    from tibin.policies import make_policy

    policy = _Timed(make_policy(name, spec))
    if warmup:
        evaluate(spec, source, policy, range(episodes, episodes + warmup), num_bins=1)
    policy.seconds = []
    t0 = time.perf_counter()
    result = evaluate(spec, source, policy, range(episodes), num_bins=1)
    wall = time.perf_counter() - t0
    ms = 1e3 * np.asarray(policy.seconds)
    return {
        "policy": name,
        "episodes": episodes,
        "utilization": 100 * float(np.mean([r.utilization for r in result.episodes])),
        "placements": int(result.num_placements),
        "decisions": int(ms.size),
        "decision_ms_median": float(np.median(ms)),
        "decision_ms_mean": float(ms.mean()),
        "decision_ms_p95": float(np.percentile(ms, 95)),
        "placement_ms": 1e3 * wall / max(1, result.num_placements),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="pct")
    ap.add_argument("--support", default=None, help="support rule (default: the preset's)")
    ap.add_argument("--policies", nargs="+", default=["grid-flat"])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=2, help="untimed episodes first (2)")
    ap.add_argument("--seed", type=int, default=10000, help="item seed of the held-out episodes")
    ap.add_argument("--core", type=int, default=None, help="the CPU core to run on (default: the last)")
    add_outputs(ap, DEFAULT_OUT)
    args = ap.parse_args(argv)
    try:
        check_outputs(args)
        out = args.out
        if args.episodes < 1 or args.warmup < 0:
            raise ValueError("--episodes must be >= 1 and --warmup >= 0")
        cores = sorted(os.sched_getaffinity(0))
        core = cores[-1] if args.core is None else args.core
        if core not in cores:
            raise ValueError(f"--core {core} is not one of this process's cores {cores}")
        from tibin.setting import resolve_setting

        setting = resolve_setting(preset=args.preset, support_rule=args.support, seed=args.seed)
    except ValueError as exc:
        print(f"decision_latency.py: error: {exc}", file=sys.stderr)
        return 2
    os.sched_setaffinity(0, {core})
    torch.set_num_threads(1)
    from tibin.engine import init_taichi

    init_taichi("cpu", cpu_max_num_threads=1)
    start_load = load_average()
    command = "python benchmarks/decision_latency.py " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = []
    for name in args.policies:
        try:
            rows.append(_row(name, setting.spec, setting.source, args.episodes, args.warmup))
        except ValueError as exc:
            print(f"decision_latency.py: error: {name}: {exc}", file=sys.stderr)
            return 2
        r = rows[-1]
        print(
            f"{name}: {r['decision_ms_median']:.2f} ms median decision (p95 {r['decision_ms_p95']:.2f}), "
            f"{r['placement_ms']:.2f} ms per placement, {r['utilization']:.1f} %",
            flush=True,
        )
    write_json_atomic(
        out,
        {
            **run_record(start_load, command),
            "preset": args.preset,
            "support_rule": setting.spec.support_rule,
            "core": core,
            "rows": rows,
        },
    )
    rule = setting.spec.support_rule
    print(f"\n{args.preset}, {rule}, one bin on core {core}, {args.episodes} episodes:\n")
    print("| policy | utilization % | decision ms: median / mean / p95 | placement ms (decision and step) |")
    print("| --- | ---: | ---: | ---: |")
    for r in rows:
        print(
            f"| `{r['policy']}` | {r['utilization']:.1f} | {r['decision_ms_median']:.2f} / "
            f"{r['decision_ms_mean']:.2f} / {r['decision_ms_p95']:.2f} | {r['placement_ms']:.2f} |"
        )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
