"""Placing items: the commit of a box into the grid, height map, score grid, colsum and extreme
points (HHPPO actions and target positions).

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import (
    _BONUS,
    _OCC,
    _PEN_ORI,
    _PEN_POINT,
    _SUP,
    CAND_FEASIBLE,
    CAND_KEY,
    CAND_SCORE,
    CAND_WASTE,
    CAND_Z,
    I8_4,
    I32_1,
    I32_2,
    I32_3,
    I32_4,
    PL_A,
    PL_B,
    PL_C,
    PL_KIND,
    PL_ORI,
    PL_PENALTY,
    PL_SCORE,
    PL_SLOT,
    PL_WASTE,
    PL_X,
    PL_Y,
    PL_Z,
    ST_EP_OVERFLOW,
    ST_FLOOR_CELLS,
    ST_NUM_ITEMS,
    ST_VOLUME,
    ST_WASTE,
    U8_1,
    _keep,
    _keep_bin_state,
)
from .support import _stable_safe, _support_ok


@ti.func
def _insert_ep(
    ep_pos: ti.template(),
    ep_valid: ti.template(),
    ep_birth: ti.template(),
    stats: ti.template(),
    b,
    px,
    py,
    pz,
    birth,
) -> ti.i32:
    E = ep_valid.shape[1]
    slot = -1
    for e in range(E):
        if slot < 0:
            if ep_valid[b, e]:
                if ep_pos[b, e, 0] == px and ep_pos[b, e, 1] == py:
                    slot = e
    if slot < 0:
        for e in range(E):
            if slot < 0:
                if not ep_valid[b, e]:
                    slot = e
        if slot >= 0:
            ep_valid[b, slot] = 1
            ep_birth[b, slot] = birth
            ep_pos[b, slot, 0] = px
            ep_pos[b, slot, 1] = py
            ep_pos[b, slot, 2] = pz
        else:
            stats[b, ST_EP_OVERFLOW] += 1
    return slot


@ti.func
def _commit(
    b,
    slot,
    ori,
    x,
    y,
    z,
    a,
    bb,
    c,
    waste,
    s_score,
    penalty,
    kind,
    grid: ti.template(),
    heights: ti.template(),
    score: ti.template(),
    colsum: ti.template(),
    ep_pos: ti.template(),
    ep_valid: ti.template(),
    ep_birth: ti.template(),
    last_slots: ti.template(),
    last_pos: ti.template(),
    stats: ti.template(),
    top_id: ti.template(),
    top_safe: ti.template(),
    placed: ti.template(),
    margin,
):
    """Place a box of size (a, bb, c) at (x, y, z) in bin b: every state update of a placement
    (``top_id`` / ``top_safe`` of the stable rule whatever the rule)."""
    L = grid.shape[1]
    W = grid.shape[2]
    H = grid.shape[3]
    E = ep_valid.shape[1]
    # insertion order of the new points: (items placed before + 1) * 3 + (0 front, 1 right, 2 up)
    birth0 = (stats[b, ST_NUM_ITEMS] + 1) * 3
    # column tops of the stable rule, from the heights before the placement
    q0, q1, q2, q3 = _stable_safe(heights, top_id, top_safe, b, x, y, a, bb, z, margin)
    # grid and heights
    for i, j in ti.ndrange(a, bb):
        top_id[b, x + i, y + j] = stats[b, ST_NUM_ITEMS]
        top_safe[b, x + i, y + j, 0] = q0
        top_safe[b, x + i, y + j, 1] = q1
        top_safe[b, x + i, y + j, 2] = q2
        top_safe[b, x + i, y + j, 3] = q3
        for k in range(z, z + c):
            grid[b, x + i, y + j, k] = ti.cast(_OCC, ti.i8)
        if z + c < H:
            grid[b, x + i, y + j, z + c] = ti.cast(_SUP, ti.i8)
        heights[b, x + i, y + j] = z + c
    # DBLF scores: +3 on the empty face neighbours, 0 inside the item
    for j, k in ti.ndrange(bb, c):
        for side in ti.static(range(2)):
            i = x - 1 if side == 0 else x + a
            if 0 <= i and i < L:
                if grid[b, i, y + j, z + k] != _OCC:
                    score[b, i, y + j, z + k] = (L - i) + (W - y - j) + (H - z - k) + _BONUS
    for i, k in ti.ndrange(a, c):
        for side in ti.static(range(2)):
            j = y - 1 if side == 0 else y + bb
            if 0 <= j and j < W:
                if grid[b, x + i, j, z + k] != _OCC:
                    score[b, x + i, j, z + k] = (L - x - i) + (W - j) + (H - z - k) + _BONUS
    for i, j in ti.ndrange(a, bb):
        for side in ti.static(range(2)):
            k = z - 1 if side == 0 else z + c
            if 0 <= k and k < H:
                if grid[b, x + i, y + j, k] != _OCC:
                    score[b, x + i, y + j, k] = (L - x - i) + (W - y - j) + (H - k) + _BONUS
        for k in range(z, z + c):
            score[b, x + i, y + j, k] = 0
    # column prefix sums of the scores, over the footprint and its 4 side strips
    k0 = ti.max(z - 1, 0)
    for i, j in ti.ndrange((-1, a + 1), (-1, bb + 1)):
        inside_x = 0 <= i and i < a
        inside_y = 0 <= j and j < bb
        if inside_x or inside_y:
            ci = x + i
            cj = y + j
            if 0 <= ci and ci < L and 0 <= cj and cj < W:
                acc = colsum[b, ci, cj, k0]
                for k in range(k0, H):
                    acc += score[b, ci, cj, k]
                    colsum[b, ci, cj, k + 1] = acc
    # extreme points: drop those whose column rose, add front, right, upper
    for e in range(E):
        if ep_valid[b, e]:
            if heights[b, ep_pos[b, e, 0], ep_pos[b, e, 1]] != ep_pos[b, e, 2]:
                ep_valid[b, e] = 0
    front = -1
    py = y + bb
    if py < W:
        if heights[b, x, py] <= z:
            px = x
            while px > 0:
                if heights[b, px - 1, py] <= z:
                    px -= 1
                else:
                    break
            front = _insert_ep(ep_pos, ep_valid, ep_birth, stats, b, px, py, heights[b, px, py], birth0)
    right = -1
    px2 = x + a
    if px2 < L:
        if heights[b, px2, y] <= z:
            py2 = y
            while py2 > 0:
                if heights[b, px2, py2 - 1] <= z:
                    py2 -= 1
                else:
                    break
            right = _insert_ep(
                ep_pos, ep_valid, ep_birth, stats, b, px2, py2, heights[b, px2, py2], birth0 + 1
            )
    if z + c < H:
        _insert_ep(ep_pos, ep_valid, ep_birth, stats, b, x, y, z + c, birth0 + 2)
    last_slots[b, 0] = front
    last_slots[b, 1] = right
    last_pos[b, 0] = x
    last_pos[b, 1] = y
    last_pos[b, 2] = z
    stats[b, ST_NUM_ITEMS] += 1
    stats[b, ST_VOLUME] += a * bb * c
    stats[b, ST_WASTE] += waste
    if z == 0:
        stats[b, ST_FLOOR_CELLS] += a * bb
    placed[b, PL_SLOT] = slot
    placed[b, PL_ORI] = ori
    placed[b, PL_X] = x
    placed[b, PL_Y] = y
    placed[b, PL_Z] = z
    placed[b, PL_A] = a
    placed[b, PL_B] = bb
    placed[b, PL_C] = c
    placed[b, PL_WASTE] = waste
    placed[b, PL_SCORE] = s_score
    placed[b, PL_PENALTY] = penalty
    placed[b, PL_KIND] = kind


@ti.kernel
def place_items(
    mask: U8_1,
    items: I32_2,
    actions: I32_1,
    action_slot: I32_2,
    action_feasible: I32_2,
    cand: I32_4,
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
    placed: I32_2,
    margin: ti.i32,
):
    """Resolve each bin's action (fallback + Eq. 7 penalty) and place its item.

    Bins with ``mask`` 1 must have a feasible candidate (``any_feasible``); ``placed[b]`` gets
    the placement record (``PL_*`` fields).
    """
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
    _keep(placed)
    for b in range(mask.shape[0]):
        if mask[b]:
            kind = actions[b] // 2
            act = actions[b]
            slot, ori, penalty = _resolve_action(b, act, action_slot, action_feasible, cand, ep_pos, last_pos)
            a, bb, c = _oriented(items, b, ori)
            x = ep_pos[b, slot, 0]
            y = ep_pos[b, slot, 1]
            z = cand[b, slot, ori, CAND_Z]
            waste = cand[b, slot, ori, CAND_WASTE]
            s_score = cand[b, slot, ori, CAND_SCORE]
            _commit(
                b,
                slot,
                ori,
                x,
                y,
                z,
                a,
                bb,
                c,
                waste,
                s_score,
                penalty,
                kind,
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
                placed,
                margin,
            )


@ti.func
def _resolve_action(
    b,
    act,
    action_slot: ti.template(),
    action_feasible: ti.template(),
    cand: ti.template(),
    ep_pos: ti.template(),
    last_pos: ti.template(),
):
    """``(slot, ori, penalty)`` for HHPPO action ``act`` in bin ``b``: its own candidate, else
    the same kind in the other orientation (penalty Eq. 7 ``_PEN_ORI``), else the feasible
    candidate nearest the action's point (or the last placement), fewest orientation changes,
    lowest key, best score (``_PEN_POINT``)."""
    E = cand.shape[1]
    kind = act // 2
    o = act % 2
    slot = -1
    ori = o
    penalty = 0
    if action_feasible[b, act]:
        slot = action_slot[b, act]
    elif action_feasible[b, kind * 2 + 1 - o]:
        slot = action_slot[b, kind * 2 + 1 - o]
        ori = 1 - o
        penalty = _PEN_ORI
    else:
        penalty = _PEN_POINT
        s = action_slot[b, act]
        rx = last_pos[b, 0]
        ry = last_pos[b, 1]
        rz = last_pos[b, 2]
        if s >= 0:
            rx = ep_pos[b, s, 0]
            ry = ep_pos[b, s, 1]
            rz = ep_pos[b, s, 2]
        bd = 0
        bsame = 0
        bkey = 0
        bscore = 0
        for e in range(E):
            for oo in range(2):
                if cand[b, e, oo, CAND_FEASIBLE]:
                    dx = ep_pos[b, e, 0] - rx
                    dy = ep_pos[b, e, 1] - ry
                    dz = ep_pos[b, e, 2] - rz
                    d = dx * dx + dy * dy + dz * dz
                    diff = 1 if oo != o else 0
                    k = cand[b, e, oo, CAND_KEY]
                    sc = cand[b, e, oo, CAND_SCORE]
                    better = 0
                    if slot < 0:
                        better = 1
                    elif d < bd:
                        better = 1
                    elif d == bd:
                        if diff < bsame:
                            better = 1
                        elif diff == bsame:
                            better = _ranks_before(k, sc, bkey, bscore)
                    if better:
                        slot = e
                        ori = oo
                        bd = d
                        bsame = diff
                        bkey = k
                        bscore = sc
    return slot, ori, penalty


@ti.kernel
def resolve_actions(
    mask: U8_1,
    actions: I32_1,
    action_slot: I32_2,
    action_feasible: I32_2,
    cand: I32_4,
    ep_pos: I32_3,
    last_pos: I32_2,
    out: I32_2,
):
    """``out[b] = (x, y, orientation, z, penalty)``: where :func:`place_items` would place bin
    b's current item for ``actions[b]`` (the same resolution), without placing it."""
    for b in range(mask.shape[0]):
        if mask[b]:
            act = actions[b]
            slot, ori, penalty = _resolve_action(b, act, action_slot, action_feasible, cand, ep_pos, last_pos)
            out[b, 0] = ep_pos[b, slot, 0]
            out[b, 1] = ep_pos[b, slot, 1]
            out[b, 2] = ori
            out[b, 3] = cand[b, slot, ori, CAND_Z]
            out[b, 4] = penalty


@ti.func
def _ranks_before(k, s, bkey, bscore) -> ti.i32:
    """1 when a candidate of priority key ``k`` and DBLF score ``s`` ranks before one of
    ``(bkey, bscore)``: the lower key first, then the higher score."""
    better = 0
    if k < bkey:
        better = 1
    elif k == bkey and s > bscore:
        better = 1
    return better


@ti.func
def _oriented(items: ti.template(), b, o):
    """``(a, b, c)``: bin b's current item in orientation ``o`` (1 swaps the footprint sides)."""
    a = items[b, 0]
    bb = items[b, 1]
    if o == 1:
        a = items[b, 1]
        bb = items[b, 0]
    return a, bb, items[b, 2]


@ti.func
def _footprint(heights: ti.template(), b, x, y, a, bb):
    """(max, sum) of the heights over a footprint."""
    zr = 0
    hsum = 0
    for i, j in ti.ndrange(a, bb):
        hv = heights[b, x + i, y + j]
        zr = ti.max(zr, hv)
        hsum += hv
    return zr, hsum


@ti.func
def _target_ok(
    heights: ti.template(),
    top_id: ti.template(),
    top_safe: ti.template(),
    items: ti.template(),
    target: ti.template(),
    b,
    rule,
    allow_rotation,
    H,
    margin,
):
    """(feasible, x, y, ori, a, bb, c, z, hsum) of bin b's target placement."""
    L = heights.shape[1]
    W = heights.shape[2]
    x = target[b, 0]
    y = target[b, 1]
    ori = target[b, 2]
    a, bb, c = _oriented(items, b, ori)
    ok = 0
    if 0 <= x and 0 <= y and x + a <= L and y + bb <= W and (ori == 0 or (ori == 1 and allow_rotation)):
        ok = 1
    z = 0
    hsum = 0
    if ok:
        z, hsum = _footprint(heights, b, x, y, a, bb)
        if z + c > H:
            ok = 0
        elif not _support_ok(heights, top_id, top_safe, b, x, y, a, bb, z, rule, margin):
            ok = 0
    return ok, x, y, ori, a, bb, c, z, hsum


@ti.kernel
def place_at(
    mask: U8_1,
    items: I32_2,
    target: I32_2,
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
    placed: I32_2,
    num_bad: I32_1,
    rule: ti.i32,
    allow_rotation: ti.i32,
    margin: ti.i32,
):
    """Place each masked bin's item at footprint ``target[b] = (x, y, orientation)``.

    Any footprint position, not only extreme points (the record's slot is the EP at ``(x, y)``
    or -1, its kind -1). If any masked target is infeasible, ``num_bad[0]`` counts them, their
    ``placed[b, PL_SLOT]`` is -2 and no bin is changed.
    """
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
    _keep(placed)
    _keep(num_bad)
    H = grid.shape[3]
    num_bad[0] = 0
    for b in range(mask.shape[0]):
        if mask[b]:
            ok, x, y, ori, a, bb, c, z, hsum = _target_ok(
                heights, top_id, top_safe, items, target, b, rule, allow_rotation, H, margin
            )
            placed[b, PL_SLOT] = -1
            if not ok:
                placed[b, PL_SLOT] = -2
                ti.atomic_add(num_bad[0], 1)
    for b in range(mask.shape[0]):
        if mask[b] and num_bad[0] == 0:
            ok, x, y, ori, a, bb, c, z, hsum = _target_ok(
                heights, top_id, top_safe, items, target, b, rule, allow_rotation, H, margin
            )
            s_score = 0
            for i, j in ti.ndrange(a, bb):
                s_score += colsum[b, x + i, y + j, z + c] - colsum[b, x + i, y + j, z]
            slot = -1
            for e in range(ep_valid.shape[1]):
                if slot < 0:
                    if ep_valid[b, e]:
                        if ep_pos[b, e, 0] == x and ep_pos[b, e, 1] == y:
                            slot = e
            _commit(
                b,
                slot,
                ori,
                x,
                y,
                z,
                a,
                bb,
                c,
                a * bb * z - hsum,
                s_score,
                0,
                -1,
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
                placed,
                margin,
            )
