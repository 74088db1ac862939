"""Taichi kernels over many bins at once (the semantics are defined in :mod:`tibin.reference`).

Every kernel takes ``ti.types.ndarray`` arguments: the engine passes torch tensors, which Taichi
reads and writes in place (zero-copy on CPU and CUDA). There is no ``ti.init`` and no field here:
the caller initialises Taichi with the arch of its choice (see :func:`tibin.engine.init_taichi`).

Shapes use ``B`` bins, ``E`` extreme point slots, ``L x W x H`` cells. Masks are uint8 ``(B,)``;
a bin whose mask is 0 is not touched. Taichi's ``and`` does not short-circuit by default, so
bounds are checked with nested ``if`` before every neighbour read.
"""

import taichi as ti

# cell states (tibin.types)
_UNSUP = 0
_SUP = 1
_OCC = 2
_BIG = 1 << 20  # tibin.reference.BIG
_BONUS = 3  # DBLF neighbour bonus, paper 2.3.2
_PEN_ORI = 5  # paper Eq. 7
_PEN_POINT = 10  # paper Eq. 7

# support rules (tibin.types.SUPPORT_RULES order)
_PARTIAL = 0
_FULL = 1
_DRL2021 = 2
_NONE = 3

# candidate record fields: cand[b, e, o, field]
CAND_FEASIBLE = 0
CAND_Z = 1
CAND_WASTE = 2
CAND_KEY = 3
CAND_SCORE = 4
NUM_CAND_FIELDS = 5

# placement record fields: placed[b, field]
PL_SLOT = 0
PL_ORI = 1
PL_X = 2
PL_Y = 3
PL_Z = 4
PL_A = 5
PL_B = 6
PL_C = 7
PL_WASTE = 8
PL_SCORE = 9
PL_PENALTY = 10
PL_KIND = 11
NUM_PL_FIELDS = 12

# grid action selections (tibin.types.GRID_SELECTIONS order)
GRID_BOTTOM_LEFT = 0
GRID_CORNERS = 1
GRID_ALL = 2

# per-bin counters: stats[b, field]
ST_NUM_ITEMS = 0
ST_VOLUME = 1
ST_WASTE = 2
ST_EP_OVERFLOW = 3
ST_FLOOR_CELLS = 4
NUM_STATS = 5
STAT_NAMES = ("num_items", "placed_volume", "total_waste", "ep_overflow", "floor_cells")

__all__ = [
    *(n for n in dir() if n.isupper() and not n.startswith("_")),
    "reset_bins",
    "see_items",
    "evaluate_candidates",
    "select_actions",
    "place_items",
    "place_at",
    "best_grid_positions",
    "footprint_heights",
    "surface_change",
    "grid_candidates",
]

U8_1 = ti.types.ndarray(dtype=ti.u8, ndim=1)
I8_4 = ti.types.ndarray(dtype=ti.i8, ndim=4)
I32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
I32_2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
I32_3 = ti.types.ndarray(dtype=ti.i32, ndim=3)
I32_4 = ti.types.ndarray(dtype=ti.i32, ndim=4)


def _copies_in_read_arrays_only() -> bool:
    """True on the Taichi backend running now if it copies a host (torch CPU) array to the
    device only when a kernel reads it: Vulkan (and Taichi's other graphics-API backends). The
    CPU reads host memory in place, and CUDA copies every host array both ways."""
    return ti.lang.impl.current_cfg().arch not in (ti.x64, ti.arm64, ti.cuda)


@ti.func
def _keep(arr: ti.template()):
    """Read one element of ``arr`` and write it back: marks ``arr`` as read by the kernel.

    Every kernel calls this first on each array it writes. Taichi's Vulkan backend copies a
    host array to the device only when the kernel reads it, and copies back every array it
    writes: an array a kernel only writes, and only in part (the masked bins), would come back
    with zeros everywhere else (``tests/test_backends.py`` shows it). On the CPU and CUDA,
    which never lose data this way, it compiles to nothing (decided when a kernel compiles).
    """
    if ti.static(_copies_in_read_arrays_only()):
        n = 1
        for d in ti.static(range(ti.static(len(arr.shape)))):
            n *= arr.shape[d]
        if n > 0:
            arr[ti.static((0,) * len(arr.shape))] = arr[ti.static((0,) * len(arr.shape))]


@ti.func
def _keep_bin_state(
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
):
    """:func:`_keep` on the bin-state arrays that a reset and a placement write."""
    _keep(grid)
    _keep(heights)
    _keep(score)
    _keep(colsum)
    _keep(ep_pos)
    _keep(ep_valid)
    _keep(ep_birth)
    _keep(last_slots)
    _keep(last_pos)
    _keep(stats)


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
    min_h: I32_3,
):
    """Empty the bins listed in ``idx`` (bin indices): floor supported, one EP at the origin.
    The arrays come in the engine's ``_commit_arrays`` order, then ``min_h``."""
    _keep_bin_state(grid, heights, score, colsum, ep_pos, ep_valid, ep_birth, last_slots, last_pos, stats)
    _keep(min_h)
    L = grid.shape[1]
    W = grid.shape[2]
    H = grid.shape[3]
    for n, i, j in ti.ndrange(idx.shape[0], L, W):
        b = idx[n]
        heights[b, i, j] = 0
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


@ti.func
def _support_ok(heights: ti.template(), b, x, y, a, bb, z, rule) -> ti.i32:
    ok = 1
    if rule == _FULL:
        for i, j in ti.ndrange(a, bb):
            if heights[b, x + i, y + j] != z:
                ok = 0
    elif rule == _DRL2021:
        c00 = heights[b, x, y]
        c10 = heights[b, x + a - 1, y]
        c01 = heights[b, x, y + bb - 1]
        c11 = heights[b, x + a - 1, y + bb - 1]
        rm = ti.max(ti.max(c00, c10), ti.max(c01, c11))
        sc = 0
        if c00 == rm:
            sc += 1
        if c10 == rm:
            sc += 1
        if c01 == rm:
            sc += 1
        if c11 == rm:
            sc += 1
        ok = 0
        if sc >= 3:
            count = 0
            for i, j in ti.ndrange(a, bb):
                if heights[b, x + i, y + j] == z:
                    count += 1
            area = a * bb
            if 100 * count > 95 * area:
                ok = 1
            if rm == z and sc == 3 and 100 * count > 85 * area:
                ok = 1
            if rm == z and sc == 4 and 2 * count > area:
                ok = 1
    elif rule == _PARTIAL:
        cx1 = a // 2
        cx0 = cx1 if a % 2 == 1 else cx1 - 1
        cy1 = bb // 2
        cy0 = cy1 if bb % 2 == 1 else cy1 - 1
        for i in range(cx0, cx1 + 1):
            for j in range(cy0, cy1 + 1):
                if heights[b, x + i, y + j] != z:
                    ok = 0
        if ok:
            l_space = a
            for j in range(cy0, cy1 + 1):
                lo = cx0
                while lo > 0:
                    if heights[b, x + lo - 1, y + j] == z:
                        lo -= 1
                    else:
                        break
                hi = cx1
                while hi < a - 1:
                    if heights[b, x + hi + 1, y + j] == z:
                        hi += 1
                    else:
                        break
                l_space = ti.min(l_space, hi - lo + 1)
            w_space = bb
            for i in range(cx0, cx1 + 1):
                lo = cy0
                while lo > 0:
                    if heights[b, x + i, y + lo - 1] == z:
                        lo -= 1
                    else:
                        break
                hi = cy1
                while hi < bb - 1:
                    if heights[b, x + i, y + hi + 1] == z:
                        hi += 1
                    else:
                        break
                w_space = ti.min(w_space, hi - lo + 1)
            if not (a < 2 * l_space and bb < 2 * w_space):
                ok = 0
    return ok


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
    colsum: I32_4,
    ep_pos: I32_3,
    ep_valid: I32_2,
    min_h: I32_3,
    cand: I32_4,
    rule: ti.i32,
    allow_rotation: ti.i32,
    container_height: ti.i32,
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
                            if _support_ok(heights, b, x, y, a, bb, zr, rule):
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
                            better = 0
                            if best < 0:
                                better = 1
                            elif k < bkey:
                                better = 1
                            elif k == bkey and s > bscore:
                                better = 1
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
    placed: ti.template(),
):
    """Place a box of size (a, bb, c) at (x, y, z) in bin b: every state update of a placement."""
    L = grid.shape[1]
    W = grid.shape[2]
    H = grid.shape[3]
    E = ep_valid.shape[1]
    # insertion order of the new points: (items placed before + 1) * 3 + (0 front, 1 right, 2 up)
    birth0 = (stats[b, ST_NUM_ITEMS] + 1) * 3
    # grid and heights
    for i, j in ti.ndrange(a, bb):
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
    placed: I32_2,
):
    """Resolve each bin's action (fallback + Eq. 7 penalty) and place its item.

    Bins with ``mask`` 1 must have a feasible candidate (``any_feasible``); ``placed[b]`` gets
    the placement record (``PL_*`` fields).
    """
    _keep_bin_state(grid, heights, score, colsum, ep_pos, ep_valid, ep_birth, last_slots, last_pos, stats)
    _keep(placed)
    for b in range(mask.shape[0]):
        if mask[b]:
            E = cand.shape[1]
            act = actions[b]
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
                                    if k < bkey:
                                        better = 1
                                    elif k == bkey and sc > bscore:
                                        better = 1
                            if better:
                                slot = e
                                ori = oo
                                bd = d
                                bsame = diff
                                bkey = k
                                bscore = sc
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
                placed,
            )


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
    heights: ti.template(), items: ti.template(), target: ti.template(), b, rule, allow_rotation, H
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
        elif not _support_ok(heights, b, x, y, a, bb, z, rule):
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
    placed: I32_2,
    num_bad: I32_1,
    rule: ti.i32,
    allow_rotation: ti.i32,
):
    """Place each masked bin's item at footprint ``target[b] = (x, y, orientation)``.

    Any footprint position, not only extreme points (the record's slot is the EP at ``(x, y)``
    or -1, its kind -1). If any masked target is infeasible, ``num_bad[0]`` counts them, their
    ``placed[b, PL_SLOT]`` is -2 and no bin is changed.
    """
    _keep_bin_state(grid, heights, score, colsum, ep_pos, ep_valid, ep_birth, last_slots, last_pos, stats)
    _keep(placed)
    _keep(num_bad)
    H = grid.shape[3]
    num_bad[0] = 0
    for b in range(mask.shape[0]):
        if mask[b]:
            ok, x, y, ori, a, bb, c, z, hsum = _target_ok(heights, items, target, b, rule, allow_rotation, H)
            placed[b, PL_SLOT] = -1
            if not ok:
                placed[b, PL_SLOT] = -2
                ti.atomic_add(num_bad[0], 1)
    for b in range(mask.shape[0]):
        if mask[b] and num_bad[0] == 0:
            ok, x, y, ori, a, bb, c, z, hsum = _target_ok(heights, items, target, b, rule, allow_rotation, H)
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
                placed,
            )


@ti.kernel
def footprint_heights(
    mask: U8_1,
    items: I32_2,
    heights: I32_3,
    zmap: I32_4,
    rule: ti.i32,
    allow_rotation: ti.i32,
    container_height: ti.i32,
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
                        if _support_ok(heights, b, x, y, a, bb, z, rule):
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


@ti.kernel
def surface_change(
    bins: I32_1,
    heights: I32_3,
    pos_x: I32_2,
    pos_y: I32_2,
    side_a: I32_2,
    side_b: I32_2,
    top: I32_2,
    container_height: ti.i32,
    gap: I32_2,
    bump: I32_2,
):
    """Per row ``r`` and candidate ``k``: how setting the footprint ``pos_x, pos_y, side_a,
    side_b`` (``(n, K)``) of bin ``bins[r]`` to height ``top`` changes the gap volume and the
    bumpiness of that bin's height map (definitions: :func:`tibin.reference.surface_measures`).
    Only the footprint and a ring of one cell around it can change, so only they are visited."""
    _keep(gap)
    _keep(bump)
    L = heights.shape[1]
    W = heights.shape[2]
    H = container_height
    for r, k in ti.ndrange(pos_x.shape[0], pos_x.shape[1]):
        b = bins[r]
        x = pos_x[r, k]
        y = pos_y[r, k]
        a = side_a[r, k]
        bb = side_b[r, k]
        t = top[r, k]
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
        gap[r, k] = dg
        bump[r, k] = db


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
