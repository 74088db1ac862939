"""An independent model of the ``stable`` rule and a rigid-body physics oracle, for the tests.

:func:`stable_tops` recomputes, from the list of placements alone (never from the engine's or
the reference's incremental arrays), which box is on top of each column (``top_id``) and its
safe load rectangle (``top_safe``), and :func:`stable_feasible` the rule itself: the
definitions of the :mod:`tibin.reference` docstring ("The stable rule"), written differently on
purpose (boxes painted in order, one rectangle per box, supporters grouped in a dict, the
quadrant test run on every corner of the tested rectangle against every corner of the regions,
and the growth of step 5 as a search over every tick value of a side, from the bound inwards).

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


def _corners(rects) -> np.ndarray:
    """``(4 n, 2)``: the corners of the rectangles ``(x0, y0, x1, y1)``."""
    r = np.asarray(rects, dtype=np.int64).reshape(-1, 4)
    return np.concatenate([r[:, [0, 1]], r[:, [2, 1]], r[:, [0, 3]], r[:, [2, 3]]])


def _point_passes(points: np.ndarray, px: int, py: int) -> bool:
    """Each closed quadrant of ``(px, py)`` holds one of ``points``."""
    dx, dy = points[:, 0] - px, points[:, 1] - py
    return all(bool(((sx * dx >= 0) & (sy * dy >= 0)).any()) for sx in (1, -1) for sy in (1, -1))


def _passes(rects, x0: int, y0: int, x1: int, y1: int) -> bool:
    """The quadrant test of the rectangle ``(x0, y0, x1, y1)`` against ``rects``: each of its
    four corners passes against the corners of the rectangles."""
    points = _corners(rects)
    return len(points) > 0 and all(_point_passes(points, px, py) for px in (x0, x1) for py in (y0, y1))


def _grow(rects, q, bounds, axis: int) -> tuple[int, int, int, int]:
    """Step 5's growth along ``axis``: each moving side at the value nearest its bound (tick by
    tick from the bound inwards) where the rectangle still passes, never past where it is."""
    q = list(q)
    for side, step in ((axis, 1), (axis + 2, -1)):
        for v in range(bounds[side], q[side] + step, step):
            if step * (q[side] - v) <= 0:
                break  # reached where it is: stay
            trial = list(q)
            trial[side] = v
            if _passes(rects, *trial):
                q[side] = v
                break
    return tuple(q)


class Tops:
    """The column tops of a bin rebuilt from its boxes: heights, top box, safe rectangles."""

    def __init__(self, dims, boxes: list[Box] = (), margin: int = M):
        L, W = dims[0], dims[1]
        self.m = margin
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
        cells = [(int(i) + x, int(j) + y) for i, j in zip(ii, jj)]
        cx, cy = T * x + T * a // 2, T * y + T * b // 2
        m = self.m
        square = (cx - m, cy - m, cx + m, cy + m)
        groups: dict[int, list] = {}
        for i, j in cells:
            groups.setdefault(int(self.top[i, j]), []).append((T * i, T * j, T * i + T, T * j + T))
        one = len(groups) == 1
        plain = [r for rs in groups.values() for r in rs]
        self.why = "refused (A)"
        ok = _passes(plain, *square)
        if ok and one:
            (k,) = groups
            q = self.rect_of(k)
            ok = q[0] <= cx <= q[2] and q[1] <= cy <= q[3]
            self.why = "one supporter" if ok else "refused (B), one supporter"
            regions = plain
        elif ok:
            regions = []
            for k, rs in groups.items():
                q = self.rect_of(k)
                for r in rs:
                    u = (max(r[0], q[0]), max(r[1], q[1]), min(r[2], q[2]), min(r[3], q[3]))
                    if u[0] <= u[2] and u[1] <= u[3]:
                        regions.append(u)
            ok = _passes(regions, *square)
            self.why = f"{min(len(groups), 9)}{'+' * (len(groups) > 8)} supporters"
            if regions != plain:
                self.why += ", contacts cut"
            self.why = self.why if ok else "refused (B), several supporters"
        if not ok:
            return False, EMPTY_SAFE_RECT
        r = np.array(regions)
        x0, y0, x1, y1 = int(r[:, 0].min()), int(r[:, 1].min()), int(r[:, 2].max()), int(r[:, 3].max())
        x0, y0 = x0 + m * (x0 != foot[0]), y0 + m * (y0 != foot[1])
        x1, y1 = x1 - m * (x1 != foot[2]), y1 - m * (y1 != foot[3])
        bounds = (x0, y0, x1, y1)
        if not (x0 <= x1 and y0 <= y1 and _passes(regions, *bounds)):
            xy = _grow(regions, _grow(regions, square, bounds, 0), bounds, 1)
            yx = _grow(regions, _grow(regions, square, bounds, 1), bounds, 0)
            area = [(q[2] - q[0]) * (q[3] - q[1]) for q in (xy, yx)]
            x0, y0, x1, y1 = yx if area[1] > area[0] else xy
            # m inside every side that stopped short of its bound (at a region's edge)
            x0, y0 = x0 + m * (x0 > bounds[0]), y0 + m * (y0 > bounds[1])
            x1, y1 = x1 - m * (x1 < bounds[2]), y1 - m * (y1 < bounds[3])
            self.why += ", Q grown"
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


def stable_tops(dims, boxes: list[Box], margin: int = M) -> tuple[np.ndarray, np.ndarray]:
    """``(top_id, top_safe)`` of a bin holding ``boxes`` (in placement order)."""
    tops = Tops(dims, boxes, margin)
    return tops.top, tops.top_safe()


def stable_feasible(dims, boxes: list[Box], x: int, y: int, a: int, b: int, margin: int = M) -> bool:
    """Whether ``stable`` accepts footprint ``(x, y, a, b)`` on a bin holding ``boxes``."""
    return Tops(dims, boxes, margin).check(x, y, a, b)[0]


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


def lp_balanced(boxes: list[Box], loads=()) -> bool:
    """Whether nonnegative vertical forces at the corners of the contact cells can hold every box
    in static equilibrium (forces and moments about x and y) under its own weight, mass =
    volume at the box centre (plain feasibility: no margin), and under the extra ``loads``:
    ``(box, px, py, force)``, a downward point force on top of ``box`` at ``(px, py)`` ticks."""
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
    for box, px, py, force in loads:  # moments in the same units: 2 x in cells = x in ticks / 10
        b_eq[3 * box] += force
        b_eq[3 * box + 1] += force * 2 * px / T
        b_eq[3 * box + 2] += force * 2 * py / T
    if n == 0:
        return False
    A = coo_matrix((vals, (rows, cols)), shape=(3 * len(boxes), n)).tocsr()
    res = linprog(np.zeros(n), A_eq=A, b_eq=np.array(b_eq), bounds=(0, None), method="highs")
    assert res.status in (0, 2), res.message  # 0 feasible, 2 infeasible
    return res.status == 0
