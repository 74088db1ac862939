"""``scripts/train_taichi.py`` loaded as a module (once), and the arguments of a tiny run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load():
    if "train_taichi" in sys.modules:
        return sys.modules["train_taichi"]
    spec = importlib.util.spec_from_file_location("train_taichi", ROOT / "scripts" / "train_taichi.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["train_taichi"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


train_mod = _load()


def tiny_args(out_dir, **kw):
    """``Args`` of a run of a few seconds on ``pct`` (16 bins x 8 steps x 6 updates), no
    evaluations, ``latest.pt`` every 2 updates; ``kw`` overrides any field."""
    base = dict(
        preset="pct",
        num_bins=16,
        num_steps=8,
        total_timesteps=16 * 8 * 6,
        eval_interval=0,
        final_eval_episodes=0,
        save_interval=2,
        hidden=32,
        channels=4,
        out_dir=str(out_dir),
        quiet=True,
    )
    base.update(kw)
    return train_mod.Args(**base)
