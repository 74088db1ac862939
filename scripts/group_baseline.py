"""Fine-tune a grid-action agent with a group baseline instead of a critic (an experiment).

    python scripts/group_baseline.py --init-from pretrained:pct-stable --preset pct --support stable

Each iteration packs ``--groups`` item sequences, each in ``--group-size`` bins at once (the
same items in the same order; the agent samples its placements, so the bins differ). An
episode's advantage is its utilization minus the mean of its group's (POMO-style: Kwon et al.,
NeurIPS 2020), given to each of its steps, normalised over the batch; then PPO's clipped
policy loss and an entropy bonus, ``--update-epochs`` passes. There is no critic: the spread
between sequences (lucky or unlucky items) cancels within a group, which the critic, seeing
only the current item, cannot predict. The baseline comes from the same sequence's samples; as the
mean includes the bin itself, the gradient is the unbiased one scaled by (K - 1) / K for
``K = --group-size`` (POMO's choice too). The agent still sees only the current item when it
decides.

Every ``--eval-interval`` iterations the greedy agent packs ``--eval-episodes`` held-out
episodes (``--eval-seed``), and the best so far is written to ``best.pt``; ``final.pt`` at the
end (also when ``--time-limit-s`` stops the run early); both are written atomically and load
like ``scripts/train_taichi.py``'s, on the CPU. One row per
iteration goes to ``progress.csv``. ``pretrained:pct-stable``'s last stage was trained with
this script's prototype (the same algorithm and settings): docs/experiments.md, its lineage.

On a GPU (``--device cuda --taichi-arch cuda``) the bins, the model and the steps stay on it;
the periodic evaluations run on the CPU. ``benchmarks/gpu_check.sh`` measures its steps/s there.
"""

from __future__ import annotations

import copy
import csv
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402

from tibin._io import check_writable, run_cli  # noqa: E402
from tibin.engine import PackingEngine, check_device  # noqa: E402
from tibin.evaluate import evaluate  # noqa: E402
from tibin.features import LEGACY_NUM_FEATURES, NUM_FEATURES  # noqa: E402
from tibin.memory import require_memory  # noqa: E402
from tibin.policy.agent import PPOPolicy, grid_logits  # noqa: E402
from tibin.policy.checkpoint import (  # noqa: E402
    agent_checkpoint,
    build_model,
    grid_fine_tune_args,
    init_model_from,
    save_checkpoint,
)
from tibin.policy.model import after_state_bytes  # noqa: E402
from tibin.setting import resolve_setting  # noqa: E402


@dataclass
class Args:
    init_from: str
    """the agent to start from: ``checkpoint:PATH`` or ``pretrained:NAME`` of a grid-action agent"""
    out_dir: str = "runs/group-baseline"
    """folder of progress.csv, best.pt and final.pt (must not hold a previous run)"""
    preset: str = "pct"
    """item preset (its container must be the agent's)"""
    support: Literal["partial", "stable", "full", "drl2021", "none"] | None = None
    """support rule (default: the preset's)"""
    groups: int = 128
    """item sequences per iteration"""
    group_size: int = 8
    """bins that pack each sequence (>= 2: the baseline is the others' mean)"""
    iterations: int = 400
    """iterations (each packs groups x group_size episodes, then updates)"""
    learning_rate: float = 2e-4
    """Adam learning rate (constant)"""
    update_epochs: int = 2
    """passes over each iteration's steps"""
    minibatch_size: int = 4096
    """steps per minibatch"""
    clip_coef: float = 0.2
    """PPO clip"""
    ent_coef: float = 0.003
    """entropy bonus"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    hidden: int | None = None
    """width of the model (default: the checkpoint's; a wider one starts from it, as --init-from:
    the first policy is the checkpoint's)"""
    attention: int | None = None
    """candidate attention blocks (default: the checkpoint's; more may be added, as --init-from)"""
    afterstate: int | None = None
    """width of the after-state view (default: the checkpoint's; one may be added to a checkpoint
    without it, its output starting at zero, as --init-from)"""
    num_features: int | None = None
    """action features the model reads (default: the checkpoint's; more may be added, their
    weights starting at zero, as --init-from: 16 adds ``room_share``)"""
    grid_actions: int | None = None
    """candidates per decision (default: the checkpoint's; a grid agent scores each candidate on
    its own, so it may be fine-tuned to another count, as --init-from: 64 keeps the ``corners``
    that 32 cut on ``pct``)"""
    eval_interval: int = 10
    """evaluate the greedy agent every N iterations (0: never)"""
    eval_episodes: int = 100
    """held-out episodes of each evaluation"""
    eval_seed: int = 30_000
    """item seed of the held-out episodes (not the training stream's)"""
    seed: int = 7
    """seed of torch and the training item stream"""
    torch_threads: int = 1
    """torch intra-op threads"""
    device: str = "cpu"
    """torch device of the model, the bins and the steps (cpu, cuda or cuda:N)"""
    taichi_arch: Literal["cpu", "cuda", "vulkan"] = "cpu"
    """Taichi backend of the bins: cpu, cuda (with --device cuda) or vulkan"""
    time_limit_s: float | None = None
    """stop after the first iteration that ends past this many seconds of training (then
    ``final.pt`` as at the end), for a machine lent for a fixed time"""


def group_advantages(utilization: np.ndarray, group_size: int) -> np.ndarray:
    """``(B,)`` each bin's utilization minus its group's mean (bins ``g * K .. g * K + K - 1``
    pack sequence ``g``)."""
    groups = np.asarray(utilization, dtype=np.float64).reshape(-1, group_size)
    return (groups - groups.mean(axis=1, keepdims=True)).reshape(-1)


@torch.no_grad()
def collect(engine, model, sequences, group_size: int, grid_options, spec) -> tuple[dict, np.ndarray]:
    """Pack ``sequences[b // group_size]`` in bin ``b`` until its item fits nowhere, sampling
    the agent's placements. Returns the steps (``heights (N, L, W)``, ``item (N, 3)``,
    ``features (N, A, F)``, ``feasible (N, A)``, ``action (N,)``, ``logprob (N,)``, ``bin (N,)``)
    and each bin's utilization ``(B,)``."""
    B = engine.num_bins
    dev = engine.device
    engine.reset(torch.ones(B, dtype=torch.bool, device=dev))
    engine.enable_grid(*grid_options)
    # the bookkeeping stays on the engine's device: on a GPU a step reads back only what ends the
    # loop (is any bin live) and what place_at checks, not the masks and items of every bin
    lengths = torch.tensor([len(s) for s in sequences], device=dev).repeat_interleave(group_size)  # (B,)
    # each sequence's items, padded past its end (never read there)
    padded = np.ones((len(sequences), max(int(lengths.max()), 1), 3), dtype=np.int32)
    for g, s in enumerate(sequences):
        padded[g, : len(s)] = s
    padded = torch.as_tensor(padded, device=dev)
    group = torch.arange(B, device=dev) // group_size
    ptr = torch.zeros(B, dtype=torch.long, device=dev)
    volume = torch.zeros(B, dtype=torch.float64, device=dev)
    live = torch.ones(B, dtype=torch.bool, device=dev)
    keys = ("heights", "item", "features", "feasible", "action", "logprob", "bin")
    steps: dict[str, list] = {k: [] for k in keys}
    while True:
        live &= ptr < lengths
        if not live.any():
            break
        items = torch.where(live[:, None], padded[group, torch.minimum(ptr, lengths - 1)], 0)
        engine.show(items, live)
        live &= engine.show_grid(live) > 0  # no candidate: the episode ends
        if not live.any():
            break
        logits, features, feasible = grid_logits(model, engine)
        dist = torch.distributions.Categorical(logits=logits)
        action = dist.sample()
        rows = torch.nonzero(live).squeeze(1)
        for key, value in (
            ("heights", engine.state.heights),
            ("item", engine.items),
            ("features", features),
            ("feasible", feasible),
            ("action", action),
            ("logprob", dist.log_prob(action)),
        ):
            steps[key].append(value[rows].clone())
        steps["bin"].append(rows)
        targets, _ = engine.grid_targets(action)
        engine.place_at(targets, live)
        volume += torch.where(live, items.prod(dim=1), 0).double()
        ptr += live.long()
    return {k: torch.cat(v) for k, v in steps.items()}, (volume / spec.volume).cpu().numpy()


#: the :class:`Args` that may change the checkpoint's model (``None``: keep the checkpoint's)
RESHAPING = ("hidden", "attention", "afterstate", "num_features", "grid_actions")


def check_args(args: Args) -> None:
    """ValueError (one line naming the option) for a value this script cannot use."""
    for name, low in (
        ("groups", 1),
        ("group_size", 2),
        ("iterations", 1),
        ("update_epochs", 1),
        ("minibatch_size", 1),
        ("eval_interval", 0),
        ("eval_episodes", 1),
        ("torch_threads", 1),
    ):
        if getattr(args, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    for name in ("learning_rate", "clip_coef", "ent_coef", "max_grad_norm"):
        if not np.isfinite(getattr(args, name)) or getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be finite and >= 0")
    if args.time_limit_s is not None and not (np.isfinite(args.time_limit_s) and args.time_limit_s > 0):
        raise ValueError(f"--time-limit-s must be a finite number > 0, got {args.time_limit_s}")
    check_device(args.device, args.taichi_arch)
    for name, low in (("hidden", 1), ("attention", 0), ("afterstate", 0), ("grid_actions", 1)):
        if getattr(args, name) is not None and getattr(args, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    if args.num_features is not None and not LEGACY_NUM_FEATURES <= args.num_features <= NUM_FEATURES:
        raise ValueError(
            f"--num-features must be in {LEGACY_NUM_FEATURES}..{NUM_FEATURES}, got {args.num_features}"
        )


def train(args: Args) -> dict:
    check_args(args)
    out = Path(args.out_dir)
    if (out / "progress.csv").exists():
        raise ValueError(f"{out} holds a previous run (progress.csv): give another --out-dir")
    check_writable(out, "--out-dir", folder=True, files=("progress.csv", "best.pt", "final.pt"))
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    device = torch.device(args.device)
    setting = resolve_setting(preset=args.preset, support_rule=args.support, seed=args.seed)
    spec = setting.spec
    run_args, saved = grid_fine_tune_args(args.init_from, spec, args.preset)
    run_args.update({k: getattr(args, k) for k in RESHAPING if getattr(args, k) is not None})
    if run_args["afterstate"]:  # the most steps the model reads at once: a minibatch, or the bins
        steps = max(args.minibatch_size, args.groups * args.group_size)
        require_memory(
            after_state_bytes(steps, run_args["grid_actions"], spec.container_dims),
            f"the after-state maps of {steps} steps (--afterstate, --minibatch-size, --groups, --group-size)",
        )
    model = build_model(run_args, spec.container_dims)
    init_model_from(model, args.init_from, spec, run_args, saved)
    model.to(device)
    grid_options = (int(run_args["grid_actions"]), run_args["grid_selection"])
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5)
    engine = PackingEngine(spec, args.groups * args.group_size, device=device, taichi_arch=args.taichi_arch)
    held_out = resolve_setting(preset=args.preset, support_rule=args.support, seed=args.eval_seed).source
    out.mkdir(parents=True, exist_ok=True)

    def on_cpu():
        return copy.deepcopy(model).cpu().eval()

    def agent(extra=None) -> dict:
        return {**agent_checkpoint(run_args, spec, setting.name, on_cpu()), **(extra or {})}

    def greedy_eval() -> float:
        res = evaluate(spec, held_out, PPOPolicy.for_args(on_cpu(), run_args), range(args.eval_episodes))
        return float(100 * np.mean([e.utilization for e in res.episodes]))

    fields = ["iteration", "steps", "steps_per_s", "utilization", "group_spread", "entropy", "clip_fraction"]
    fields.append("eval_utilization")
    with open(out / "progress.csv", "w", newline="") as f:
        csv.writer(f).writerow(fields)
    best = None
    t_start = time.perf_counter()
    for it in range(args.iterations):
        t0 = time.perf_counter()
        first = it * args.groups
        sequences = [np.asarray(setting.source.sequence(first + g)) for g in range(args.groups)]
        model.eval()
        steps, util = collect(engine, model, sequences, args.group_size, grid_options, spec)
        adv = torch.as_tensor(group_advantages(util, args.group_size), dtype=torch.float32, device=device)
        adv = adv[steps["bin"]]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        model.train()
        n = len(adv)
        clipped, entropy = [], []
        for _epoch in range(args.update_epochs):
            order = torch.randperm(n, device=device)
            for start in range(0, n, args.minibatch_size):
                mb = order[start : start + args.minibatch_size]
                obs = [steps[k][mb] for k in ("heights", "item", "features", "feasible")]
                logits, _ = model(*obs, masked=True)
                dist = torch.distributions.Categorical(logits=logits)
                ratio = (dist.log_prob(steps["action"][mb]) - steps["logprob"][mb]).exp()
                low, high = 1 - args.clip_coef, 1 + args.clip_coef
                policy_loss = -torch.min(ratio * adv[mb], ratio.clamp(low, high) * adv[mb]).mean()
                ent = dist.entropy().mean()
                optimizer.zero_grad()
                (policy_loss - args.ent_coef * ent).backward()
                torch.nn.utils.clip_grad_norm_(params, args.max_grad_norm)
                optimizer.step()
                clipped.append(float(((ratio - 1).abs() > args.clip_coef).float().mean()))
                entropy.append(float(ent.detach()))
        ev = None
        if args.eval_interval and (it + 1) % args.eval_interval == 0:
            ev = greedy_eval()
            if best is None or ev > best:
                best = ev
                save_checkpoint(out / "best.pt", agent({"eval_utilization": ev}))
        row = [it + 1, n, n / (time.perf_counter() - t0), 100 * float(util.mean())]
        row += [100 * float(util.reshape(-1, args.group_size).std(axis=1).mean()), np.mean(entropy)]
        row += [np.mean(clipped), ev]
        with open(out / "progress.csv", "a", newline="") as f:
            csv.writer(f).writerow(row)
        if args.time_limit_s is not None and time.perf_counter() - t_start > args.time_limit_s:
            break
    save_checkpoint(out / "final.pt", agent())
    return {"best_eval_utilization": best, "out_dir": str(out)}


def main(argv=None) -> int:
    def body() -> None:
        train(tyro.cli(Args, args=argv))  # tyro exits with 2 (its usage line printed) on bad flags

    return run_cli("group_baseline", body)


if __name__ == "__main__":
    sys.exit(main())
