"""Container specification, cell states and the batched bin state (with shapes).

Axes and units: a container has ``L x W x H`` integer cells (``container_dims``); ``x`` runs
along ``L`` (length), ``y`` along ``W`` (width), ``z`` up along ``H`` (height). Items are integer
boxes ``(l, w, h)`` in the same cells. Positions are the minimum corner of a box, in cells.

Orientations (rotation about the vertical axis only; the paper's arm cannot tilt boxes):
orientation 0 is ``(l, w, h)``, orientation 1 is ``(w, l, h)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported lazily: `import tibin` stays fast
    import torch

# --- the paper's 3-state grid (Fig. 2) ---------------------------------------------------------
EMPTY_UNSUPPORTED = 0
"""Empty cell with nothing directly below it (it hangs above air)."""
EMPTY_SUPPORTED = 1
"""Empty cell directly above the floor or above an occupied cell."""
OCCUPIED = 2
"""Cell taken by a placed item."""

SUPPORT_RULES = ("partial", "full", "drl2021", "none", "stable")
"""Support rules; see :mod:`tibin.reference` for their exact definitions."""
SUPPORT_RULE_IDS = {name: i for i, name in enumerate(SUPPORT_RULES)}

# --- the ``stable`` rule's integer geometry (tibin.reference, "stable") -------------------------
TICKS_PER_CELL = 20
"""Sub-cell units of the ``stable`` rule: cell boundary ``i`` is at ``20 * i`` ticks, so a box
centre ``(x + a/2, y + b/2)`` is at ``(10 * (2x + a), 10 * (2y + b))`` ticks (integers)."""
STABLE_MARGIN_TICKS = 3
"""Default margin of the ``stable`` rule in ticks (0.15 cell; :attr:`ContainerSpec.stable_margin_ticks`
sets it per spec): a box's centre must stay this far inside its support polygon (a square of
half-side 3 ticks around it), and the safe load rectangle of a box is shrunk by it on its sides
inside the footprint. Chosen by the physics sweep (``benchmarks/stability_sweep.py --rules stable
--stable-margins 0 3 --gaps-mm 3``, benchmarks/README.md): at 3 mm clearance (the robot's, 1.5 mm
per side: 3 ticks at 1 cm cells) margin 0 lets boxes rest with their centre on a support edge
and every ``paper-m1`` episode fell (20 of 20, every policy); margin 3 covers the clearance."""
MAX_STABLE_MARGIN_TICKS = TICKS_PER_CELL // 2
"""Largest margin accepted (half a cell): the square around a 1-cell box's centre then covers its
whole footprint."""
EMPTY_SAFE_RECT = (0, 0, -1, -1)
"""``top_safe`` of a box on which nothing may rest under ``stable`` (``x0 > x1``): a box that
``stable`` would have refused (placed under another rule). Every load is refused against it."""

NUM_ORIENTATIONS = 2
NUM_ACTIONS = 6
"""HHPPO actions (paper 2.3.1): ``action = point_kind * 2 + orientation`` with point_kind
0 = front point of the last placed item, 1 = its right point, 2 = best other point by priority."""
POINT_KIND_NAMES = ("front", "right", "other")

PENALTY_OTHER_ORIENTATION = 5  # paper Eq. 7: the chosen action's other orientation was placed
PENALTY_OTHER_POINT = 10  # paper Eq. 7: another extreme point (or grid candidate) was placed
DBLF_NEIGHBOUR_BONUS = 3  # paper 2.3.2, Fig. 5: an empty cell with an occupied face neighbour

GRID_SELECTIONS = ("bottom-left", "corners", "all")
"""Which feasible footprints are *grid actions* (``action_mode="grid"``, not in the paper; see
:meth:`tibin.reference.ReferenceBin.grid_candidates`): ``bottom-left`` = cannot slide to
``-x`` nor to ``-y`` at the same resting height; ``corners`` = blocked on one side along x and
on one side along y (corners of all four kinds); ``all`` = every feasible footprint."""

DEFAULT_MAX_EPS = 256
"""Extreme-point slots per bin by default (:attr:`ContainerSpec.max_eps`)."""

MAX_CONTAINER_SIDE = 1024
"""Largest container side accepted (cells); bigger grids do not fit memory with many bins."""


class SpecError(ValueError):
    """A container specification that cannot be used (one clear line)."""


@dataclass(frozen=True)
class ContainerSpec:
    """What a bin is and which placements are allowed.

    Attributes:
        container_dims: ``(L, W, H)`` in cells, each a positive integer.
        support_rule: one of :data:`SUPPORT_RULES` (default ``"partial"``, paper Eq. 1-3).
        allow_rotation: whether orientation 1 (``(w, l, h)``) may be used.
        max_eps: most extreme points kept per bin; overflow is counted in ``ep_overflow``.
        stable_margin_ticks: the ``stable`` rule's margin ``m`` in ticks, an integer in
            ``0 .. MAX_STABLE_MARGIN_TICKS`` (default :data:`STABLE_MARGIN_TICKS`); the other
            rules ignore it, but every rule records the column tops (``top_safe``) with it.
    """

    container_dims: tuple[int, int, int] = (40, 30, 20)
    support_rule: str = "partial"
    allow_rotation: bool = True
    max_eps: int = DEFAULT_MAX_EPS
    stable_margin_ticks: int = STABLE_MARGIN_TICKS

    def __post_init__(self) -> None:
        dims = tuple(self.container_dims)
        if len(dims) != 3:
            raise SpecError(f"container_dims must have 3 sides (L, W, H), got {self.container_dims!r}")
        clean = []
        for side in dims:
            if isinstance(side, bool) or not _is_integral(side) or int(side) <= 0:
                raise SpecError(f"container_dims must be positive integers, got {self.container_dims!r}")
            if int(side) > MAX_CONTAINER_SIDE:
                raise SpecError(f"container side {side} exceeds the maximum of {MAX_CONTAINER_SIDE} cells")
            clean.append(int(side))
        object.__setattr__(self, "container_dims", tuple(clean))
        L, W, H = clean
        if L * W * H * (L + W + H + 3) >= 2**31:
            # the largest S_score (an item filling the bin) must fit the engine's int32 sums
            raise SpecError(
                f"container {L} x {W} x {H} is too large: its DBLF scores overflow int32 "
                "(keep volume * (L + W + H + 3) below 2**31)"
            )
        if self.support_rule not in SUPPORT_RULES:
            choices = ", ".join(SUPPORT_RULES)
            raise SpecError(f"unknown support rule {self.support_rule!r}; choose one of {choices}")
        if not _is_integral(self.max_eps) or int(self.max_eps) < 4:
            raise SpecError(f"max_eps must be an integer >= 4, got {self.max_eps!r}")
        if int(self.max_eps) > max_useful_eps(L, W):
            # a live extreme point sits on top of its column (z == heights[x, y]) and points of
            # the same column merge: at most L * W are live at once, further slots are never used
            raise SpecError(
                f"max_eps {self.max_eps} is more than a {L} x {W} floor can use (at most one live "
                f"extreme point per column): use at most {max_useful_eps(L, W)}"
            )
        object.__setattr__(self, "max_eps", int(self.max_eps))
        m = self.stable_margin_ticks
        if not _is_integral(m) or not 0 <= int(m) <= MAX_STABLE_MARGIN_TICKS:
            raise SpecError(
                f"stable_margin_ticks must be an integer in 0..{MAX_STABLE_MARGIN_TICKS} "
                f"(ticks, {TICKS_PER_CELL} per cell), got {m!r}"
            )
        object.__setattr__(self, "stable_margin_ticks", int(m))
        object.__setattr__(self, "allow_rotation", bool(self.allow_rotation))

    @property
    def x_len(self) -> int:
        return self.container_dims[0]

    @property
    def y_len(self) -> int:
        return self.container_dims[1]

    @property
    def z_len(self) -> int:
        return self.container_dims[2]

    @property
    def volume(self) -> int:
        return self.x_len * self.y_len * self.z_len

    @property
    def support_rule_id(self) -> int:
        return SUPPORT_RULE_IDS[self.support_rule]

    @property
    def num_orientations(self) -> int:
        return 2 if self.allow_rotation else 1

    def fits_empty(self, item) -> bool:
        """Whether an item ``(l, w, h)`` fits an empty container in some allowed orientation."""
        l, w, h = (int(v) for v in item)
        L, W, H = self.container_dims
        if h > H:
            return False
        return (l <= L and w <= W) or (self.allow_rotation and w <= L and l <= W)


def max_useful_eps(x_len: int, y_len: int) -> int:
    """The largest ``max_eps`` accepted for an ``x_len x y_len`` floor: one slot per column
    (``L * W``; more are never used), or :data:`DEFAULT_MAX_EPS` if that is larger."""
    return max(DEFAULT_MAX_EPS, int(x_len) * int(y_len))


def _is_integral(value) -> bool:
    if isinstance(value, (bool, str, bytes)) or type(value).__name__ in ("bool", "bool_"):
        return False  # float("7") and float(True) would pass
    try:
        f = float(value)
    except (TypeError, ValueError):
        return False
    return math.isfinite(f) and f == int(f)


@dataclass
class BinState:
    """The batched state that :class:`tibin.engine.PackingEngine` owns (torch tensors).

    The bin index comes first (``B = num_bins``, ``E = max_eps``). Kernels in
    :mod:`tibin.kernels` read and write these tensors in place (zero-copy), so a policy can read
    them without copies.
    """

    grid: "torch.Tensor"  # (B, L, W, H) int8: EMPTY_UNSUPPORTED / EMPTY_SUPPORTED / OCCUPIED
    heights: "torch.Tensor"  # (B, L, W) int32: top of the highest occupied cell per column
    score: "torch.Tensor"  # (B, L, W, H) int32: DBLF score grid (0 on occupied cells)
    colsum: "torch.Tensor"  # (B, L, W, H + 1) int32: colsum[..., k] = score[..., :k].sum(-1)
    ep_pos: "torch.Tensor"  # (B, E, 3) int32: extreme points (x, y, z), z == heights[x, y]
    ep_valid: "torch.Tensor"  # (B, E) int32: 1 where the slot holds a live extreme point
    ep_birth: "torch.Tensor"  # (B, E) int32: insertion order of each EP (origin 0, then 3n + k)
    min_h: "torch.Tensor"  # (B, L + 1, W + 1) int32: lowest seen item fitting footprint (p, q)
    last_slots: "torch.Tensor"  # (B, 2) int32: EP slot of the last item's front / right point
    last_pos: "torch.Tensor"  # (B, 3) int32: position of the last placed item (origin if none)
    stats: "torch.Tensor"  # (B, NUM_STATS) int32: counters, see tibin.kernels.STAT_NAMES
    # column tops for the ``stable`` rule (written by every placement, whatever the rule):
    top_id: "torch.Tensor"  # (B, L, W) int32: placement number (0-based) of the column's top box, -1 floor
    top_safe: "torch.Tensor"  # (B, L, W, 4) int32: that box's safe load rectangle (x0, y0, x1, y1), ticks
