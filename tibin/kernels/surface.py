"""Surface measures: how a footprint changes the height map around it (height steps and gaps),
for :func:`tibin.kernels.footprint_measures`.

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti


@ti.func
def _h_at(heights: ti.template(), b, i, j, x, y, a, bb, top, new, H):
    """Height of cell ``(i, j)``: ``H`` outside the container (walls), ``top`` inside the
    footprint ``x, y, a, bb`` when ``new``, else the height map."""
    L = heights.shape[1]
    W = heights.shape[2]
    hv = H
    if i >= 0 and i < L and j >= 0 and j < W:
        hv = heights[b, i, j]
        if new:
            if i >= x and i < x + a and j >= y and j < y + bb:
                hv = top
    return hv


@ti.func
def _gap_at(heights: ti.template(), b, i, j, x, y, a, bb, top, new, H):
    c = _h_at(heights, b, i, j, x, y, a, bb, top, new, H)
    gx = ti.min(
        _h_at(heights, b, i - 1, j, x, y, a, bb, top, new, H),
        _h_at(heights, b, i + 1, j, x, y, a, bb, top, new, H),
    )
    gy = ti.min(
        _h_at(heights, b, i, j - 1, x, y, a, bb, top, new, H),
        _h_at(heights, b, i, j + 1, x, y, a, bb, top, new, H),
    )
    return ti.max(0, ti.max(gx, gy) - c)


@ti.func
def _surface_change_at(heights: ti.template(), b, x, y, a, bb, t, H):
    """``(gap, bump)``: how setting the footprint ``x, y, a, bb`` of bin ``b`` to height ``t``
    changes the gap volume and the bumpiness of its height map (definitions:
    :func:`tibin.reference.surface_measures`). Only the footprint and a ring of one cell around
    it can change, so only they are visited."""
    L = heights.shape[1]
    W = heights.shape[2]
    dg = 0
    db = 0
    for u, v in ti.ndrange(a + 2, bb + 2):
        i = x - 1 + u
        j = y - 1 + v
        if i >= 0 and i < L and j >= 0 and j < W:
            dg += _gap_at(heights, b, i, j, x, y, a, bb, t, 1, H)
            dg -= _gap_at(heights, b, i, j, x, y, a, bb, t, 0, H)
            c1 = _h_at(heights, b, i, j, x, y, a, bb, t, 1, H)
            c0 = _h_at(heights, b, i, j, x, y, a, bb, t, 0, H)
            if u + 1 < a + 2 and i + 1 < L:  # the pair (i, j)-(i+1, j), both in the ring
                n1 = _h_at(heights, b, i + 1, j, x, y, a, bb, t, 1, H)
                n0 = _h_at(heights, b, i + 1, j, x, y, a, bb, t, 0, H)
                db += ti.abs(n1 - c1) - ti.abs(n0 - c0)
            if v + 1 < bb + 2 and j + 1 < W:
                n1 = _h_at(heights, b, i, j + 1, x, y, a, bb, t, 1, H)
                n0 = _h_at(heights, b, i, j + 1, x, y, a, bb, t, 0, H)
                db += ti.abs(n1 - c1) - ti.abs(n0 - c0)
    return dg, db
