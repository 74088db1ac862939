"""Grid actions: footprints anywhere on the grid, their heights and the candidate lists of the grid
action mode.

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .candidates import _priority_key
from .layout import (
    CAND_FEASIBLE,
    CAND_KEY,
    CAND_SCORE,
    CAND_WASTE,
    CAND_Z,
    GRID_BOTTOM_LEFT,
    GRID_CORNERS,
    I32_1,
    I32_2,
    I32_3,
    I32_4,
    NUM_CAND_FIELDS,
    U8_1,
    _keep,
)
from .placement import _footprint, _oriented
from .support import _support_ok


@ti.kernel
def footprint_heights(
    mask: U8_1,
    items: I32_2,
    heights: I32_3,
    top_id: I32_3,
    top_safe: I32_4,
    zmap: I32_4,
    rule: ti.i32,
    allow_rotation: ti.i32,
    container_height: ti.i32,
    margin: ti.i32,
):
    """``zmap[b, o, x, y]`` (``(B, 2, L, W)``): the resting height of the current item's
    footprint at ``(x, y)`` in orientation ``o`` where it is feasible (inside, under the lid,
    supported by ``rule``), else -1. The grid actions and deepest-bottom-left read it."""
    _keep(zmap)
    L = heights.shape[1]
    W = heights.shape[2]
    for b, o, x, y in ti.ndrange(mask.shape[0], 2, L, W):
        if mask[b]:
            zr = -1
            if o == 0 or allow_rotation:
                a, bb, c = _oriented(items, b, o)
                if x + a <= L and y + bb <= W:
                    z, _ = _footprint(heights, b, x, y, a, bb)
                    if z + c <= container_height:
                        if _support_ok(heights, top_id, top_safe, b, x, y, a, bb, z, rule, margin):
                            zr = z
            zmap[b, o, x, y] = zr


@ti.kernel
def best_grid_positions(mask: U8_1, zmap: I32_4, target: I32_2):
    """Deepest-bottom-left over :func:`footprint_heights`' ``zmap``: the feasible ``(x, y,
    orientation)`` with the lowest resting ``z``, then lowest ``x``, then ``y``, then
    orientation; ``(-1, -1, -1)`` if none."""
    _keep(target)
    L = zmap.shape[2]
    W = zmap.shape[3]
    for b in range(mask.shape[0]):
        if mask[b]:
            bx = -1
            by = -1
            bo = -1
            bz = -1
            for x in range(L):
                for y in range(W):
                    for o in range(2):
                        z = zmap[b, o, x, y]
                        if z >= 0 and (bz < 0 or z < bz):
                            bx = x
                            by = y
                            bo = o
                            bz = z
            target[b, 0] = bx
            target[b, 1] = by
            target[b, 2] = bo


@ti.func
def _slides(zmap: ti.template(), b, o, x, y, z) -> ti.i32:
    """1 when the footprint at ``(x, y)`` (possibly outside the grid) is feasible at height ``z``."""
    L = zmap.shape[2]
    W = zmap.shape[3]
    r = 0
    if x >= 0 and x < L and y >= 0 and y < W:
        if zmap[b, o, x, y] == z:
            r = 1
    return r


@ti.kernel
def grid_candidates(
    mask: U8_1,
    items: I32_2,
    heights: I32_3,
    colsum: I32_4,
    min_h: I32_3,
    zmap: I32_4,
    pos: I32_3,
    cand: I32_3,
    rank: I32_2,
    count: I32_1,
    total: I32_1,
    selection: ti.i32,
):
    """The grid actions (:meth:`tibin.reference.ReferenceBin.grid_candidates`) of every masked
    bin, from :func:`footprint_heights`' ``zmap``.

    Per bin, the selected positions in ``x, y, orientation`` order fill the ``K`` slots:
    ``pos[b, k] = (x, y, orientation)`` (``(B, K, 3)``, -1 past ``count[b]``),
    ``cand[b, k] = (feasible, z, waste, key, score)`` (``(B, K, 5)``, as the EP candidates),
    ``rank[b, k]`` = candidates ranked before by ``(key, -score, k)`` (``count[b]`` past it);
    ``total[b]`` counts the selected positions before the cut at ``K``.
    """
    _keep(pos)
    _keep(cand)
    _keep(rank)
    _keep(count)
    _keep(total)
    L = heights.shape[1]
    W = heights.shape[2]
    K = pos.shape[1]
    for b in range(mask.shape[0]):
        if mask[b]:
            n = 0
            for x in range(L):
                for y in range(W):
                    for o in range(2):
                        z = zmap[b, o, x, y]
                        if z >= 0:
                            take = 1
                            if selection == GRID_BOTTOM_LEFT:
                                if _slides(zmap, b, o, x - 1, y, z) or _slides(zmap, b, o, x, y - 1, z):
                                    take = 0
                            elif selection == GRID_CORNERS:
                                if _slides(zmap, b, o, x - 1, y, z) and _slides(zmap, b, o, x + 1, y, z):
                                    take = 0
                                if _slides(zmap, b, o, x, y - 1, z) and _slides(zmap, b, o, x, y + 1, z):
                                    take = 0
                            if take:
                                if n < K:
                                    pos[b, n, 0] = x
                                    pos[b, n, 1] = y
                                    pos[b, n, 2] = o
                                n += 1
            total[b] = n
            count[b] = ti.min(n, K)
    for b, k in ti.ndrange(mask.shape[0], K):
        if mask[b]:
            for f in ti.static(range(NUM_CAND_FIELDS)):
                cand[b, k, f] = 0
            if k < count[b]:
                x = pos[b, k, 0]
                y = pos[b, k, 1]
                o = pos[b, k, 2]
                a, bb, c = _oriented(items, b, o)
                z, hsum = _footprint(heights, b, x, y, a, bb)
                s_score = 0
                for i, j in ti.ndrange(a, bb):
                    s_score += colsum[b, x + i, y + j, z + c] - colsum[b, x + i, y + j, z]
                cand[b, k, CAND_FEASIBLE] = 1
                cand[b, k, CAND_Z] = z
                cand[b, k, CAND_WASTE] = a * bb * z - hsum
                cand[b, k, CAND_KEY] = _priority_key(heights, min_h, b, x, y, a, bb, c, z)
                cand[b, k, CAND_SCORE] = s_score
            else:
                for d in ti.static(range(3)):
                    pos[b, k, d] = -1
    for b, k in ti.ndrange(mask.shape[0], K):
        if mask[b]:
            n = count[b]
            r = n
            if k < n:
                r = 0
                key = cand[b, k, CAND_KEY]
                sc = cand[b, k, CAND_SCORE]
                for q in range(n):
                    kq = cand[b, q, CAND_KEY]
                    sq = cand[b, q, CAND_SCORE]
                    if kq < key or (kq == key and (sq > sc or (sq == sc and q < k))):
                        r += 1
            rank[b, k] = r
