"""What one step of online policy improvement is worth: the agent's choice checked by rollouts.

    python benchmarks/rollout_improvement.py --policy pretrained:pct-stable --top-k 4 --futures 64 \
        --episodes 40

At each item, the agent's ``--top-k`` most likely feasible candidates are each placed in
``--futures`` copies of the bin; copy ``j`` of every candidate is then finished by the greedy
agent on the same sampled future ``j`` (items drawn from the setting's own generator with
``--future-seed``, as many as are left of the sequence), and the candidate whose copies place the
most volume on average is placed. This is Bertsekas' rollout algorithm: with exact averages it
packs at least as well as the agent it rolls out. Unlike ``clairvoyant_beam.py`` it is online:
it knows the current item and the item distribution, not the items to come, so what it gains
over the agent is what a better policy could gain without foresight (and what distilling such
a search into the agent could teach it). It is not a 2 ms policy: each decision steps
``top-k x futures`` bins to the end of the episode.

``--top-k 1`` is the greedy agent itself (checked against ``tibin.evaluate`` in
``tests/test_rollout_improvement.py``). Each future is drawn for its episode and item only
(``--future-seed``, sequence ``episode * 1000 + item``), so the results do not depend on
``--workers``, which splits the episodes over processes.

``--min-gain P`` leaves the agent's first choice unless the best candidate beats it by more than
``P`` points on the futures. ``--follow RUN`` places an earlier run's placements and values its
decisions on this run's futures: how often two searches choose alike, and what the first run's
changes gain on independent futures (``label_agreement``). Each episode's row records its
decisions, the labels of ``scripts/distill_rollouts.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _machine import add_outputs, args_record, check_outputs, grid_agent, load_average, run_record

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "rollout_improvement.json"
#: futures of episode ``e``'s item ``t`` are the generator's sequences from ``(e * STRIDE + t) * futures``
#: on: each of an episode's first STRIDE items gets futures of its own (a pct bin closes after about 30)
STRIDE = 1000
#: items of each future drawn at first (a pct bin closes after about 30); more when a rollout needs them
FUTURE_BLOCK = 64


def draw_futures(source, first: int, futures: int, n: int, top_k: int):
    """``(ahead (top_k * futures, n, 3), length (top_k * futures,))``: the first ``n`` items of
    ``source``'s sequences ``first .. first + futures - 1`` (padded with ones past a shorter
    one's end), future ``j`` in rows ``k * futures + j``, and how many of them each has (``n``
    for one that may go on). A sequence is drawn only as far as a rollout may need
    (``prefix``), not to its full length (1,001 items on ``pct``)."""
    ahead = np.ones((futures, n, 3), dtype=np.int32)
    length = np.zeros(futures, dtype=np.int64)
    for j in range(futures):
        drawn = source.prefix(first + j, n)
        ahead[j, : len(drawn)], length[j] = drawn, len(drawn)
    return torch.as_tensor(np.tile(ahead, (top_k, 1, 1))), torch.as_tensor(np.tile(length, top_k))


@torch.no_grad()
def rollout_episode(
    main,
    roll,
    agent,
    sequence,
    future_source,
    episode: int,
    top_k: int,
    futures: int,
    record=None,
    follow=None,
    min_gain: float = 0.0,
):
    """``(placements (n, 3), changed)``: the ``(x, y, orientation)`` of each placed item of
    ``sequence`` (``(N, 3)``) until one fits nowhere, and how many of them the rollouts moved away
    from the agent's first choice. ``agent`` is a greedy grid-action
    :class:`~tibin.policy.agent.PPOPolicy`. ``main`` holds 1 bin, ``roll`` ``top_k x futures`` bins, both
    with the agent's grid actions enabled. ``record`` (a list) gets, for each decision the
    rollouts made, ``(item index, candidates, mean volume placed after each)``. ``follow``
    (``(n, 3)`` placements of an earlier run) places item ``t`` at ``follow[t]`` whatever the
    rollouts choose, up to its end: the same decisions valued on other futures. ``min_gain``
    (cells): the best candidate replaces the agent's first choice only if its mean beats the
    first's by more than this (``--min-gain`` in points); the record keeps every mean."""
    from tibin.policy.agent import grid_logits

    R = top_k * futures
    main.reset()
    placements, changed = [], 0
    items = np.asarray(sequence, dtype=np.int32)
    for t, item in enumerate(items if follow is None else items[: len(follow)]):
        current = torch.as_tensor(item[None])
        main.show(current, None, candidates=False)
        count = int(main.show_grid()[0])
        if count == 0:
            break
        if t >= STRIDE:
            raise ValueError(
                f"episode {episode} placed {STRIDE} items: the futures of its next ones would repeat"
            )
        scores, _, feasible = grid_logits(agent.model, main)
        ok = (feasible[0] > 0) & (torch.arange(scores.shape[1]) < count)
        order = torch.argsort(torch.where(ok, scores[0], -torch.inf), descending=True, stable=True)
        cands = order[: min(top_k, int(ok.sum()))]
        choice = cands[0]
        if len(cands) > 1:
            roll.load_state_dict(main.state_dict(grid=False), bins=torch.zeros(R, dtype=torch.long))
            roll.show(current.repeat(R, 1), None, candidates=False)
            roll.show_grid()
            tried = torch.cat([cands, cands[:1].repeat(top_k - len(cands))]).repeat_interleave(futures)
            roll.place_at(roll.grid_targets(tried)[0])
            left = len(sequence) - t - 1
            first = (episode * STRIDE + t) * futures
            ahead, length = draw_futures(future_source, first, futures, min(left, FUTURE_BLOCK), top_k)
            volume = torch.zeros(R, dtype=torch.float64)
            live = torch.ones(R, dtype=torch.bool)
            for s in range(left):
                if s == ahead.shape[1]:  # past the items drawn so far: draw twice as many
                    ahead, length = draw_futures(future_source, first, futures, min(left, 2 * s), top_k)
                live &= s < length
                roll.show(ahead[:, s], live, candidates=False)
                decision = agent.act(roll, live)  # the greedy agent, as tibin.evaluate runs it
                live &= ~decision.closed
                if not live.any():
                    break
                roll.place_at(decision.targets, live)
                volume += torch.where(live, ahead[:, s].prod(dim=1), 0).double()
            means = volume.view(top_k, futures).mean(dim=1)[: len(cands)]
            best = int(means.argmax())
            choice = cands[best if means[best] - means[0] > min_gain else 0]
            if record is not None:
                record.append((t, cands.tolist(), means.tolist()))
            changed += int(choice != cands[0])
        target, _ = main.grid_targets(choice.view(1))
        if follow is not None:
            target = torch.as_tensor(np.asarray(follow[t], dtype=np.int32)[None])
        main.place_at(target)
        placements.append(target[0].tolist())
    return np.asarray(placements, dtype=np.int32).reshape(-1, 3), changed


def _run(job: dict) -> list[dict]:
    """Worker: the episodes ``job['episodes']`` (one process's share)."""
    from tibin.engine import PackingEngine
    from tibin.policies import make_policy
    from tibin.setting import resolve_setting

    torch.set_num_threads(1)
    setting = resolve_setting(preset=job["preset"], support_rule=job["support"], seed=job["seed"])
    spec = setting.spec
    policy = make_policy(job["policy"], spec)
    grid, selection = policy.grid_options
    futures = setting.source.reseeded(job["future_seed"])
    main = PackingEngine(spec, 1)
    main.enable_grid(grid, selection)
    roll = PackingEngine(spec, job["top_k"] * job["futures"])
    roll.enable_grid(grid, selection)
    rows = []
    for e in job["episodes"]:
        seq = np.asarray(setting.source.sequence(e))
        t0, decisions = time.perf_counter(), []
        follow = job["follow"][str(e)] if job.get("follow") else None
        min_gain = job["min_gain"] * spec.volume / 100  # points -> cells
        placed, changed = rollout_episode(
            main, roll, policy, seq, futures, e, job["top_k"], job["futures"], decisions, follow, min_gain
        )
        n = len(placed)
        rows.append(
            {
                "episode": e,
                "utilization": 100 * float(np.prod(seq[:n], axis=1).sum()) / spec.volume,
                "items": n,
                "changed": changed,
                "seconds": time.perf_counter() - t0,
                "placements": placed.tolist(),
                # each decision the rollouts made: [item index, the agent's candidates in its order,
                # the mean volume (cells) placed after each]: what scripts/distill_rollouts.py learns
                "decisions": [[t, c, v] for t, c, v in decisions],
            }
        )
        print(f"episode {e}: {rows[-1]['utilization']:.1f} %, {changed}/{n} changed", flush=True)
    return rows


def read_followed(ap, args, episodes) -> dict:
    """The episodes (``{episode: row}``) of the ``--follow`` results file that lie in ``episodes``;
    ``ap.error`` (one line) for a file that is not such a record or was made otherwise (another
    agent, setting, item seed or top-k, or the same futures)."""
    import json

    try:
        data = json.loads(args.follow.read_text())
        made = data["args"]
        rows = {int(r["episode"]): r for r in data["episodes"] if "decisions" in r}
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError):
        ap.error(f"--follow {args.follow}: not a readable rollout_improvement.py results file with decisions")
    for key in ("policy", "preset", "support", "seed", "top_k"):
        if made.get(key) != getattr(args, key):
            ap.error(
                f"--follow {args.follow}: made with --{key.replace('_', '-')} {made.get(key)}, "
                f"not {getattr(args, key)}"
            )
    if made.get("future_seed") == args.future_seed:
        ap.error(f"--follow {args.follow}: made with the same --future-seed {args.future_seed}: give another")
    mine = {e: rows[e] for e in episodes if e in rows}
    if not mine:
        ap.error(f"--follow {args.follow}: none of episodes {episodes[0]}..{episodes[-1]} is in it")
    return mine


def label_agreement(rows, followed: dict, volume: int) -> dict:
    """How alike two searches value the same decisions (``rows``: this run's, which followed
    ``followed``'s placements): the share where both choose the same candidate, and for each
    candidate after the agent's first, its value gap to the first (points) in both runs: the
    spread of the true gaps (``signal_sd_points``, the covariance of the two estimates) and the
    noise of one estimate (``noise_sd_points``, half the variance of their difference); and the
    followed run's changed choices (its best candidate not the agent's first), their gain over
    the agent's first by the followed run's own values (``claimed_gain_points``, chosen on them:
    biased up by its noise) and by this run's (``confirmed_gain_points`` and its standard error:
    unbiased)."""
    from tibin.evaluate import mean_and_se

    same, a, b, claimed, confirmed = [], [], [], [], []
    for row in rows:
        theirs = {t: (c, v) for t, c, v in followed[row["episode"]]["decisions"]}
        for t, cands, values in row["decisions"]:
            if t not in theirs or theirs[t][0] != cands:  # an agent changed under the same name
                raise ValueError(
                    f"episode {row['episode']}, item {t}: the followed run's agent had other candidates"
                )
            other = theirs[t][1]
            same.append(int(np.argmax(values)) == int(np.argmax(other)))
            chosen = int(np.argmax(other))
            if chosen:
                claimed.append(100 * (other[chosen] - other[0]) / volume)
                confirmed.append(100 * (values[chosen] - values[0]) / volume)
            for k in range(1, len(cands)):
                a.append(100 * (values[k] - values[0]) / volume)
                b.append(100 * (other[k] - other[0]) / volume)
    a, b = np.asarray(a), np.asarray(b)
    many = len(a) > 1
    gain, gain_se = mean_and_se(confirmed) if confirmed else (None, None)
    return {
        "changed": len(claimed),
        "claimed_gain_points": float(np.mean(claimed)) if claimed else None,
        "confirmed_gain_points": gain,
        "confirmed_gain_se": gain_se if gain_se is not None and np.isfinite(gain_se) else None,
        "decisions": len(same),
        "same_choice": float(np.mean(same)) if same else None,
        "signal_sd_points": float(np.sqrt(max(np.cov(a, b)[0, 1], 0))) if many else None,
        "noise_sd_points": float(np.sqrt(np.var(a - b, ddof=1) / 2)) if many else None,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="pretrained:pct-stable", help="a grid-action agent")
    ap.add_argument("--preset", default="pct")
    ap.add_argument("--support", default="stable", help="support rule (stable)")
    ap.add_argument("--top-k", type=int, default=4, help="the agent's candidates the rollouts compare (4)")
    ap.add_argument("--futures", type=int, default=64, help="sampled futures per candidate (64)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--first", type=int, default=0, help="first episode (0)")
    ap.add_argument("--seed", type=int, default=30000, help="item seed of the episodes (30000)")
    ap.add_argument("--future-seed", type=int, default=777, help="item seed of the sampled futures (777)")
    ap.add_argument("--workers", type=int, default=1, help="processes that split the episodes (1)")
    ap.add_argument(
        "--min-gain",
        type=float,
        default=0.0,
        help="points of the container's volume by which the best candidate must beat the agent's "
        "first choice on the futures to replace it (0: any gain)",
    )
    ap.add_argument(
        "--follow",
        type=Path,
        help="a previous run's results: place its placements and value its decisions on this run's "
        "futures (--future-seed), to measure how often two searches choose alike",
    )
    add_outputs(ap, DEFAULT_OUT)
    args = ap.parse_args(argv)
    check_outputs(args, ap)
    for name in ("top_k", "futures", "episodes", "workers"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.first < 0:
        ap.error(f"--first must be >= 0, got {args.first}")
    if not (np.isfinite(args.min_gain) and args.min_gain >= 0):
        ap.error(f"--min-gain must be a finite number >= 0, got {args.min_gain}")
    if args.future_seed == args.seed:
        ap.error("--future-seed must differ from --seed (the futures would be the episodes themselves)")
    from tibin._io import write_json_atomic
    from tibin.evaluate import evaluate, mean_and_se

    setting, policy = grid_agent(ap, args)
    episodes = list(range(args.first, args.first + args.episodes))
    base = {
        k: getattr(args, k)
        for k in ("policy", "preset", "support", "seed", "future_seed", "top_k", "futures", "min_gain")
    }
    followed = None
    if args.follow is not None:
        followed = read_followed(ap, args, episodes)
        episodes = sorted(followed)
        base["follow"] = {str(e): followed[e]["placements"] for e in episodes}
    jobs = [
        {**base, "episodes": part.tolist()} for part in np.array_split(episodes, args.workers) if len(part)
    ]
    start_load, t0 = load_average(), time.perf_counter()
    try:
        if len(jobs) == 1:
            rows = _run(jobs[0])
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(len(jobs)) as pool:
                rows = [r for part in pool.map(_run, jobs) for r in part]
    except ValueError as exc:  # an episode too long for its futures (a worker's raises here too)
        ap.error(str(exc))
    seconds = time.perf_counter() - t0
    res = evaluate(setting.spec, setting.source, policy, episodes, num_bins=min(len(episodes), 250))
    agent = np.asarray([100 * e.utilization for e in res.episodes])
    util = np.asarray([r["utilization"] for r in rows])
    paired, se = mean_and_se(util - agent)
    changed = sum(r["changed"] for r in rows) / max(sum(r["items"] for r in rows), 1)
    print(f"\n{args.policy} on {args.preset} under {setting.spec.support_rule}, episodes {episodes[0]}..")
    gate = f", changed only when {args.min_gain:g} points better" if args.min_gain else ""
    print(f"{episodes[-1]} of seed {args.seed}: top {args.top_k} candidates x {args.futures} futures{gate}\n")
    print("| policy | utilization | paired with the agent | decisions changed | s per episode |")
    print("| --- | ---: | --- | ---: | ---: |")
    print(f"| the agent | {agent.mean():.2f} % | | | |")
    print(
        f"| rollouts | {util.mean():.2f} % | {paired:+.2f} +- {se:.2f} | {100 * changed:.1f} % | "
        f"{np.mean([r['seconds'] for r in rows]):.1f} |"
    )
    agreement = None
    if followed is not None:
        try:
            agreement = label_agreement(rows, followed, setting.spec.volume)
        except ValueError as exc:
            ap.error(str(exc))
    if agreement is not None and agreement["noise_sd_points"] is not None:
        print(
            f"\nthe same {agreement['decisions']} decisions valued on two sets of futures: the same choice "
            f"in {100 * agreement['same_choice']:.1f} %; a candidate's value gap to the agent's first "
            f"choice spreads by {agreement['signal_sd_points']:.2f} points between candidates, its "
            f"estimate's noise is {agreement['noise_sd_points']:.2f} points"
        )
        if agreement["confirmed_gain_se"] is not None:
            print(
                f"the followed run's {agreement['changed']} changed choices gain "
                f"{agreement['claimed_gain_points']:+.3f} points over the agent's first by its own "
                f"futures, {agreement['confirmed_gain_points']:+.3f} +- {agreement['confirmed_gain_se']:.3f} "
                "on these"
            )
    command = "python benchmarks/rollout_improvement.py " + " ".join(sys.argv[1:] if argv is None else argv)
    write_json_atomic(
        args.out,
        {
            **run_record(start_load, command),
            "args": args_record(args),
            "support_rule": setting.spec.support_rule,
            "seconds": seconds,
            "agent_utilization": agent.tolist(),
            "utilization": util.tolist(),
            "paired": paired,
            "paired_se": se if np.isfinite(se) else None,
            "changed_share": changed,
            "follow": agreement,
            "episodes": rows,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
