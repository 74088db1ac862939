"""Every heuristic baseline on the presets and on the public Zhao et al. 2021 test sets.

Settings (``--settings``):

``paper-m1``, ``paper-m2``, ``pct``
    the preset's generator with seed 0 (``get_preset(name).make_source(0)``), its own spec
    (support rule, rotation), episodes 0..99 (``--quick``: 0..9), 100 bins in parallel.
``rs``, ``cut_1``, ``cut_2``
    ``shared/benchmarks/zhao2021/{name}.jsonl`` (Zhao et al., AAAI 2021): bin 10 x 10 x 10,
    their stability rule (``drl2021``), no rotation, sequences with 0-based index 1..2000 (their
    evaluation skips sequence 0; ``--quick``: 1..50), 250 bins in parallel.

Episode ``k`` packs sequence ``k`` whatever the number of bins (see :func:`tibin.evaluate.evaluate`),
so ``num_bins`` only changes the speed (except for ``random``, whose draws depend on the bins).

For each (setting, policy) it prints a progress line and stores the mean utilization, its std,
lowest / highest, top / bottom 5 %, the mean number of items per bin and the wall time per
placement (all bins working together). At the end it prints two Markdown tables: utilization
and items per setting and policy, then the published figures next to the best heuristic
measured here for each setting.

Usage::

    python benchmarks/heuristics.py                    # the full run (minutes)
    python benchmarks/heuristics.py --quick            # smoke run
    python benchmarks/heuristics.py --settings rs cut_1 --policies dblf heightmap-min
    python benchmarks/heuristics.py --settings paper-m1 pct --support stable   # the robot's rule

``--support RULE`` packs every setting under that rule instead of its own (the published
figures stay those of the settings' own rules).

The JSON goes to ``--out`` (atomically), the two tables to ``--markdown``. ``shared/`` is found
beside the repository (``--shared DIR`` overrides it); its data is read in place, never copied.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# _machine is beside this script and sets up the checkout
from _machine import DEFAULT_SHARED, add_outputs, args_record, check_outputs, load_average, machine_info

from tibin._io import write_json_atomic
from tibin.evaluate import evaluate, summary
from tibin.heuristics import HEURISTICS
from tibin.policies import make_policy
from tibin.setting import resolve_setting
from tibin.types import SUPPORT_RULES

DEFAULT_OUT = Path("benchmarks/results/heuristics.json")
DEFAULT_MARKDOWN = Path("benchmarks/results/heuristics.md")

PRESET_SETTINGS = ("paper-m1", "paper-m2", "pct")
ZHAO_SETTINGS = ("rs", "cut_1", "cut_2")
SETTINGS = PRESET_SETTINGS + ZHAO_SETTINGS
LABELS = {
    "paper-m1": "paper-m1",
    "paper-m2": "paper-m2",
    "pct": "pct",
    "rs": "RS",
    "cut_1": "CUT-1",
    "cut_2": "CUT-2",
}

PRESET_EPISODES, PRESET_EPISODES_QUICK = 100, 10
ZHAO_FIRST, ZHAO_LAST, ZHAO_LAST_QUICK = 1, 2000, 50
PRESET_BINS, ZHAO_BINS = 100, 250
SEED = 0
ZHAO_BIN = (10, 10, 10)  # Zhao et al. 2021: bin 10 x 10 x 10, their rule (drl2021), no rotation

# Published figures, copied from /work/shared/benchmarks/README.md (shared/benchmarks/README.md
# beside the repository): (who / what, utilization %, items per bin or None).
PUBLISHED: dict[str, list[tuple[str, float, float | None]]] = {
    "rs": [
        ("Zhao 2021 pretrained model, run on these sequences (machine like ours)", 49.3, 11.87),
        ("Zhao 2021 paper, BPP-1", 50.5, 12.2),
        ("Zhao 2021 paper, heuristic BPH", 35.4, None),
        ("Zhao 2021 paper, boundary rule", 34.9, None),
    ],
    "cut_1": [
        ("Zhao 2021 pretrained model, run on these sequences (machine like ours)", 74.9, 19.32),
        ("Zhao 2021 paper, BPP-1", 73.4, 19.1),
        ("Zhao 2021 paper, heuristic BPH", 51.9, None),
        ("Zhao 2021 paper, boundary rule", 41.2, None),
    ],
    "cut_2": [
        ("Zhao 2021 pretrained model, run on these sequences (machine like ours)", 66.0, 17.45),
        ("Zhao 2021 paper, BPP-1", 66.9, 17.5),
        ("Zhao 2021 paper, heuristic BPH", 49.2, None),
        ("Zhao 2021 paper, boundary rule", 40.8, None),
    ],
    "paper-m1": [
        ("HHPPO paper, Model 1 (100 tests; 92 % highest, 74 % lowest)", 83.0, 455.0),
        ("HHPPO paper, its baseline model", 80.0, None),
    ],
    "paper-m2": [
        ("HHPPO paper, Model 2 (80 % highest, 48 % lowest)", 65.0, 80.0),
    ],
    "pct": [
        ("PCT (ICLR 2022), setting 1", 76.0, 29.4),
        ("GOPT paper (RA-L 2024), best-fit extreme points", 57.9, None),
        ("GOPT paper, heightmap minimization", 56.5, None),
        ("GOPT paper, OnlineBPH", 51.6, None),
    ],
}
PUBLISHED_NOTES = (
    "paper-m1 / paper-m2: the HHPPO paper's item tables were lost; tibin's presets are "
    "reconstructions, so these rows compare settings that may differ.",
    "pct: tibin's `pct` preset uses the `partial` support rule for PCT's stability check and "
    "GOPT's support check; the published PCT / GOPT figures use their own rules.",
    "RS / CUT-1 / CUT-2: the bin, rule (`drl2021`), no rotation and sequences 1..2000 of the Zhao "
    "2021 evaluation (the `episodes` count says how many of them were run here).",
    "`random` depends on `num_bins` (its draws are per bin); every other heuristic is deterministic.",
)


# ---------------------------------------------------------------------------------- settings
def build_setting(name: str, quick: bool, shared: Path, support_rule: str | None = None) -> dict[str, Any]:
    """spec, source, indices, num_bins and a description of one setting (under
    ``support_rule`` instead of its own where given)."""
    if name in PRESET_SETTINGS:
        setting = resolve_setting(preset=name, seed=SEED, support_rule=support_rule)
        n = PRESET_EPISODES_QUICK if quick else PRESET_EPISODES
        return {
            "spec": setting.spec,
            "source": setting.source,
            "indices": list(range(n)),
            "num_bins": PRESET_BINS,
            "items": f"preset {name}, seed {SEED}",
        }
    path = shared / "benchmarks" / "zhao2021" / f"{name}.jsonl"
    if not path.is_file():
        raise SystemExit(
            f"heuristics.py: {path} not found; pass --shared DIR (the folder holding benchmarks/)"
        )
    last = ZHAO_LAST_QUICK if quick else ZHAO_LAST
    setting = resolve_setting(
        items=path,
        container_dims=ZHAO_BIN,
        support_rule=support_rule or "drl2021",
        allow_rotation=False,
        first=ZHAO_FIRST,
        last=last,
    )
    source = setting.source
    return {
        "spec": setting.spec,
        "source": source,
        "indices": source.indices(),
        "num_bins": ZHAO_BINS,
        "items": str(path),
    }


class _Prefix:
    """The first ``n`` items of each sequence of a source (for the warm-up)."""

    def __init__(self, source, n: int):
        self._source, self._n = source, n

    def sequence(self, index: int) -> np.ndarray:
        return self._source.prefix(index, self._n)


def warm_up(settings: dict[str, dict], policies: list[str]) -> float:
    """Compile every kernel each policy uses on each spec (excluded from the timings)."""
    t0 = time.perf_counter()
    for s in settings.values():
        for p in policies:
            evaluate(s["spec"], _Prefix(s["source"], 12), make_policy(p), s["indices"][:2], num_bins=2)
    return time.perf_counter() - t0


# ---------------------------------------------------------------------------------- one run
def run_one(setting: dict[str, Any], policy: str) -> dict[str, Any]:
    result = evaluate(
        setting["spec"],
        setting["source"],
        make_policy(policy),
        setting["indices"],
        num_bins=setting["num_bins"],
        seed=SEED,
    )
    util = [100.0 * r.utilization for r in result.episodes]
    items = [r.num_items for r in result.episodes]
    s = summary(util)
    return {
        "policy": policy,
        "episodes": len(util),
        "mean_utilization": s["average"],
        "std_utilization": s["std"],
        "lowest_utilization": s["lowest"],
        "highest_utilization": s["highest"],
        "top5_utilization": s["top 5%"],
        "bottom5_utilization": s["bottom 5%"],
        "mean_items": float(np.mean(items)),
        "ms_per_placement": result.ms_per_placement,
        "seconds": result.seconds,
        "num_placements": result.num_placements,
        # episodes that ended because the sequence ran out, not on an item that fits nowhere
        "sequences_exhausted": sum(r.unplaced_item is None for r in result.episodes),
        "per_episode": [
            {"index": r.index, "utilization": 100.0 * r.utilization, "num_items": r.num_items}
            for r in result.episodes
        ],
    }


# ---------------------------------------------------------------------------------- tables
def results_table(results: dict[str, dict[str, dict]], settings: list[str], policies: list[str]) -> str:
    head = "| policy | " + " | ".join(LABELS[s] for s in settings) + " |"
    lines = [head, "| --- |" + " ---: |" * len(settings)]
    for p in policies:
        cells = []
        for s in settings:
            r = results.get(s, {}).get(p)
            cells.append("-" if r is None else f"{r['mean_utilization']:.1f} % ({r['mean_items']:.1f})")
        lines.append(f"| `{p}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def best_of(results: dict[str, dict], setting: str) -> dict | None:
    rows = list(results.get(setting, {}).values())
    return max(rows, key=lambda r: r["mean_utilization"]) if rows else None


def comparison_table(results: dict[str, dict[str, dict]]) -> str:
    lines = [
        "| setting | published | measured here (tibin heuristic, this machine) |",
        "| --- | --- | --- |",
    ]
    for s in ("rs", "cut_1", "cut_2", "paper-m1", "paper-m2", "pct"):
        pub = []
        for who, util, items in PUBLISHED[s]:
            extra = "" if items is None else f" ({items:g} items)"
            pub.append(f"{who}: {util:.1f} %{extra}")
        best = best_of(results, s)
        if best is None:
            measured = "not run"
        else:
            measured = (
                f"best: `{best['policy']}` {best['mean_utilization']:.1f} % "
                f"({best['mean_items']:.1f} items), {best['episodes']} episodes"
            )
        lines.append(f"| {LABELS[s]} | published: " + "; ".join(pub) + f" | {measured} |")
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in PUBLISHED_NOTES)


# ---------------------------------------------------------------------------------- main
def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="10 episodes per preset, 50 Zhao sequences")
    ap.add_argument("--policies", nargs="+", default=list(HEURISTICS), choices=list(HEURISTICS))
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument(
        "--support",
        choices=SUPPORT_RULES,
        default=None,
        help="pack every setting under this rule (default: its own)",
    )
    ap.add_argument(
        "--shared", type=Path, default=DEFAULT_SHARED, help="the shared/ folder (default: %(default)s)"
    )
    add_outputs(ap, DEFAULT_OUT, DEFAULT_MARKDOWN)
    args = ap.parse_args(argv)
    check_outputs(args, ap)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    t_start = time.perf_counter()
    load_start = load_average()
    names = [s for s in SETTINGS if s in args.settings]  # fixed order
    policies = list(dict.fromkeys(args.policies))
    settings = {s: build_setting(s, args.quick, args.shared, args.support) for s in names}
    warm_s = warm_up(settings, policies)
    print(f"warm-up (kernel compilation, excluded): {warm_s:.1f} s", flush=True)

    results: dict[str, dict[str, dict]] = {s: {} for s in names}
    meta: dict[str, dict] = {}
    total = len(names) * len(policies)
    k = 0
    for s in names:
        st = settings[s]
        spec = st["spec"]
        meta[s] = {
            "container": list(spec.container_dims),
            "support_rule": spec.support_rule,
            "allow_rotation": spec.allow_rotation,
            "items": st["items"],
            "indices": [st["indices"][0], st["indices"][-1]],
            "episodes": len(st["indices"]),
            "num_bins": st["num_bins"],
            "seed": SEED,
        }
        for p in policies:
            k += 1
            r = run_one(st, p)
            results[s][p] = r
            print(
                f"[{k:2d}/{total}] {s:8s} {p:13s} util {r['mean_utilization']:5.1f} % "
                f"+- {r['std_utilization']:4.1f} "
                f"({r['lowest_utilization']:.1f}..{r['highest_utilization']:.1f}) "
                f"items {r['mean_items']:6.1f}  {r['ms_per_placement']:.3f} ms/placement  "
                f"{r['seconds']:.1f} s",
                flush=True,
            )

    table = results_table(results, names, policies)
    comparison = comparison_table(results)
    total_s = time.perf_counter() - t_start
    machine = machine_info()
    print()
    print("Mean utilization % (mean items per bin), tibin heuristics on this machine:")
    print()
    print(table)
    print()
    print("Published vs measured here:")
    print()
    print(comparison)
    print()
    print(f"total {total_s:.1f} s")

    mode = " (--quick: numbers mean little)" if args.quick else ""
    if args.support:
        mode += f", every setting under `{args.support}`"
    md = (
        f"# tibin heuristics{mode}\n\n{machine['date']}, {machine['processor']}, "
        f"{machine['cpu_count']} CPUs, total {total_s:.0f} s\n\n"
        f"## Mean utilization % (mean items per bin), measured here\n\n{table}\n\n"
        f"## Published vs measured here\n\n{comparison}\n"
    )
    args.markdown.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.markdown.with_name(args.markdown.name + ".tmp")
    tmp.write_text(md)
    os.replace(tmp, args.markdown)

    data = {
        "machine": machine,
        "args": args_record(args),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "load_average_start": load_start,
        "load_average_end": load_average(),
        "warm_up_seconds": warm_s,
        "total_seconds": total_s,
        "settings": meta,
        "results": results,
        "published": {
            s: [{"what": w, "utilization": u, "items": i} for w, u, i in v] for s, v in PUBLISHED.items()
        },
        "published_source": "shared/benchmarks/README.md",
        "table_markdown": table,
        "comparison_markdown": comparison,
    }
    write_json_atomic(args.out, data)
    print(f"wrote {args.out} and {args.markdown}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
