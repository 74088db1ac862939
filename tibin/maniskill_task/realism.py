"""Realism switches of ``BinPackSuction-v1``: what a real cell adds to the ideal one.

Off by default (the ideal task: exact boxes, noise-free depth, ground-truth segmentation, a cup
that holds any load, exact poses). ``gym.make("BinPackSuction-v1", realism=Realism(...))`` or a
name of :data:`SWITCHES` (``realism="depth-noise"``, several joined by ``+``, or ``"all"``).
Each switch and what it models:

``depth_noise_m``, ``depth_dropout`` (switch ``depth-noise``)
    Gaussian noise on every depth pixel of the pick camera (std, m) and a fraction of pixels with
    no depth at all (holes, as a structured-light or ToF camera has on edges and dark spots).
    Perception sees fewer, noisier top-face points.
``segmentation_from_depth`` (``seg-from-depth``)
    The box's pixels are found from depth (everything on the pad higher than
    ``SEGMENTATION_MIN_HEIGHT_M`` above it) instead of the simulator's actor ids.
``size_offgrid_m`` (``off-grid``)
    Box sides are not whole cells: each of the three sides is shorter than its cells (less the
    clearance in x, y) by a uniform draw in ``[0, size_offgrid_m]``. Perception rounds up to
    whole cells, so the planner gets cells that contain the box; a stack on a short box stands
    lower than planned (the z check sees it).
``mass_scale``, ``com_offset``, ``friction`` (``mass``)
    Per box: density times a uniform draw in ``mass_scale`` (kg / m^3 x), the centre of mass
    shifted off the middle by up to ``com_offset`` of each half side (uniform), the friction
    coefficient a uniform draw in ``friction``.
``suction_max_n`` (``suction-limit``)
    The cup holds at most this force (N): a held box whose weight plus the force to accelerate
    it exceeds it drops (failure ``dropped``).
``pick_noise_m``, ``pick_noise_deg``, ``place_noise_m`` (``pose-noise``)
    The arm's pick pose (cup on the box top) off by a Gaussian draw (std, m and deg) in x, y and
    yaw, and its place target off in x, y: a calibration and control error the planner knows
    nothing of.
``conveyor_speed_m_s`` (``conveyor``)
    Boxes arrive on a moving belt instead of waiting on the pad
    (:mod:`tibin.maniskill_task.conveyor`): each is put on the belt moving with it, measured on
    the move and picked on the move by conveyor tracking (the belt's travel since the picture
    added to the pick's commanded poses). A pick the arm does not keep up with misses the box
    (``not picked``) or grips it off centre and places it off target (``misplaced``).

Draws: the box properties (sizes, masses, centres of mass, friction) are the box's own, from
the item sequence and the box's index (``_box_rng``), so the pool is built once per sequence;
the noise of each measurement and pose from the episode seed and the box's index, so an episode
replays exactly.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Realism", "SWITCHES", "FAILURES", "parse_realism"]

#: segmentation from depth: a pixel is the box's when its point is this far above the pad (m)
SEGMENTATION_MIN_HEIGHT_M = 0.004

#: the fastest belt (m/s) whose boxes the arm picks inside the pick window: at 0.1 m/s a box is
#: picked about 0.2 m downstream of the camera (the arm takes about 2 s to get there), and the
#: belt ends at :data:`tibin.maniskill_task.conveyor.BELT_TRAVEL_M` (0.3 m, the arm's reach).
#: A faster belt needs a longer window than this layout has, or a cell that stops the belt.
MAX_CONVEYOR_SPEED_M_S = 0.12

#: the failure reasons of a box (``info["failure_code"]``: 0 none, then these in order)
FAILURES = (
    "mis-measured",
    "dropped",
    "unreachable",
    "not picked",
    "misplaced",
    "moved after release",
    "toppled",
)


@dataclass(frozen=True)
class Realism:
    """The realism switches (module docstring); the defaults are all off."""

    depth_noise_m: float = 0.0
    depth_dropout: float = 0.0
    segmentation_from_depth: bool = False
    size_offgrid_m: float = 0.0
    mass_scale: tuple[float, float] = (1.0, 1.0)
    com_offset: float = 0.0
    friction: tuple[float, float] | None = None
    suction_max_n: float | None = None
    pick_noise_m: float = 0.0
    pick_noise_deg: float = 0.0
    place_noise_m: float = 0.0
    conveyor_speed_m_s: float = 0.0

    def __post_init__(self):
        def check(name, ok, what):
            if not ok:
                raise ValueError(f"realism {name} must be {what}, got {getattr(self, name)!r}")

        def number(v):
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("depth_noise_m", "size_offgrid_m", "pick_noise_m", "pick_noise_deg", "place_noise_m"):
            check(name, number(getattr(self, name)) and getattr(self, name) >= 0, "a number >= 0")
        speed = self.conveyor_speed_m_s
        ok = number(speed) and 0 <= speed <= MAX_CONVEYOR_SPEED_M_S
        check("conveyor_speed_m_s", ok, f"a speed in [0, {MAX_CONVEYOR_SPEED_M_S}] m/s")
        check("depth_dropout", number(self.depth_dropout) and 0 <= self.depth_dropout < 1, "in [0, 1)")
        check("com_offset", number(self.com_offset) and 0 <= self.com_offset <= 1, "in [0, 1]")
        lo, hi = self.mass_scale
        check("mass_scale", number(lo) and number(hi) and 0 < lo <= hi, "(low, high) with 0 < low <= high")
        if self.friction is not None:
            lo, hi = self.friction
            ok = number(lo) and number(hi) and 0 <= lo <= hi
            check("friction", ok, "(low, high) with 0 <= low <= high")
        if self.suction_max_n is not None:
            check("suction_max_n", number(self.suction_max_n) and self.suction_max_n > 0, "a force > 0 (N)")
        check("segmentation_from_depth", isinstance(self.segmentation_from_depth, bool), "True or False")

    @property
    def any(self) -> bool:
        return self != Realism()

    def merged(self, other: Realism) -> Realism:
        """The switches of both (``other``'s where it sets one)."""
        base = Realism()
        changes = {
            f.name: getattr(other, f.name)
            for f in dataclasses.fields(self)
            if getattr(other, f.name) != getattr(base, f.name)
        }
        return dataclasses.replace(self, **changes)


#: the named switches: what each models at what strength (README table, docs/robot.md)
SWITCHES: dict[str, Realism] = {
    # a good industrial RGB-D camera at 0.5 m: about 1 mm depth noise, 2 % holes
    "depth-noise": Realism(depth_noise_m=0.001, depth_dropout=0.02),
    "seg-from-depth": Realism(segmentation_from_depth=True),
    # cardboard boxes up to 2 mm short of their nominal size on every side
    "off-grid": Realism(size_offgrid_m=0.002),
    # boxes of half to twice the density, the centre of mass up to 30 % off, friction 0.4..0.8
    "mass": Realism(mass_scale=(0.5, 2.0), com_offset=0.3, friction=(0.4, 0.8)),
    # a small cup for these light boxes: paper-m1's weigh 0.016-0.25 N at 200 kg/m^3; 0.2 N
    # (with the force that accelerates them) drops the largest ones
    "suction-limit": Realism(suction_max_n=0.2),
    # a calibrated arm: 0.5 mm and 0.5 deg at the pick, 0.5 mm at the place
    "pose-noise": Realism(pick_noise_m=0.0005, pick_noise_deg=0.5, place_noise_m=0.0005),
    # a slow parcel belt (sorting belts run 0.1-0.5 m/s): picked on the move
    "conveyor": Realism(conveyor_speed_m_s=0.1),
}


def parse_realism(value) -> Realism:
    """A :class:`Realism`, None (all off), a name of :data:`SWITCHES`, names joined by ``+`` or
    ``"all"``; ``ValueError`` naming the choices otherwise."""
    if value is None or value == "" or value == "none":
        return Realism()
    if isinstance(value, Realism):
        return value
    if not isinstance(value, str):
        raise ValueError(f"realism must be a Realism, a switch name or None, got {value!r}")
    names = list(SWITCHES) if value == "all" else value.split("+")
    out = Realism()
    for name in names:
        if name not in SWITCHES:
            raise ValueError(f"unknown realism switch {name!r}: choose from {', '.join(SWITCHES)}, all")
        out = out.merged(SWITCHES[name])
    return out


def box_rng(sequence_seed: int, index: int) -> np.random.Generator:
    """The RNG of box ``index``'s own properties (the same box in every episode of a sequence)."""
    return np.random.default_rng([int(sequence_seed), 0x5EED, int(index)])


def noise_rng(episode_seed: int, index: int, what: int) -> np.random.Generator:
    """The RNG of one noisy event of box ``index`` in an episode (``what``: 0 the measurement,
    1 the pick, 2 the place)."""
    return np.random.default_rng([int(episode_seed), 0x7015E, int(index), int(what)])
