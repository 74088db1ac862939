"""Distil the rollout search into a grid-action agent: fine-tune it to take the choices that
``benchmarks/rollout_improvement.py`` made (an experiment; one step of approximate policy iteration).

    python benchmarks/rollout_improvement.py --seed 50000 --episodes 200 --out labels.json
    python scripts/distill_rollouts.py --labels labels.json --init-from pretrained:pct-stable

The labels are the rollout search's recorded decisions (``episodes[*].decisions``: at item
``t``, the agent's top-k candidates and the mean volume the greedy agent placed after each over
the sampled futures). Each labelled episode is replayed in the engine from its item sequence
(the labels' preset, support rule and item seed) and its recorded placements; at each decision
the bin, the item, the candidates' action features and their feasibility are kept, and the
placement is checked against the candidate the search took (so labels made with other grid
candidates, another setting or another item seed are refused instead of learned wrongly). The
search's choices depend only on what the agent sees (the bin, the item, the item distribution),
unlike a clairvoyant search's, so an agent can learn them.

The agent (``--init-from``; the same grid candidates as the labels') is then trained by
cross-entropy: towards the search's choice (``--temperature`` unset), or towards a softmax of the
candidates' values in utilization points (``--temperature T``). ``--validation-share`` of the
labelled episodes are kept out of training; each epoch prints how often the agent's first choice
is the search's there. The rolled-out policy's utilization is what counts: at the end the greedy
student and the start pack ``--eval-episodes`` episodes of ``--eval-seed`` (which the labels'
seed must not be), paired. ``final.pt`` (atomically, loads as ``checkpoint:``), ``progress.csv``
and ``summary.json`` go to ``--out-dir``. The student may label the next round
(``rollout_improvement.py --policy checkpoint:OUT/final.pt``): approximate policy iteration.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402

from tibin._io import check_writable, run_cli, write_json_atomic  # noqa: E402
from tibin.engine import PackingEngine  # noqa: E402
from tibin.evaluate import evaluate, paired_difference  # noqa: E402
from tibin.policy.agent import PPOPolicy, grid_logits  # noqa: E402
from tibin.policy.checkpoint import (  # noqa: E402
    agent_checkpoint,
    build_model,
    grid_fine_tune_args,
    init_model_from,
    save_checkpoint,
)
from tibin.setting import resolve_setting  # noqa: E402

#: bins replayed at once
REPLAY_BINS = 256


@dataclass
class Args:
    labels: tuple[str, ...]
    """JSON files of ``benchmarks/rollout_improvement.py`` (one setting; episodes may not repeat)"""
    init_from: str = "pretrained:pct-stable"
    """the agent to fine-tune: ``checkpoint:PATH`` or ``pretrained:NAME`` of a grid-action agent"""
    out_dir: str = "runs/distill"
    """folder of progress.csv, summary.json and final.pt (must not hold a previous run)"""
    epochs: int = 3
    """passes over the training states"""
    learning_rate: float = 1e-4
    """Adam learning rate (constant)"""
    minibatch_size: int = 1024
    """states per minibatch"""
    temperature: float | None = None
    """unset: learn the search's choice; else soft targets, a softmax of the candidates' values
    (utilization points) at this temperature"""
    validation_share: float = 0.1
    """share of the labelled episodes kept out of training (the last ones)"""
    eval_episodes: int = 1000
    """episodes the student and the start pack at the end, paired (0: none)"""
    eval_seed: int = 40_000
    """item seed of those episodes (the labels' must differ)"""
    seed: int = 0
    """seed of torch (the minibatch order)"""
    torch_threads: int = 1
    """torch intra-op threads"""


def check_args(args: Args) -> None:
    """ValueError (one line naming the option) for a value this script cannot use."""
    if not args.labels:
        raise ValueError("--labels: give at least one rollout_improvement.py JSON file")
    for name, low in (("epochs", 1), ("minibatch_size", 1), ("eval_episodes", 0), ("torch_threads", 1)):
        if getattr(args, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    if not (np.isfinite(args.learning_rate) and args.learning_rate >= 0):
        raise ValueError(f"--learning-rate must be finite and >= 0, got {args.learning_rate}")
    if args.temperature is not None and not (np.isfinite(args.temperature) and args.temperature > 0):
        raise ValueError(f"--temperature must be a finite number > 0, got {args.temperature}")
    if not 0 <= args.validation_share < 1:
        raise ValueError(f"--validation-share must be in [0, 1), got {args.validation_share}")


def _valid_row(row) -> bool:
    """An episode row as rollout_improvement.py writes it: ``episode`` (int >= 0), ``placements``
    (``(n, 3)`` ints) and ``decisions`` (``[t < n, candidates (ints), values (one per candidate)]``)."""
    try:
        placed = np.asarray(row["placements"])
        if placed.size and (placed.ndim != 2 or placed.shape[1] != 3 or placed.dtype.kind not in "iu"):
            return False
        for t, cands, values in row["decisions"]:
            ok = isinstance(t, int) and 0 <= t < len(placed) and 0 < len(cands) == len(values)
            if not (ok and all(isinstance(c, int) for c in cands)):
                return False
            if not all(isinstance(v, (int, float)) and np.isfinite(v) for v in values):
                return False
        return isinstance(row["episode"], int) and row["episode"] >= 0
    except (TypeError, ValueError):
        return False


def read_labels(paths) -> tuple[dict, list[dict]]:
    """``(setting, episodes)``: the labels' ``preset``, ``support`` and ``seed`` (one for all
    files) and each labelled episode (``episode``, ``placements``, ``decisions``). One-line
    ValueError for a file that is not such a record, mixes settings, or repeats an episode."""
    setting, episodes, seen = None, [], {}
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
            args = data["args"]
            mine = {k: args[k] for k in ("preset", "support", "seed")}
            rows = data["episodes"]
            if not all(_valid_row(row) for row in rows):
                raise TypeError
        except FileNotFoundError:
            raise ValueError(f"--labels {path}: no such file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(
                f"--labels {path}: not a readable JSON file ({exc.__class__.__name__})"
            ) from None
        except (KeyError, TypeError):
            raise ValueError(
                f"--labels {path}: not a rollout_improvement.py record with its decisions "
                "(args, episodes[*].placements / decisions)"
            ) from None
        if setting is None:
            setting = mine
        elif mine != setting:
            raise ValueError(f"--labels {path}: labels of {mine}, the first file's are of {setting}")
        for row in rows:
            e = int(row["episode"])
            if e in seen:
                raise ValueError(f"--labels: episode {e} is in {seen[e]} and in {path}")
            seen[e] = path
            episodes.append(row)
    return setting, episodes


@torch.no_grad()
def replay(engine, model, sequences, episodes, volume: float, temperature: float | None) -> dict:
    """The labelled states of ``episodes`` (their ``placements`` and ``decisions``; ``sequences``
    their items) replayed in ``engine`` (as many bins as episodes, grid actions enabled):
    ``heights (N, L, W)``, ``item (N, 3)``, ``features (N, K, F)``, ``feasible (N, K)``, ``target
    (N, K)`` (the distribution learned), ``label (N,)`` (the search's choice), ``episode (N,)``.
    ValueError where a recorded placement is not the candidate its decision took."""
    B = len(episodes)
    engine.reset(torch.ones(B, dtype=torch.bool))
    placed = [np.asarray(e["placements"], dtype=np.int32).reshape(-1, 3) for e in episodes]
    by_step = [{int(t): (c, v) for t, c, v in e["decisions"]} for e in episodes]
    lengths = torch.tensor([len(p) for p in placed])
    K = engine.grid_actions
    keys = ("heights", "item", "features", "feasible", "target", "label", "episode")
    out: dict[str, list] = {k: [] for k in keys}
    for t in range(int(lengths.max()) if B else 0):
        live = t < lengths
        items = torch.as_tensor(np.stack([s[min(t, len(s) - 1)] for s in sequences]).astype(np.int32))
        engine.show(items, live)
        engine.show_grid(live)
        rows = [b for b in range(B) if live[b] and t in by_step[b]]
        if rows:
            _, features, feasible = grid_logits(model, engine)
            labels = torch.zeros(B, dtype=torch.long)
            for b in rows:
                cands, values = by_step[b][t]
                labels[b] = int(cands[int(np.argmax(values))])
                if not (min(cands) >= 0 and max(cands) < K) or feasible[b, labels[b]] <= 0:
                    raise ValueError(
                        f"episode {episodes[b]['episode']}, item {t}: the labelled candidate "
                        f"{int(labels[b])} is not a feasible grid candidate here (other grid candidates, "
                        "setting or items?)"
                    )
            targets, _ = engine.grid_targets(labels)
            for b in rows:
                cands, values = by_step[b][t]
                if targets[b].tolist() != placed[b][t].tolist():
                    raise ValueError(
                        f"episode {episodes[b]['episode']}, item {t}: the recorded placement "
                        f"{placed[b][t].tolist()} is not candidate {int(labels[b])} "
                        f"({targets[b].tolist()}): labels of other grid candidates, setting or items"
                    )
                dist = torch.zeros(K, dtype=torch.float64)
                if temperature is None:
                    dist[labels[b]] = 1.0
                else:  # values in cells -> utilization points
                    values = torch.as_tensor(values, dtype=torch.float64)
                    dist[torch.as_tensor(cands)] = torch.softmax(100 * values / volume / temperature, dim=0)
                for key, value in (
                    ("heights", engine.state.heights[b]),
                    ("item", engine.items[b]),
                    ("features", features[b]),
                    ("feasible", feasible[b]),
                    ("target", dist.float()),
                    ("label", labels[b]),
                    ("episode", torch.tensor(int(episodes[b]["episode"]))),
                ):
                    out[key].append(value.clone())
        try:  # a bin past its placements (or with none) is masked off: any target will do
            at = [p[min(t, len(p) - 1)] if len(p) else np.zeros(3, np.int32) for p in placed]
            engine.place_at(torch.as_tensor(np.stack(at)), live)
        except ValueError:
            raise ValueError(
                f"item {t} of episodes {[e['episode'] for e in episodes]}: a recorded placement is "
                "infeasible in the labels' setting (other items, rule or edited labels?)"
            ) from None
    return {k: torch.stack(v) if v else torch.zeros(0) for k, v in out.items()}


def agreement(model, states: dict, batch: int = 4096) -> float:
    """Share of ``states`` where ``model``'s first choice is the search's."""
    if len(states["label"]) == 0:
        return float("nan")
    hits = 0
    with torch.no_grad():
        for s in range(0, len(states["label"]), batch):
            obs = [states[k][s : s + batch] for k in ("heights", "item", "features", "feasible")]
            logits, _ = model(*obs, masked=True)
            hits += int((logits.argmax(dim=1) == states["label"][s : s + batch]).sum())
    return hits / len(states["label"])


def train(args: Args) -> dict:
    check_args(args)
    out = Path(args.out_dir)
    if (out / "progress.csv").exists():
        raise ValueError(f"{out} holds a previous run (progress.csv): give another --out-dir")
    check_writable(
        out, "--out-dir", folder=True, files=("progress.csv", "summary.json", "final.pt"), inputs=args.labels
    )
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    found, episodes = read_labels(args.labels)
    if int(found["seed"]) == args.eval_seed:
        raise ValueError(f"--eval-seed {args.eval_seed} is the labels' item seed: evaluate on other episodes")
    setting = resolve_setting(preset=found["preset"], support_rule=found["support"], seed=int(found["seed"]))
    spec = setting.spec
    run_args, saved = grid_fine_tune_args(args.init_from, spec, found["preset"])
    run_args["distilled_from"] = [os.fspath(p) for p in args.labels]
    model = build_model(run_args, spec.container_dims)
    init_model_from(model, args.init_from, spec, run_args, saved)
    start = PPOPolicy.from_checkpoint(args.init_from, spec)
    grid_options = (int(run_args["grid_actions"]), run_args["grid_selection"])

    t0 = time.perf_counter()
    engine = PackingEngine(spec, min(len(episodes), REPLAY_BINS))
    parts = []
    for s in range(0, len(episodes), REPLAY_BINS):
        chunk = episodes[s : s + REPLAY_BINS]
        if len(chunk) != engine.num_bins:
            engine = PackingEngine(spec, len(chunk))
        engine.enable_grid(*grid_options)
        sequences = [np.asarray(setting.source.sequence(int(e["episode"]))) for e in chunk]
        parts.append(replay(engine, model.eval(), sequences, chunk, spec.volume, args.temperature))
    parts = [p for p in parts if len(p["label"])]
    if not parts:
        raise ValueError("--labels: the files hold no decisions to learn (--top-k 1, or no rollouts)")
    states = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    order = sorted({int(e["episode"]) for e in episodes})
    held = (
        set(order[len(order) - int(round(args.validation_share * len(order))) :])
        if args.validation_share
        else set()
    )
    is_val = torch.tensor([int(e) in held for e in states["episode"]])
    train_set = {k: v[~is_val] for k, v in states.items()}
    val_set = {k: v[is_val] for k, v in states.items()}
    n = len(train_set["label"])
    if n == 0:
        raise ValueError("--validation-share leaves no labelled episode to train on")
    print(
        f"{len(states['label'])} labelled states of {len(episodes)} episodes replayed in "
        f"{time.perf_counter() - t0:.1f} s: {n} to train on, {len(val_set['label'])} kept out",
        flush=True,
    )

    out.mkdir(parents=True, exist_ok=True)
    model.eval()
    history = [[0, None, agreement(model, train_set), agreement(model, val_set)]]
    with open(out / "progress.csv", "w", newline="") as f:
        csv.writer(f).writerows([["epoch", "loss", "train_agreement", "validation_agreement"], history[0]])
    print(f"start: the search's choice first in {100 * history[0][3]:.1f} % of the kept-out states")
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5)
    for epoch in range(1, args.epochs + 1):
        model.train()
        losses = []
        perm = torch.randperm(n)
        for s in range(0, n, args.minibatch_size):
            mb = perm[s : s + args.minibatch_size]
            obs = [train_set[k][mb] for k in ("heights", "item", "features", "feasible")]
            logits, _ = model(*obs, masked=True)
            logp = torch.log_softmax(logits, dim=1).clamp_min(-1e4)  # masked candidates: -inf
            loss = -(train_set["target"][mb] * logp).sum(dim=1).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
        model.eval()
        history.append(
            [epoch, float(np.mean(losses)), agreement(model, train_set), agreement(model, val_set)]
        )
        print(
            f"epoch {epoch}: loss {history[-1][1]:.4f}, agreement {100 * history[-1][2]:.1f} % (training "
            f"states), {100 * history[-1][3]:.1f} % (kept out)",
            flush=True,
        )
        with open(out / "progress.csv", "a", newline="") as f:
            csv.writer(f).writerow(history[-1])
    final = save_checkpoint(out / "final.pt", agent_checkpoint(run_args, spec, setting.name, model.eval()))
    summary = {
        "args": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
        "states": len(states["label"]),
        "train_states": n,
        "episodes": len(episodes),
        "history": history,
    }
    if args.eval_episodes:
        held_out = resolve_setting(preset=found["preset"], support_rule=found["support"], seed=args.eval_seed)
        student = PPOPolicy.from_checkpoint(f"checkpoint:{final}", spec)
        indices = range(args.eval_episodes)
        bins = min(args.eval_episodes, 250)
        mine = evaluate(spec, held_out.source, student, indices, num_bins=bins)
        theirs = evaluate(spec, held_out.source, start, indices, num_bins=bins)
        diff, se = paired_difference(mine, theirs)
        summary.update(
            {
                "eval_utilization": 100 * float(np.mean([e.utilization for e in mine.episodes])),
                "start_utilization": 100 * float(np.mean([e.utilization for e in theirs.episodes])),
                "paired": diff,
                "paired_se": se if np.isfinite(se) else None,
            }
        )
        print(
            f"{args.eval_episodes} episodes of seed {args.eval_seed}: the student packs "
            f"{summary['eval_utilization']:.2f} %, the start {summary['start_utilization']:.2f} %, paired "
            f"{diff:+.2f} +- {se:.2f}"
        )
    write_json_atomic(out / "summary.json", summary, indent=1)
    return summary


def main(argv=None) -> int:
    def body() -> None:
        train(tyro.cli(Args, args=argv))  # tyro exits with 2 (its usage line printed) on bad flags

    return run_cli("distill_rollouts", body)


if __name__ == "__main__":
    sys.exit(main())
