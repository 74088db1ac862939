"""Candidates at the extreme points (feasibility, waste, the priority key and the DBLF score) and
the six HHPPO actions chosen from them.

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import (
    CAND_FEASIBLE,
    CAND_KEY,
    CAND_SCORE,
    CAND_WASTE,
    CAND_Z,
    I32_1,
    I32_2,
    I32_3,
    I32_4,
    ST_NUM_ITEMS,
    U8_1,
    _keep,
)
from .placement import _oriented, _ranks_before
from .support import _support_ok


@ti.func
def _priority_key(heights: ti.template(), min_h: ti.template(), b, x, y, a, bb, c, z) -> ti.i32:
    L = heights.shape[1]
    W = heights.shape[2]
    rx = 0
    while x + a + rx < L:
        m = 0
        for j in range(bb):
            m = ti.max(m, heights[b, x + a + rx, y + j])
        if m <= z:
            rx += 1
        else:
            break
    ry = 0
    while y + bb + ry < W:
        m = 0
        for i in range(a):
            m = ti.max(m, heights[b, x + i, y + bb + ry])
        if m <= z:
            ry += 1
        else:
            break
    p0 = rx
    q0 = bb
    p1 = a
    q1 = ry
    if rx >= ry:
        q0 = bb + ry
    else:
        p1 = a + rx
    any_res = 0
    any_waste = 0
    wasted = 0
    if p0 * q0 > 0:
        any_res = 1
        if min_h[b, p0, q0] > c:
            any_waste = 1
            wasted += p0 * q0 * c
    if p1 * q1 > 0:
        any_res = 1
        if min_h[b, p1, q1] > c:
            any_waste = 1
            wasted += p1 * q1 * c
    key = any_res
    if any_waste:
        key = 1 + wasted
    return key


@ti.kernel
def evaluate_candidates(
    mask: U8_1,
    items: I32_2,
    heights: I32_3,
    top_id: I32_3,
    top_safe: I32_4,
    colsum: I32_4,
    ep_pos: I32_3,
    ep_valid: I32_2,
    min_h: I32_3,
    cand: I32_4,
    rule: ti.i32,
    allow_rotation: ti.i32,
    container_height: ti.i32,
    margin: ti.i32,
):
    """Fill ``cand[b, e, o, :]`` = (feasible, z, waste, key, score) for every EP and orientation."""
    _keep(cand)
    L = heights.shape[1]
    W = heights.shape[2]
    # parallel over bins (a masked-out bin costs one read), serial over its candidates
    for b in range(cand.shape[0]):
        if mask[b]:
            for e, o in ti.ndrange(cand.shape[1], 2):
                feasible = 0
                zr = 0
                waste = 0
                key = 0
                s_score = 0
                if ep_valid[b, e] and (o == 0 or allow_rotation):
                    a, bb, c = _oriented(items, b, o)
                    x = ep_pos[b, e, 0]
                    y = ep_pos[b, e, 1]
                    if x + a <= L and y + bb <= W:
                        hsum = 0
                        for i, j in ti.ndrange(a, bb):
                            hv = heights[b, x + i, y + j]
                            zr = ti.max(zr, hv)
                            hsum += hv
                        if zr + c <= container_height:
                            if _support_ok(heights, top_id, top_safe, b, x, y, a, bb, zr, rule, margin):
                                feasible = 1
                                waste = a * bb * zr - hsum
                                for i, j in ti.ndrange(a, bb):
                                    s_score += colsum[b, x + i, y + j, zr + c] - colsum[b, x + i, y + j, zr]
                                key = _priority_key(heights, min_h, b, x, y, a, bb, c, zr)
                if not feasible:
                    zr = 0
                cand[b, e, o, CAND_FEASIBLE] = feasible
                cand[b, e, o, CAND_Z] = zr
                cand[b, e, o, CAND_WASTE] = waste
                cand[b, e, o, CAND_KEY] = key
                cand[b, e, o, CAND_SCORE] = s_score


@ti.kernel
def select_actions(
    mask: U8_1,
    cand: I32_4,
    last_slots: I32_2,
    stats: I32_2,
    action_slot: I32_2,
    action_feasible: I32_2,
    action_rank: I32_2,
    any_feasible: I32_1,
    num_feasible: I32_1,
):
    """The EP slot of each of the 6 HHPPO actions, whether it is feasible, and whether any is.

    ``action_rank[b, a]`` counts the feasible candidates (any slot, any orientation) ranked
    before the action's by (key ascending, score descending, ``slot * 2 + orientation``
    ascending): rank 0 is ep-priority's choice. It is the number of feasible candidates when
    the action is infeasible. ``num_feasible[b]`` counts the feasible ones.
    """
    _keep(action_slot)
    _keep(action_feasible)
    _keep(action_rank)
    _keep(any_feasible)
    _keep(num_feasible)
    for b in range(cand.shape[0]):
        if mask[b]:
            E = cand.shape[1]
            front = last_slots[b, 0]
            right = last_slots[b, 1]
            empty = 1 if stats[b, ST_NUM_ITEMS] == 0 else 0
            anyf = 0
            nfeas = 0
            for o in range(2):
                best = -1
                bkey = 0
                bscore = 0
                for e in range(E):
                    if cand[b, e, o, CAND_FEASIBLE]:
                        anyf = 1
                        nfeas += 1
                        excluded = 0
                        if not empty:
                            if e == front or e == right:
                                excluded = 1
                        if not excluded:
                            k = cand[b, e, o, CAND_KEY]
                            s = cand[b, e, o, CAND_SCORE]
                            better = 1 if best < 0 else _ranks_before(k, s, bkey, bscore)
                            if better:
                                best = e
                                bkey = k
                                bscore = s
                action_slot[b, 0 + o] = front
                action_slot[b, 2 + o] = right
                action_slot[b, 4 + o] = best
            fv = ti.Vector([0, 0, 0, 0, 0, 0])
            kv = ti.Vector([0, 0, 0, 0, 0, 0])
            sv = ti.Vector([0, 0, 0, 0, 0, 0])
            rv = ti.Vector([0, 0, 0, 0, 0, 0])
            for act in ti.static(range(6)):
                s = action_slot[b, act]
                if s >= 0:
                    fv[act] = cand[b, s, act % 2, CAND_FEASIBLE]
                    if fv[act]:
                        kv[act] = cand[b, s, act % 2, CAND_KEY]
                        sv[act] = cand[b, s, act % 2, CAND_SCORE]
                action_feasible[b, act] = fv[act]
            # one pass over the candidates ranks all 6 actions
            for e, oo in ti.ndrange(E, 2):
                if cand[b, e, oo, CAND_FEASIBLE]:
                    ke = cand[b, e, oo, CAND_KEY]
                    se = cand[b, e, oo, CAND_SCORE]
                    flat = e * 2 + oo
                    for act in ti.static(range(6)):
                        if not fv[act]:
                            rv[act] += 1
                        elif ke < kv[act]:
                            rv[act] += 1
                        elif ke == kv[act]:
                            if se > sv[act]:
                                rv[act] += 1
                            elif se == sv[act] and flat < action_slot[b, act] * 2 + act % 2:
                                rv[act] += 1
            for act in ti.static(range(6)):
                action_rank[b, act] = rv[act]
            any_feasible[b] = anyf
            num_feasible[b] = nfeas
