"""Room for large boxes, the ``grid-room`` heuristic's measure of a candidate, for
:func:`tibin.kernels.footprint_measures` (the definition: :func:`tibin.reference.room_share`).

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .surface import _h_at


@ti.func
def _room_share_at(
    heights: ti.template(), best: ti.template(), r, k, b, x, y, a, bb, t, H, box_a, box_b, box_c, turn
):
    """The room share of bin ``b``'s height map once the footprint ``x, y, a, bb`` is at ``t``,
    over the boxes of sides ``1..box_a``, ``1..box_b``, ``1..box_c``. ``best[r, k]`` ``(TA, TB)``
    is scratch, ``TA >= box_a`` and ``TB >= box_b`` (and ``>= box_b`` / ``box_a`` with ``turn``,
    the rotation allowed: the turned footprints): the lowest flat ``a x b`` spot, found by
    growing each cell's flat rectangle row by row (equal heights)."""
    L = heights.shape[1]
    W = heights.shape[2]
    TA = best.shape[2]
    TB = best.shape[3]
    for u, v in ti.ndrange(TA, TB):
        best[r, k, u, v] = H + 1
    for i, j in ti.ndrange(L, W):
        z = _h_at(heights, b, i, j, x, y, a, bb, t, 1, H)
        width = ti.min(TB, W - j)  # the flat run right of (i, j) over the rows so far
        for u in range(ti.min(TA, L - i)):
            if width > 0:
                run = 0
                while run < width and _h_at(heights, b, i + u, j + run, x, y, a, bb, t, 1, H) == z:
                    run += 1
                width = run
                for v in range(width):
                    best[r, k, u, v] = ti.min(best[r, k, u, v], z)
    fit = 0
    total = 0
    for u, v in ti.ndrange(box_a, box_b):
        low = best[r, k, u, v]
        if turn:
            low = ti.min(low, best[r, k, v, u])
        for w in range(box_c):
            vol = (u + 1) * (v + 1) * (w + 1)
            total += vol
            if low + w + 1 <= H:
                fit += vol
    return fit / total
