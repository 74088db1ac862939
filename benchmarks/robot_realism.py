"""What each realism switch does to the robot: success and executed utilization per switch.

For each realism switch alone (``tibin.maniskill_task.realism.SWITCHES``), none and all of them
together, each support rule and each seed, one ``scripts/run_maniskill.py`` episode of
``--boxes`` boxes (``grid-flat``, sequence and pick poses = the seed, 3 mm clearance, no video or
storyboard) in its own process; the table gives episodes that succeeded (every box within
tolerance to the end), the mean executed and planned utilization and the boxes out of tolerance
by reason (``BinPackSuctionEnv.failure_of``).

    python benchmarks/robot_realism.py                          # 8 x 2 rules x 3 seeds of 100 boxes
    python benchmarks/robot_realism.py --switches none mass --rules stable --seeds 0 --boxes 20

About 50 s per 100-box episode on one core; ``--jobs`` episodes at once. Writes
``benchmarks/results/robot_realism.json`` (every episode's summary) and a markdown table
(``--markdown``) after every episode (``"finished": false`` until the end).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# _machine is beside this script and sets up the checkout
from _machine import add_outputs, check_outputs, load_average, run_record

from tibin._io import atomic_write, write_json_atomic
from tibin.maniskill_task.realism import SWITCHES, parse_realism

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = Path("benchmarks/results/robot_realism.json")
DEFAULT_MARKDOWN = Path("benchmarks/results/robot_realism.md")
CHOICES = ("none", *SWITCHES, "all")


def _episode(switch: str, rule: str, seed: int, boxes: int, policy: str, work: Path) -> dict:
    out = work / f"{switch}_{rule}_{seed}"
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "run_maniskill.py"),
        "--policy",
        policy,
        "--boxes",
        str(boxes),
        "--seed",
        str(seed),
        "--support",
        rule,
        "--realism",
        switch,
        "--no-video",
        "--no-storyboard",
        "--quiet",
        "--out",
        str(out),
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    row = {
        "switch": switch,
        "rule": rule,
        "seed": seed,
        "exit": proc.returncode,
        "seconds": time.perf_counter() - t0,
    }
    results = out / "results.json"
    if results.is_file():
        s = json.loads(results.read_text())["summary"]
        keys = ("boxes", "as_planned", "success", "failures", "end_reason", "failed_at_box")
        row.update({k: s.get(k) for k in keys})
        row["executed_utilization"] = s["executed_utilization"]
        row["planned_utilization"] = s["planned_utilization"]
    else:
        row["error"] = (proc.stderr.strip().splitlines() or ["no results.json"])[-1]
    return row


def _table(rows: list[dict], switches, rules, seeds) -> str:
    head = "| switch | " + " | ".join(
        f"`{r}`: succeeded, executed / planned, out of tolerance" for r in rules
    )
    lines = [head + " |", "| --- |" + " --- |" * len(rules)]
    for sw in switches:
        cells = []
        for rule in rules:
            got = [x for x in rows if x["switch"] == sw and x["rule"] == rule and "boxes" in x]
            if not got:
                cells.append("-")
                continue
            ok = sum(bool(x["success"]) for x in got)
            ex = 100 * sum(x["executed_utilization"] for x in got) / len(got)
            pl = 100 * sum(x["planned_utilization"] for x in got) / len(got)
            why: dict[str, int] = {}
            for x in got:
                for k, v in (x.get("failures") or {}).items():
                    why[k] = why.get(k, 0) + v
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(why.items())) or "none"
            cells.append(f"{ok} / {len(got)}, {ex:.1f} / {pl:.1f} %, {reasons}")
        lines.append(f"| `{sw}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--switches",
        nargs="+",
        default=list(CHOICES),
        help=f"switch names, several joined by + for one run of them together ({', '.join(CHOICES)})",
    )
    ap.add_argument(
        "--rules",
        nargs="+",
        choices=("full", "stable", "drl2021", "partial", "none"),
        default=["full", "stable"],
    )
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--boxes", type=int, default=100)
    ap.add_argument("--policy", default="grid-flat")
    ap.add_argument("--jobs", type=int, default=1, help="episodes at once (1)")
    add_outputs(ap, DEFAULT_OUT, DEFAULT_MARKDOWN)
    args = ap.parse_args(argv)
    try:
        check_outputs(args)
        out, md = args.out, args.markdown
        for sw in args.switches:
            parse_realism(sw)
        if args.boxes < 1 or args.jobs < 1:
            raise ValueError("--boxes and --jobs must be >= 1")
    except ValueError as exc:
        print(f"robot_realism.py: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    start_load = load_average()
    command = "python benchmarks/robot_realism.py " + " ".join(sys.argv[1:] if argv is None else argv)
    runs = [(sw, rule, seed) for sw in args.switches for rule in args.rules for seed in args.seeds]
    rows: list[dict] = []

    def write(finished: bool) -> None:
        data = {
            **run_record(start_load, command),
            "boxes": args.boxes,
            "policy": args.policy,
            "switches": {sw: parse_realism(sw).__dict__ for sw in args.switches},
            "finished": finished,
            "total_seconds": time.perf_counter() - t0,
            "rows": rows,
        }
        write_json_atomic(out, data)
        state = "" if finished else f", unfinished: {len(rows)} of {len(runs)} episodes"
        date, total = data["machine"].get("date", ""), data["total_seconds"]
        text = f"# Robot realism\n\n{date}, total {total:.0f} s{state}\n\n"
        table = _table(rows, args.switches, args.rules, args.seeds)
        atomic_write(md, lambda tmp: Path(tmp).write_text(text + table))

    with tempfile.TemporaryDirectory(prefix="robot_realism_") as tmp, ThreadPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(_episode, sw, r, s, args.boxes, args.policy, Path(tmp)) for sw, r, s in runs]
        for f in futures:
            row = f.result()
            rows.append(row)
            print(
                f"{row['switch']:>15s} {row['rule']:>7s} seed {row['seed']}: "
                + (
                    f"{'SUCCESS' if row['success'] else 'FAILED'} {row['as_planned']}/{row['boxes']} boxes, "
                    f"executed {100 * row['executed_utilization']:.1f} %, {row['failures'] or ''} "
                    if "boxes" in row
                    else f"no result: {row.get('error')} "
                )
                + f"({row['seconds']:.0f} s)",
                flush=True,
            )
            write(False)
    write(True)
    print(_table(rows, args.switches, args.rules, args.seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
