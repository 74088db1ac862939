"""Resetting bins and the items each bin has seen (the minimum item sides of paper 2.3.1).

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import (
    _BIG,
    _SUP,
    _TICKS,
    _UNSUP,
    I8_4,
    I32_1,
    I32_2,
    I32_3,
    I32_4,
    U8_1,
    _keep,
    _keep_bin_state,
)


@ti.kernel
def reset_bins(
    idx: I32_1,
    grid: I8_4,
    heights: I32_3,
    score: I32_4,
    colsum: I32_4,
    ep_pos: I32_3,
    ep_valid: I32_2,
    ep_birth: I32_2,
    last_slots: I32_2,
    last_pos: I32_2,
    stats: I32_2,
    top_id: I32_3,
    top_safe: I32_4,
    min_h: I32_3,
):
    """Empty the bins listed in ``idx`` (bin indices): floor supported, one EP at the origin.
    The arrays come in the engine's ``_commit_arrays`` order, then ``min_h``."""
    _keep_bin_state(
        grid,
        heights,
        score,
        colsum,
        ep_pos,
        ep_valid,
        ep_birth,
        last_slots,
        last_pos,
        stats,
        top_id,
        top_safe,
    )
    _keep(min_h)
    L = grid.shape[1]
    W = grid.shape[2]
    H = grid.shape[3]
    for n, i, j in ti.ndrange(idx.shape[0], L, W):
        b = idx[n]
        heights[b, i, j] = 0
        top_id[b, i, j] = -1  # the floor, which takes any load
        top_safe[b, i, j, 0] = 0
        top_safe[b, i, j, 1] = 0
        top_safe[b, i, j, 2] = _TICKS * L
        top_safe[b, i, j, 3] = _TICKS * W
        acc = 0
        colsum[b, i, j, 0] = 0
        for k in range(H):
            grid[b, i, j, k] = ti.cast(_SUP if k == 0 else _UNSUP, ti.i8)
            v = (L - i) + (W - j) + (H - k)
            score[b, i, j, k] = v
            acc += v
            colsum[b, i, j, k + 1] = acc
    for n, p in ti.ndrange(idx.shape[0], min_h.shape[1]):
        b = idx[n]
        for q in range(min_h.shape[2]):
            min_h[b, p, q] = _BIG
    for n, e in ti.ndrange(idx.shape[0], ep_valid.shape[1]):
        b = idx[n]
        ep_valid[b, e] = 1 if e == 0 else 0
        ep_birth[b, e] = 0
        for d in ti.static(range(3)):
            ep_pos[b, e, d] = 0
    for n in range(idx.shape[0]):
        b = idx[n]
        last_slots[b, 0] = 0
        last_slots[b, 1] = 0
        for d in ti.static(range(3)):
            last_pos[b, d] = 0
        for st in range(stats.shape[1]):
            stats[b, st] = 0


@ti.func
def _see_one(min_h: ti.template(), b, l, w, h):
    # min_h[b] is non-increasing in p and in q (every update lowers an upper-right quadrant),
    # so the scan stops at the first entry already <= h: a dominated item costs O(1).
    P = min_h.shape[1]
    Q = min_h.shape[2]
    if l < P and w < Q:
        for p in range(l, P):
            if min_h[b, p, w] <= h:
                break
            for q in range(w, Q):
                if min_h[b, p, q] <= h:
                    break
                min_h[b, p, q] = h


@ti.kernel
def see_items(mask: U8_1, items: I32_2, min_h: I32_3, allow_rotation: ti.i32):
    """``min_h[b, p, q] = min(min_h, h)`` for every footprint ``p x q`` the item fits."""
    _keep(min_h)
    for b in range(mask.shape[0]):
        if mask[b]:
            _see_one(min_h, b, items[b, 0], items[b, 1], items[b, 2])
            if allow_rotation:
                _see_one(min_h, b, items[b, 1], items[b, 0], items[b, 2])
