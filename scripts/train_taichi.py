"""HHPPO: PPO over many parallel Taichi bins (paper 2.3), in one readable file (CleanRL style).

    python scripts/train_taichi.py                          # the default run (a few minutes, CPU)
    python scripts/train_taichi.py --total-timesteps 3000000 --num-bins 1024
    python scripts/train_taichi.py --resume runs/ppo-1/latest.pt     # continue a killed run
    python scripts/train_taichi.py --action-mode grid --grid-actions 80 --prior 1.0   # grid actions

The agent picks one of the 6 heuristic candidates (front / right / best other point x 2
orientations) of :class:`tibin.env.BinPackVectorEnv`, or with ``--action-mode grid`` one of up
to ``--grid-actions`` footprints anywhere on the grid (tibin's addition); its reward is
Eq. 6 / 7 / 4 of the paper (``--reward paper``) or the utilization gained per step
(``--reward utilization``). Rollout
buffers are ``(num_steps, num_bins, ...)`` torch tensors on ``--device``; the env hands torch
tensors over without copies. Logs go to ``runs/<exp-name>-<seed>/`` (``progress.csv`` and
TensorBoard), checkpoints to ``latest.pt`` (every ``--save-interval`` updates, written
atomically), ``best.pt`` (the agent of the best periodic evaluation so far) and ``final.pt``.
A resumed run continues exactly as if it had not been stopped, and its ``progress.csv`` keeps
each update once (the rows logged after the checkpoint are dropped, to be logged again).

A run directory holds one run: a fresh run into one with a previous run's files (logs,
checkpoints) is refused; continue that run with ``--resume <dir>/latest.pt``, or give
``--overwrite`` to delete its files first (only those; other files in the folder stay).
A lock (``<dir>/.lock``) keeps a second training out of the directory while one runs.
At the end the agent and ``--compare`` (the paper's heuristic) are evaluated on the same
held-out episodes and printed as the paper's Tables 3 and 4.

Data-parallel on many processes or machines: ``torchrun --nproc_per_node N
scripts/train_taichi.py ...``. Each process steps its own ``--num-bins`` bins and the
gradients are averaged over the processes (:mod:`tibin.distributed` has the plumbing and the
rules: seeds, what is averaged, what rank 0 does, the resume rule); ``--total-timesteps``
counts the steps of all processes together.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
import typing
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402
from tqdm import tqdm  # noqa: E402

from tibin import distributed  # noqa: E402
from tibin._io import print_error as _print_error  # noqa: E402
from tibin._io import run_cli, write_json_atomic  # noqa: E402
from tibin.engine import check_device  # noqa: E402
from tibin.env import BinPackVectorEnv  # noqa: E402
from tibin.evaluate import evaluate, format_table, summary  # noqa: E402
from tibin.features import DEFAULT_NUM_FEATURES, FEATURE_NAMES, LEGACY_NUM_FEATURES, NUM_FEATURES  # noqa: E402
from tibin.items import SeededGenerator, get_preset  # noqa: E402
from tibin.memory import require_memory  # noqa: E402
from tibin.policies import POLICY_HELP, is_policy_name, make_policy  # noqa: E402
from tibin.policy.agent import PPOPolicy  # noqa: E402
from tibin.policy.checkpoint import (  # noqa: E402
    CheckpointError,
    agent_checkpoint,
    build_model,
    check_resumable,
    check_setting,
    init_model_from,
    load_checkpoint,
    load_model_state,
    save_checkpoint,
)
from tibin.policy.model import after_state_bytes, heuristic_order  # noqa: E402
from tibin.policy.ppo import RewardNormalizer, compute_gae, ppo_loss, rng_state, set_rng_state  # noqa: E402
from tibin.reward import REWARDS  # noqa: E402
from tibin.run_dir import run_directory, start_logs  # noqa: E402
from tibin.setting import DEFAULT_GRID_ACTIONS  # noqa: E402
from tibin.types import NUM_ACTIONS  # noqa: E402


@dataclass
class Args:
    exp_name: str = "ppo"
    """run name: logs and checkpoints go to ``<out-dir>/<exp-name>-<seed>/``"""
    out_dir: str = "runs"
    """folder of the runs"""
    seed: int = 1
    """seed of torch, the item streams and the env"""
    preset: str | None = "paper-m1"
    """item preset (container, support rule, rotation, item sizes), or presets of one setting mixed
    with ``+`` (``zhao2021-cut1+zhao2021-cut2``: half the episodes each); see ``tibin presets``"""
    items: str | None = None
    """item file (.jsonl, .csv, .pt) instead of a preset; needs ``--container``"""
    container: tuple[int, int, int] | None = None
    """container cells L W H (default: the preset's)"""
    support: Literal["partial", "stable", "full", "drl2021", "none"] | None = None
    """support rule (default: the preset's)"""
    stable_margin: int | None = None
    """the stable rule's margin in ticks of 1/20 cell, 0..10 (default: tibin.types.STABLE_MARGIN_TICKS)"""
    no_rotation: bool = False
    """forbid orientation 1"""
    reward: Literal["paper", "utilization", "space"] = "paper"
    """paper (paper Eq. 4, 6, 7), utilization (item volume share per step) or space (the volume
    placed minus the space it wastes)"""
    invalid_action: Literal["penalty", "mask"] = "penalty"
    """penalty (paper Eq. 7, fallback placement) or mask (infeasible actions masked out)"""
    action_mode: Literal["ep", "grid"] = "ep"
    """ep (the paper's 6 heuristic candidates at the extreme points) or grid (a footprint
    anywhere on the grid: the grid candidates of ``--grid-selection``, at most ``--grid-actions``)"""
    grid_actions: int = DEFAULT_GRID_ACTIONS
    """grid mode: candidate slots per bin (the action count)"""
    grid_selection: Literal["bottom-left", "corners", "all"] = "bottom-left"
    """grid mode: which footprints are candidates: bottom-left, corners or all"""
    num_bins: int = 256
    """bins packed in parallel (the vector env's num_envs)"""
    num_steps: int = 64
    """steps per bin per rollout"""
    total_timesteps: int = 1_500_000
    """env steps (placements) of the whole run"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    anneal_lr: bool = True
    """decay the learning rate linearly to 0"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 4
    """epochs over each rollout"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: float = 0.2
    """PPO clip"""
    clip_vloss: bool = True
    """clip the value loss too"""
    ent_coef: float = 0.01
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    target_kl: float | None = None
    """stop an update's epochs early above this KL"""
    prior: float = 0.0
    """heuristic prior of the actor: each action's logit is lowered by this (learned) scale times
    the number of feasible actions the priority sorting ranks better, so that the untrained
    policy already prefers ep-priority's choice; 0 = no prior (the paper's agent)"""
    prior_rule: Literal["priority", "flat", "safe"] = "priority"
    """the rule of the prior and of the imitation teacher: priority (ep-priority's priority
    sorting, grid-priority's in grid mode), flat (grid-flat's linear score) or safe
    (grid-safe's: grid-flat's and the safe_share feature; needs --num-features 15)"""
    bc_coef: float = 0.0
    """weight of an imitation loss (cross-entropy towards the best-ranked feasible action, the
    choice of the ``--prior-rule`` heuristic) added to the PPO loss; 0 = pure PPO"""
    bc_fraction: float = 0.3
    """the imitation weight decays linearly from bc_coef to 0 over this fraction of the updates"""
    norm_reward: bool = True
    """divide rewards by the running std of the discounted return"""
    hidden: int = 64
    """width of the actor-critic"""
    encoder: Literal["pool", "conv"] = "pool"
    """height-map encoder: pool (pooled + linear, fast on CPU) or conv (strided convolutions)"""
    channels: int = 16
    """channels of the conv encoder"""
    patch: int = 0
    """local view: each action also sees a patch x patch window of the height map at its footprint
    (0 = off; the largest item side + 2 covers every footprint and its neighbours)"""
    attention: int = 0
    """residual self-attention blocks over the candidates' embeddings (each candidate's score
    may then depend on the others; 0 = off). ``--init-from`` a checkpoint without them starts
    them as the identity"""
    afterstate: int = 0
    """after-state view: each action also sees the whole height map as it would leave it, through
    an MLP this wide (0 = off). ``--init-from`` a checkpoint without it starts its output at zero"""
    num_features: int = DEFAULT_NUM_FEATURES
    """action features the model reads: the first N of ``tibin.features.FEATURE_NAMES``
    (15 with ``safe_share``, the stable rule's safe load share of the placed item's top; 14
    without it, as the agents trained before it; 16 with ``room_share``, the room for large
    boxes left, whose kernel is costly on large bins)"""
    device: str = "cpu"
    """torch device of the model, the buffers and the env state (cpu, cuda or cuda:N)"""
    taichi_arch: Literal["cpu", "cuda", "vulkan"] = "cpu"
    """Taichi backend: cpu, cuda (with --device cuda) or vulkan"""
    torch_threads: int = 0
    """torch intra-op threads (0: torch's default)"""
    eval_interval: int = 10
    """evaluate every N updates on the held-out episodes, keeping the best agent in ``best.pt``
    (0: only at the end)"""
    eval_episodes: int = 20
    """held-out episodes of the periodic evaluation"""
    eval_seed: int = 10_000
    """item seed of the held-out episodes (never used for training)"""
    final_eval_episodes: int = 100
    """episodes of the final table"""
    compare: str = "ep-priority"
    """policy printed next to the agent in the final table"""
    save_interval: int = 10
    """write latest.pt every N updates"""
    resume: str | None = None
    """continue from this checkpoint (latest.pt of a stopped run)"""
    overwrite: bool = False
    """start afresh in a run directory that holds a previous run: delete that run's logs and
    checkpoints first (progress.csv, latest.pt, best.pt, final.pt, summary.json, TensorBoard
    events; nothing else in the folder); without it such a run is refused"""
    init_from: str | None = None
    """fine-tune: start the model's weights from this checkpoint (``checkpoint:PATH`` or
    ``pretrained:NAME``), trained for the same container, rotation and model shape (action mode,
    grid actions, widths, encoder, prior on/off; a checkpoint without ``--patch``, with fewer
    ``--num-features``, a smaller ``--hidden`` or fewer ``--attention`` blocks may start a run with
    them), under any support rule; the optimizer, the reward normaliser and the step count start afresh"""
    stop_after_updates: int | None = None
    """stop after this many updates of this process, without saving (as if killed; for tests)"""
    quiet: bool = False
    """no progress bar"""


def make_env(args: Args, seed: int, num_bins: int) -> BinPackVectorEnv:
    return BinPackVectorEnv(
        num_envs=num_bins,
        preset=None if args.items else args.preset,
        items=args.items,
        container_dims=args.container,
        support_rule=args.support,
        stable_margin_ticks=args.stable_margin,
        allow_rotation=False if args.no_rotation else None,
        invalid_action=args.invalid_action,
        reward_fn=REWARDS[args.reward](),
        include_grid=False,
        final_obs=False,  # episodes end only by termination: the closing observation is unused
        torch_obs=True,
        device=args.device,
        taichi_arch=args.taichi_arch,
        seed=seed,
        action_mode=args.action_mode,
        grid_actions=args.grid_actions,
        grid_selection=args.grid_selection,
        num_features=args.num_features,
    )


def held_out_source(env: BinPackVectorEnv, seed: int):
    """The item source of the evaluations: a generator reseeded with ``seed``; a file as is."""
    src = env.source
    return src.reseeded(seed) if isinstance(src, SeededGenerator) else src


def init_weights(model, args: Args, spec) -> None:
    """Load ``--init-from``'s weights into ``model`` (:func:`init_model_from`: a narrower or
    patch-less checkpoint is widened; CheckpointError if it does not fit)."""
    name = args.init_from if ":" in args.init_from else f"checkpoint:{args.init_from}"
    defaults = {k: f.default for k, f in Args.__dataclass_fields__.items()}
    init_model_from(model, name, spec, asdict(args), defaults)


def eval_indices(source, n: int) -> list[int]:
    return list(range(n)) if source.num_sequences is None else source.indices()[:n]


def check_args(args: Args) -> None:
    """Raise ValueError (one line naming the option) for a value training cannot use; called
    before anything is allocated or written, also on a resumed run's saved arguments."""

    def need(ok: bool, name: str, what: str) -> None:
        if not ok:
            raise ValueError(f"--{name.replace('_', '-')} must be {what}, got {getattr(args, name)!r}")

    def real(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    for name, hint in typing.get_type_hints(Args).items():  # tyro checks these on the command line
        if typing.get_origin(hint) is Literal:
            need(
                getattr(args, name) in typing.get_args(hint),
                name,
                f"one of {', '.join(typing.get_args(hint))}",
            )
    need(args.reward in REWARDS, "reward", f"one of {', '.join(REWARDS)}")
    for name, low in (
        *(("num_bins", 1), ("num_steps", 1), ("num_minibatches", 1), ("update_epochs", 1)),
        *(("total_timesteps", 1), ("save_interval", 1), ("grid_actions", 1), ("hidden", 1)),
        *(("channels", 1), ("patch", 0), ("torch_threads", 0), ("eval_interval", 0)),
        *(("eval_episodes", 0), ("final_eval_episodes", 0), ("attention", 0), ("afterstate", 0)),
    ):
        v = getattr(args, name)
        need(isinstance(v, int) and not isinstance(v, bool) and v >= low, name, f"an integer >= {low}")
    batch = args.num_bins * args.num_steps
    need(
        args.num_minibatches <= batch,
        "num_minibatches",
        f"at most the batch ({batch} = num_bins x num_steps)",
    )
    if args.eval_interval > 0:
        need(
            args.eval_episodes >= 1,
            "eval_episodes",
            ">= 1 with --eval-interval > 0 (--eval-interval 0 turns it off)",
        )
    for name in ("gamma", "gae_lambda"):
        need(real(getattr(args, name)) and 0 <= getattr(args, name) <= 1, name, "in [0, 1]")
    need(real(args.learning_rate) and args.learning_rate >= 0, "learning_rate", "finite and >= 0")
    need(real(args.clip_coef) and args.clip_coef > 0, "clip_coef", "finite and > 0")
    for name in ("ent_coef", "vf_coef", "max_grad_norm", "bc_coef"):
        need(real(getattr(args, name)) and getattr(args, name) >= 0, name, "finite and >= 0")
    need(real(args.bc_fraction) and 0 < args.bc_fraction <= 1, "bc_fraction", "in (0, 1]")
    need(real(args.prior), "prior", "finite")
    need(
        isinstance(args.num_features, int) and LEGACY_NUM_FEATURES <= args.num_features <= NUM_FEATURES,
        "num_features",
        f"an integer in {LEGACY_NUM_FEATURES}..{NUM_FEATURES}",
    )
    need(
        args.prior_rule != "safe" or args.num_features > FEATURE_NAMES.index("safe_share"),
        "num_features",
        f"at least {FEATURE_NAMES.index('safe_share') + 1} with --prior-rule safe (it weighs safe_share)",
    )
    if args.target_kl is not None:
        need(isinstance(args.target_kl, (int, float)) and args.target_kl > 0, "target_kl", "> 0")
    if args.stop_after_updates is not None:
        need(
            isinstance(args.stop_after_updates, int) and args.stop_after_updates >= 0,
            "stop_after_updates",
            ">= 0",
        )
    need(is_policy_name(args.compare), "compare", f"one of {POLICY_HELP}")
    if args.resume is not None and args.overwrite:
        raise ValueError("--resume continues a run and --overwrite deletes it: give one of them")
    check_device(args.device, args.taichi_arch)


def rollout_bytes(args: Args, container_dims) -> int:
    """Bytes of the rollout buffers ``(num_steps, num_bins, ...)`` and of what each update
    computes over the whole batch (advantages and returns; the imitation teacher's pairwise
    comparisons, ``batch x A x A`` booleans, with ``--bc-coef``), and with ``--afterstate`` the
    after-state maps of a minibatch."""
    L, W, _ = container_dims
    A = args.grid_actions if args.action_mode == "grid" else NUM_ACTIONS
    per_step = L * W + 3 * 4 + A * NUM_FEATURES * 4 + A  # heights (uint8), item, features, mask
    per_step += 8 + 4 * 4 + 2 * 4  # action (int64); log-prob, reward, done, value; adv., returns
    if args.bc_coef > 0:
        per_step += 2 * A * A
    total = args.num_bins * args.num_steps * per_step
    if args.afterstate > 0:  # the after-state maps of the largest batch the model reads at once
        batch = args.num_bins * args.num_steps
        total += after_state_bytes(max(batch // args.num_minibatches, args.num_bins), A, container_dims)
    return total


def check_rollout_memory(args: Args) -> None:
    """:func:`require_memory` for :func:`rollout_bytes`, before the env is built."""
    if args.container is not None:
        dims = args.container
    elif args.items is None and args.preset is not None:
        dims = get_preset(args.preset).container_dims
    else:
        return  # no container: the env says what is missing
    A = args.grid_actions if args.action_mode == "grid" else NUM_ACTIONS
    what = (
        f"the rollout buffers (--num-bins {args.num_bins} x --num-steps {args.num_steps} steps of "
        f"{dims[0]} x {dims[1]} height maps and {A} actions"
        + (
            f", and a minibatch's after-state maps, --afterstate {args.afterstate})"
            if args.afterstate
            else ")"
        )
    )
    require_memory(rollout_bytes(args, dims), what)


def load_resume(path: str, args: Args, world: distributed.World = distributed.SINGLE) -> tuple[dict, Args]:
    """``--resume``'s checkpoint and the run's arguments: the saved ones, but for those of
    this process (a CheckpointError line if the file cannot continue a run, or was saved by
    another number of processes than ``world`` has)."""
    data = load_checkpoint(path)
    check_resumable(data, path, set(Args.__dataclass_fields__))
    distributed.check_world_size(data, path, world)
    distributed.check_resume_device(data["args"].get("device", "cpu"), args.device, path, world)
    keep = {"resume", "stop_after_updates", "quiet", "overwrite"}
    resumed = Args(**{**data["args"], **{k: getattr(args, k) for k in keep}})
    try:
        check_args(resumed)
    except ValueError as exc:
        raise CheckpointError(f"{path} was saved with arguments this script refuses: {exc}") from None
    return data, resumed


def train(args: Args) -> dict:
    """Check ``args`` (and ``--resume``'s checkpoint), hold the run directory, train. Under
    torchrun every process runs this; each check is agreed by all of them (one fails, all
    stop), and only rank 0 reads ``--resume`` and holds the run directory."""
    with distributed.session(args.device, report=print_error) as world:
        world.check(distributed.check_launch, args.device, args.taichi_arch, world)
        world.check(check_args, args)
        world.check_same_args(asdict(args), Path(__file__))  # the same arguments and code everywhere
        resume = None
        if args.resume:
            resume, args = distributed.split_resume(
                world.on_main(load_resume, args.resume, args, world), world
            )
        world.check(check_rollout_memory, args)
        run_dir = Path(args.out_dir) / f"{args.exp_name}-{args.seed}"
        held = run_directory(run_dir, resume=args.resume is not None, overwrite=args.overwrite)
        with world.main_only(held):
            return train_loop(args, resume, run_dir, world)


def train_loop(args: Args, resume: dict | None, run_dir: Path, world: distributed.World) -> dict:
    """The training of :func:`train` (its arguments checked, its run directory held by rank 0)."""
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed + world.rank)  # the only RNG of training (the env seeds its item streams)

    envs = make_env(args, args.seed + world.rank, args.num_bins)
    spec = envs.container
    source_name = args.items or args.preset
    B, T = args.num_bins, args.num_steps
    batch_size = B * T  # of this process; all of them together step world.size times as many
    minibatch_size = batch_size // args.num_minibatches
    num_updates = max(1, args.total_timesteps // (batch_size * world.size))
    model = build_model(asdict(args), spec.container_dims).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=1e-5)
    normalizer = RewardNormalizer(B, args.gamma, device=device)
    masked = args.invalid_action == "mask"
    L, W, _ = spec.container_dims

    start_update, global_step = 0, 0
    best_eval = None  # the best periodic evaluation so far (best.pt holds its agent)
    next_done = torch.zeros(B, dtype=torch.float32, device=device)
    if resume is not None:  # every rank: the shared state and its own bins, normaliser, RNG

        def restore():
            check_setting(resume, spec, args.resume)
            load_model_state(model, resume["model"], args.resume)
            try:
                optimizer.load_state_dict(resume["optimizer"])
                normalizer.load_state_dict(resume["normalizer"])
                set_rng_state(resume, device)
                envs.load_state_dict(resume["env"])
                return envs.observation(), resume["next_done"].to(device)
            except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError) as exc:
                why = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                raise CheckpointError(
                    f"{args.resume}: its training state does not fit this run ({why})"
                ) from None

        next_obs, next_done = world.check(restore)
        start_update, global_step = resume["update"], resume["global_step"]
        best_eval = resume.get("best_eval")
    else:
        if args.init_from:
            world.on_main(init_weights, model, args, spec)
        world.broadcast_module(model)  # every rank starts from rank 0's weights
        options = distributed.reset_options(envs.source, world)
        next_obs, _ = envs.reset(seed=args.seed + world.rank, options=options)

    # rollout buffers (num_steps, num_bins, ...) on the device
    buf_heights = torch.zeros((T, B, L, W), dtype=torch.uint8, device=device)
    buf_item = torch.zeros((T, B, 3), dtype=torch.int32, device=device)
    buf_feat = torch.zeros((T, B, *next_obs["action_features"].shape[1:]), device=device)
    A = envs.num_actions
    buf_mask = torch.zeros((T, B, A), dtype=torch.bool, device=device)
    buf_action = torch.zeros((T, B), dtype=torch.long, device=device)
    buf_logprob = torch.zeros((T, B), device=device)
    buf_reward = torch.zeros((T, B), device=device)
    buf_done = torch.zeros((T, B), device=device)
    buf_value = torch.zeros((T, B), device=device)

    csv_path = run_dir / "progress.csv"
    fields = ["update", "global_step", "steps_per_s", "lr", "episodes", "utilization", "return"]
    fields += ["items", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"]
    fields += ["eval_utilization"]

    def open_logs():
        """Start progress.csv and return the TensorBoard writer (rank 0 only)."""
        start_logs(
            run_dir, args.overwrite, None if resume is None else resume["update"]
        )  # --overwrite: the old run's files go; resume: its later rows
        if resume is None or not csv_path.exists():
            with open(csv_path, "w", newline="") as f:
                csv.writer(f).writerow(fields)
        try:
            from torch.utils.tensorboard import SummaryWriter

            # a resumed run hides the events the stopped one logged after its checkpoint
            return SummaryWriter(str(run_dir), purge_step=None if resume is None else global_step + 1)
        except ImportError:  # pragma: no cover - tensorboard is a dependency; CSV logs still work
            return None

    writer = world.on_main(open_logs)

    def agent(update: int) -> dict:
        """The slim checkpoint (final.pt, best.pt; latest.pt adds the training state)."""
        return agent_checkpoint(asdict(args), spec, source_name, model, update, global_step)

    eval_source = held_out_source(envs, args.eval_seed)
    first_eval = None
    history = []
    steps_per_update = batch_size * world.size  # env steps of all processes per update
    bar = tqdm(
        total=num_updates * steps_per_update,
        initial=global_step,
        unit="step",
        disable=args.quiet or not world.main,
    )
    updates_here = 0
    try:
        for update in range(start_update, num_updates):
            if args.stop_after_updates is not None and updates_here >= args.stop_after_updates:
                resume_from = run_dir / "latest.pt"
                if world.main:
                    print(
                        f"stopped after {updates_here} updates (as if killed); resume: --resume {resume_from}"
                    )
                return {"stopped": True, "update": update}
            t_start = time.perf_counter()
            lr = args.learning_rate * (1.0 - update / num_updates) if args.anneal_lr else args.learning_rate
            for group in optimizer.param_groups:
                group["lr"] = lr
            ep_util, ep_return, ep_items = [], [], []
            for step in range(T):
                global_step += B * world.size
                buf_heights[step] = next_obs["heights"].to(torch.uint8)
                buf_item[step] = next_obs["item"]
                buf_feat[step] = next_obs["action_features"]
                buf_mask[step] = next_obs["action_mask"].bool()
                buf_done[step] = next_done
                with torch.no_grad():
                    logits, value = model(
                        next_obs["heights"],
                        next_obs["item"],
                        next_obs["action_features"],
                        buf_mask[step],
                        masked,
                    )
                dist = torch.distributions.Categorical(logits=logits)
                action = dist.sample()
                buf_action[step] = action
                buf_logprob[step] = dist.log_prob(action)
                buf_value[step] = value
                next_obs, reward, terminated, _, info = envs.step(action)
                reward = reward.to(device)
                if args.norm_reward:
                    reward = normalizer(reward, terminated)
                buf_reward[step] = reward.to(torch.float32)
                next_done = terminated.to(torch.float32)
                if "episode" in info:
                    m = info["_episode"]
                    ep_util += info["episode"]["utilization"][m].tolist()
                    ep_return += info["episode"]["r"][m].tolist()
                    ep_items += info["episode"]["num_items"][m].tolist()
            with torch.no_grad():
                obs = next_obs
                _, next_value = model(
                    obs["heights"], obs["item"], obs["action_features"], obs["action_mask"], masked
                )
                advantages, returns = compute_gae(
                    buf_reward, buf_value, buf_done, next_value, next_done, args.gamma, args.gae_lambda
                )

            b_heights = buf_heights.reshape(batch_size, L, W)
            b_item = buf_item.reshape(batch_size, 3)
            b_feat = buf_feat.reshape(batch_size, *buf_feat.shape[2:])
            b_mask = buf_mask.reshape(batch_size, A)
            b_action = buf_action.reshape(-1)
            b_logprob = buf_logprob.reshape(-1)
            b_adv = advantages.reshape(-1)
            b_ret = returns.reshape(-1)
            b_val = buf_value.reshape(-1)
            world.trace_batch(  # tests (TIBIN_DIST_TRACE): the first update's batch and weights
                model, lr, heights=b_heights, item=b_item, feat=b_feat, mask=b_mask, action=b_action,
                logprob=b_logprob, adv=b_adv, ret=b_ret, val=b_val,
            )  # fmt: skip
            bc_weight = args.bc_coef * max(0.0, 1.0 - update / max(args.bc_fraction * num_updates, 1e-9))
            if bc_weight > 0:  # the teacher: the prior rule's choice, the action no feasible one ranks above
                b_teacher = heuristic_order(b_feat, model.prior_weights).argmin(dim=1)
            info_loss = None
            for _epoch in range(args.update_epochs):
                order = torch.randperm(batch_size, device=device)
                for start in range(0, batch_size, minibatch_size):
                    mb = order[start : start + minibatch_size]
                    logits, new_value = model(b_heights[mb], b_item[mb], b_feat[mb], b_mask[mb], masked)
                    dist = torch.distributions.Categorical(logits=logits)
                    loss, info_loss = ppo_loss(
                        dist.log_prob(b_action[mb]),
                        b_logprob[mb],
                        b_adv[mb],
                        new_value,
                        b_val[mb],
                        b_ret[mb],
                        dist.entropy(),
                        args.clip_coef,
                        args.clip_vloss,
                        args.ent_coef,
                        args.vf_coef,
                        args.norm_adv,
                    )
                    if bc_weight > 0:
                        loss = loss + bc_weight * torch.nn.functional.cross_entropy(logits, b_teacher[mb])
                    optimizer.zero_grad()
                    loss.backward()
                    world.average_gradients(model)  # the mean over the processes (one all-reduce)
                    torch.nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
                    optimizer.step()
                if args.target_kl is not None and world.mean(info_loss.approx_kl) > args.target_kl:
                    break
            updates_here += 1
            sps = steps_per_update / (time.perf_counter() - t_start)
            world.trace_update(update + 1, model)
            ep_util, ep_return, ep_items = world.gather_lists(ep_util, ep_return, ep_items)

            if world.main:  # rank 0 alone evaluates, logs and writes files
                eval_util = None
                if args.eval_interval > 0 and (update + 1) % args.eval_interval == 0:
                    res = evaluate(
                        spec,
                        eval_source,
                        PPOPolicy.for_args(model, asdict(args)),
                        eval_indices(eval_source, args.eval_episodes),
                        num_bins=args.eval_episodes,
                        device=args.device,
                        taichi_arch=args.taichi_arch,
                    )
                    model.train()
                    eval_util = 100 * summary([e.utilization for e in res.episodes])["average"]
                    first_eval = eval_util if first_eval is None else first_eval
                    if best_eval is None or eval_util > best_eval:
                        best_eval = eval_util
                        best = {**agent(update + 1), "eval_utilization": eval_util}
                        save_checkpoint(run_dir / "best.pt", best)
                row = {
                    "update": update + 1,
                    "global_step": global_step,
                    "steps_per_s": sps,
                    "lr": lr,
                    "episodes": len(ep_util),
                    "utilization": 100 * float(np.mean(ep_util)) if ep_util else None,
                    "return": float(np.mean(ep_return)) if ep_return else None,
                    "items": float(np.mean(ep_items)) if ep_items else None,
                    **{
                        k: getattr(info_loss, k)
                        for k in ("policy_loss", "value_loss", "entropy", "approx_kl")
                    },
                    "clip_fraction": info_loss.clip_fraction,
                    "eval_utilization": eval_util,
                }
                history.append(row)
                with open(csv_path, "a", newline="") as f:
                    csv.writer(f).writerow([row[k] for k in fields])
                if writer is not None:
                    for k, v in row.items():
                        if v is not None and k not in ("update", "global_step"):
                            writer.add_scalar(f"train/{k}", v, global_step)
                bar.update(steps_per_update)
                bar.set_postfix(
                    sps=f"{sps:.0f}",
                    util=f"{row['utilization']:.1f}" if row["utilization"] is not None else "-",
                    ret=f"{row['return']:.1f}" if row["return"] is not None else "-",
                    eval=f"{eval_util:.1f}" if eval_util is not None else "-",
                )
            if (update + 1) % args.save_interval == 0 or update + 1 == num_updates:
                mine = {  # what each process has of its own: its bins, normaliser and RNG
                    "normalizer": normalizer.state_dict(),
                    **rng_state(device),
                    "env": envs.state_dict(),
                    "next_done": next_done.cpu(),
                }
                states = world.gather(mine)  # rank 0: every process's, in rank order
                if world.main:
                    payload = {
                        **agent(update + 1),
                        "optimizer": optimizer.state_dict(),
                        **distributed.rank_payload(states),
                        "best_eval": best_eval,
                    }
                    save_checkpoint(run_dir / "latest.pt", payload)
    finally:  # also when stopped early or on an error: no event write after the lock goes
        bar.close()
        if writer is not None:
            writer.close()

    if not world.main:
        return {"run_dir": str(run_dir), "global_step": global_step, "history": [], "rank": world.rank}
    # the final checkpoint: the agent and its setting, without the optimizer and env state
    save_checkpoint(run_dir / "final.pt", agent(num_updates))

    summary_out = {"run_dir": str(run_dir), "global_step": global_step, "history": history}
    if world.size > 1:
        summary_out["distributed"] = comm = world.stats(updates_here)
        print(
            f"{world.size} processes: {comm['allreduce_bytes_per_update'] / 1e3:.1f} kB of gradients "
            f"all-reduced per update ({comm['allreduces_per_update']:.0f} all-reduces), "
            f"{comm['allreduce_ms_per_update']:.1f} ms per update in them (rank 0)"
        )
    summary_out["best_eval_utilization"] = best_eval
    if args.final_eval_episodes > 0:
        idx = eval_indices(eval_source, args.final_eval_episodes)
        kw = dict(num_bins=min(len(idx), 100), device=args.device, taichi_arch=args.taichi_arch)
        mine = evaluate(spec, eval_source, PPOPolicy.for_args(model, asdict(args)), idx, **kw)
        other = evaluate(spec, eval_source, make_policy(args.compare, spec), idx, **kw)
        u, ou = (summary([100 * e.utilization for e in r.episodes]) for r in (mine, other))
        n, on = (summary([e.num_items for e in r.episodes]) for r in (mine, other))
        print()
        print(format_table("Utilization", "space utilization %", u, "HHPPO", ou, args.compare))
        print()
        print(format_table("Items", "items placed per episode", n, "HHPPO", on, args.compare))
        mean_sps = float(np.mean([h["steps_per_s"] for h in history]))
        print(f"\ntraining: {global_step} steps, {mean_sps:.0f} steps/s (env + policy + update)")
        print(f"checkpoint: {run_dir / 'final.pt'} (tibin eval --policy checkpoint:{run_dir / 'final.pt'})")
        if best_eval is not None:
            print(f"best periodic evaluation: {best_eval:.1f} % ({run_dir / 'best.pt'})")
        summary_out.update(final_utilization=u, compare_utilization=ou, final_items=n, compare_items=on)
        summary_out["first_eval_utilization"] = first_eval
    write_json_atomic(run_dir / "summary.json", summary_out)
    return summary_out


def print_error(message: str) -> None:
    """``train_taichi: error: MESSAGE`` (one line) on stderr."""
    _print_error("train_taichi", message)


def main(argv=None) -> int:
    def body() -> int:
        args = tyro.cli(Args, args=argv)  # a usage error exits 2 (tyro printed it), --help 0
        try:
            train(args)
        except distributed.Aborted:  # a process failed a check that all agreed on: rank 0 said why
            return 2
        return 0

    return run_cli("train_taichi", body)


if __name__ == "__main__":
    sys.exit(main())
