"""The ``tibin`` command.

``tibin eval``      pack item sequences with a policy on parallel bins, print the paper's Tables 3
                    and 4 (optionally against ``--compare``), write every placement (``--out``).
``tibin plot``      PNG figures of a results file (the paper's Fig. 8: per-episode utilization
                    and items, histograms, the best and worst bins in 3D from top and bottom).
``tibin view``      one self-contained interactive HTML page of an episode (rotate, step through).
``tibin audit``     physics check of a results file: the planned boxes spawned in SAPIEN one
                    after another; how many moved more than 1 cm or tilted more than 5 deg.
``tibin presets``   the built-in item settings.

Bad input (unknown preset or policy, unreadable or malformed item file, an item that fits no
container, bad numbers, a bad results file, an output path that cannot be written, a run too
big for the memory) gives one line ``tibin: error: ...`` and exit status 2
(:func:`tibin._io.run_cli`). Output paths are checked before the work starts.
"""

from __future__ import annotations

import argparse
import os
import sys

from ._io import OneLineParser, check_writable, run_cli
from .types import (
    DEFAULT_MAX_EPS,
    MAX_STABLE_MARGIN_TICKS,
    STABLE_MARGIN_TICKS,
    SUPPORT_RULES,
    TICKS_PER_CELL,
)


def _setting(args):
    """(spec, source, source name, indices) from the command line (:func:`tibin.setting.resolve_setting`)."""
    from .setting import resolve_setting

    if args.items is not None:
        if args.container is None:
            raise ValueError("--items needs --container L W H")
        if args.preset is not None:
            raise ValueError("give --preset or --items, not both")
    elif args.first is not None or args.last is not None:
        raise ValueError("--first / --last select sequences of an --items file")
    setting = resolve_setting(
        preset=args.preset,
        items=args.items,
        container_dims=args.container,
        support_rule=args.support,
        allow_rotation=False if args.no_rotation else None,
        max_eps=args.max_eps,
        stable_margin_ticks=args.stable_margin,
        seed=args.seed,
        first=args.first,
        last=args.last,
        limit=args.episodes,
    )
    if args.items is not None:
        return setting.spec, setting.source, setting.name, setting.source.indices()
    episodes = 100 if args.episodes is None else args.episodes
    return setting.spec, setting.source, setting.name, range(episodes)


def _rule_name(spec) -> str:
    """The support rule, with the stable rule's margin (``stable (margin 3 ticks)``)."""
    if spec.support_rule == "stable":
        return f"stable (margin {spec.stable_margin_ticks} ticks)"
    return spec.support_rule


def _run_eval(args, policy_name: str, spec, source, indices):
    from tqdm import tqdm

    from .evaluate import evaluate
    from .policies import make_policy

    policy = make_policy(policy_name, spec)
    with tqdm(total=len(indices), unit="episode", desc=policy_name, disable=args.quiet, leave=False) as bar:
        result = evaluate(
            spec,
            source,
            policy,
            indices,
            num_bins=args.bins,
            seed=args.seed,
            taichi_arch=args.taichi_arch,
            progress=lambda n: bar.update(n - bar.n),
        )
    return result


def _check_results_memory(args, spec, source, indices) -> None:
    """Refuse, before the run, an evaluation whose results cannot fit in memory."""
    from .evaluate import estimate_result_bytes
    from .memory import require_memory

    evaluations = 2 if args.compare else 1
    need = estimate_result_bytes(spec, source, indices, evaluations)
    per_episode = need // (evaluations * len(indices))
    require_memory(
        need,
        f"--episodes {len(indices)}: keeping every placement of {len(indices)} episodes"
        f"{' for both policies' if evaluations == 2 else ''} (~{per_episode} bytes per episode)",
    )


def _eval(args) -> int:
    from ._io import write_json_atomic
    from .viewer import PLOT_NAMES

    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    if args.bins < 1:
        raise ValueError("--bins must be >= 1")
    if args.episodes is not None and args.episodes < 1:
        raise ValueError("--episodes must be >= 1")
    inputs = [args.items] if args.items else []
    if args.out is not None:
        check_writable(args.out, "--out", inputs=inputs)
    if args.plot is not None:
        check_writable(args.plot, "--plot", folder=True, files=PLOT_NAMES, inputs=inputs)
    spec, source, source_name, indices = _setting(args)

    from .evaluate import format_table, paired_difference, results_dict, summary  # torch, taichi
    from .policies import make_policy

    make_policy(args.policy, spec)  # fail fast on a bad name or checkpoint
    if args.compare:
        make_policy(args.compare, spec)
    if not indices:
        raise ValueError("no sequences selected")
    _check_results_memory(args, spec, source, indices)
    print(
        f"tibin eval: {args.policy} on {source_name}, container "
        f"{' x '.join(map(str, spec.container_dims))}, support {_rule_name(spec)}, "
        f"rotation {'on' if spec.allow_rotation else 'off'}, {len(indices)} episodes, "
        f"{min(args.bins, len(indices))} bins in parallel"
    )
    result = _run_eval(args, args.policy, spec, source, indices)
    other = _run_eval(args, args.compare, spec, source, indices) if args.compare else None
    util = summary([100 * r.utilization for r in result.episodes])
    items = summary([r.num_items for r in result.episodes])
    o_util = summary([100 * r.utilization for r in other.episodes]) if other else None
    o_items = summary([r.num_items for r in other.episodes]) if other else None
    print()
    print(format_table("Utilization", "space utilization %", util, args.policy, o_util, args.compare or ""))
    print()
    print(format_table("Items", "items placed per episode", items, args.policy, o_items, args.compare or ""))
    print(
        f"\n{args.policy}: {util['average']:.1f} +- {util['std']:.1f} % over {len(indices)} episodes, "
        f"{result.ms_per_placement:.3f} ms per placement ({result.num_placements} placements, "
        f"{result.seconds:.1f} s)"
    )
    if other:
        print(
            f"{args.compare}: {o_util['average']:.1f} +- {o_util['std']:.1f} %, "
            f"{other.ms_per_placement:.3f} ms per placement"
        )
        diff, se = paired_difference(result, other)
        print(
            f"difference: {diff:+.2f} +- {se:.2f} points (mean and standard error of the paired "
            f"per-episode difference, {args.policy} minus {args.compare})"
        )
    if args.out is not None:
        data = results_dict(spec, source_name, result, args.seed)
        if other:
            data["compare"] = results_dict(spec, source_name, other, args.seed)
        write_json_atomic(args.out, data)
        print(f"wrote {args.out}")
    if args.plot is not None:
        from .viewer import plot_results, validate_results

        data = validate_results(results_dict(spec, source_name, result, args.seed), source_name)
        for path in plot_results(data, args.plot):
            print(f"wrote {path}")
    return 0


def _plot(args) -> int:
    from .results import load_results
    from .viewer import PLOT_NAMES, plot_results

    names = [args.prefix + name for name in PLOT_NAMES]
    check_writable(args.out, "--out", folder=True, files=names, inputs=[args.results])
    data = load_results(args.results)
    for path in plot_results(data, args.out, prefix=args.prefix):
        print(f"wrote {path}")
    return 0


def _view(args) -> int:
    from .results import load_results
    from .viewer import write_viewer

    if args.out is not None:
        out = check_writable(args.out, "--out", inputs=[args.results])
    else:
        out = f"{os.path.splitext(args.results)[0]}-episode{args.episode}.html"
        out = check_writable(out, "the default --out", inputs=[args.results])
    data = load_results(args.results)
    path = write_viewer(data, args.episode, out)
    print(f"wrote {path} (open it in a browser: drag to rotate, slider to step through placements)")
    return 0


def _presets(_args) -> int:
    from .items import PRESETS

    width = max(len(name) for name in PRESETS)
    for p in PRESETS.values():
        dims = " x ".join(map(str, p.container_dims))
        rotation = "on" if p.allow_rotation else "off"
        print(f"{p.name:{width}s} {dims:12s} {p.support_rule:8s} rotation {rotation}")
        print(f"{'':{width}s} {p.description}")
    print("Presets of one container, rule and rotation mix with '+' (half the episodes each), e.g.")
    print("--preset zhao2021-cut1+zhao2021-cut2")
    return 0


def _add_eval_arguments(p: argparse.ArgumentParser, default_policy: str) -> None:
    p.add_argument(
        "--preset",
        default=None,
        help="item preset, or presets mixed with '+' (default paper-m1; see `tibin presets`)",
    )
    p.add_argument("--items", default=None, help="item file (.jsonl, .csv, .pt) instead of a preset")
    p.add_argument("--container", type=int, nargs=3, metavar=("L", "W", "H"), help="container cells")
    p.add_argument(
        "--support", default=None, choices=SUPPORT_RULES, help="support rule (default: the preset's)"
    )
    p.add_argument(
        "--stable-margin",
        type=int,
        default=None,
        metavar="TICKS",
        help=f"the stable rule's margin in 1/{TICKS_PER_CELL} cell (0..{MAX_STABLE_MARGIN_TICKS}; "
        f"default {STABLE_MARGIN_TICKS})",
    )
    p.add_argument("--no-rotation", action="store_true", help="forbid orientation 1")
    p.add_argument(
        "--policy", default=default_policy, help="ep-priority, dblf, first-fit, heightmap-min, ..."
    )
    p.add_argument("--compare", default=None, help="a second policy: adds its column and the difference")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default 100; all of a file)")
    p.add_argument("--first", type=int, default=None, help="first sequence (0-based line) of --items")
    p.add_argument("--last", type=int, default=None, help="last sequence (inclusive) of --items")
    p.add_argument("--bins", type=int, default=100, help="episodes packed in parallel")
    p.add_argument("--seed", type=int, default=0, help="item generator seed (presets) and random policy")
    p.add_argument(
        "--max-eps",
        type=int,
        default=DEFAULT_MAX_EPS,
        help=f"extreme points kept per bin ({DEFAULT_MAX_EPS})",
    )
    p.add_argument("--out", default=None, help="write every episode and placement to this JSON file")
    p.add_argument("--plot", default=None, metavar="DIR", help="also write the PNG figures to DIR")
    p.add_argument("--taichi-arch", default="cpu", choices=["cpu", "cuda", "vulkan"])
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_eval)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="tibin", description="online 3D bin packing on parallel bins")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_eval_arguments(
        sub.add_parser("eval", help="evaluate a policy and print the paper's tables"), "ep-priority"
    )
    plot = sub.add_parser("plot", help="PNG figures of a results file (per-episode series, best/worst bins)")
    plot.add_argument("results", help="a results.json written by `tibin eval --out`")
    plot.add_argument("--out", default="plots", help="folder of the PNG files (default ./plots)")
    plot.add_argument("--prefix", default="", help="prefix of the file names")
    plot.set_defaults(func=_plot)
    view = sub.add_parser("view", help="one interactive, self-contained HTML page of an episode")
    view.add_argument("results", help="a results.json written by `tibin eval --out`")
    view.add_argument("--episode", type=int, default=0, help="the episode's index field (default 0)")
    view.add_argument("--out", default=None, help="HTML file (default RESULTS-episodeK.html)")
    view.set_defaults(func=_view)
    sub.add_parser(
        "audit",
        help="physics check of a results file in SAPIEN (see `tibin audit --help`)",
        add_help=False,
    )
    presets = sub.add_parser("presets", help="list the item presets")
    presets.set_defaults(func=_presets)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``tibin`` command: returns the exit status (2 with one line on stderr for bad input,
    see :func:`tibin._io.run_cli`)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "audit":  # its own parser (tibin.audit)
        from .audit import main_audit

        return main_audit(argv[1:])

    def body() -> int:
        args = build_parser().parse_args(argv)
        return args.func(args)

    return run_cli("tibin", body)


if __name__ == "__main__":
    sys.exit(main())
