"""An independent model of the ``stable`` rule and a rigid-body physics oracle, for the tests.

:func:`stable_tops` recomputes, from the list of placements alone (never from the engine's or
the reference's incremental arrays), which box is on top of each column (``top_id``) and its
safe load rectangle (``top_safe``), and :func:`stable_feasible` the rule itself: the
definitions of the :mod:`tibin.reference` docstring ("The stable rule"), written differently on
purpose (boxes painted in order, one rectangle per box, the quadrant test reduced to the far
corner of each quadrant, supporters grouped in a dict).

:func:`lp_balanced` is the physics: a linear program over nonnegative vertical contact forces
at the corners of every contact cell (box on box, box on floor) with every box in force and
moment equilibrium under its weight (uniform density, mass = volume). It knows nothing of the
rule: it only looks at the geometry. The margin is left out: it checks plain static balance.
"""

from __future__ import annotations

import numpy as np

from tibin.types import EMPTY_SAFE_RECT, STABLE_MARGIN_TICKS, TICKS_PER_CELL

T = TICKS_PER_CELL
M = STABLE_MARGIN_TICKS
Box = tuple[int, int, int, int, int, int]  # (x, y, z, a, b, c)


def _quadrants(cells: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> bool:
    """The quadrant test of the four corners of the rectangle ``(x0, y0, x1, y1)`` against
    ``cells`` (``(n, 2)``): the NE quadrant of ``(x1, y1)`` holds the NE corner of some cell,
    and so on (a corner in the quadrant of the far corner is in that of all four)."""
    lo = cells * T
    hi = lo + T
    east, west = hi[:, 0] >= x1, lo[:, 0] <= x0
    north, south = hi[:, 1] >= y1, lo[:, 1] <= y0
    return bool((east & north).any() & (west & north).any() & (west & south).any() & (east & south).any())


class Tops:
    """The column tops of a bin rebuilt from its boxes: heights, top box, safe rectangles."""

    def __init__(self, dims, boxes: list[Box] = ()):
        L, W = dims[0], dims[1]
        self.dims = (L, W)
        self.heights = np.zeros((L, W), dtype=np.int64)
        self.top = np.full((L, W), -1, dtype=np.int64)
        self.safe: list[tuple[int, int, int, int]] = []
        self.why = ""
        self.whys: list[str] = []  # :attr:`why` of each box added
        for box in boxes:
            self.add(box)

    def rect_of(self, k: int) -> tuple[int, int, int, int]:
        L, W = self.dims
        return (0, 0, T * L, T * W) if k < 0 else self.safe[k]

    def check(self, x: int, y: int, a: int, b: int) -> tuple[bool, tuple[int, int, int, int]]:
        """``(feasible under stable, Q)`` of a box with footprint ``(x, y, a, b)`` dropped now;
        :attr:`why` says which case of the rule decided (for coverage checks)."""
        foot = (T * x, T * y, T * (x + a), T * (y + b))
        z = int(self.heights[x : x + a, y : y + b].max())
        self.why = "floor"
        if z == 0:
            return True, foot
        ii, jj = np.nonzero(self.heights[x : x + a, y : y + b] == z)
        cells = np.stack([ii + x, jj + y], axis=1)
        cx, cy = T * x + T * a // 2, T * y + T * b // 2
        groups: dict[int, list] = {}
        for i, j in cells.tolist():
            groups.setdefault(int(self.top[i, j]), []).append((i, j))
        one = len(groups) == 1
        self.why = "refused (A)"
        ok = _quadrants(cells, cx - M, cy - M, cx + M, cy + M)
        if ok and one:
            q = self.rect_of(next(iter(groups)))
            ok = q[0] <= cx <= q[2] and q[1] <= cy <= q[3]
            self.why = "one supporter" if ok else "refused (B), one supporter"
        elif ok:
            for k, own in groups.items():
                lo, hi = np.min(own, axis=0) * T, np.max(own, axis=0) * T + T
                q = self.rect_of(k)
                ok = ok and q[0] <= lo[0] and q[1] <= lo[1] and hi[0] <= q[2] and hi[1] <= q[3]
            self.why = f"{min(len(groups), 9)}{'+' * (len(groups) > 8)} supporters"
            self.why = self.why if ok else "refused (B), several supporters"
        if not ok:
            return False, EMPTY_SAFE_RECT
        x0, y0 = T * int(cells[:, 0].min()), T * int(cells[:, 1].min())
        x1, y1 = T * int(cells[:, 0].max()) + T, T * int(cells[:, 1].max()) + T
        x0, y0 = x0 + M * (x0 != foot[0]), y0 + M * (y0 != foot[1])
        x1, y1 = x1 - M * (x1 != foot[2]), y1 - M * (y1 != foot[3])
        if not (x0 <= x1 and y0 <= y1 and _quadrants(cells, x0, y0, x1, y1)):
            x0, y0, x1, y1 = cx - M, cy - M, cx + M, cy + M
            self.why += ", Q the square"
        if one:
            q = self.rect_of(next(iter(groups)))
            cut = max(x0, q[0]), max(y0, q[1]), min(x1, q[2]), min(y1, q[3])
            if cut != (x0, y0, x1, y1):
                self.why += ", Q cut by the supporter's"
            x0, y0, x1, y1 = cut
        if x0 > x1 or y0 > y1:
            return True, EMPTY_SAFE_RECT  # not reached: the intersection holds the centre
        return True, (x0, y0, x1, y1)

    def add(self, box: Box) -> None:
        x, y, z, a, b, c = box
        assert z == self.heights[x : x + a, y : y + b].max(), "not resting top-down"
        _, q = self.check(x, y, a, b)
        self.safe.append(q)
        self.whys.append(self.why)
        self.top[x : x + a, y : y + b] = len(self.safe) - 1
        self.heights[x : x + a, y : y + b] = z + c

    def top_safe(self) -> np.ndarray:
        """``(L, W, 4)``: the safe rectangle of each column's top box (the container if none)."""
        L, W = self.dims
        out = np.zeros((L, W, 4), dtype=np.int64)
        for i in range(L):
            for j in range(W):
                out[i, j] = self.rect_of(int(self.top[i, j]))
        return out


def stable_tops(dims, boxes: list[Box]) -> tuple[np.ndarray, np.ndarray]:
    """``(top_id, top_safe)`` of a bin holding ``boxes`` (in placement order)."""
    tops = Tops(dims, boxes)
    return tops.top, tops.top_safe()


def stable_feasible(dims, boxes: list[Box], x: int, y: int, a: int, b: int) -> bool:
    """Whether ``stable`` accepts footprint ``(x, y, a, b)`` on a bin holding ``boxes``."""
    return Tops(dims, boxes).check(x, y, a, b)[0]


# --------------------------------------------------------------------------- physics
def contacts(boxes: list[Box]) -> list[tuple[int, int, tuple[int, int, int, int]]]:
    """``(upper, lower, (x0, y0, x1, y1))`` for every face contact (``lower`` -1: the floor),
    the contact region in cells (the overlap of the two footprints)."""
    out = []
    for u, (x, y, z, a, b, _) in enumerate(boxes):
        if z == 0:
            out.append((u, -1, (x, y, x + a, y + b)))
            continue
        for low, (x2, y2, z2, a2, b2, c2) in enumerate(boxes):
            if z2 + c2 != z:
                continue
            r = (max(x, x2), max(y, y2), min(x + a, x2 + a2), min(y + b, y2 + b2))
            if r[0] < r[2] and r[1] < r[3]:
                out.append((u, low, r))
    return out


def lp_balanced(boxes: list[Box]) -> bool:
    """Whether nonnegative vertical forces at the corners of the contact cells can hold every box
    in static equilibrium (forces and moments about x and y) under its own weight, mass =
    volume at the box centre (plain feasibility: no margin)."""
    from scipy.optimize import linprog
    from scipy.sparse import coo_matrix

    if not boxes:
        return True
    rows, cols, vals = [], [], []
    n = 0  # variables: one force per (contact, corner point)
    for u, low, (x0, y0, x1, y1) in contacts(boxes):
        for px in range(x0, x1 + 1):
            for py in range(y0, y1 + 1):
                # upward on `u`, downward on `low`: rows 3k (force), 3k + 1, 3k + 2 (2 x moment)
                for box, sign in ((u, 1.0), (low, -1.0)):
                    if box < 0:
                        continue
                    rows += [3 * box, 3 * box + 1, 3 * box + 2]
                    cols += [n] * 3
                    vals += [sign, sign * 2 * px, sign * 2 * py]
                n += 1
    b_eq = []
    for x, y, _, a, b, c in boxes:
        v = float(a * b * c)
        b_eq += [v, v * (2 * x + a), v * (2 * y + b)]
    if n == 0:
        return False
    A = coo_matrix((vals, (rows, cols)), shape=(3 * len(boxes), n)).tocsr()
    res = linprog(np.zeros(n), A_eq=A, b_eq=np.array(b_eq), bounds=(0, None), method="highs")
    assert res.status in (0, 2), res.message  # 0 feasible, 2 infeasible
    return res.status == 0
