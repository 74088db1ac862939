"""Run one BinPackSuction-v1 episode: a policy plans, the suction Panda executes every box.

Usage::

    python scripts/run_maniskill.py --policy ep-priority --boxes 20 --seed 0 --out runs/robot
    python scripts/run_maniskill.py --policy checkpoint:runs/ppo/ckpt.pt --items boxes.jsonl \
        --container 40 30 20 --boxes 10 --no-video

Writes into ``--out`` (default ``runs/maniskill``): ``results.json`` (settings, per-box records,
summary), ``storyboard.png`` (the bin after each of an even sample of ``--storyboard-boxes``
boxes, default 12, the first and the last included, each titled with the box, its target cell and
its placement error, red when not as planned; then the final bin from above and from the side:
:mod:`tibin.maniskill_task.storyboard`) and ``episode.mp4`` (every second control step, 10 frames
per simulated second, played at 20 fps; needs the ``imageio-ffmpeg`` wheel, which ships its own
ffmpeg binary). Prints one line per box and a final table: planned vs executed utilization, mean
placement and measurement errors, wall time per box. The per-box wall time excludes the pictures
(frames for the video and the storyboard are rendered on the CPU and timed separately);
``--no-video --no-storyboard`` gives the plain benchmark. ``--trace`` also writes ``trace.npz``
(every placed box's xy, yaw and tilt error after every placement: which placement moved a box,
or whether it crept), and the table's "largest error gain after release" says how far any box
went after it was let go.

Bad input (unknown policy or preset, unreadable item file, a box larger than the container or
the pick area, bad numbers, an ``--out`` folder that cannot be written: checked before the
episode starts) prints one line ``run_maniskill: error: ...`` and exits with status 2
(:func:`tibin._io.run_cli`); a placement the arm cannot reach exits with status 1 after writing
what was done; an episode that ran but failed (a box out of tolerance: moved, turned or
toppled; a failed pick) exits with status 3, its table's first row says ``FAILED at box N``
(the placement during which the first box went out of tolerance) and ``results.json`` has
``summary.failed_at_box`` and ``summary.failed_boxes``.

``--support partial|stable|full|drl2021|none`` picks the engine's support rule (default
:data:`tibin.setting.ROBOT_SUPPORT_RULE`, ``stable``: the preset's ``partial`` topples with the
robot's clearances), ``--stable-margin TICKS`` the ``stable`` rule's margin, and ``--clearance
C`` how much narrower than its cells each box is in ``x`` and ``y`` (cells, default 0.3).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from tibin._io import (
    OneLineParser,
    atomic_write,
    check_writable,
    one_line,
    print_error,
    run_cli,
    write_json_atomic,
)
from tibin.maniskill_task.realism import SWITCHES
from tibin.maniskill_task.storyboard import DEFAULT_BOXES as STORYBOARD_BOXES  # SAPIEN loads on use
from tibin.types import SUPPORT_RULES

PROG = "run_maniskill"

#: the files written into ``--out``
RESULTS_NAME, STORYBOARD_NAME, VIDEO_NAME = "results.json", "storyboard.png", "episode.mp4"
TRACE_NAME = "trace.npz"


def build_parser() -> OneLineParser:
    ap = OneLineParser(prog=PROG, description="One BinPackSuction-v1 episode with a tibin policy.")
    ap.add_argument(
        "--policy", default="ep-priority", help="heuristic name, checkpoint:PATH or pretrained:NAME"
    )
    ap.add_argument("--boxes", type=int, default=10, help="boxes to place at most (10)")
    ap.add_argument("--seed", type=int, default=0, help="item sequence index and pick-pose randomization (0)")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--preset", default=None, help="item preset (default paper-m1)")
    src.add_argument("--items", default=None, help="item file (.jsonl / .csv / .pt); needs --container")
    ap.add_argument("--container", type=int, nargs=3, metavar=("L", "W", "H"), default=None)
    ap.add_argument("--cell-size", type=float, default=0.01, help="metres per cell (0.01)")
    ap.add_argument("--perception", choices=("camera", "ground_truth"), default="camera")
    ap.add_argument(
        "--support",
        choices=SUPPORT_RULES,
        default=None,
        help="the engine's support rule (default stable; partial topples with robot clearances)",
    )
    ap.add_argument(
        "--stable-margin",
        type=int,
        default=None,
        metavar="TICKS",
        help="the stable rule's margin in 1/20 cell (0..10; default tibin.types.STABLE_MARGIN_TICKS)",
    )
    ap.add_argument(
        "--clearance",
        type=float,
        default=None,
        help="how much narrower than its cells a box is in x and y, in cells (default 0.3)",
    )
    ap.add_argument(
        "--realism",
        default=None,
        metavar="SWITCHES",
        help="realism switches (tibin.maniskill_task.realism): "
        + ", ".join(SWITCHES)
        + ", several joined by +, or all (default: none)",
    )
    ap.add_argument("--out", default="runs/maniskill", help="output folder (runs/maniskill)")
    ap.add_argument("--no-video", action="store_true", help="no episode.mp4")
    ap.add_argument("--no-storyboard", action="store_true", help="no storyboard.png")
    ap.add_argument(
        "--storyboard-boxes",
        type=int,
        default=STORYBOARD_BOXES,
        metavar="N",
        help=f"boxes shown in storyboard.png: an even sample over the episode, first and last included "
        f"({STORYBOARD_BOXES})",
    )
    ap.add_argument("--quiet", action="store_true", help="no per-box lines")
    ap.add_argument(
        "--trace",
        action="store_true",
        help="write trace.npz: every placed box's errors after every placement (finds what moved a box)",
    )
    return ap


def _write_trace(rows: list[list[tuple[float, float, float]]], path: Path) -> None:
    """``trace.npz``: ``xy_error_mm``, ``yaw_error_deg``, ``tilt_deg``, each ``(placements,
    boxes)`` float64: row k is every record's error after placement k, NaN for the boxes not yet
    placed (record order, as in ``results.json``'s ``boxes``)."""
    n = len(rows)
    m = np.full((n, n, 3), np.nan)
    for k, row in enumerate(rows):
        m[k, : len(row)] = row

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, xy_error_mm=m[..., 0], yaw_error_deg=m[..., 1], tilt_deg=m[..., 2])

    atomic_write(path, write)


def _write_video(frames: list[np.ndarray], path: Path, fps: int) -> str | None:
    """Write the mp4; the reason as a string when it cannot be written."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary)
    except ImportError as err:
        return f"no mp4: imageio / imageio-ffmpeg missing ({err})"

    def write(tmp):
        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=8) as wr:
            for f in frames:
                wr.append_data(f)

    atomic_write(path, write, suffix=".tmp.mp4")  # ffmpeg picks the format by the suffix
    return None


def _summary(env, wall_s: float, ends: list[dict | None]) -> dict:
    """The episode's summary; ``ends[i]``: record i's errors at the end (``_box_error``), None
    for a box never picked."""
    recs = env.records
    n = len(recs)
    info = env.evaluate()
    # the camera names the box's sides along its own axes in [-45, 45) deg of yaw: a box near 45
    # deg may be seen with x and y swapped, which is the same box turned by 90 deg

    def swapped(v):
        return [v[1], v[0], v[2]]

    meas = [
        min(
            (
                np.abs(np.subtract(r["measured_size_m"], t))
                for t in (r["true_size_m"], swapped(r["true_size_m"]))
            ),
            key=lambda e: float(e.sum()),
        )
        for r in recs
    ]
    cells_ok = [r["measured_cells"] in (r["true_cells"], swapped(r["true_cells"])) for r in recs]
    picked = [r for r in recs if r["picked"]]
    ends_all = ends
    # the records' errors are taken when each box was released; these at the end of the episode
    ends = [e for e in ends if e is not None]  # in the order of ``picked``
    final = [1e3 * e["error_xy_m"] for e in ends]
    final_yaw = [e["error_yaw_deg"] for e in ends]
    # how far boxes went after their release: a box pushed by a later placement, or creeping
    moved_after = [1e3 * (e["error_xy_m"] - r["error_xy_m"]) for e, r in zip(ends, picked)]
    turned_after = [e["error_yaw_deg"] - r["error_yaw_deg"] for e, r in zip(ends, picked)]

    def mean(key, rs, scale=1.0):
        return float(np.mean([r[key] * scale for r in rs])) if rs else float("nan")

    failures: dict[str, int] = {}
    for r, e in zip(recs, ends_all):
        why = env.failure_of(r, e)
        if why is not None:
            failures[why] = failures.get(why, 0) + 1
    return {
        "boxes": n,
        "as_planned": int(info["num_as_planned"][0]),
        "failures": failures,
        "success": bool(info["success"][0]),
        "fail": bool(info["fail"][0]),
        "end_reason": env.end_reason,
        "failed_at_box": env.failed_at,
        "failed_boxes": list(env.failed_boxes),
        "planned_utilization": float(info["planned_utilization"][0]),
        "executed_utilization": float(info["executed_utilization"][0]),
        "mean_xy_error_mm": mean("error_xy_m", picked, 1e3),
        "max_xy_error_mm": float(max((r["error_xy_m"] * 1e3 for r in picked), default=float("nan"))),
        "final_mean_xy_error_mm": float(np.mean(final)) if final else float("nan"),
        "final_max_xy_error_mm": float(max(final, default=float("nan"))),
        "final_max_yaw_error_deg": float(max(final_yaw, default=float("nan"))),
        "max_xy_error_gain_after_release_mm": float(max(moved_after, default=float("nan"))),
        "max_yaw_error_gain_after_release_deg": float(max(turned_after, default=float("nan"))),
        "mean_z_error_mm": mean("error_z_m", picked, 1e3),
        "mean_yaw_error_deg": mean("error_yaw_deg", picked),
        "max_tilt_deg": float(max((r["tilt_deg"] for r in picked), default=float("nan"))),
        "mean_size_error_mm": float(np.mean(meas) * 1e3) if meas else float("nan"),
        "max_size_error_mm": float(np.max(meas) * 1e3) if meas else float("nan"),
        "cells_measured_right": float(np.mean(cells_ok)) if cells_ok else float("nan"),
        "wall_s_per_box": mean("wall_s", recs),
        "control_steps_per_box": mean("control_steps", recs),
        "perception_s_per_box": env.perception_seconds / max(n, 1),
        "picture_s": env.render_seconds,
        "episode_wall_s": wall_s,
    }


def _table(s: dict) -> str:
    if s["success"]:
        verdict = f"SUCCESS ({s['end_reason']})"
    else:
        where = "" if s.get("failed_at_box") is None else f" at box {s['failed_at_box']}"
        verdict = f"FAILED{where}: {s.get('error') or s['end_reason'] or 'episode not finished'}"
    rows = [
        ("episode", verdict),
        ("support rule / clearance", f"{s['support_rule']} / {s['clearance_mm']:.1f} mm"),
        ("boxes placed / as planned", f"{s['boxes']} / {s['as_planned']}"),
        (
            "boxes out of tolerance, why",
            ", ".join(f"{k} {v}" for k, v in sorted(s.get("failures", {}).items())) or "none",
        ),
        ("planned utilization", f"{100 * s['planned_utilization']:.2f} %"),
        ("executed utilization", f"{100 * s['executed_utilization']:.2f} %"),
        (
            "placement error xy (at release) mean / max",
            f"{s['mean_xy_error_mm']:.2f} / {s['max_xy_error_mm']:.2f} mm",
        ),
        (
            "xy error at the end mean / max",
            f"{s['final_mean_xy_error_mm']:.2f} / {s['final_max_xy_error_mm']:.2f} mm",
        ),
        ("yaw error at the end max", f"{s['final_max_yaw_error_deg']:.2f} deg"),
        (
            "largest error gain after release xy / yaw",
            f"{s['max_xy_error_gain_after_release_mm']:.2f} mm / "
            f"{s['max_yaw_error_gain_after_release_deg']:.2f} deg",
        ),
        ("placement error z mean", f"{s['mean_z_error_mm']:.2f} mm"),
        ("yaw error mean / tilt max", f"{s['mean_yaw_error_deg']:.2f} / {s['max_tilt_deg']:.2f} deg"),
        (
            "size measurement error mean / max",
            f"{s['mean_size_error_mm']:.2f} / {s['max_size_error_mm']:.2f} mm",
        ),
        ("cells measured right", f"{100 * s['cells_measured_right']:.0f} %"),
        ("wall time per box (no pictures)", f"{s['wall_s_per_box']:.3f} s"),
        ("  of which perception", f"{s['perception_s_per_box']:.3f} s"),
        ("control steps per box", f"{s['control_steps_per_box']:.0f}"),
        ("pictures (video + storyboard)", f"{s['picture_s']:.1f} s"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def main(argv=None) -> int:
    """The command: returns the exit status (see the module docstring)."""
    return run_cli(PROG, lambda: _main(list(sys.argv[1:] if argv is None else argv)))


def _main(argv: list[str]) -> int:
    def fail(msg, code=2) -> int:
        print_error(PROG, msg)
        return code

    args = build_parser().parse_args(argv)
    if args.boxes < 1:
        return fail(f"--boxes must be >= 1, got {args.boxes}")
    if args.seed < 0:
        return fail(f"--seed must be >= 0, got {args.seed}")
    if args.items is not None and args.container is None:
        return fail("--items needs --container L W H")
    if args.clearance is not None and not (math.isfinite(args.clearance) and 0 <= args.clearance < 1):
        return fail(f"--clearance must be in [0, 1) cells, got {args.clearance}")
    if args.storyboard_boxes < 1:
        return fail(f"--storyboard-boxes must be >= 1, got {args.storyboard_boxes}")
    names = [RESULTS_NAME] + [STORYBOARD_NAME] * (not args.no_storyboard) + [VIDEO_NAME] * (not args.no_video)
    names += [TRACE_NAME] * args.trace
    inputs = [args.items] if args.items else []
    out = check_writable(args.out, "--out", folder=True, files=names, inputs=inputs)
    from tibin.policies import POLICY_HELP, is_policy_name

    if not is_policy_name(args.policy):
        return fail(f"unknown policy {args.policy!r}; choose one of {POLICY_HELP}")
    try:
        import gymnasium as gym

        import tibin.maniskill_task  # noqa: F401  (registers BinPackSuction-v1)
        from tibin.policies import make_policy
    except ImportError as err:
        return fail(f"needs ManiSkill 3 and SAPIEN (pip install 'tibin[robot]'): {err}")
    items = args.items if args.items is not None else (args.preset or "paper-m1")
    t0 = time.perf_counter()
    try:
        env = gym.make(
            "BinPackSuction-v1",
            items=items,
            container_dims=args.container,
            support_rule=args.support,
            stable_margin_ticks=args.stable_margin,
            clearance_m=None if args.clearance is None else args.clearance * args.cell_size,
            cell_size_m=args.cell_size,
            num_boxes=args.boxes,
            perception=args.perception,
            realism=args.realism,
            obs_mode="state_dict",
            sim_backend="cpu",
            render_backend="cpu",
        )
        u = env.unwrapped
        policy = make_policy(args.policy, u.container_spec)
    except (ValueError, OSError, MemoryError):
        raise  # ItemError, SpecError, CheckpointError...: one line from run_cli
    except Exception as err:  # simulator start-up errors etc.: still one line
        return fail(f"{type(err).__name__}: {err}")
    from tqdm import tqdm

    from tibin.maniskill_task.motion import UnreachableError

    make_s = time.perf_counter() - t0
    policy.reset(1, args.seed)
    u.capture_frames = not args.no_video
    env.reset(seed=args.seed, options={"sequence": args.seed})
    board = None
    if not args.no_storyboard:
        from tibin.maniskill_task.storyboard import Storyboard

        board = Storyboard(env, boxes=args.storyboard_boxes)  # its own cameras, after reset
    code = 0
    t1 = time.perf_counter()
    bar = tqdm(total=args.boxes, desc="boxes", unit="box", disable=args.quiet, leave=False)
    error = None
    trace = []  # after placement k: (xy error mm, yaw error deg, tilt deg) of boxes 0..k
    try:
        while not u._done:
            action = u.policy_action(policy)  # (x, y, orientation), or None: close the bin
            _, _, terminated, _, info = env.step(action) if action is not None else u.close_bin()
            if u.records and (not u.records[-1].get("_logged")):
                r = u.records[-1]
                r["_logged"] = True
                bar.update(1)
                if board is not None:
                    board.capture()
                if args.trace:
                    errs = [u._box_error(q) for q in u.records]
                    trace.append([(1e3 * e["error_xy_m"], e["error_yaw_deg"], e["tilt_deg"]) for e in errs])
                if not args.quiet:
                    tqdm.write(
                        f"box {r['index']:3d} true {r['true_cells']} measured {r['measured_cells']} "
                        f"-> ({r['position'][0]:2d},{r['position'][1]:2d},{r['position'][2]:2d}) "
                        f"o{r['orientation']} "
                        f"xy {1e3 * r['error_xy_m']:5.2f} mm z {1e3 * r['error_z_m']:4.2f} mm "
                        f"yaw {r['error_yaw_deg']:4.2f} deg tilt {r['tilt_deg']:4.2f} "
                        f"{'ok' if r['as_planned'] else 'NOT AS PLANNED'} {r['wall_s']:.3f} s"
                        + (f" ({r['error']})" if "error" in r else "")
                    )
            if bool(terminated[0]):
                break
    except UnreachableError as err:
        error = one_line(err)
        code = 1
    except ValueError as err:
        error = one_line(err)
        code = 2
    bar.close()
    wall = time.perf_counter() - t1
    ends = [u._box_error(r) if r["picked"] else None for r in u.records]  # final poses, once
    if board is not None:  # the final panels: the boxes out of tolerance at the end in red
        board.finish([r["index"] for r, e in zip(u.records, ends) if e is None or not e["ok"]])
    s = _summary(u, wall, ends)
    if code == 1:  # the box the arm could not reach
        s["failures"]["unreachable"] = s["failures"].get("unreachable", 0) + 1
    if board is not None:
        s["picture_s"] += board.seconds
    s["make_s"] = make_s
    s["support_rule"] = u.container_spec.support_rule
    s["stable_margin_ticks"] = u.container_spec.stable_margin_ticks
    s["clearance_mm"] = 1e3 * u.clearance_m
    s["realism"] = args.realism or "none"
    if error:
        s["error"] = error
    records = [{k: v for k, v in r.items() if k not in ("actor", "_logged")} for r in u.records]
    for rec, end in zip(records, ends):
        if end is not None:
            rec["final_error_xy_m"], rec["final_error_yaw_deg"] = end["error_xy_m"], end["error_yaw_deg"]
    data = {
        "env": "BinPackSuction-v1",
        "policy": args.policy,
        "items": items,
        "container": list(u.container_spec.container_dims),
        "support_rule": u.container_spec.support_rule,
        "stable_margin_ticks": u.container_spec.stable_margin_ticks,
        "cell_size_m": u.cell_size_m,
        "clearance_m": u.clearance_m,
        "seed": args.seed,
        "perception": args.perception,
        "summary": s,
        "boxes": records,
    }
    notes = []
    try:
        write_json_atomic(out / RESULTS_NAME, data, indent=1)
        if board is not None:
            board.write(out / STORYBOARD_NAME)
        if args.trace:
            _write_trace(trace, out / TRACE_NAME)
        if u.frames:
            why = _write_video(u.frames, out / VIDEO_NAME, fps=20)
            if why:
                notes.append(why)
    except OSError as err:
        return fail(f"cannot write to {out}: {err.strerror or err}")
    print(_table(s))
    for n in notes:
        print(n)
    print(
        f"wrote {out / RESULTS_NAME}"
        + (", storyboard.png" if board is not None else "")
        + (", episode.mp4" if u.frames and not notes else "")
        + (", trace.npz" if args.trace else "")
    )
    env.close()
    if error:
        return fail(error, code)
    if s["fail"]:
        where = "" if s["failed_at_box"] is None else f" at box {s['failed_at_box']}"
        print(f"{PROG}: episode FAILED{where}: {one_line(s['end_reason'])}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
