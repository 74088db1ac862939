"""The ``tibin`` command.

``tibin demo``: the main job until a trained agent ships: packs episodes of a preset with the
paper's heuristic alone (extreme point priority sorting) on parallel bins and prints the paper's
table. ``tibin presets``: the built-in item settings.
"""

from __future__ import annotations

import argparse
import os
import sys


def _demo(args) -> int:
    from tqdm import tqdm

    from .env import BinPackVectorEnv
    from .evaluate import POLICIES, run_episodes, summary

    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    if args.episodes < 1 or args.bins < 1:
        raise ValueError("--episodes and --bins must be >= 1")
    env = BinPackVectorEnv(
        num_envs=min(args.bins, args.episodes),
        preset=args.preset,
        items=args.items,
        container_dims=tuple(args.container) if args.container else None,
        support_rule=args.support,
        allow_rotation=False if args.no_rotation else None,
        include_grid=False,
        taichi_arch=args.taichi_arch,
    )
    policy = POLICIES[args.policy]
    spec = env.container
    print(
        f"tibin demo: {args.policy} on {args.items or args.preset}, container "
        f"{' x '.join(map(str, spec.container_dims))}, support {spec.support_rule}, "
        f"rotation {'on' if spec.allow_rotation else 'off'}, {args.episodes} episodes on {env.num_envs} bins"
    )
    with tqdm(total=args.episodes, unit="episode", disable=args.quiet) as bar:
        results = run_episodes(env, policy, args.episodes, seed=args.seed, progress=lambda n: bar.update(1))
    util = summary([100 * r.utilization for r in results])
    items = summary([r.num_items for r in results])
    print(f"\n{'':12s}{'utilization %':>15s}{'items placed':>15s}")
    for row in ("highest", "top 5%", "average", "bottom 5%", "lowest"):
        print(f"{row:12s}{util[row]:15.1f}{items[row]:15.1f}")
    print(f"{'std':12s}{util['std']:15.1f}{items['std']:15.1f}")
    ms = run_episodes.last_seconds_per_step * 1e3
    print(f"\ntime per placement: {ms:.3f} ms (all bins together: one step places one item per bin)")
    return 0


def _presets(_args) -> int:
    from .items import PRESETS

    for p in PRESETS.values():
        dims = " x ".join(map(str, p.container_dims))
        rotation = "on" if p.allow_rotation else "off"
        print(f"{p.name:10s} {dims:12s} {p.support_rule:8s} rotation {rotation}")
        print(f"{'':10s} {p.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tibin", description="online 3D bin packing on parallel bins")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="pack a preset with the paper's heuristic and print the table")
    demo.add_argument("--preset", default="paper-m1", help="item preset (see `tibin presets`)")
    demo.add_argument("--items", default=None, help="item file (.jsonl, .csv, .pt) instead of a preset")
    demo.add_argument("--container", type=int, nargs=3, metavar=("L", "W", "H"), help="container cells")
    demo.add_argument("--support", default=None, help="support rule: partial, full, drl2021, none")
    demo.add_argument("--no-rotation", action="store_true", help="forbid orientation 1")
    demo.add_argument("--policy", default="ep-priority", choices=["ep-priority"])
    demo.add_argument("--episodes", type=int, default=100)
    demo.add_argument("--bins", type=int, default=100, help="episodes run in parallel")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--taichi-arch", default="cpu", choices=["cpu", "cuda", "vulkan"])
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)
    presets = sub.add_parser("presets", help="list the item presets")
    presets.set_defaults(func=_presets)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .items import ItemError
    from .types import SpecError

    args = build_parser().parse_args(argv)
    if getattr(args, "items", None) and args.preset == "paper-m1" and args.container is None:
        print("tibin: error: --items needs --container L W H", file=sys.stderr)
        return 2
    if getattr(args, "items", None):
        args.preset = None
    try:
        return args.func(args)
    except (ItemError, SpecError, ValueError, FileNotFoundError) as exc:
        print(f"tibin: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tibin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
