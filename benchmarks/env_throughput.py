"""Throughput of full environment steps: the Taichi vector env against the NumPy reference.

A *bin-step* is one bin taking one step: its current item is placed by a (random, valid or
not) HHPPO action with the fallback, every candidate of its next item is evaluated (``show``),
the reward and the observation are computed and, when the bin closes, it is reset and shown its
first item (``SAME_STEP`` autoreset). ``num_bins`` bins stepped ``steps`` times make
``steps * num_bins`` bin-steps.

Rows (``impl``):

``taichi-env``
    :class:`tibin.env.BinPackVectorEnv` ``.step`` with ``include_grid=True`` for every
    ``--bins`` value, and once with ``include_grid=False`` at the largest one (the grid is the
    biggest observation array; that row shows what copying it costs).
``taichi-engine``
    :class:`tibin.engine.PackingEngine` driven directly at the largest ``--bins`` value:
    ``place`` / ``show`` / ``reset`` by mask, items from a pre-generated pool, no reward, no
    observation, no info: the gap to ``taichi-env`` is the wrapper's overhead.
``numpy-reference``
    :class:`tibin.reference.ReferenceBin` (one bin, pure NumPy) stepping random actions for a
    wall-clock budget, resetting itself when it closes; counted in placements (= bin-steps).

Every Taichi config is warmed up first (kernel compilation is excluded) and then *burnt in*:
stepped untimed for 1.5 mean episode lengths (as the reference measured them with random
actions). All bins start empty together; by then they have closed and restarted at different
times, so the timed window sees the steady mix of fresh, half-full and closing bins (and their
autoresets) that a long training run sees. A freshly reset batch would look too fast. The timed window
is split into chunks; their spread shows how noisy the machine was.

Usage::

    python benchmarks/env_throughput.py                       # the full run (~2-3 min)
    python benchmarks/env_throughput.py --quick               # smoke run, a few seconds
    python benchmarks/env_throughput.py --bins 1 64 1024 --presets paper-m1 pct --profile

``--support RULE ...`` measures every row under each support rule (default: the preset's own)
in the same run, and prints each rule's rate relative to ``partial`` (issue 16's target:
``stable`` >= 0.6x ``partial`` at 1024 ``paper-m1`` bins)::

    python benchmarks/env_throughput.py --bins 1024 --presets paper-m1 --support partial stable

It prints a Markdown table and writes JSON to ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

# _machine is beside this script and sets up the checkout
from _machine import add_outputs, args_record, check_outputs, load_average, machine_info

from tibin.engine import TAICHI_ARCHS, init_taichi
from tibin.items import PRESETS, get_preset
from tibin.reference import ReferenceBin
from tibin.types import NUM_ACTIONS, SUPPORT_RULES

DEFAULT_OUT = Path("benchmarks/results/env_throughput.json")
TARGET_PRESET = "paper-m1"
TARGET_BINS = 1024
TARGET_RATE = 20_000.0  # bin-steps/s of taichi-env (grid on) at TARGET_BINS
TARGET_SPEEDUP = 50.0  # x the NumPy reference of the same preset
TARGET_STABLE_RATIO = 0.6  # bin-steps/s of the stable rule / partial's, same config (issue 16)
RANDOM_FILL = 0.6  # utilization a random policy reaches (observed), for the episode estimate


# ---------------------------------------------------------------------------------- helpers
def now() -> float:
    return time.perf_counter()


class Sync:
    """Waits for the device before a clock is read (a no-op on CPU)."""

    def __init__(self, device: str):
        self.cuda = torch.device(device).type == "cuda"

    def __call__(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()


def steps_for(num_bins: int, quick: bool) -> int:
    """Timed steps per config: ~40k bin-steps, at least 80 and at most 2000 steps."""
    if quick:
        return int(np.clip(round(200 / num_bins), 3, 20))
    return int(np.clip(round(40_000 / num_bins), 80, 2000))


def estimated_episode_length(preset: str) -> float:
    """Items a random policy packs: RANDOM_FILL * volume / mean item volume."""
    p = get_preset(preset)
    mean_vol = float(np.mean(p.sides_x) * np.mean(p.sides_y) * np.mean(p.sides_z))
    L, W, H = p.container_dims
    return RANDOM_FILL * L * W * H / mean_vol


def chunk_bounds(steps: int, chunks: int) -> list[int]:
    chunks = max(1, min(chunks, steps))
    return [round(i * steps / chunks) for i in range(chunks + 1)]


def rate_summary(bounds: list[int], times: list[float], num_bins: int) -> dict[str, Any]:
    """Overall and per-chunk bin-steps/s from chunk boundaries and their clock readings."""
    seconds = times[-1] - times[0]
    steps = bounds[-1]
    per_chunk = [
        (bounds[i + 1] - bounds[i]) * num_bins / max(times[i + 1] - times[i], 1e-12)
        for i in range(len(bounds) - 1)
    ]
    return {
        "steps": steps,
        "bin_steps": steps * num_bins,
        "seconds": seconds,
        "bin_steps_per_s": steps * num_bins / max(seconds, 1e-12),
        "ms_per_step": 1e3 * seconds / max(steps, 1),
        "chunk_bin_steps_per_s": per_chunk,
    }


class CallProfiler:
    """Wraps bound methods of one object (instance attributes only, nothing global) and keeps
    inclusive and exclusive (minus wrapped callees) wall time per label."""

    def __init__(self):
        self.incl: dict[str, float] = {}
        self.excl: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._stack: list[list[float]] = []  # per active call: [child time]
        self._undo: list[tuple[Any, str]] = []

    def wrap(self, obj: Any, name: str, label: str) -> None:
        fn = getattr(obj, name)

        def wrapped(*args, **kwargs):
            self._stack.append([0.0])
            t0 = now()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = now() - t0
                child = self._stack.pop()[0]
                if self._stack:
                    self._stack[-1][0] += dt
                self.incl[label] = self.incl.get(label, 0.0) + dt
                self.excl[label] = self.excl.get(label, 0.0) + dt - child
                self.calls[label] = self.calls.get(label, 0) + 1

        setattr(obj, name, wrapped)
        self._undo.append((obj, name))

    def unwrap(self) -> None:
        for obj, name in self._undo:
            try:
                delattr(obj, name)  # back to the class attribute
            except AttributeError:
                pass
        self._undo.clear()


# ---------------------------------------------------------------------------------- benches
def spec_for(preset: str, support: str | None):
    """The preset's ContainerSpec, with the support rule ``support`` when given."""
    spec = get_preset(preset).spec()
    return spec if support is None else dataclasses.replace(spec, support_rule=support)


def bench_reference(preset: str, budget_s: float, seed: int, support: str | None = None) -> dict[str, Any]:
    """ReferenceBin on random actions for ``budget_s`` seconds; placements per second."""
    p = get_preset(preset)
    source = p.make_source(seed)
    rb = ReferenceBin(spec_for(preset, support))
    rng = np.random.default_rng(seed)
    episode = 0
    seq = source.sequence(episode)
    ptr = 0
    placements = 0
    lengths: list[int] = []
    utilization: list[float] = []
    t0 = now()
    deadline = t0 + budget_s
    while True:
        closed = ptr >= len(seq)
        if not closed:
            placement, closed = rb.step(seq[ptr], int(rng.integers(0, NUM_ACTIONS)))
        if closed:
            lengths.append(rb.num_items)
            utilization.append(rb.utilization)
            rb.reset()
            episode += 1
            seq = source.sequence(episode)
            ptr = 0
        else:
            placements += 1
            ptr += 1
        t = now()
        if t >= deadline:
            break
    seconds = t - t0
    return {
        "preset": preset,
        "support": rb.spec.support_rule,
        "impl": "numpy-reference",
        "num_bins": 1,
        "include_grid": None,
        "steps": placements,
        "bin_steps": placements,
        "seconds": seconds,
        "bin_steps_per_s": placements / seconds,
        "ms_per_step": 1e3 * seconds / max(placements, 1),
        "chunk_bin_steps_per_s": [],
        "episodes_closed": len(lengths),
        "mean_episode_length": float(np.mean(lengths)) if lengths else None,
        "mean_utilization": float(np.mean(utilization)) if utilization else None,
        "budget_s": budget_s,
    }


def run_timed(step, engine, rng, num_bins: int, steps: int, burn_in: int, chunks: int, sync):
    """Burn in with ``burn_in`` untimed calls of ``step(actions) -> terminations``, then time
    ``steps`` calls in ``chunks``. Returns the row fields shared by every Taichi config."""
    t0 = now()
    for _ in range(burn_in):
        step(rng.integers(0, NUM_ACTIONS, size=num_bins))
    sync()
    burn_s = now() - t0
    actions = rng.integers(0, NUM_ACTIONS, size=(steps, num_bins))
    bounds = chunk_bounds(steps, chunks)
    items_start = float(engine.num_items.to(torch.float64).mean())
    terminations = 0
    sync()
    times = [now()]
    for c in range(len(bounds) - 1):
        for i in range(bounds[c], bounds[c + 1]):
            terminations += step(actions[i])
        sync()
        times.append(now())
    return {
        **rate_summary(bounds, times, num_bins),
        "burn_in_steps": burn_in,
        "burn_in_s": burn_s,
        "terminations": terminations,
        "mean_items_in_bin_start": items_start,
        "mean_items_in_bin_end": float(engine.num_items.to(torch.float64).mean()),
    }


def bench_env(
    preset: str,
    num_bins: int,
    include_grid: bool,
    steps: int,
    burn_in: int,
    args: argparse.Namespace,
    profile_steps: int = 0,
    support: str | None = None,
) -> dict[str, Any]:
    """``BinPackVectorEnv.step`` with random actions: warm-up + burn-in untimed, then timed."""
    from tibin.env import BinPackVectorEnv

    sync = Sync(args.device)
    env = BinPackVectorEnv(
        num_envs=num_bins,
        preset=preset,
        support_rule=support,
        include_grid=include_grid,
        seed=args.seed,
        device=args.device,
        taichi_arch=args.taichi_arch,
    )
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)

    def step(actions: np.ndarray) -> int:
        _, _, terminated, _, _ = env.step(actions)
        return int(np.count_nonzero(terminated))

    row = {
        "preset": preset,
        "support": env.engine.spec.support_rule,
        "impl": "taichi-env",
        "num_bins": num_bins,
        "include_grid": include_grid,
        **run_timed(step, env.engine, rng, num_bins, steps, burn_in, args.chunks, sync),
    }
    if profile_steps > 0:
        row["profile"] = profile_env(env, rng, profile_steps, sync)
    env.close()
    step = env = None  # free the state before the next config
    gc.collect()
    return row


def profile_env(env, rng, steps: int, sync) -> dict[str, Any]:
    """Where ``env.step`` spends its time: wraps the engine and env methods of this instance
    (untimed in the rows above) and reports exclusive wall time per call, per step."""
    prof = CallProfiler()
    eng = env.engine
    for obj, name, label in (
        (eng, "place", "engine.place"),
        (eng, "show", "engine.show"),
        (eng, "reset", "engine.reset"),
        (env, "_observation", "env._observation (dict, clone, numpy copies)"),
        (env, "action_features", "env.action_features"),
        (env, "_start_episodes", "env._start_episodes (python loop)"),
        (env.source, "sequence", "source.sequence"),
        (env, "_base_info", "env._base_info"),
        (env, "_to_out", "env._to_out (info copies)"),
    ):
        prof.wrap(obj, name, label)
    step_total = 0.0
    terminations = 0
    try:
        for _ in range(steps):
            a = rng.integers(0, NUM_ACTIONS, size=env.num_envs)
            t0 = now()
            _, _, terminated, _, _ = env.step(a)
            sync()
            step_total += now() - t0
            terminations += int(np.count_nonzero(terminated))
    finally:
        prof.unwrap()
    accounted = sum(prof.excl.values())
    calls = {
        label: {
            "ms_per_step": 1e3 * prof.excl[label] / steps,
            "inclusive_ms_per_step": 1e3 * prof.incl[label] / steps,
            "share": prof.excl[label] / step_total,
            "calls": prof.calls[label],
        }
        for label in sorted(prof.excl, key=lambda k: -prof.excl[k])
    }
    calls["env.step rest (validation, reward, masks)"] = {
        "ms_per_step": 1e3 * (step_total - accounted) / steps,
        "inclusive_ms_per_step": None,
        "share": (step_total - accounted) / step_total,
        "calls": steps,
    }
    return {
        "steps": steps,
        "ms_per_step": 1e3 * step_total / steps,
        "terminations": terminations,
        "exclusive": calls,
    }


def bench_engine(
    preset: str,
    num_bins: int,
    steps: int,
    burn_in: int,
    args: argparse.Namespace,
    support: str | None = None,
) -> dict[str, Any]:
    """PackingEngine driven directly (place, show, reset by mask); no reward/observation."""
    from tibin.engine import PackingEngine

    sync = Sync(args.device)
    p = get_preset(preset)
    dev = torch.device(args.device)
    engine = PackingEngine(spec_for(preset, support), num_bins, device=dev, taichi_arch=args.taichi_arch)
    source = p.make_source(args.seed)
    pool_size = int(min(max(num_bins, 16), 256))
    L, W, H = p.container_dims
    sentinel = max(L, W, H) + 1  # fits nowhere: ends a sequence like the env does
    pool = torch.full((pool_size, source.max_len + 1, 3), sentinel, dtype=torch.int32)
    for k in range(pool_size):
        seq = torch.as_tensor(source.sequence(k), dtype=torch.int32)
        pool[k, : len(seq)] = seq
    pool = pool.to(dev)
    seq_idx = torch.arange(num_bins, device=dev) % pool_size
    ptr = torch.zeros(num_bins, dtype=torch.int64, device=dev)
    next_seq = [num_bins]
    rng = np.random.default_rng(args.seed)

    def items() -> torch.Tensor:
        return pool[seq_idx, ptr]

    def step(actions: np.ndarray) -> int:
        engine.place(torch.from_numpy(actions).to(dev))
        ptr.add_(1)
        closed = engine.show(items()) == 0
        n = int(closed.sum())
        if n:
            engine.reset(closed)
            seq_idx[closed] = (torch.arange(n, device=dev) + next_seq[0]) % pool_size
            next_seq[0] += n
            ptr[closed] = 0
            engine.show(items(), closed)
        return n

    engine.reset()
    engine.show(items())
    row = {
        "preset": preset,
        "support": engine.spec.support_rule,
        "impl": "taichi-engine",
        "num_bins": num_bins,
        "include_grid": None,
        **run_timed(step, engine, rng, num_bins, steps, burn_in, args.chunks, sync),
        "item_pool_sequences": pool_size,
    }
    engine = pool = None  # free the state before the next config
    gc.collect()
    return row


def warm_up(presets: list[str], args: argparse.Namespace) -> dict[str, float]:
    """Compile every kernel (and touch the autoreset path) on tiny batches, untimed."""
    from tibin.env import BinPackVectorEnv

    out = {}
    t0 = now()
    init_taichi(args.taichi_arch)
    out["init_taichi_s"] = now() - t0
    for preset in presets:
        t0 = now()
        env = BinPackVectorEnv(
            num_envs=2, preset=preset, seed=args.seed, device=args.device, taichi_arch=args.taichi_arch
        )
        env.reset(seed=args.seed)
        rng = np.random.default_rng(args.seed)
        for _ in range(5000):  # until a bin closes and is reset (a few hundred steps at most)
            _, _, terminated, _, _ = env.step(rng.integers(0, NUM_ACTIONS, size=2))
            if terminated.any():
                break
        env.close()
        out[preset] = now() - t0
    return out


# ---------------------------------------------------------------------------------- output
def fmt_rate(v: float) -> str:
    return f"{v:,.0f}"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| preset | support | impl | bins | grid | steps | bin-steps/s | ms/step "
        "| chunk min-max (bin-steps/s) | x numpy |"
    )
    lines = [head, "| --- | --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        grid = "-" if r["include_grid"] is None else ("yes" if r["include_grid"] else "no")
        chunks = r["chunk_bin_steps_per_s"]
        spread = f"{fmt_rate(min(chunks))}-{fmt_rate(max(chunks))}" if chunks else "-"
        sp = r.get("speedup_vs_numpy")
        lines.append(
            f"| {r['preset']} | {r['support']} | {r['impl']} | {r['num_bins']} | {grid} | {r['steps']} | "
            f"{fmt_rate(r['bin_steps_per_s'])} | {r['ms_per_step']:.2f} | {spread} | "
            f"{'-' if sp is None else f'{sp:.1f}x'} |"
        )
    return "\n".join(lines)


def profile_text(rows: list[dict[str, Any]]) -> str:
    out = []
    for r in rows:
        prof = r.get("profile")
        if not prof:
            continue
        grid = "grid" if r["include_grid"] else "no grid"
        out.append(
            f"\nProfile: {r['preset']} taichi-env {r['num_bins']} bins, {grid}: "
            f"{prof['ms_per_step']:.1f} ms/step over {prof['steps']} steps "
            f"({prof['terminations']} terminations); exclusive time per call:"
        )
        for label, c in prof["exclusive"].items():
            out.append(f"  {label:48s} {c['ms_per_step']:8.2f} ms/step  {100 * c['share']:5.1f} %")
    return "\n".join(out)


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, allow_nan=False, default=float)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def check_targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for r in rows:
        if r["impl"] == "taichi-env" and r["num_bins"] == TARGET_BINS and r["include_grid"]:
            out.append(
                {
                    "preset": r["preset"],
                    "what": f"taichi-env, {TARGET_BINS} bins, grid, support {r['support']}",
                    "bin_steps_per_s": r["bin_steps_per_s"],
                    "rate_target": TARGET_RATE if r["preset"] == TARGET_PRESET else None,
                    "rate_met": r["bin_steps_per_s"] >= TARGET_RATE if r["preset"] == TARGET_PRESET else None,
                    "speedup_vs_numpy": r.get("speedup_vs_numpy"),
                    "speedup_target": TARGET_SPEEDUP,
                    "speedup_met": (r.get("speedup_vs_numpy") or 0.0) >= TARGET_SPEEDUP,
                }
            )
    return out


def support_ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each Taichi row's rate relative to the ``partial`` row of the same preset, impl, bins and
    grid (when ``partial`` was measured too), with issue 16's target for ``stable``."""
    base = {
        (r["preset"], r["impl"], r["num_bins"], r["include_grid"]): r["bin_steps_per_s"]
        for r in rows
        if r["support"] == "partial"
    }
    out = []
    for r in rows:
        key = (r["preset"], r["impl"], r["num_bins"], r["include_grid"])
        if r["support"] == "partial" or key not in base or r["impl"] == "numpy-reference":
            continue
        ratio = r["bin_steps_per_s"] / base[key]
        target = TARGET_STABLE_RATIO if r["support"] == "stable" else None
        out.append(
            {
                "preset": r["preset"],
                "support": r["support"],
                "impl": r["impl"],
                "num_bins": r["num_bins"],
                "include_grid": r["include_grid"],
                "ratio_vs_partial": ratio,
                "ratio_target": target,
                "ratio_met": None if target is None else ratio >= target,
            }
        )
    return out


def ratios_text(ratios: list[dict[str, Any]]) -> str:
    lines = []
    for t in ratios:
        grid = "" if t["include_grid"] is None else (", grid" if t["include_grid"] else ", no grid")
        line = f"- {t['preset']} {t['impl']} {t['num_bins']} bins{grid}: "
        line += f"{t['support']} {t['ratio_vs_partial']:.2f}x partial"
        if t["ratio_target"] is not None:
            line += f" (target >= {t['ratio_target']}x: {'met' if t['ratio_met'] else 'MISSED'})"
        lines.append(line)
    return "\n".join(lines)


def targets_text(targets: list[dict[str, Any]]) -> str:
    lines = []
    for t in targets:
        parts = []
        if t["rate_target"] is not None:
            ok = "met" if t["rate_met"] else "MISSED"
            rate, target = fmt_rate(t["bin_steps_per_s"]), fmt_rate(t["rate_target"])
            parts.append(f"{rate} bin-steps/s vs >= {target}: {ok}")
        ok = "met" if t["speedup_met"] else "MISSED"
        parts.append(f"{t['speedup_vs_numpy']:.1f}x numpy vs >= {t['speedup_target']:.0f}x: {ok}")
        lines.append(f"- {t['preset']} ({t['what']}): " + "; ".join(parts))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description="Full env steps per second: tibin's Taichi vector env vs the NumPy reference.",
    )
    add_outputs(ap, DEFAULT_OUT)
    ap.add_argument("--quick", action="store_true", help="smoke run: tiny step counts and budgets")
    ap.add_argument(
        "--bins", type=int, nargs="+", default=[1, 64, 1024], help="num_bins values (default 1 64 1024)"
    )
    ap.add_argument(
        "--presets", nargs="+", default=["paper-m1", "pct"], help="item presets (default paper-m1 pct)"
    )
    ap.add_argument(
        "--support",
        nargs="+",
        default=None,
        choices=SUPPORT_RULES,
        help="support rules to measure, each in every config (default: each preset's own)",
    )
    ap.add_argument("--taichi-arch", default="cpu", choices=TAICHI_ARCHS, help="Taichi backend (default cpu)")
    ap.add_argument(
        "--device", default=None, help="torch device of the state (default: cuda for arch cuda, else cpu)"
    )
    ap.add_argument("--steps", type=int, default=None, help="timed steps per config (default ~40k bin-steps)")
    ap.add_argument(
        "--burn-in",
        type=int,
        default=None,
        help="untimed steps before timing (default: 1.5 x the reference's mean episode length)",
    )
    ap.add_argument(
        "--reference-seconds", type=float, default=None, help="NumPy reference budget per preset (default 5)"
    )
    ap.add_argument("--chunks", type=int, default=5, help="clock the timed window in N chunks (default 5)")
    ap.add_argument("--profile", action="store_true", help="per-call breakdown of env.step, largest bins")
    ap.add_argument("--profile-steps", type=int, default=None, help="steps of the profile pass (default 30)")
    ap.add_argument("--torch-threads", type=int, default=None, help="torch.set_num_threads (default torch's)")
    ap.add_argument("--seed", type=int, default=0, help="items and actions (default 0)")
    args = ap.parse_args(argv)
    check_outputs(args, ap)
    for name in args.presets:
        if name not in PRESETS:
            ap.error(f"unknown preset {name!r}; choose from {', '.join(sorted(PRESETS))}")
    if any(b < 1 for b in args.bins):
        ap.error("--bins values must be >= 1")
    if args.steps is not None and args.steps < 1:
        ap.error("--steps must be >= 1")
    if args.burn_in is not None and args.burn_in < 0:
        ap.error("--burn-in must be >= 0")
    if args.device is None:
        args.device = "cuda" if args.taichi_arch == "cuda" else "cpu"
    if args.reference_seconds is None:
        args.reference_seconds = 0.3 if args.quick else 5.0
    if args.profile_steps is None:
        args.profile_steps = 3 if args.quick else 30
    args.bins = sorted(set(args.bins))
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.torch_threads is not None:
        torch.set_num_threads(args.torch_threads)
    wide = max(args.bins)
    load_start = load_average()
    print(f"warming up (taichi arch {args.taichi_arch}) ...", flush=True)
    warm = warm_up(args.presets, args)
    machine = machine_info(args.taichi_arch, args.device)
    rows: list[dict[str, Any]] = []
    t_start = now()
    for preset, support in [(p, s) for p in args.presets for s in (args.support or [None])]:
        ref = bench_reference(preset, args.reference_seconds, args.seed, support)
        ref_rate = ref["bin_steps_per_s"]
        ep_len = ref["mean_episode_length"] if ref["episodes_closed"] >= 3 else None
        ep_len_source = "reference" if ep_len is not None else "estimate"
        if ep_len is None:
            ep_len = estimated_episode_length(preset)
        if args.burn_in is not None:
            burn_in = args.burn_in
        elif args.quick:
            burn_in = 2
        else:
            burn_in = int(round(1.5 * ep_len))
        ref["speedup_vs_numpy"] = 1.0
        rows.append(ref)
        print(
            f"{preset} ({ref['support']}): numpy-reference {fmt_rate(ref_rate)} bin-steps/s "
            f"(episode length {ep_len:.0f} [{ep_len_source}], burn-in {burn_in} steps)",
            flush=True,
        )
        configs = [("env", b, True) for b in args.bins] + [("env", wide, False), ("engine", wide, None)]
        for kind, b, grid in configs:
            steps = args.steps if args.steps is not None else steps_for(b, args.quick)
            if kind == "env":
                prof = args.profile_steps if (args.profile and b == wide) else 0
                row = bench_env(preset, b, grid, steps, burn_in, args, profile_steps=prof, support=support)
            else:
                row = bench_engine(preset, b, steps, burn_in, args, support=support)
            row["speedup_vs_numpy"] = row["bin_steps_per_s"] / ref_rate
            row["episode_length_used"] = ep_len
            rows.append(row)
            print(
                f"{preset} ({row['support']}): {row['impl']:13s} bins={b:<5d} "
                f"grid={'-' if grid is None else grid!s:5s} "
                f"{fmt_rate(row['bin_steps_per_s']):>9s} bin-steps/s "
                f"({row['ms_per_step']:.2f} ms/step, {row['speedup_vs_numpy']:.1f}x numpy)",
                flush=True,
            )
    total_s = now() - t_start
    targets = check_targets(rows)
    ratios = support_ratios(rows)
    table = markdown_table(rows)
    print()
    print(table)
    if targets:
        print()
        print("Targets (reported, not asserted):")
        print(targets_text(targets))
    if ratios:
        print()
        print("Support rules against partial (same run):")
        print(ratios_text(ratios))
    text = profile_text(rows)
    if text:
        print(text)
    data = {
        "benchmark": "env_throughput",
        "schema_version": 1,
        "command": [Path(sys.executable).name, *sys.argv],
        "args": args_record(args),
        "machine": machine,
        "load_average_start": load_start,
        "load_average_end": load_average(),
        "warmup_s": warm,
        "total_s": total_s,
        "rows": rows,
        "targets": targets,
        "support_ratios": ratios,
        "table_markdown": table,
    }
    write_json_atomic(args.out, data)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
