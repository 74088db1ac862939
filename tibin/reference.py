"""Plain NumPy single-bin implementation of tibin's packing semantics: the oracle.

Written for clarity, not speed. The Taichi kernels in :mod:`tibin.kernels` must agree with it
bit for bit; the tests check that on random sequences. Every rule of the model is defined here.

The model of a bin
==================

Cells and items
    A container has ``L x W x H`` integer cells. An item ``(l, w, h)`` has orientation 0 =
    ``(l, w, h)`` or 1 = ``(w, l, h)`` (rotation about z only). Its *oriented size* is
    ``(a, b, c)``.

3-state grid (paper Fig. 2)
    ``grid[x, y, z]`` is ``OCCUPIED``, ``EMPTY_SUPPORTED`` (empty and ``z == 0`` or the cell below
    occupied) or ``EMPTY_UNSUPPORTED``. It is a pure function of occupancy and is kept
    incrementally. ``heights[x, y]`` is the top of the highest occupied cell of column ``(x, y)``
    (0 for an empty column), also kept incrementally.

Top-down placement
    An item placed at footprint ``(x, y)`` descends until it touches: it rests at
    ``z = max(heights[x:x+a, y:y+b])``. Footprint cell ``(i, j)`` is *supported* when
    ``heights[i, j] == z`` (floor or an occupied cell right below the item).
    The placement is feasible when ``x + a <= L``, ``y + b <= W``, ``z + c <= H`` and the support
    rule holds:

    ``partial`` (paper Eq. 1-3, the default)
        The *centre cells* are the cells touching the footprint's centre point: along x,
        ``x + a // 2`` when ``a`` is odd, else ``x + a/2 - 1`` and ``x + a/2`` (1 or 2 cells); the
        same along y (so 1, 2 or 4 cells). All centre cells must be supported. ``L_space`` is, for
        each centre row, the length of the run of supported footprint cells along x that contains
        the centre cells, minimised over the centre rows; ``W_space`` likewise along y over the
        centre columns. Feasible when ``a < 2 * L_space`` and ``b < 2 * W_space`` (Eq. 1, 2:
        ``a/2 < L_space``).
    ``full``
        Every footprint cell supported.
    ``drl2021`` (Zhao et al., AAAI 2021, their ``check_box``)
        With the four footprint corner heights and their maximum ``rm``, at least 3 corners must
        equal ``rm``. With ``m = z`` (the footprint maximum), ``s`` = share of footprint cells at
        height ``m``: feasible if ``s > 0.95``, or ``rm == m``, 3 corners at ``rm`` and
        ``s > 0.85``, or ``rm == m``, 4 corners and ``s > 0.5`` (compared in integers:
        ``100 * count > 95 * area`` ...).
    ``none``
        Only containment (non-overlap holds by construction).
    ``stable`` (issue 16; not in the paper)
        Refuses what can fall under the rigid-body static model, for any distribution of the
        loads; see *The stable rule* below.

The stable rule
    Integer geometry in *ticks*: ``T = TICKS_PER_CELL = 20`` ticks per cell, so cell boundary
    ``i`` is at ``T * i`` and a box centre ``c = (x + a/2, y + b/2)`` is at
    ``(10 (2x + a), 10 (2y + b))``; ``m`` is the spec's ``stable_margin_ticks`` (default
    :data:`tibin.types.STABLE_MARGIN_TICKS` = 3, from the physics sweep; ``0 .. T / 2``). Every placement,
    whatever the rule, records for the columns of its footprint ``top_id`` (its placement
    number, 0-based; -1 for an empty column, the floor) and ``top_safe`` (its *safe load
    rectangle* ``Q = (x0, y0, x1, y1)`` in ticks, closed; the whole container for an empty
    column). Rectangles are closed, in ticks; ``(x0, y0, x1, y1)`` is empty when ``x0 > x1`` or
    ``y0 > y1``.

    *Quadrant test* of a rectangle ``q = (x0, y0, x1, y1)`` against a set of rectangles:
    some rectangle ``r`` has ``r.x1 >= x1, r.y1 >= y1`` (a point in the closed NE quadrant of
    the corner ``(x1, y1)``), some has ``r.x0 <= x0, r.y1 >= y1`` (NW of ``(x0, y1)``), some
    ``r.x0 <= x0, r.y0 <= y0`` (SW of ``(x0, y0)``) and some ``r.x1 >= x1, r.y0 <= y0`` (SE of
    ``(x1, y0)``). Passing implies that ``q`` lies in the convex hull of the rectangles: a point
    in the NE quadrant of the NE corner is in the NE quadrant of every point of ``q``, so every
    point ``p`` of ``q`` has a point of the set in each of its four closed quadrants, and every
    closed half-plane through ``p`` contains a whole closed quadrant of ``p``: no line
    separates ``p`` from the set. (A point is the rectangle ``(px, py, px, py)``.)

    Placing box ``n`` of footprint ``(x, y, a, b)`` at ``z``, with ``S`` its supported cells
    (each cell ``(i, j)`` the rectangle ``(T i, T j, T (i + 1), T (j + 1))``) and ``sq`` the
    square ``(cx - m, cy - m, cx + m, cy + m)`` around its centre:

    1. ``z == 0``: feasible, ``Q_n`` = the footprint.
    2. Otherwise the *supporters* are the boxes ``top_id`` of the cells of ``S`` (any number).
       The *usable part* of a cell ``s`` of ``S`` is ``s`` intersected with the ``top_safe``
       of its column (possibly empty); ``U`` is the set of the usable parts.
    3. (A) own balance: ``sq`` passes the quadrant test against the cells of ``S``.
    4. (B) load path: one supporter ``k``: ``c`` lies in ``Q_k``; several: ``sq`` passes the
       quadrant test against ``U``. An empty ``Q`` refuses every load (its usable parts are
       empty).
    5. ``Q_n`` (feasible, ``z > 0``): with the *regions* ``G`` = the cells of ``S`` (one
       supporter) or ``U`` (several): ``B`` = the bounding box of ``G``'s nonempty rectangles,
       shrunk by ``m`` on each side that does not lie on the footprint's own boundary. If ``B``
       passes the quadrant test against ``G``, ``Q = B``; else ``Q`` is *grown* from ``sq``
       (which passes, by (A) or (B)) within ``B``, in two orders, x then y and y then x, and
       the one of larger area is kept (x then y on a tie), then shrunk by ``m`` on each side
       that stopped short of ``B``'s (at an edge of a region or still at the square, inside
       the footprint: a load there would rest on that edge; a smaller rectangle passes too,
       and it still contains ``c``). Growing along x moves ``x0`` down
       to ``max(B.x0, min r.x0 over r in G with r.y0 <= y0, min r.x0 over r with r.y1 >= y1)``
       and ``x1`` up to ``min(B.x1, max r.x1 over r with r.y0 <= y0, max r.x1 over r with
       r.y1 >= y1)``, never past where it is (the SW, NW, NE, SE conditions of the quadrant
       test at the new corners hold, so the grown rectangle passes too); along y likewise
       with the rectangles ``r.x0 <= x0`` and ``r.x1 >= x1``. With one supporter ``k``,
       ``Q_n`` is then intersected with ``Q_k`` (the intersection contains ``c``, by (A) and
       (B)). A placement that ``stable`` refuses (made under another rule) gets
       :data:`~tibin.types.EMPTY_SAFE_RECT`: nothing may rest on it under ``stable``.

    A fact used below: the cells of ``S`` with one ``top_id`` ``k`` are the whole overlap of
    the footprints of ``n`` and ``k``, a rectangle (a column of the overlap that a later box
    covered would be higher than ``k``'s top ``z``, and ``z`` is the footprint's maximum). So
    with one supporter ``S`` is a rectangle and ``B`` always passes.

    Why it is safe. Claim (by induction over the placements): each accepted box ``n`` *takes
    every load through its safe rectangle*: for any force ``F >= 0`` put on ``n`` with its
    resultant ``p`` in ``Q_n``, there are nonnegative vertical forces at points of ``n``'s
    contact with the boxes below (or the floor) that balance ``n``'s weight ``w`` at ``c``
    and ``F`` at ``p`` (force and both moments), such that the forces on each supporter ``k``
    have their resultant in ``Q_k``. The resultant ``P`` of ``w`` at ``c`` and ``F`` at ``p``
    lies on the segment from ``c`` to ``p``, in ``conv(c, Q_n)``; whatever the masses.

    * On the floor, ``P`` is in the footprint, where the floor can push.
    * One supporter ``k``: all of ``n``'s contact forces act on ``k``, so their resultant is
      ``P`` whatever their split. ``c`` (by (A)) and ``Q_n`` (its grown or bounding rectangle
      passes the quadrant test against ``S``) lie in the hull of ``S``, so ``P`` does, and
      nonnegative forces at the corners of ``S`` balance ``n``; ``c`` is in ``Q_k`` (B) and
      ``Q_n`` within ``Q_k`` (step 5), so ``P`` is in ``Q_k``.
    * Several: ``c`` (B) and ``Q_n`` (step 5) lie in the hull of ``U``, so ``P`` is a convex
      combination of corners of usable parts; forces in those proportions at those corners
      balance ``n``. Each such corner lies in a cell of ``S`` (a contact with its supporter
      ``k``) and in ``Q_k``, so the forces on ``k`` have their resultant in ``Q_k`` (a convex
      set).

    The loads on a box come from the boxes resting on it, each with its resultant in the box's
    ``Q``, so their sum has its resultant there too. Taking the boxes from the last placed to
    the first (a box rests only on earlier ones), the claim gives forces that hold every box:
    no accepted placement makes an already placed box unstable, for any masses and any
    distribution of them, under the rigid-body static model (vertical contact forces only, no
    friction, no tilt). Masses do not enter, so the rule is conservative for any densities. The
    margin keeps a square of half-side ``m`` around each box's own centre inside its support
    polygon (and, with several supporters, inside the hull of the usable parts) and keeps the
    safe rectangle ``m`` inside the sides of the support that lie inside the footprint (where
    a box overhangs): against placement error and clearance; the argument holds for any
    ``m >= 0``.

    Conservative spots: the quadrant test refuses points inside the hull near its diagonal
    edges (a 2 x 2 box centred on the inner corner of an L of three supported cells, or on two
    diagonal ones); ``Q`` is one rectangle inside the hull (the bounding box or a greedy
    growth from the square), not the whole polygon, and ``top_safe`` is the same rectangle on
    every column of a box; with several supporters only the parts of the contacts inside the
    supporters' ``Q`` carry, however little of the load might go to the rest; with one, ``Q_n``
    is cut to the supporter's ``Q_k`` and ``c`` must lie in it (a heavy enough load anywhere
    else would tip ``k``); no weights are added up, so a light box is held to the same
    rectangles as a heavy one; a box that the rule refused under another rule carries nothing.

Waste
    The empty cells that a placement covers under the item, ``sum(z - heights[i, j])`` over
    the footprint, are wasted (they can never be filled from above). The bin's total waste is
    the number of empty cells below the height map.

Extreme points (Crainic, Perboli & Tadei 2008; paper 2.1, 2.3.1)
    A live extreme point (EP) ``(x, y, z)`` always satisfies ``z == heights[x, y]``: it is a
    corner on top of a column where a new item's minimum corner can go. A bin starts with the
    single EP ``(0, 0, 0)``. After placing an item at ``(x, y, z)`` with size ``(a, b, c)``:

    1. every EP whose column rose (``heights[ex, ey] != ez``) is dropped (it is inside or under
       the new item);
    2. three points are generated, in this order, from the new heights:

       * *front* (+y): start at ``(x, y + b)``; dropped if ``y + b == W`` or that column is
         higher than ``z``; else projected along -x (slide while the column at ``px - 1`` is not
         higher than ``z``), then down onto the column top;
       * *right* (+x): start at ``(x + a, y)``; dropped if ``x + a == L`` or that column is higher
         than ``z``; else projected along -y likewise, then down;
       * *upper*: ``(x, y, z + c)`` on the item's top, dropped if ``z + c == H``.

    3. each point that duplicates a live EP (same ``x, y``) merges into it; else it takes the
       lowest free slot of the ``max_eps`` slots; if none is free it is lost and ``ep_overflow``
       counts it. A new point's ``ep_birth`` (insertion order) is ``3 * n + k`` for the
       ``n``-th placement (1-based) and k = 0 front, 1 right, 2 upper; the origin's is 0.
       The slots of the front and right points (or -1) are remembered as the *last item's*
       front and right points.

Seen items
    ``min_h[p, q]`` is the lowest height of an item shown to this bin so far (the current one
    included) whose footprint fits ``p x q`` in an allowed orientation (``BIG`` if none).

Residual spaces and extreme point priority (paper 2.1, Algorithm 1)
    For a candidate at ``(x, y, z)`` with size ``(a, b, c)``: ``rx`` = number of consecutive
    columns-strips ``x + a, x + a + 1, ...`` (within ``L``) whose heights over ``y .. y + b - 1``
    are all ``<= z``; ``ry`` likewise for the rows ``y + b, ...`` over ``x .. x + a - 1``. The
    x-residual is ``rx x b``, the y-residual ``a x ry``, both of height ``c``; the shared corner
    ``rx x ry`` goes to the longer one: if ``rx >= ry`` the x-residual becomes ``rx x (b + ry)``,
    else the y-residual becomes ``(a + rx) x ry``. A residual ``p x q`` (height ``c``) is *empty*
    when ``p * q == 0``, *available* when a seen item fits it (``min_h[p, q] <= c``), else
    *wasted* with volume ``p * q * c``. The priority key (lower is better) is 0 when both
    residuals are empty, ``1 + total wasted volume`` when any residual is wasted, else 1.

DBLF score grid (paper 2.3.2, Fig. 4-5)
    ``init(x, y, z) = (L - x) + (W - y) + (H - z)``: from ``L + W + H`` at the deepest bottom-left
    corner down to 3 at the opposite one. ``score = 0`` on occupied cells, ``init + 3`` on an
    empty cell with an occupied face neighbour (once, however many), else ``init``.
    ``S_score(pos, ori)`` = the sum of ``score`` over the cells the item would occupy.

Actions (paper 2.3.1)
    ``action = kind * 2 + orientation``; kind 0 = the last item's front point, 1 = its right point,
    2 = the best *other* point: among live EPs other than those two slots (all EPs in an empty
    bin, where all three are the origin), the feasible one with the lowest priority key, then
    the highest ``S_score``, then the lowest slot.

Fallback (paper Eq. 7)
    If the chosen action is infeasible: the same kind with the other orientation if feasible
    (``penalty = 5``); else the feasible candidate (any slot, any orientation) nearest to the
    action's point (its EP, else the last item's position), ties by same orientation first,
    key, ``-S_score``, slot, orientation (``penalty = 10``).

Episode
    The bin is closed when the current item is feasible nowhere (no EP, no orientation).

Grid actions (``action_mode="grid"``, not in the paper)
    Instead of the 6 EP actions, the candidates are footprints anywhere on the grid. A feasible
    footprint *slides* to a neighbour ``(x +- 1, y)`` or ``(x, y +- 1)`` when that neighbour is
    feasible at the same resting height. The selection ``bottom-left`` keeps the feasible
    footprints that slide neither to ``-x`` nor to ``-y``, ``corners`` those that do not slide
    both ways along x and do not slide both ways along y, ``all`` every feasible one; they are
    listed in order of ``x``, then ``y``, then orientation, and cut at ``K``. Each carries the
    priority key and the DBLF score of its placement, and its rank is the number of candidates
    before it by ``(key, -score, index)``; the ``grid-priority`` heuristic takes rank 0. An
    invalid grid action (an index past the list) falls back to rank 0 (penalty 10). In grid
    mode the bin is closed when no footprint of the grid takes the item.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .types import (
    DBLF_NEIGHBOUR_BONUS,
    EMPTY_SAFE_RECT,
    EMPTY_SUPPORTED,
    EMPTY_UNSUPPORTED,
    GRID_SELECTIONS,
    NUM_ACTIONS,
    OCCUPIED,
    PENALTY_OTHER_ORIENTATION,
    PENALTY_OTHER_POINT,
    TICKS_PER_CELL,
    ContainerSpec,
)

BIG = 1 << 20
"""``min_h`` entry meaning "no seen item fits this footprint"."""


def oriented_size(item, orientation: int) -> tuple[int, int, int]:
    l, w, h = (int(v) for v in item)
    return (l, w, h) if orientation == 0 else (w, l, h)


def centre_ticks(x: int, y: int, a: int, b: int) -> tuple[int, int]:
    """The centre of footprint ``(x, y, a, b)`` in ticks (``TICKS_PER_CELL`` per cell)."""
    half = TICKS_PER_CELL // 2
    return half * (2 * x + a), half * (2 * y + b)


def cell_rects(cells: np.ndarray) -> np.ndarray:
    """``(n, 4)`` tick rectangles ``(x0, y0, x1, y1)`` of the cells ``(n, 2)`` (global ``(i, j)``)."""
    T = TICKS_PER_CELL
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 2) * T
    return np.concatenate([c, c + T], axis=1)


def clip_rects(rects: np.ndarray, safe: np.ndarray) -> np.ndarray:
    """The nonempty intersections of the rectangles ``rects`` with ``safe`` (both ``(n, 4)``,
    row by row): the *usable parts* of the stable rule (module doc, step 2)."""
    r = np.concatenate([np.maximum(rects[:, :2], safe[:, :2]), np.minimum(rects[:, 2:], safe[:, 2:])], axis=1)
    return r[(r[:, 0] <= r[:, 2]) & (r[:, 1] <= r[:, 3])]


def quadrant_test(q, rects: np.ndarray) -> bool:
    """Whether the rectangle ``q = (x0, y0, x1, y1)`` (a point: ``x0 == x1, y0 == y1``) passes
    the quadrant test against the nonempty rectangles ``rects`` (``(n, 4)``): then ``q`` lies
    in their convex hull (module doc, stable)."""
    x0, y0, x1, y1 = q
    r = np.asarray(rects).reshape(-1, 4)
    east, west, north, south = r[:, 2] >= x1, r[:, 0] <= x0, r[:, 3] >= y1, r[:, 1] <= y0
    return all(bool(v.any()) for v in (east & north, west & north, west & south, east & south))


def grow_rect(q, rects: np.ndarray, bounds, axis: int) -> tuple[int, int, int, int]:
    """``q`` (passing :func:`quadrant_test` against ``rects``) grown along ``axis`` (0: x, 1: y)
    within ``bounds`` as far as the quadrant test allows (module doc, stable, step 5)."""
    q = [int(v) for v in q]
    lo, hi = axis, axis + 2  # the sides that move: x0, x1 or y0, y1
    cross_lo, cross_hi = 1 - axis, 3 - axis  # the other sides, which stay
    r = np.asarray(rects).reshape(-1, 4)
    below = r[r[:, cross_lo] <= q[cross_lo]]  # rectangles reaching the side at cross_lo
    above = r[r[:, cross_hi] >= q[cross_hi]]
    new_lo = max(int(bounds[lo]), int(below[:, lo].min()), int(above[:, lo].min()))
    new_hi = min(int(bounds[hi]), int(below[:, hi].max()), int(above[:, hi].max()))
    q[lo], q[hi] = min(q[lo], new_lo), max(q[hi], new_hi)
    return tuple(q)


def rect_area(r) -> int:
    return (r[2] - r[0]) * (r[3] - r[1])


def rect_empty(r) -> bool:
    return r[0] > r[2] or r[1] > r[3]


def rect_inside(inner, outer) -> bool:
    """Whether the closed rectangle ``inner`` lies in ``outer`` (never, if ``outer`` is empty)."""
    return (
        not rect_empty(outer)
        and outer[0] <= inner[0]
        and outer[1] <= inner[1]
        and inner[2] <= outer[2]
        and inner[3] <= outer[3]
    )


def dblf_initial_scores(container_dims) -> np.ndarray:
    """``init(x, y, z) = (L - x) + (W - y) + (H - z)`` as an ``(L, W, H)`` int32 array."""
    L, W, H = container_dims
    x = np.arange(L)[:, None, None]
    y = np.arange(W)[None, :, None]
    z = np.arange(H)[None, None, :]
    return ((L - x) + (W - y) + (H - z)).astype(np.int32)


@dataclass
class Candidate:
    """One (extreme point, orientation) candidate; all zero when infeasible."""

    feasible: bool
    z: int = 0
    waste: int = 0
    key: int = 0
    score: int = 0


@dataclass
class Placement:
    slot: int
    orientation: int
    position: tuple[int, int, int]
    size: tuple[int, int, int]
    waste: int
    score: int
    penalty: int
    kind: int


@dataclass
class GridCandidate:
    """A grid action: footprint ``(x, y)``, orientation, and its candidate record."""

    x: int
    y: int
    orientation: int
    cand: Candidate


class ReferenceBin:
    """One bin with the full semantics (see the module docstring)."""

    def __init__(self, spec: ContainerSpec):
        self.spec = spec
        self.init_scores = dblf_initial_scores(spec.container_dims)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        L, W, H = self.spec.container_dims
        E = self.spec.max_eps
        self.grid = np.full((L, W, H), EMPTY_UNSUPPORTED, dtype=np.int8)
        self.grid[:, :, 0] = EMPTY_SUPPORTED
        self.heights = np.zeros((L, W), dtype=np.int32)
        self.score = self.init_scores.copy()
        self.ep_pos = np.zeros((E, 3), dtype=np.int32)
        self.ep_valid = np.zeros(E, dtype=np.int32)
        self.ep_valid[0] = 1
        self.ep_birth = np.zeros(E, dtype=np.int32)
        self.min_h = np.full((L + 1, W + 1), BIG, dtype=np.int32)
        self.last_slots = [0, 0]
        self.last_pos = (0, 0, 0)
        self.num_items = 0
        self.placed_volume = 0
        self.total_waste = 0
        self.ep_overflow = 0
        self.placements: list[Placement] = []
        # column tops for the stable rule (module doc, "The stable rule")
        self.top_id = np.full((L, W), -1, dtype=np.int32)
        self.top_safe = np.zeros((L, W, 4), dtype=np.int32)
        self.top_safe[...] = (0, 0, TICKS_PER_CELL * L, TICKS_PER_CELL * W)

    # ------------------------------------------------------------------ items seen
    def see_item(self, item) -> None:
        """Record ``item`` in ``min_h`` (idempotent)."""
        L, W, _ = self.spec.container_dims
        for o in range(self.spec.num_orientations):
            a, b, c = oriented_size(item, o)
            if a <= L and b <= W:
                block = self.min_h[a:, b:]
                np.minimum(block, c, out=block)

    # ------------------------------------------------------------------ candidates
    def supported(self, x: int, y: int, a: int, b: int, z: int, rule: str | None = None) -> bool:
        """The support rule (the spec's, or ``rule``) for footprint ``(x, y, a, b)`` resting
        at ``z``."""
        rule = self.spec.support_rule if rule is None else rule
        foot = self.heights[x : x + a, y : y + b]
        sup = foot == z
        if rule == "none":
            return True
        if rule == "stable":
            return self.stable_ok(x, y, a, b, z)
        if rule == "full":
            return bool(sup.all())
        if rule == "drl2021":
            corners = [foot[0, 0], foot[a - 1, 0], foot[0, b - 1], foot[a - 1, b - 1]]
            rm = max(corners)
            sc = sum(int(v == rm) for v in corners)
            if sc < 3:
                return False
            count = int(sup.sum())
            area = a * b
            if 100 * count > 95 * area:
                return True
            if rm == z and sc == 3 and 100 * count > 85 * area:
                return True
            return bool(rm == z and sc == 4 and 2 * count > area)
        # partial (paper Eq. 1-3)
        cxs = [a // 2] if a % 2 else [a // 2 - 1, a // 2]
        cys = [b // 2] if b % 2 else [b // 2 - 1, b // 2]
        for i in cxs:
            for j in cys:
                if not sup[i, j]:
                    return False
        l_space = a
        for j in cys:
            lo, hi = cxs[0], cxs[-1]
            while lo > 0 and sup[lo - 1, j]:
                lo -= 1
            while hi < a - 1 and sup[hi + 1, j]:
                hi += 1
            l_space = min(l_space, hi - lo + 1)
        w_space = b
        for i in cxs:
            lo, hi = cys[0], cys[-1]
            while lo > 0 and sup[i, lo - 1]:
                lo -= 1
            while hi < b - 1 and sup[i, hi + 1]:
                hi += 1
            w_space = min(w_space, hi - lo + 1)
        return a < 2 * l_space and b < 2 * w_space

    def _support_cells(self, x: int, y: int, a: int, b: int, z: int) -> np.ndarray:
        """``(n, 2)`` global ``(i, j)`` of the footprint cells at height ``z``, in ``(i, j)``
        order."""
        return np.argwhere(self.heights[x : x + a, y : y + b] == z) + (x, y)

    def stable_ok(self, x: int, y: int, a: int, b: int, z: int) -> bool:
        """The ``stable`` rule, steps 1-4 of the module doc (z is the footprint's maximum)."""
        return z == 0 or self._stable_regions(x, y, a, b, z) is not None

    def _stable_regions(self, x: int, y: int, a: int, b: int, z: int):
        """``None`` where ``stable`` refuses the footprint at ``z > 0`` (steps 3-4), else
        ``(regions, one)``: the rectangles ``G`` of step 5 and whether there is one supporter."""
        m = self.spec.stable_margin_ticks
        cells = self._support_cells(x, y, a, b, z)
        rects = cell_rects(cells)
        cx, cy = centre_ticks(x, y, a, b)
        square = (cx - m, cy - m, cx + m, cy + m)
        # (A) own balance: the square of half-side m around the centre
        if not quadrant_test(square, rects):
            return None
        # (B) load path
        ids = self.top_id[cells[:, 0], cells[:, 1]]
        safe = self.top_safe[cells[:, 0], cells[:, 1]].astype(np.int64)
        if (ids == ids[0]).all():
            return (rects, True) if rect_inside((cx, cy, cx, cy), safe[0]) else None
        usable = clip_rects(rects, safe)
        if len(usable) == 0 or not quadrant_test(square, usable):
            return None
        return usable, False

    def safe_rect(self, x: int, y: int, a: int, b: int, z: int) -> tuple[int, int, int, int]:
        """``Q_n`` (ticks) of a box placed at footprint ``(x, y, a, b)`` resting at ``z``
        (module doc, stable, step 5), computed before it is placed."""
        T = TICKS_PER_CELL
        m = self.spec.stable_margin_ticks
        if z == 0:
            return (T * x, T * y, T * (x + a), T * (y + b))
        found = self._stable_regions(x, y, a, b, z)
        if found is None:
            return EMPTY_SAFE_RECT
        regions, one = found
        cx, cy = centre_ticks(x, y, a, b)
        x0, y0 = int(regions[:, 0].min()), int(regions[:, 1].min())
        x1, y1 = int(regions[:, 2].max()), int(regions[:, 3].max())
        # shrink the sides inside the footprint (not on its boundary)
        x0 += m if x0 > T * x else 0
        y0 += m if y0 > T * y else 0
        x1 -= m if x1 < T * (x + a) else 0
        y1 -= m if y1 < T * (y + b) else 0
        bounds = (x0, y0, x1, y1)
        if not rect_empty(bounds) and quadrant_test(bounds, regions):
            q = bounds
        else:  # grow the square around the centre (it passed (A) or (B)) within the bounds
            square = (cx - m, cy - m, cx + m, cy + m)
            xy = grow_rect(grow_rect(square, regions, bounds, 0), regions, bounds, 1)
            yx = grow_rect(grow_rect(square, regions, bounds, 1), regions, bounds, 0)
            q = yx if rect_area(yx) > rect_area(xy) else xy
            # and kept m inside the sides where the growth stopped short of the bounds (at an
            # edge of a region, inside the footprint: a load there would sit on that edge)
            q = (
                q[0] + m if q[0] > bounds[0] else q[0],
                q[1] + m if q[1] > bounds[1] else q[1],
                q[2] - m if q[2] < bounds[2] else q[2],
                q[3] - m if q[3] < bounds[3] else q[3],
            )
        if one:  # within the safe rectangle of the one supporter
            cell = self._support_cells(x, y, a, b, z)[0]
            qk = self.top_safe[cell[0], cell[1]]
            q = (max(q[0], qk[0]), max(q[1], qk[1]), min(q[2], qk[2]), min(q[3], qk[3]))
        q = tuple(int(v) for v in q)
        return EMPTY_SAFE_RECT if rect_empty(q) else q

    def priority_key(self, x: int, y: int, a: int, b: int, c: int, z: int) -> int:
        """Algorithm 1's ranking key for a placement (lower is better); see the module doc."""
        L, W, _ = self.spec.container_dims
        rx = 0
        while x + a + rx < L and self.heights[x + a + rx, y : y + b].max() <= z:
            rx += 1
        ry = 0
        while y + b + ry < W and self.heights[x : x + a, y + b + ry].max() <= z:
            ry += 1
        if rx >= ry:
            residuals = [(rx, b + ry), (a, ry)]
        else:
            residuals = [(rx, b), (a + rx, ry)]
        any_residual = False
        wasted = 0
        any_wasted = False
        for p, q in residuals:
            if p * q == 0:
                continue
            any_residual = True
            if self.min_h[p, q] > c:
                any_wasted = True
                wasted += p * q * c
        if any_wasted:
            return 1 + wasted
        return 1 if any_residual else 0

    def candidate(self, item, slot: int, orientation: int) -> Candidate:
        """The placement at extreme point ``slot``: :meth:`target_candidate` there, with its
        priority key."""
        if not self.ep_valid[slot]:
            return Candidate(False)
        x, y, _ = (int(v) for v in self.ep_pos[slot])
        cd = self.target_candidate(item, x, y, orientation)
        if not cd.feasible:
            return cd
        a, b, c = oriented_size(item, orientation)
        return Candidate(True, cd.z, cd.waste, self.priority_key(x, y, a, b, c, cd.z), cd.score)

    def candidates(self, item) -> list[list[Candidate]]:
        """``[slot][orientation]`` candidates for ``item`` (calls :meth:`see_item` first)."""
        self.see_item(item)
        return [[self.candidate(item, e, o) for o in range(2)] for e in range(self.spec.max_eps)]

    def action_slots(self, cands) -> list[int]:
        """The EP slot each of the 6 actions refers to (-1 when there is none)."""
        front, right = self.last_slots
        excluded = set() if self.num_items == 0 else {front, right}
        slots = []
        for action in range(NUM_ACTIONS):
            kind, o = divmod(action, 2)
            if kind == 0:
                slots.append(front)
            elif kind == 1:
                slots.append(right)
            else:
                best = -1
                best_rank = None
                for e in range(self.spec.max_eps):
                    cd = cands[e][o]
                    if e in excluded or not cd.feasible:
                        continue
                    rank = (cd.key, -cd.score, e)
                    if best_rank is None or rank < best_rank:
                        best, best_rank = e, rank
                slots.append(best)
        return slots

    def action_feasible(self, cands, slots) -> list[bool]:
        return [slots[a] >= 0 and cands[slots[a]][a % 2].feasible for a in range(NUM_ACTIONS)]

    def action_ranks(self, cands, slots) -> list[int]:
        """Per action: feasible candidates ranked before it by (key, -score, slot * 2 +
        orientation), so that rank 0 is ep-priority's choice; all of them if the action is
        infeasible."""
        feas = self.action_feasible(cands, slots)
        flat = [
            (cd.key, -cd.score, e * 2 + o)
            for e, row in enumerate(cands)
            for o, cd in enumerate(row)
            if cd.feasible
        ]
        ranks = []
        for a in range(NUM_ACTIONS):
            if not feas[a]:
                ranks.append(len(flat))
                continue
            me = cands[slots[a]][a % 2]
            mine = (me.key, -me.score, slots[a] * 2 + a % 2)
            ranks.append(sum(1 for other in flat if other < mine))
        return ranks

    def any_feasible(self, cands) -> bool:
        return any(cd.feasible for row in cands for cd in row)

    def resolve(self, action: int, cands, slots) -> tuple[int, int, int]:
        """``(slot, orientation, penalty)`` actually used for ``action`` (paper Eq. 7)."""
        kind, o = divmod(action, 2)
        feas = self.action_feasible(cands, slots)
        if feas[action]:
            return slots[action], o, 0
        other = kind * 2 + (1 - o)
        if feas[other]:
            return slots[other], 1 - o, PENALTY_OTHER_ORIENTATION
        s = slots[action]
        ref = self.ep_pos[s] if s >= 0 else np.asarray(self.last_pos, dtype=np.int32)
        best = None
        best_rank = None
        for e in range(self.spec.max_eps):
            for oo in range(2):
                cd = cands[e][oo]
                if not cd.feasible:
                    continue
                d = self.ep_pos[e].astype(np.int64) - ref.astype(np.int64)
                rank = (int((d * d).sum()), int(oo != o), cd.key, -cd.score, e, oo)
                if best_rank is None or rank < best_rank:
                    best, best_rank = (e, oo), rank
        if best is None:
            raise RuntimeError("resolve() called on a closed bin: no feasible candidate")
        return best[0], best[1], PENALTY_OTHER_POINT

    # ------------------------------------------------------------------ placing
    def place(self, item, slot: int, orientation: int, penalty: int = 0, kind: int = -1) -> Placement:
        """Place ``item`` at EP ``slot`` with ``orientation`` (must be feasible)."""
        cd = self.candidate(item, slot, orientation)
        if not cd.feasible:
            raise ValueError(f"infeasible placement: slot {slot}, orientation {orientation}")
        x, y, _ = (int(v) for v in self.ep_pos[slot])
        return self._commit(item, slot, orientation, x, y, cd, penalty, kind)

    def target_candidate(self, item, x: int, y: int, orientation: int) -> Candidate:
        """The placement at any footprint ``(x, y)`` (not only an extreme point); key 0."""
        L, W, H = self.spec.container_dims
        if orientation >= self.spec.num_orientations or x < 0 or y < 0:
            return Candidate(False)
        a, b, c = oriented_size(item, orientation)
        if x + a > L or y + b > W:
            return Candidate(False)
        foot = self.heights[x : x + a, y : y + b]
        z = int(foot.max())
        if z + c > H or not self.supported(x, y, a, b, z):
            return Candidate(False)
        score = int(self.score[x : x + a, y : y + b, z : z + c].sum())
        return Candidate(True, z, int((z - foot).sum()), 0, score)

    def best_grid_position(self, item) -> tuple[int, int, int] | None:
        """Deepest-bottom-left over every footprint: lowest z, then x, then y, then orientation."""
        L, W, _ = self.spec.container_dims
        best = None
        for o in range(self.spec.num_orientations):
            a, b, _ = oriented_size(item, o)
            for x in range(L - a + 1):
                for y in range(W - b + 1):
                    cd = self.target_candidate(item, x, y, o)
                    if cd.feasible and (best is None or (cd.z, x, y, o) < best):
                        best = (cd.z, x, y, o)
        return None if best is None else best[1:]

    def grid_candidates(
        self, item, max_candidates: int, selection: str = "bottom-left"
    ) -> tuple[list[GridCandidate], int]:
        """The *grid actions* for ``item`` (``action_mode="grid"``): the feasible footprints
        ``(x, y, orientation)`` that ``selection`` keeps (:data:`tibin.types.GRID_SELECTIONS`),
        in order of ``x``, then ``y``, then orientation; the first ``max_candidates`` are kept.

        A footprint *slides* to a neighbour ``(x +- 1, y)`` or ``(x, y +- 1)`` when that
        neighbour is feasible at the same resting height. ``bottom-left`` keeps those that slide
        neither to ``-x`` nor to ``-y``; ``corners`` those that do not slide both ways along x and
        do not slide both ways along y; ``all`` every feasible one. The deepest-bottom-left
        position (:meth:`best_grid_position`) is kept by all three, so the list is empty exactly
        when the item fits nowhere on the grid.

        Returns ``(kept, total)``, ``total`` counting before the cut; each kept one carries its
        priority key (calls :meth:`see_item` first).
        """
        if selection not in GRID_SELECTIONS:
            raise ValueError(f"selection must be one of {GRID_SELECTIONS}, got {selection!r}")
        self.see_item(item)
        L, W, _ = self.spec.container_dims

        def slides(x, y, o, z):
            cd = self.target_candidate(item, x, y, o)
            return cd.feasible and cd.z == z

        kept: list[GridCandidate] = []
        total = 0
        for x in range(L):
            for y in range(W):
                for o in range(self.spec.num_orientations):
                    cd = self.target_candidate(item, x, y, o)
                    if not cd.feasible:
                        continue
                    z = cd.z
                    if selection == "bottom-left":
                        take = not (slides(x - 1, y, o, z) or slides(x, y - 1, o, z))
                    elif selection == "corners":
                        take = not (slides(x - 1, y, o, z) and slides(x + 1, y, o, z)) and not (
                            slides(x, y - 1, o, z) and slides(x, y + 1, o, z)
                        )
                    else:
                        take = True
                    if not take:
                        continue
                    total += 1
                    if len(kept) < max_candidates:
                        a, b, c = oriented_size(item, o)
                        key = self.priority_key(x, y, a, b, c, z)
                        kept.append(GridCandidate(x, y, o, Candidate(True, z, cd.waste, key, cd.score)))
        return kept, total

    @staticmethod
    def grid_ranks(kept: list[GridCandidate]) -> list[int]:
        """Per grid candidate ``k``: the candidates ranked before it by ``(key, -score, k)``
        (the priority sorting of ep-priority over the grid candidates; rank 0 is its choice)."""
        keys = [(g.cand.key, -g.cand.score, k) for k, g in enumerate(kept)]
        return [sum(1 for other in keys if other < mine) for mine in keys]

    def place_at(self, item, x: int, y: int, orientation: int) -> Placement:
        """Place ``item`` at footprint ``(x, y)`` (any position; must be feasible)."""
        cd = self.target_candidate(item, x, y, orientation)
        if not cd.feasible:
            raise ValueError(f"infeasible placement at ({x}, {y}), orientation {orientation}")
        slot = -1
        for e in range(self.spec.max_eps):
            if self.ep_valid[e] and self.ep_pos[e, 0] == x and self.ep_pos[e, 1] == y:
                slot = e
                break
        return self._commit(item, slot, orientation, x, y, cd, 0, -1)

    def _commit(self, item, slot, orientation, x, y, cd: Candidate, penalty, kind) -> Placement:
        L, W, H = self.spec.container_dims
        a, b, c = oriented_size(item, orientation)
        z = cd.z
        # column tops for the stable rule (from the heights before the placement)
        self.top_safe[x : x + a, y : y + b] = self.safe_rect(x, y, a, b, z)
        self.top_id[x : x + a, y : y + b] = self.num_items
        # grid, heights, score
        self.grid[x : x + a, y : y + b, z : z + c] = OCCUPIED
        if z + c < H:
            self.grid[x : x + a, y : y + b, z + c] = EMPTY_SUPPORTED
        self.heights[x : x + a, y : y + b] = z + c
        self._mark_neighbours(x, y, z, a, b, c)
        self.score[x : x + a, y : y + b, z : z + c] = 0
        # extreme points
        for e in range(self.spec.max_eps):
            if self.ep_valid[e]:
                ex, ey, ez = self.ep_pos[e]
                if self.heights[ex, ey] != ez:
                    self.ep_valid[e] = 0
        front = self._front_point(x, y, z, a, b)
        right = self._right_point(x, y, z, a, b)
        upper = (x, y, z + c) if z + c < H else None
        birth0 = (self.num_items + 1) * 3
        slots = [self._insert_ep(p, birth0 + k) for k, p in enumerate((front, right, upper))]
        self.last_slots = [slots[0], slots[1]]
        self.last_pos = (x, y, z)
        self.num_items += 1
        self.placed_volume += a * b * c
        self.total_waste += cd.waste
        pl = Placement(slot, orientation, (x, y, z), (a, b, c), cd.waste, cd.score, penalty, kind)
        self.placements.append(pl)
        return pl

    def _mark_neighbours(self, x, y, z, a, b, c) -> None:
        L, W, H = self.spec.container_dims
        lo = (x, y, z)
        hi = (x + a, y + b, z + c)
        dims = (L, W, H)
        for axis in range(3):
            for side in (lo[axis] - 1, hi[axis]):
                if side < 0 or side >= dims[axis]:
                    continue
                sl = [slice(lo[k], hi[k]) for k in range(3)]
                sl[axis] = slice(side, side + 1)
                block = self.score[tuple(sl)]
                init = self.init_scores[tuple(sl)]
                occ = self.grid[tuple(sl)] == OCCUPIED
                block[...] = np.where(occ, 0, init + DBLF_NEIGHBOUR_BONUS)

    def _front_point(self, x, y, z, a, b):
        W = self.spec.y_len
        py = y + b
        if py >= W or self.heights[x, py] > z:
            return None
        px = x
        while px > 0 and self.heights[px - 1, py] <= z:
            px -= 1
        return (px, py, int(self.heights[px, py]))

    def _right_point(self, x, y, z, a, b):
        L = self.spec.x_len
        px = x + a
        if px >= L or self.heights[px, y] > z:
            return None
        py = y
        while py > 0 and self.heights[px, py - 1] <= z:
            py -= 1
        return (px, py, int(self.heights[px, py]))

    def _insert_ep(self, point, birth: int) -> int:
        if point is None:
            return -1
        px, py, pz = point
        for e in range(self.spec.max_eps):
            if self.ep_valid[e] and self.ep_pos[e, 0] == px and self.ep_pos[e, 1] == py:
                return e
        for e in range(self.spec.max_eps):
            if not self.ep_valid[e]:
                self.ep_pos[e] = (px, py, pz)
                self.ep_valid[e] = 1
                self.ep_birth[e] = birth
                return e
        self.ep_overflow += 1
        return -1

    # ------------------------------------------------------------------ summaries
    @property
    def utilization(self) -> float:
        """``S_ratio`` (paper Eq. 5) as a fraction: placed volume / container volume."""
        return self.placed_volume / self.spec.volume

    def floor_free_cells(self) -> int:
        """Floor cells (``z == 0``) not occupied: ``waste_first`` of paper Eq. 4, in cells."""
        return int((self.grid[:, :, 0] != OCCUPIED).sum())

    def step(self, item, action: int) -> tuple[Placement | None, bool]:
        """Show ``item``, take ``action`` with the fallback; returns (placement, closed).

        When ``item`` is feasible nowhere the bin is closed and nothing is placed.
        """
        cands = self.candidates(item)
        if not self.any_feasible(cands):
            return None, True
        slots = self.action_slots(cands)
        slot, o, penalty = self.resolve(action, cands, slots)
        return self.place(item, slot, o, penalty, kind=action // 2), False


def surface_measures(heights: np.ndarray, H: int) -> tuple[int, int]:
    """``(gap, bump)`` of a height map ``(L, W)`` whose walls count as height ``H``.

    ``gap``: over cells ``c``, ``max(0, min(h[left], h[right]) - h[c])`` along x or along y,
    whichever is larger: the volume of one-cell-wide trenches, which no item with both sides
    >= 2 can fill. ``bump``: ``|h[c] - h[c']|`` summed over neighbouring cells of the
    container (walls excluded)."""
    h = np.asarray(heights, dtype=np.int64)
    L, W = h.shape
    pad = np.full((L + 2, W + 2), H, dtype=np.int64)
    pad[1:-1, 1:-1] = h
    c = pad[1:-1, 1:-1]
    gx = np.minimum(pad[:-2, 1:-1], pad[2:, 1:-1]) - c
    gy = np.minimum(pad[1:-1, :-2], pad[1:-1, 2:]) - c
    gap = int(np.maximum(0, np.maximum(gx, gy)).sum())
    bump = int(np.abs(np.diff(h, axis=0)).sum() + np.abs(np.diff(h, axis=1)).sum())
    return gap, bump


def surface_change(heights: np.ndarray, x: int, y: int, a: int, b: int, top: int, H: int) -> tuple[int, int]:
    """Change of :func:`surface_measures` when the footprint ``[x, x+a) x [y, y+b)`` is set to
    ``top`` (what an item placed there would leave): the action features ``gap_change`` and
    ``bump_change`` before their scaling (:func:`tibin.features.action_features`)."""
    after = np.array(heights, dtype=np.int64)
    after[x : x + a, y : y + b] = top
    g0, b0 = surface_measures(heights, H)
    g1, b1 = surface_measures(after, H)
    return g1 - g0, b1 - b0


def room_sides(container_dims) -> tuple[int, int, int]:
    """The largest sides of :func:`room_share`'s boxes: half the container per axis (at least 1).
    On ``pct`` (10 x 10 x 10) these are PCT's 125 box types, sides 1..5."""
    return tuple(max(1, int(d) // 2) for d in container_dims)


def room_share(heights: np.ndarray, H: int, allow_rotation: bool) -> float:
    """The room a height map ``(L, W)`` leaves for large boxes: over the boxes ``(a, b, c)`` with
    sides ``1..room_sides`` per axis, weighted by their volume, the share that fit on a flat
    spot, some ``a x b`` window of equal heights ``z`` with ``z + c <= H`` (or ``b x a`` when
    ``allow_rotation``). A flat spot supports the whole footprint (``stable`` may still refuse
    it for the loads the box would put on the boxes below), so the share approximates the
    chance that the next item fits when the items are drawn uniformly from those boxes,
    weighted to the large ones that end episodes."""
    h = np.asarray(heights, dtype=np.int64)
    L, W = h.shape
    sa, sb, sc = room_sides((L, W, H))
    ta, tb = (max(sa, sb),) * 2 if allow_rotation else (sa, sb)  # footprints, turned ones too
    big = np.iinfo(np.int64).max // 2
    best = np.full((ta + 1, tb + 1), big, dtype=np.int64)  # best[a, b]: lowest flat a x b spot
    for a in range(1, min(ta, L) + 1):
        for b in range(1, min(tb, W) + 1):
            win = np.lib.stride_tricks.sliding_window_view(h, (a, b))
            top, low = win.max(axis=(2, 3)), win.min(axis=(2, 3))
            flat = top[top == low]
            if flat.size:
                best[a, b] = flat.min()
    fit = total = 0
    for a in range(1, sa + 1):
        for b in range(1, sb + 1):
            z = best[a, b]
            if allow_rotation:
                z = min(z, best[b, a])
            for c in range(1, sc + 1):
                v = a * b * c
                total += v
                fit += v if z + c <= H else 0
    return fit / total


def room_share_after(
    heights: np.ndarray, x: int, y: int, a: int, b: int, top: int, H: int, allow_rotation: bool
):
    """:func:`room_share` of the height map once the footprint ``[x, x+a) x [y, y+b)`` is at
    ``top`` (what an item placed there would leave): ``grid-room``'s measure of a candidate."""
    after = np.array(heights, dtype=np.int64)
    after[x : x + a, y : y + b] = top
    return room_share(after, H, allow_rotation)
