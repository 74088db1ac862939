"""What knowing the whole sequence is worth: a beam search that sees every item in advance.

    python benchmarks/clairvoyant_beam.py --policy pretrained:pct-stable --widths 1 16 64 --episodes 100

Online, a placement is chosen knowing only the current item. Here the search knows the whole
sequence: it keeps ``W`` bins (the beam); at each item every beam bin tries each of its grid
candidates (``K`` per bin, the agent's), and the ``W`` children with the highest score survive,
where a child's score is its parent's plus the agent's log-probability of the candidate plus
``--room-weight`` times the candidate's ``room_share`` (the share of large boxes that would still
fit on a flat spot, ``tibin.reference.room_share``). An episode ends when no beam bin can place
the next item; its utilization is the deepest bin's (every surviving bin holds the same items).
Width 1 runs with room weight 0, so it is the greedy agent itself (checked against
``tibin.evaluate`` in ``tests/test_clairvoyant_beam.py``), and each width's paired difference
with it on the same episodes says how much more a packer with foresight and that much search
would pack. It is not an upper bound on the optimum (a wider or smarter search packs more),
but it sizes what an online agent can still gain: what the episodes end on is the future,
which it cannot see.

Cost: a width-``W`` episode steps ``W x K`` bins at once (14 s per ``pct`` episode at W = 64 on
one core).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _machine import add_outputs, args_record, check_outputs, grid_agent, load_average, run_record

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "clairvoyant_beam.json"


@torch.no_grad()
def beam_episode(engine, model, sequence, width: int, room_weight: float) -> tuple[int, np.ndarray]:
    """``(depth, paths)``: how many items of ``sequence`` (``(N, 3)``) the beam places, and the
    ``(S, depth, 3)`` targets ``(x, y, orientation)`` of the beam's ``S`` surviving bins, best
    first. ``engine`` holds ``width x K`` bins with ``K`` grid actions enabled."""
    from tibin.features import FEATURE_NAMES, NUM_FEATURES
    from tibin.policy.agent import grid_logits

    K = engine.grid_actions
    B = width * K
    rows = torch.arange(B, device=engine.device)
    engine.reset(torch.ones(B, dtype=torch.bool))
    beam = engine.state_dict(grid=False, bins=torch.zeros(width, dtype=torch.long))
    alive = torch.zeros(width, dtype=torch.bool)
    alive[0] = True  # the empty bin, once
    score = torch.zeros(width, dtype=torch.float64)
    slot = rows % K  # bin w * K + k tries its parent's candidate k
    path = torch.zeros((width, len(sequence), 3), dtype=torch.int32)  # each beam bin's targets
    for depth, item in enumerate(np.asarray(sequence, dtype=np.int32)):
        engine.load_state_dict(beam, bins=rows // K)  # bin w * K + k starts as beam bin w
        parent = alive.repeat_interleave(K)
        engine.show(torch.as_tensor(item).repeat(B, 1), parent)
        count = engine.show_grid(parent).long()
        # room_share (the last feature) only where the score weighs it
        logits, features, feasible = grid_logits(
            model, engine, num_features=NUM_FEATURES if room_weight else None
        )
        valid = parent & (slot < count) & (feasible[rows, slot] > 0)
        if not valid.any():
            return depth, path[alive, :depth].numpy()
        gain = torch.log_softmax(logits.double(), dim=1)[rows, slot]
        if room_weight:
            gain = gain + room_weight * features[rows, slot, FEATURE_NAMES.index("room_share")].double()
        child = torch.where(valid, score.repeat_interleave(K) + gain, -torch.inf)
        targets, _ = engine.grid_targets(slot)
        engine.place_at(targets, valid)
        top = torch.topk(child, width).indices
        alive, score = torch.isfinite(child[top]), child[top]
        beam = engine.state_dict(grid=False, bins=top)
        path = path.repeat_interleave(K, dim=0)[top]
        path[:, depth] = targets[top]
    return len(sequence), path[alive].numpy()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="pretrained:pct-stable", help="a grid-action agent")
    ap.add_argument("--preset", default="pct")
    ap.add_argument("--support", default="stable", help="support rule (stable)")
    ap.add_argument("--widths", type=int, nargs="+", default=[1, 16, 64], help="beam widths (1 16 64)")
    ap.add_argument("--room-weight", type=float, default=5.0, help="weight of room_share in the score (5)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=10000, help="item seed of the held-out episodes")
    add_outputs(ap, DEFAULT_OUT)
    args = ap.parse_args(argv)
    check_outputs(args, ap)
    if args.episodes < 1 or min(args.widths) < 1 or not np.isfinite(args.room_weight):
        ap.error("--episodes and --widths must be >= 1, --room-weight finite")
    from tibin._io import write_json_atomic
    from tibin.engine import PackingEngine
    from tibin.evaluate import mean_and_se

    setting, policy = grid_agent(ap, args)
    model, (grid, selection) = policy.model, policy.grid_options
    torch.set_num_threads(1)
    model.eval()
    spec = setting.spec
    sequences = [np.asarray(setting.source.sequence(e)) for e in range(args.episodes)]
    volumes = [np.cumsum(np.prod(s, axis=1)) for s in sequences]
    rows, start_load = [], load_average()
    command = "python benchmarks/clairvoyant_beam.py " + " ".join(sys.argv[1:] if argv is None else argv)
    for width in args.widths:
        engine = PackingEngine(spec, width * grid)
        engine.enable_grid(grid, selection)
        t0 = time.perf_counter()
        util = []
        for s, v in zip(sequences, volumes):
            depth, _ = beam_episode(engine, model, s, width, args.room_weight if width > 1 else 0.0)
            util.append(100 * (v[depth - 1] if depth else 0) / spec.volume)
        rows.append({"width": width, "utilization": util, "seconds": time.perf_counter() - t0})
        print(f"width {width}: {np.mean(util):.2f} %, {rows[-1]['seconds']:.0f} s", flush=True)
    greedy = np.asarray(rows[0]["utilization"])
    first = args.widths[0]
    print(f"\n{args.policy} on {args.preset} under {spec.support_rule}, {args.episodes} episodes of seed")
    print(f"{args.seed}, room weight {args.room_weight} (width 1: the agent alone)\n")
    print(f"| width | utilization | paired with width {first} |")
    print("| ---: | ---: | --- |")
    for r in rows:
        r["paired"], se = mean_and_se(np.asarray(r["utilization"]) - greedy)
        r["mean"], r["paired_se"] = float(np.mean(r["utilization"])), se if np.isfinite(se) else None
        print(f"| {r['width']} | {r['mean']:.2f} % | {r['paired']:+.2f} +- {se:.2f} |")
    write_json_atomic(
        args.out,
        {
            **run_record(start_load, command),
            "args": args_record(args),
            "support_rule": spec.support_rule,
            "rows": rows,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
