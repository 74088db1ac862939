"""Physics audit of packing plans: do the planned stacks stand up under gravity?

The HHPPO paper claims that its *partial support* rule (a box may overhang as long as the
supported runs through its centre are longer than half its sides) keeps stacks stable. The
packing engine only checks that rule geometrically, box by box; this module checks the result
with a rigid-body simulator (SAPIEN 3, CPU PhysX, no rendering, no ManiSkill environment).

What is simulated
=================

Units and frames
    A plan (``tibin eval --out results.json``) is in integer cells; ``cell_size_m`` (default
    0.01: 1 cell = 1 cm, so the 40 x 30 x 20 ``paper-m1`` bin is 40 x 30 x 20 cm) turns cells into
    metres. World ``x, y, z`` are the plan's axes (``z`` up, gravity -9.81 m/s^2 along ``-z``);
    the container's inner floor is the plane ``z = 0`` and its inner corner the origin.
    Displacements are in metres, rotations in degrees, times in simulated seconds.

The container
    Five static boxes: a floor below ``z = 0`` and four walls of the container's inner height
    ``H`` cells around it, all ``wall_cells`` cells thick. A static ground plane at the floor's
    underside catches boxes that fall out over a wall.

The boxes
    Each placement becomes one dynamic box of uniform ``density_kg_m3`` (default 200 kg/m^3,
    cardboard-like; the masses cancel out of stability questions among boxes of one density,
    but they set contact forces against friction). A placement with a ``mass_kg`` (from an
    item file with masses) gets that mass instead: its box's uniform density is ``mass_kg``
    over the box's simulated volume (the gap included, :func:`_densities`), so PhysX gives
    it exactly that mass. Every box is shrunk by ``gap_m`` (default
    1 % of a cell: 0.1 mm at 1 cm cells) along ``x`` and ``y`` and spawned ``gap_m`` above its
    planned pose, so that no box starts in contact with or inside another (float rounding of
    exactly touching faces would otherwise pre-stress the pack); it then drops that distance
    onto its supports. Heights are not shrunk, so stack tops stay where planned. The boxes are
    spawned one after another in placement order at their planned poses (centre
    ``(position + size / 2) * cell_size_m``, no rotation: orientation 1 is already in ``size``),
    at rest; after each spawn the scene runs ``spawn_settle_s`` (default 0.1 s), after the last
    one ``settle_s`` (default 1 s) more. A box spawned where an earlier box has already fallen
    is pushed out (depenetration speed capped at 1 m/s); its episode has failed anyway.

Contacts
    One material for everything: static and dynamic friction ``friction`` (default 0.6),
    restitution 0. PhysX TGS solver with ``solver_iterations`` position iterations (default 40)
    and 1 velocity iteration, time step ``timestep`` (default 1/240 s), contact offset 20 % of a
    cell, rest offset 0. Sleep threshold ``sleep_threshold`` (default ``0.005 * cell_size_m``
    m^2/s^2: PhysX's 0.005 scaled from metre- to cell-sized bodies). In practice nothing sleeps
    while the stack is built: the boxes form one contact island, which every spawn wakes, so
    the cost grows like ``boxes^2 * spawn_settle_s / timestep`` (about 15-20 s for a 450-box
    ``paper-m1`` episode on one core); ``spawn_settle_s`` is the knob for speed.

What is reported
    For every box, its *displacement* (distance between its final centre and its planned
    centre), its *tilt* (the angle between its final and its planned vertical axis: tipping)
    and its *yaw* (the turn about the vertical of the rotation from the planned orientation to
    the final one), with their total *rotation* (the rotation's angle, whatever its axis). A box
    *moved* when its displacement exceeds ``move_tol_m`` (default 0.01 m = 1 cell at the
    default scale), *tilted* when its tilt exceeds ``tilt_tol_deg`` (default 5 degrees) and
    *yawed* when its yaw exceeds ``yaw_tol_deg`` (default 5 degrees). An episode is ``stable``
    when no box moved or tilted: a box that turned about the vertical while flat on its
    supports did not fall. Yaw is counted apart because it is, in this simulator, a creep of
    boxes resting on two or more supporters that nothing touches: in ``paper-m1`` episode 1
    of ``ep-priority`` under ``stable`` (3 mm gap) boxes 77 and 83 turn 0.5, 1.4, 2.2, 2.8 deg
    after 90, 110, 125, 138 spawns and 15.5 deg by the end while tilted 0.03 deg; at 20
    solver iterations the same plan has no box past 4.4 deg (docs/robot.md). ``first_failure``
    is the placement number (0-based, in placement order) of the first box seen moved or
    tilted while the stack was being built (checked after every spawn's settling) and
    ``failed_after`` how many boxes had been spawned then: a collapse usually starts at one
    badly loaded box and takes its neighbours with it. A box that strays and comes back (pushed
    upright by a later box) sets ``first_failure`` in an episode that still ends ``stable``.

Determinism
    The PhysX scene runs single-threaded with enhanced determinism and is built in the same
    order every time, so two audits of one plan give identical numbers (only ``seconds``, the
    wall time, differs).

Assumptions and limits
    Boxes are rigid, exactly the planned sizes (less the gap) and appear at rest at their planned
    poses: no robot, no drop, no placement error, no deformation of cardboard. The simulator's
    own noise (contact compression, solver drift) moves well-supported boxes by a fraction of a
    millimetre at 1 cm cells; the tolerances are far above that.

API: :func:`audit_episode`, :func:`audit_results`, :class:`AuditResult`; :func:`main_audit` is the
``tibin audit`` command (``results.json [--episodes I ... | --max-episodes N] [--cell-size M]
[--settle S] [--out audit.json]``). SAPIEN is imported only when a simulation runs.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ._io import OneLineParser, check_writable, run_cli, write_json_atomic

__all__ = ["AuditResult", "audit_episode", "audit_results", "summarize", "main_audit", "DEFAULTS"]

#: Default simulation parameters of :func:`audit_episode` (keyword arguments of the same names).
DEFAULTS: dict[str, Any] = {
    "cell_size_m": 0.01,
    "settle_s": 1.0,
    "spawn_settle_s": 0.1,
    "timestep": 1.0 / 240.0,
    "density_kg_m3": 200.0,
    "friction": 0.6,
    "move_tol_m": 0.01,
    "tilt_tol_deg": 5.0,
    "yaw_tol_deg": 5.0,
    "gap_m": None,  # 1 % of a cell
    "wall_cells": 1.0,
    # PhysX TGS position iterations. At 10 (the first audits) a box landing on a partial
    # support is not converged: paper-m1 episode 3 of `random` under `stable` (3 mm gap):
    # box 10, a 5-cell cube on 3/5 of its base with its centre 3.5 mm inside the real edge,
    # tips over 90 deg at 10 iterations and stands (under 1.4 deg) at 20 and 40, at 1/960 s
    # steps, with friction 0.3 or with 0.5 s settling; 40 costs 1.4-2x. Boxes flat on two
    # supporters still creep in yaw at 40 (counted as "yawed", not as failures; 80 stops it,
    # the robot task's SOLVER_POSITION_ITERATIONS, at twice the cost).
    "solver_iterations": 40,
    "sleep_threshold": None,  # 0.005 * cell_size_m
}

_MAX_DEPENETRATION_M_S = 1.0


@dataclass
class AuditResult:
    """The physics audit of one episode (see the module docstring for the definitions).

    ``displacement_m[i]`` and ``rotation_deg[i]`` belong to placement ``i`` (placement order).
    """

    index: int
    num_boxes: int
    moved: int
    tilted: int
    failed: int
    max_displacement_m: float
    max_rotation_deg: float
    yawed: int
    max_tilt_deg: float
    max_yaw_deg: float
    first_failure: int | None
    failed_after: int | None
    seconds: float
    displacement_m: list[float] = field(default_factory=list, repr=False)
    rotation_deg: list[float] = field(default_factory=list, repr=False)
    tilt_deg: list[float] = field(default_factory=list, repr=False)
    yaw_deg: list[float] = field(default_factory=list, repr=False)

    @property
    def stable(self) -> bool:
        """No box moved more than ``move_tol_m`` or tilted more than ``tilt_tol_deg`` (yaw is
        counted in ``yawed``, not here: see the module docstring)."""
        return self.moved == 0 and self.tilted == 0

    @property
    def moved_fraction(self) -> float:
        return self.moved / self.num_boxes if self.num_boxes else 0.0

    @property
    def tilted_fraction(self) -> float:
        return self.tilted / self.num_boxes if self.num_boxes else 0.0

    def to_dict(self, per_box: bool = True) -> dict:
        """JSON-ready; with ``per_box`` the per-box displacements and rotations too."""
        d = asdict(self)
        if not per_box:
            for key in ("displacement_m", "rotation_deg", "tilt_deg", "yaw_deg"):
                d.pop(key)
        d["stable"] = self.stable
        d["moved_fraction"] = self.moved_fraction
        d["tilted_fraction"] = self.tilted_fraction
        return d

    def physics(self) -> dict:
        """Everything but the wall time: equal for two audits of one plan (determinism)."""
        d = self.to_dict()
        d.pop("seconds")
        return d


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------
def _validated(results: Any) -> dict:
    from .results import validate_results

    return validate_results(results, "results")


def _params(kwargs: dict) -> dict:
    unknown = sorted(set(kwargs) - set(DEFAULTS))
    if unknown:
        raise TypeError(f"unknown audit parameter(s): {', '.join(unknown)}")
    p = {**DEFAULTS, **kwargs}

    def number(name: str, low: float, strict: bool) -> float:
        v = p[name]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        if v < low or (strict and v == low):
            raise ValueError(f"{name} must be {'>' if strict else '>='} {low:g}, got {v!r}")
        return float(v)

    for name in (
        "cell_size_m",
        "timestep",
        "density_kg_m3",
        "move_tol_m",
        "tilt_tol_deg",
        "yaw_tol_deg",
        "wall_cells",
    ):
        p[name] = number(name, 0.0, strict=True)
    for name in ("settle_s", "spawn_settle_s", "friction"):
        p[name] = number(name, 0.0, strict=False)
    if p["gap_m"] is None:
        p["gap_m"] = 0.01 * p["cell_size_m"]
    p["gap_m"] = number("gap_m", 0.0, strict=False)
    if p["gap_m"] >= 0.5 * p["cell_size_m"]:
        raise ValueError(
            f"gap_m must be below half a cell ({0.5 * p['cell_size_m']:g} m), got {p['gap_m']!r}"
        )
    if p["sleep_threshold"] is None:
        p["sleep_threshold"] = 0.005 * p["cell_size_m"]
    p["sleep_threshold"] = number("sleep_threshold", 0.0, strict=False)
    it = p["solver_iterations"]
    if isinstance(it, bool) or not isinstance(it, int) or not 1 <= it <= 255:
        raise ValueError(f"solver_iterations must be an integer in 1..255, got {it!r}")
    return p


def _find_episode(results: dict, episode_index: int) -> dict:
    for ep in results["episodes"]:
        if ep["index"] == episode_index:
            return ep
    have = [ep["index"] for ep in results["episodes"]]
    shown = ", ".join(map(str, have[:10])) + (", ..." if len(have) > 10 else "")
    raise ValueError(f"no episode with index {episode_index!r} (the file has {shown})")


def _masses(ep: dict) -> np.ndarray:
    """Each placement's ``mass_kg`` (NaN where it has none: ``density_kg_m3`` then)."""
    return np.array([pl.get("mass_kg", math.nan) for pl in ep["placements"]], dtype=np.float64)


def _half_sizes(size: np.ndarray, p: dict) -> np.ndarray:
    """Half sizes in metres of the simulated boxes of ``size`` cells: ``gap_m`` narrower in x
    and y (clearance to the neighbours), heights exact."""
    half = size * p["cell_size_m"] / 2.0
    half[:, :2] -= p["gap_m"] / 2.0
    return half


def _densities(half: np.ndarray, mass_kg: np.ndarray, p: dict) -> np.ndarray:
    """Each box's density in kg/m^3: ``mass_kg`` over its simulated volume ``8 * prod(half)``
    where a mass is given, ``density_kg_m3`` where it is NaN (none given)."""
    volume_m3 = 8.0 * np.prod(half, axis=1)
    return np.where(np.isnan(mass_kg), p["density_kg_m3"], mass_kg / volume_m3)


def _boxes(ep: dict) -> tuple[np.ndarray, np.ndarray]:
    """(lo, size) of the placements, in cells; ValueError when two boxes overlap."""
    n = len(ep["placements"])
    lo = np.array([pl["position"] for pl in ep["placements"]], dtype=np.float64).reshape(n, 3)
    size = np.array([pl["size"] for pl in ep["placements"]], dtype=np.float64).reshape(n, 3)
    if n > 1:
        hi = lo + size
        eps = 1e-9
        over = np.all(
            (lo[:, None, :] < hi[None, :, :] - eps) & (lo[None, :, :] < hi[:, None, :] - eps), axis=2
        )
        np.fill_diagonal(over, False)
        i, j = np.argwhere(np.triu(over))[0] if over.any() else (None, None)
        if i is not None:
            raise ValueError(
                f"episode {ep['index']}: placements {i} and {j} overlap "
                f"(at {lo[i].tolist()} size {size[i].tolist()}, at {lo[j].tolist()} size {size[j].tolist()})"
            )
    return lo, size


# --------------------------------------------------------------------------------------------
# simulation
# --------------------------------------------------------------------------------------------
def _import_sapien():
    try:
        import sapien
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"the physics audit needs SAPIEN 3 (pip install 'tibin[robot]'): {err}".replace("\n", " ")
        ) from None
    return sapien


def _make_scene(sapien, p: dict):
    """A physics-only scene (no render system), single-threaded and deterministic."""
    physx = sapien.physx
    previous = physx.get_scene_config()
    cfg = physx.PhysxSceneConfig()
    cfg.enable_enhanced_determinism = True
    cfg.enable_ccd = False
    try:
        physx.set_scene_config(cfg)
        system = physx.PhysxCpuSystem()
    finally:
        physx.set_scene_config(previous)  # the config is global: leave it as it was
    scene = sapien.Scene(systems=[system])
    scene.set_timestep(p["timestep"])
    return scene


def _rotation_deg(q) -> float:
    """Angle of the rotation with unit quaternion ``q = (w, x, y, z)`` from the identity."""
    w = min(1.0, abs(float(q[0])) / max(1e-12, math.sqrt(sum(float(v) * float(v) for v in q))))
    return math.degrees(2.0 * math.acos(w))


def _tilt_deg(q) -> float:
    """The angle between the vertical axis turned by ``q`` (w, x, y, z) and the vertical."""
    _, x, y, _ = (float(v) for v in q)
    return math.degrees(math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (x * x + y * y)))))


def _yaw_deg(q) -> float:
    """The turn of ``q`` about the vertical (swing-twist: the twist about z), in 0..180."""
    w, _, _, z = (float(v) for v in q)
    return math.degrees(2.0 * math.atan2(abs(z), abs(w))) if (w or z) else 180.0


def _simulate(
    sapien, container, lo, size, p: dict, episode_index: int, mass_kg: np.ndarray | None = None
) -> AuditResult:
    physx = sapien.physx
    t0 = time.perf_counter()
    cell = p["cell_size_m"]
    gap = p["gap_m"]
    scene = _make_scene(sapien, p)
    mat = scene.create_physical_material(p["friction"], p["friction"], 0.0)
    contact_offset = 0.2 * cell

    def build(half, centre, name, dynamic, density=p["density_kg_m3"]):
        b = scene.create_actor_builder()
        b.add_box_collision(half_size=[float(v) for v in half], material=mat, density=float(density))
        b.set_physx_body_type("dynamic" if dynamic else "static")
        b.set_name(name)
        entity = b.build_entity()
        comp = entity.find_component_by_type(
            physx.PhysxRigidDynamicComponent if dynamic else physx.PhysxRigidStaticComponent
        )
        for shape in comp.collision_shapes:
            shape.set_contact_offset(contact_offset)
            shape.set_rest_offset(0.0)
        if dynamic:
            comp.set_solver_position_iterations(p["solver_iterations"])
            comp.set_solver_velocity_iterations(1)
            comp.set_sleep_threshold(p["sleep_threshold"])
            comp.set_max_depenetration_velocity(_MAX_DEPENETRATION_M_S)
        entity.pose = sapien.Pose(p=[float(v) for v in centre])
        scene.add_entity(entity)
        return entity

    # the open container: floor + 4 walls, inner box [0, L] x [0, W] x [0, H] (metres)
    L, W, H = (float(v) * cell for v in container)
    t = p["wall_cells"] * cell
    build([L / 2 + t, W / 2 + t, t / 2], [L / 2, W / 2, -t / 2], "floor", False)
    for sx in (-1.0, 1.0):
        build([t / 2, W / 2 + t, H / 2], [L / 2 + sx * (L / 2 + t / 2), W / 2, H / 2], "wall_x", False)
    for sy in (-1.0, 1.0):
        build([L / 2, t / 2, H / 2], [L / 2, W / 2 + sy * (W / 2 + t / 2), H / 2], "wall_y", False)
    scene.add_ground(-t, render=False, material=mat)

    n = len(lo)
    planned = (lo + size / 2.0) * cell  # (n, 3) planned centres, metres
    half = _half_sizes(size, p)  # clearance to the neighbours; heights exact
    density = _densities(half, np.full(n, math.nan) if mass_kg is None else mass_kg, p)
    spawn_steps = int(round(p["spawn_settle_s"] / p["timestep"]))
    settle_steps = int(round(p["settle_s"] / p["timestep"]))
    entities = []
    first_failure = failed_after = None

    def measure(count: int) -> tuple[np.ndarray, ...]:
        poses = [e.pose for e in entities[:count]]
        pos = np.array([ps.p for ps in poses], dtype=np.float64).reshape(count, 3)
        disp = np.linalg.norm(pos - planned[:count], axis=1)
        rot, tilt, yaw = (
            np.array([f(ps.q) for ps in poses], dtype=np.float64)
            for f in (_rotation_deg, _tilt_deg, _yaw_deg)
        )
        return disp, rot, tilt, yaw

    for i in range(n):
        centre = planned[i] + np.array([0.0, 0.0, gap])
        entities.append(build(half[i], centre, f"box{i}", True, density[i]))
        for _ in range(spawn_steps):
            scene.step()
        if first_failure is None:
            disp, _, tilt, _ = measure(i + 1)
            bad = np.flatnonzero((disp > p["move_tol_m"]) | (tilt > p["tilt_tol_deg"]))
            if bad.size:
                first_failure, failed_after = int(bad[0]), i + 1
    for _ in range(settle_steps):
        scene.step()
    disp, rot, tilt, yaw = measure(n)
    moved = disp > p["move_tol_m"]
    tilted = tilt > p["tilt_tol_deg"]
    if first_failure is None and (moved | tilted).any():  # failed during the final settling
        first_failure, failed_after = int(np.flatnonzero(moved | tilted)[0]), n
    return AuditResult(
        index=int(episode_index),
        num_boxes=n,
        moved=int(moved.sum()),
        tilted=int(tilted.sum()),
        failed=int((moved | tilted).sum()),
        max_displacement_m=float(disp.max()) if n else 0.0,
        max_rotation_deg=float(rot.max()) if n else 0.0,
        yawed=int((yaw > p["yaw_tol_deg"]).sum()),
        max_tilt_deg=float(tilt.max()) if n else 0.0,
        max_yaw_deg=float(yaw.max()) if n else 0.0,
        first_failure=first_failure,
        failed_after=failed_after,
        seconds=time.perf_counter() - t0,
        displacement_m=[float(v) for v in disp],
        rotation_deg=[float(v) for v in rot],
        tilt_deg=[float(v) for v in tilt],
        yaw_deg=[float(v) for v in yaw],
    )


def audit_episode(
    results: dict, episode_index: int, cell_size_m: float = 0.01, settle_s: float = 1.0, **kwargs
):
    """Simulate the episode whose ``index`` is ``episode_index``; return its :class:`AuditResult`.

    ``results`` is a ``tibin eval --out`` dict (checked with
    :func:`tibin.results.validate_results`; overlapping boxes are refused too). Other keyword
    arguments: see :data:`DEFAULTS` and the module docstring. Bad input raises ``ValueError``.
    """
    p = _params({**kwargs, "cell_size_m": cell_size_m, "settle_s": settle_s})
    results = _validated(results)
    ep = _find_episode(results, episode_index)
    lo, size = _boxes(ep)
    return _simulate(_import_sapien(), results["container"], lo, size, p, ep["index"], _masses(ep))


def audit_results(
    results: dict,
    episodes: Sequence[int] | None = None,
    progress: Callable[[AuditResult], None] | None = None,
    **kwargs,
) -> list[AuditResult]:
    """Audit the episodes with the given ``index`` values (default all, in file order).

    Every episode is checked before the first simulation starts; ``progress(result)`` is called
    after each one. Keyword arguments as for :func:`audit_episode`.
    """
    p = _params(kwargs)
    results = _validated(results)
    if episodes is None:
        chosen = list(results["episodes"])
    else:
        episodes = list(episodes)
        if not episodes:
            raise ValueError("no episodes to audit")
        chosen = [_find_episode(results, k) for k in episodes]
    boxes = [_boxes(ep) for ep in chosen]
    sapien = _import_sapien()
    out = []
    for ep, (lo, size) in zip(chosen, boxes):
        r = _simulate(sapien, results["container"], lo, size, p, ep["index"], _masses(ep))
        out.append(r)
        if progress is not None:
            progress(r)
    return out


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------
def _build_parser() -> OneLineParser:
    ap = OneLineParser(
        prog="tibin audit",
        description="Physics check of a `tibin eval --out` results file: spawn every planned box "
        "in order in a SAPIEN (PhysX) scene and report the boxes that moved or tilted.",
    )
    ap.add_argument("results", help="a results.json written by `tibin eval --out`")
    which = ap.add_mutually_exclusive_group()
    which.add_argument(
        "--episodes", type=int, nargs="+", metavar="I", help="episode index fields (default all)"
    )
    which.add_argument("--max-episodes", type=int, metavar="N", help="only the first N episodes of the file")
    ap.add_argument("--cell-size", type=float, default=DEFAULTS["cell_size_m"], help="metres per cell (0.01)")
    ap.add_argument(
        "--settle", type=float, default=DEFAULTS["settle_s"], help="seconds after the last box (1)"
    )
    ap.add_argument(
        "--gap",
        type=float,
        default=None,
        metavar="M",
        help="metres each box is narrower than its cells in x and y, as on the robot "
        "(default 1 %% of a cell)",
    )
    ap.add_argument("--density", type=float, default=DEFAULTS["density_kg_m3"], help="kg/m^3 (200)")
    ap.add_argument("--friction", type=float, default=DEFAULTS["friction"], help="friction coefficient (0.6)")
    ap.add_argument("--move-tol", type=float, default=DEFAULTS["move_tol_m"], help="metres (0.01)")
    ap.add_argument("--tilt-tol", type=float, default=DEFAULTS["tilt_tol_deg"], help="degrees of tipping (5)")
    ap.add_argument(
        "--yaw-tol", type=float, default=DEFAULTS["yaw_tol_deg"], help="degrees about the vertical (5)"
    )
    ap.add_argument(
        "--solver-iterations",
        type=int,
        default=DEFAULTS["solver_iterations"],
        help=f"PhysX position iterations ({DEFAULTS['solver_iterations']})",
    )
    ap.add_argument("--out", default=None, help="write the audit as JSON (audit.json)")
    return ap


def _row(r: AuditResult) -> str:
    first = "-" if r.first_failure is None else f"{r.first_failure}@{r.failed_after}"
    return (
        f"{r.index:>7d} {r.num_boxes:>6d} {r.moved:>6d} {100 * r.moved_fraction:>7.1f} {r.tilted:>6d} "
        f"{r.yawed:>6d} {1e3 * r.max_displacement_m:>9.1f} {r.max_tilt_deg:>8.1f} {r.max_yaw_deg:>7.1f} "
        f"{first:>11s} "
        f"{'yes' if r.stable else 'NO':>6s} {r.seconds:>6.1f}"
    )


_HEADER = (
    f"{'episode':>7s} {'boxes':>6s} {'moved':>6s} {'moved%':>7s} {'tilted':>6s} {'yawed':>6s} "
    f"{'maxdisp_mm':>9s} {'maxtilt°':>8s} {'maxyaw°':>7s} {'first_fail':>11s} {'stable':>6s} {'wall_s':>6s}"
)


def summarize(audits: Sequence[AuditResult]) -> dict:
    """Episodes audited, boxes, mean fractions moved / tilted, episodes with any collapse."""
    n = len(audits)
    return {
        "episodes": n,
        "boxes": int(sum(r.num_boxes for r in audits)),
        "mean_moved_fraction": float(np.mean([r.moved_fraction for r in audits])) if n else 0.0,
        "mean_tilted_fraction": float(np.mean([r.tilted_fraction for r in audits])) if n else 0.0,
        "yawed_boxes": int(sum(r.yawed for r in audits)),
        "collapsed_episodes": int(sum(not r.stable for r in audits)),
        "seconds": float(sum(r.seconds for r in audits)),
    }


def main_audit(argv: Sequence[str] | None = None) -> int:
    """``tibin audit``: returns the exit status (0 done, 2 bad input with one line on stderr,
    :func:`tibin._io.run_cli`; ``--out`` is checked before the first simulation).

    The exit status does not depend on the physics verdict: collapses are results, not errors.
    """
    return run_cli("tibin audit", lambda: _main_audit(list(sys.argv[1:] if argv is None else argv)))


def _main_audit(argv: list[str]) -> int:
    from .results import load_results

    args = _build_parser().parse_args(argv)
    if args.out is not None:
        check_writable(args.out, "--out", inputs=[args.results])
    results = load_results(args.results)
    if args.max_episodes is not None:
        if args.max_episodes < 1:
            raise ValueError(f"--max-episodes must be >= 1, got {args.max_episodes}")
        episodes = [ep["index"] for ep in results["episodes"][: args.max_episodes]]
    else:
        episodes = args.episodes
    params = {
        "cell_size_m": args.cell_size,
        "gap_m": args.gap,
        "settle_s": args.settle,
        "density_kg_m3": args.density,
        "friction": args.friction,
        "move_tol_m": args.move_tol,
        "tilt_tol_deg": args.tilt_tol,
        "yaw_tol_deg": args.yaw_tol,
        "solver_iterations": args.solver_iterations,
    }
    shown = []

    def show(r: AuditResult) -> None:
        if not shown:
            print(
                f"{args.results}: container {results['container']}, support rule "
                f"{results.get('support_rule', '?')}, policy {results.get('policy', '?')}; "
                f"cell {args.cell_size:g} m, gap {1e3 * _params(params)['gap_m']:g} mm, "
                f"moved > {1e3 * args.move_tol:g} mm, "
                f"tilted > {args.tilt_tol:g} deg (yawed > {args.yaw_tol:g} deg apart), "
                f"{args.solver_iterations} solver iterations"
            )
            print(_HEADER)
        shown.append(r)
        print(_row(r), flush=True)

    audits = audit_results(results, episodes, progress=show, **params)
    s = summarize(audits)
    print(
        f"audited {s['episodes']} episodes ({s['boxes']} boxes, {s['seconds']:.1f} s): "
        f"mean {100 * s['mean_moved_fraction']:.1f} % of boxes moved > {1e3 * args.move_tol:g} mm, "
        f"mean {100 * s['mean_tilted_fraction']:.1f} % tilted > {args.tilt_tol:g} deg "
        f"({s['yawed_boxes']} boxes yawed > {args.yaw_tol:g} deg); "
        f"{s['collapsed_episodes']}/{s['episodes']} episodes with a collapse"
    )
    if args.out is not None:
        data = {
            "results": str(args.results),
            "container": results["container"],
            "support_rule": results.get("support_rule"),
            "policy": results.get("policy"),
            "source": results.get("source"),
            "params": _params(params),
            "summary": s,
            "episodes": [r.to_dict() for r in audits],
        }
        write_json_atomic(args.out, data)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main_audit())
