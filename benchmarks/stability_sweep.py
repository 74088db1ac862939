"""Do the plans stand? Every support rule x policy x robot clearance, packed and then simulated.

For each setting (``paper-m1``, ``pct``), support rule and policy, the held-out episodes (item
seed ``--seed``) are packed by the engine; each plan is then built in SAPIEN physics
(:mod:`tibin.audit`) with every box narrower than its cells by each ``--gaps-mm`` (the
clearance a suction robot needs), and the boxes that moved more than 1 cm or tilted more than
5 degrees are counted. ``random`` (uniform among the feasible placements) finds the weak cases
that good heuristics avoid.

    python benchmarks/stability_sweep.py --quick          # minutes: 2 + 5 episodes, 3 mm
    python benchmarks/stability_sweep.py                  # 20 paper-m1 + 50 pct episodes, 0.1 / 1 / 3 mm
    python benchmarks/stability_sweep.py --rules partial stable --policies random --gaps-mm 3

Writes ``benchmarks/results/stability_sweep.json`` (every episode's audit) and a markdown table
(``--markdown``), after every finished row (``"finished": false`` until the end). Physics costs
20-80 s per 450-box ``paper-m1`` episode on one core at the audit's 40 solver iterations;
``--jobs`` runs that many simulations at once (one episode each).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

# _machine is beside this script and sets up the checkout
from _machine import add_outputs, check_outputs, load_average, run_record

from tibin._io import atomic_write, write_json_atomic
from tibin.evaluate import evaluate, results_dict, summary
from tibin.policies import make_policy
from tibin.setting import resolve_setting
from tibin.types import STABLE_MARGIN_TICKS, SUPPORT_RULES, TICKS_PER_CELL

DEFAULT_OUT = Path("benchmarks/results/stability_sweep.json")
DEFAULT_MARKDOWN = Path("benchmarks/results/stability_sweep.md")
SETTINGS = ("paper-m1", "pct")
POLICIES = ("grid-flat", "ep-priority", "random")
GAPS_MM = (0.1, 1.0, 3.0)
EPISODES = {"paper-m1": 20, "pct": 50}  # issue 16: at least 20 paper-m1 and 50 pct episodes
EPISODES_QUICK = {"paper-m1": 2, "pct": 5}
#: metres per cell: paper-m1's 40 x 30 x 20 cells at 1 cm, as on the robot (BinPackSuction-v1's
#: cell_size_m); pct's 10 x 10 x 10 at 4 cm, a bin of the same 40 cm length (at 1 cm a 1-cell box
#: with a 3 mm gap is a 7 mm column that tips over even on a flat floor: measured, --quick)
CELL_M = {"paper-m1": 0.01, "pct": 0.04}


def _audit(job: tuple) -> dict:
    """One episode of a plan built in physics at one gap (runs in a worker process)."""
    from tibin.audit import audit_results

    key, results, gap_mm, index, iterations = job
    t0 = time.perf_counter()
    (audit,) = audit_results(
        results, [index], cell_size_m=CELL_M[key[0]], gap_m=gap_mm / 1000.0, solver_iterations=iterations
    )
    return {
        "key": key,
        "gap_mm": gap_mm,
        "seconds": time.perf_counter() - t0,
        "episode": audit.to_dict(per_box=False),
    }


def _plan(
    setting: str, rule: str, policy: str, episodes: int, seed: int, margin: int | None
) -> tuple[dict, float]:
    s = resolve_setting(preset=setting, support_rule=rule, seed=seed, stable_margin_ticks=margin)
    res = evaluate(
        s.spec, s.source, make_policy(policy, s.spec), range(episodes), num_bins=episodes, seed=seed
    )
    util = 100 * summary([e.utilization for e in res.episodes])["average"]
    return results_dict(s.spec, s.name, res, seed), util


def _table(rows: list[dict]) -> str:
    head = (
        "| setting | rule | margin ticks | policy | gap mm | episodes | utilization % | boxes | "
        "moved > 1 cm | tilted > 5 deg | failed episodes | yawed > 5 deg |\n"
        "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n"
    )
    lines = [
        f"| {r['setting']} | `{r['rule']}` | {'' if r['margin_ticks'] is None else r['margin_ticks']} "
        f"| `{r['policy']}` | {r['gap_mm']:g} | {r['episodes']} | "
        f"{r['utilization']:.1f} | {r['boxes']} | {r['moved']} | {r['tilted']} | {r['failed_episodes']} | "
        f"{r['yawed']} |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 paper-m1 + 5 pct episodes, 3 mm only")
    ap.add_argument("--settings", nargs="+", choices=SETTINGS, default=list(SETTINGS))
    ap.add_argument("--rules", nargs="+", choices=SUPPORT_RULES, default=list(SUPPORT_RULES))
    ap.add_argument(
        "--stable-margins",
        nargs="+",
        type=int,
        default=None,
        help=f"margins of the stable rule, in ticks of 1/{TICKS_PER_CELL} cell "
        f"(default: {STABLE_MARGIN_TICKS}); every one is swept",
    )
    ap.add_argument("--policies", nargs="+", default=list(POLICIES))
    ap.add_argument("--gaps-mm", nargs="+", type=float, default=None, help="clearances (0.1 1 3)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per setting (20 paper-m1, 50 pct)")
    ap.add_argument("--seed", type=int, default=10_000, help="item seed of the held-out episodes")
    ap.add_argument("--jobs", type=int, default=2, help="simulations at once (2; 1: in this process)")
    ap.add_argument(
        "--solver-iterations",
        type=int,
        default=None,
        help="PhysX position iterations of the audit (default: tibin.audit's, 40; the robot task runs 80)",
    )
    add_outputs(ap, DEFAULT_OUT, DEFAULT_MARKDOWN)
    args = ap.parse_args(argv)
    try:
        check_outputs(args)
        out, md = args.out, args.markdown
        for p in args.policies:
            make_policy(p)
    except ValueError as exc:
        print(f"stability_sweep.py: error: {exc}", file=sys.stderr)
        return 2
    from tibin.audit import DEFAULTS as AUDIT_DEFAULTS

    iterations = args.solver_iterations
    if iterations is None:
        iterations = AUDIT_DEFAULTS["solver_iterations"]
    if not 1 <= iterations <= 255:
        msg = f"--solver-iterations must be in 1..255, got {iterations}"
        print(f"stability_sweep.py: error: {msg}", file=sys.stderr)
        return 2
    gaps = args.gaps_mm or ([3.0] if args.quick else list(GAPS_MM))
    margins = args.stable_margins or [STABLE_MARGIN_TICKS]
    t0 = time.perf_counter()
    start_load = load_average()
    plans, utils, jobs = {}, {}, []
    for setting in args.settings:
        n = args.episodes or (EPISODES_QUICK if args.quick else EPISODES)[setting]
        for rule in args.rules:
            for margin in margins if rule == "stable" else [None]:
                for policy in args.policies:
                    key = (setting, rule, margin, policy)
                    plans[key], utils[key] = _plan(setting, rule, policy, n, args.seed, margin)
                    jobs += [(key, plans[key], g) for g in gaps]
                    tag = rule if margin is None else f"{rule}(m={margin})"
                    print(
                        f"planned {setting} {tag} {policy}: {utils[key]:.1f} % over {n} episodes", flush=True
                    )
    command = "python benchmarks/stability_sweep.py " + " ".join(sys.argv[1:] if argv is None else argv)

    def write(rows: list[dict], finished: bool) -> None:
        """The JSON and the markdown of the rows done so far (after each row: a long sweep that
        is stopped keeps what it measured)."""
        total = time.perf_counter() - t0
        data = {
            **run_record(start_load, command),
            "cell_size_m": CELL_M,
            "seed": args.seed,
            "solver_iterations": iterations,
            "finished": finished,
            "total_seconds": total,
            "rows": rows,
        }
        write_json_atomic(out, data)
        state = "" if finished else f", unfinished: {len(rows)} of {len(pending)} rows"
        text = f"# Stability sweep\n\n{data['machine'].get('date', '')}, total {total:.0f} s{state}\n\n"
        atomic_write(md, lambda tmp: Path(tmp).write_text(text + _table(rows)))

    # one job per episode (both cores busy to the end); a row is done when all its episodes are
    pending: dict[tuple, list] = {(key, gap): [] for key, _, gap in jobs}
    episode_jobs = [
        (key, results, gap, ep["index"], iterations)
        for key, results, gap in jobs
        for ep in results["episodes"]
    ]
    rows: list[dict] = []
    pool = ProcessPoolExecutor(max_workers=args.jobs) if args.jobs > 1 else None
    with pool or contextlib.nullcontext():
        for done in (pool.map if pool else map)(_audit, episode_jobs):
            eps = pending[(done["key"], done["gap_mm"])]
            eps.append({**done["episode"], "seconds": done["seconds"]})
            if len(eps) < len(plans[done["key"]]["episodes"]):
                continue
            setting, rule, margin, policy = done["key"]
            row = {
                "setting": setting,
                "rule": rule,
                "margin_ticks": margin,
                "policy": policy,
                "gap_mm": done["gap_mm"],
                "episodes": len(eps),
                "utilization": utils[done["key"]],
                "boxes": sum(e["num_boxes"] for e in eps),
                "moved": sum(e["moved"] for e in eps),
                "tilted": sum(e["tilted"] for e in eps),
                "yawed": sum(e["yawed"] for e in eps),
                "failed_episodes": sum(not e["stable"] for e in eps),
                "seconds": sum(e["seconds"] for e in eps),
                "audits": eps,
            }
            rows.append(row)
            write(rows, finished=False)
            print(
                f"{setting:8s} {rule:8s} m={margin} {policy:12s} gap {done['gap_mm']:g} mm: "
                f"{row['failed_episodes']}/{row['episodes']} episodes failed, {row['moved']} moved, "
                f"{row['tilted']} tilted, {row['yawed']} yawed ({row['seconds']:.0f} s)",
                flush=True,
            )
    write(rows, finished=True)
    print(_table(rows))
    print(f"wrote {out} and {md} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
