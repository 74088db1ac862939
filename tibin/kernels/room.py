"""Room for large boxes: :func:`room_share`, the ``grid-room`` heuristic's measure of a candidate
(the definition: :func:`tibin.reference.room_share`).

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import F32_2, I32_1, I32_2, I32_3, I32_4, _keep
from .surface import _h_at


@ti.kernel
def room_share(
    bins: I32_1,
    heights: I32_3,
    pos_x: I32_2,
    pos_y: I32_2,
    side_a: I32_2,
    side_b: I32_2,
    top: I32_2,
    valid: I32_2,
    container_height: ti.i32,
    box_a: ti.i32,
    box_b: ti.i32,
    box_c: ti.i32,
    allow_rotation: ti.i32,
    best: I32_4,
    share: F32_2,
):
    """Per row ``r`` and candidate ``k`` with ``valid[r, k]``: the room share of bin
    ``bins[r]``'s height map once the footprint ``pos_x, pos_y, side_a, side_b`` (``(n, K)``)
    is at ``top`` (0 where not ``valid``), over the boxes of sides ``1..box_a``, ``1..box_b``,
    ``1..box_c``. ``best`` ``(n, K, TA, TB)`` is scratch, ``TA >= box_a`` and ``TB >= box_b``
    (and ``>= box_b`` / ``box_a`` with ``allow_rotation``, for the turned footprints): the lowest
    flat ``a x b`` spot, found by growing each cell's flat rectangle row by row (equal heights)."""
    _keep(share)
    _keep(best)
    L = heights.shape[1]
    W = heights.shape[2]
    H = container_height
    TA = best.shape[2]
    TB = best.shape[3]
    for r, k in ti.ndrange(pos_x.shape[0], pos_x.shape[1]):
        out = 0.0
        if valid[r, k]:
            b = bins[r]
            x = pos_x[r, k]
            y = pos_y[r, k]
            a = side_a[r, k]
            bb = side_b[r, k]
            t = top[r, k]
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
                if allow_rotation:
                    low = ti.min(low, best[r, k, v, u])
                for w in range(box_c):
                    vol = (u + 1) * (v + 1) * (w + 1)
                    total += vol
                    if low + w + 1 <= H:
                        fit += vol
            out = fit / total
        share[r, k] = out
