"""Cross-entropy search of a linear grid rule: how ``grid-flat``'s weights were found.

The rule (:class:`tibin.heuristics.GridScore`) places each item on the feasible grid candidate
with the lowest weighted sum of its action features (:data:`tibin.features.FEATURE_NAMES`). This
script searches the weights of ten of them (:data:`NAMES`) with the cross-entropy method:

- start: the mean :data:`START_MEAN` (a hand-made "flat surface, little waste, low" rule) and
  the spread :data:`START_STD`;
- each round: ``--samples`` weight vectors drawn from ``N(mean, std)``
  (``np.random.default_rng(--seed)``), each scored by the mean utilization of sequences
  ``0..--episodes-1`` of the preset's generator (item seed 0, the same sequences every time);
  the best ``--elite`` give the next mean and std (+1, so it never collapses);
- after ``--rounds`` rounds: the best vector seen, and the last mean, are evaluated on
  ``--val-episodes`` held-out sequences (item seed 10000).

The defaults with ``--cut-order height`` are the search that gave
:data:`tibin.heuristics.FLAT_WEIGHTS` (``zhao2021-cut1`` cuts with random ties, the order that
preset had before its ``layer`` order was found; ``corners`` selection, 32 actions, 24 x 12
evaluations of 300 episodes, 4-10 minutes on 2 cores); its best vector, rounded to 2
decimals, is printed in that form. The search is
deterministic: a rerun prints the same weights. JSON (every round, the best, the validation)
goes to ``--out``, atomically.

Usage::

    python benchmarks/tune_grid_score.py --cut-order height    # the search behind grid-flat
    python benchmarks/tune_grid_score.py --preset paper-m2 --grid-selection corners --grid-actions 128
    python benchmarks/tune_grid_score.py --quick               # smoke run (seconds)
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

# _machine is beside this script and sets up the checkout
from _machine import add_outputs, args_record, check_outputs

from tibin._io import write_json_atomic
from tibin.evaluate import evaluate, summary
from tibin.heuristics import GridScore
from tibin.items import CUT_ORDERS, get_preset

#: the features searched over (the others weigh 0: feasible is 1 for every candidate taken,
#: the item sizes are the same for every candidate without rotation)
NAMES = (
    "x",
    "y",
    "z",
    "waste",
    "residual_class",
    "residual_waste",
    "score",
    "rank",
    "gap_change",
    "bump_change",
)
START_MEAN = (1.0, 0.1, 10.0, 50.0, 0.0, 0.0, 0.0, 0.0, 50.0, 50.0)
START_STD = (5.0, 5.0, 20.0, 50.0, 20.0, 20.0, 20.0, 20.0, 50.0, 50.0)
TRAIN_SEED, VAL_SEED = 0, 10_000


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="zhao2021-cut1")
    ap.add_argument(
        "--cut-order",
        choices=CUT_ORDERS,
        default=None,
        help="the piece order of a cut preset's generator (default: the preset's own)",
    )
    ap.add_argument("--grid-selection", default="corners")
    ap.add_argument("--grid-actions", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=300, help="training sequences per evaluation")
    ap.add_argument("--val-episodes", type=int, default=500)
    ap.add_argument("--samples", type=int, default=24)
    ap.add_argument("--elite", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0, help="seed of the search's draws")
    ap.add_argument("--bins", type=int, default=200, help="episodes packed in parallel")
    ap.add_argument("--quick", action="store_true", help="2 rounds of 4 samples on 20 episodes")
    add_outputs(ap, Path("benchmarks/results/tune_grid_score.json"))
    args = ap.parse_args(argv)
    check_outputs(args, ap)
    if args.quick:
        args.episodes, args.val_episodes, args.samples, args.elite, args.rounds = 20, 20, 4, 2, 2
    if not 1 <= args.elite <= args.samples:
        ap.error("--elite must be between 1 and --samples")

    from tibin.engine import init_taichi

    init_taichi("cpu")
    preset = get_preset(args.preset)
    if args.cut_order is not None:
        if preset.generator != "cut":
            ap.error(f"--cut-order: preset {args.preset} is not a cut preset")
        preset = replace(preset, cut_order=args.cut_order)
    spec = preset.spec()
    train_src, val_src = preset.make_source(TRAIN_SEED, spec=spec), preset.make_source(VAL_SEED, spec=spec)

    def score(vec, source, n: int) -> float:
        policy = GridScore(dict(zip(NAMES, vec.tolist())), args.grid_actions, args.grid_selection)
        res = evaluate(spec, source, policy, list(range(n)), num_bins=min(n, args.bins))
        return 100 * summary([e.utilization for e in res.episodes])["average"]

    rng = np.random.default_rng(args.seed)
    mean, std = np.array(START_MEAN), np.array(START_STD)
    t0 = time.perf_counter()
    best_fit, best = score(mean, train_src, args.episodes), mean.copy()
    print(f"start: {best_fit:.2f} % on {args.episodes} episodes of {args.preset}", flush=True)
    rounds = []
    for r in range(args.rounds):
        pop = mean + std * rng.standard_normal((args.samples, len(NAMES)))
        fit = np.array([score(p, train_src, args.episodes) for p in pop])
        elite = pop[np.argsort(-fit, kind="stable")[: args.elite]]
        mean, std = elite.mean(axis=0), elite.std(axis=0) + 1.0
        if fit.max() > best_fit:
            best_fit, best = float(fit.max()), pop[int(fit.argmax())].copy()
        rounds.append({"round": r, "max": float(fit.max()), "mean": float(fit.mean()), "best": best_fit})
        print(f"round {r}: max {fit.max():.2f} mean {fit.mean():.2f} best {best_fit:.2f}", flush=True)
    rounded = {n: round(float(v), 2) for n, v in zip(NAMES, best)}
    val_best = score(np.array(list(rounded.values())), val_src, args.val_episodes)
    val_start = score(np.array(START_MEAN), val_src, args.val_episodes)
    print(
        f"held-out ({args.val_episodes} episodes, item seed {VAL_SEED}): "
        f"best {val_best:.2f} %, start {val_start:.2f} %"
    )
    print("weights = {" + ", ".join(f'"{n}": {v}' for n, v in rounded.items()) + "}")
    result = {
        "args": args_record(args),
        "names": list(NAMES),
        "rounds": rounds,
        "train_best": best_fit,
        "weights": rounded,
        "held_out": {"best": val_best, "start": val_start, "episodes": args.val_episodes, "seed": VAL_SEED},
        "seconds": time.perf_counter() - t0,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
