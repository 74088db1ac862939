"""The support rules (paper Eq. 1-3 ``partial``, ``full``, ``drl2021``, ``none``, and ``stable``)
of a footprint at height ``z``, and the safe load rectangle of a box (the ``stable`` rule's
``top_safe``; :func:`_safe_area_at`, its area for candidate placements, is an action feature
through :func:`tibin.kernels.footprint_measures`).

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import _DRL2021, _EMPTY_SAFE, _FULL, _PARTIAL, _STABLE, _TICKS

_HUGE = 1 << 30


@ti.func
def _region(top_safe: ti.template(), b, X, Y, clip):
    """The tick rectangle of supported cell ``(X, Y)``, clipped to its column's ``top_safe``
    when ``clip`` (empty: ``r0 > r2`` or ``r1 > r3``)."""
    r0 = _TICKS * X
    r1 = _TICKS * Y
    r2 = r0 + _TICKS
    r3 = r1 + _TICKS
    if clip:
        r0 = ti.max(r0, top_safe[b, X, Y, 0])
        r1 = ti.max(r1, top_safe[b, X, Y, 1])
        r2 = ti.min(r2, top_safe[b, X, Y, 2])
        r3 = ti.min(r3, top_safe[b, X, Y, 3])
    return r0, r1, r2, r3


@ti.func
def _stable_scan(
    heights: ti.template(),
    top_id: ti.template(),
    top_safe: ti.template(),
    b,
    x,
    y,
    a,
    bb,
    z,
    qx0,
    qy0,
    qx1,
    qy1,
    clip,
):
    """One pass over the supported cells of footprint ``(x, y, a, bb)`` at ``z`` (> 0), each
    as its rectangle (:func:`_region`: clipped to its column's ``top_safe`` when ``clip``, the
    usable parts of the reference).

    Returns ``(quad, multi, fx, fy, sx0, sy0, sx1, sy1)``: ``quad`` 1 when the four corners of
    the rectangle ``(qx0, qy0, qx1, qy1)`` (ticks) pass the quadrant test against the
    rectangles (NE quadrant checked at ``(qx1, qy1)``, ...: a point of a rectangle in the
    quadrant of the far corner is in that of all four), ``multi`` 1 when the cells have more
    than one ``top_id``, ``(fx, fy)`` the first supported cell in ``(i, j)`` order,
    ``(sx0, sy0, sx1, sy1)`` the bounding box of the nonempty rectangles (``sx0 > sx1`` if
    none)."""
    ne = 0
    nw = 0
    sw = 0
    se = 0
    multi = 0
    first = 1
    k0 = 0
    fx = 0
    fy = 0
    sx0 = _HUGE
    sy0 = _HUGE
    sx1 = -_HUGE
    sy1 = -_HUGE
    for i in range(a):
        for j in range(bb):
            X = x + i
            Y = y + j
            if heights[b, X, Y] == z:
                k = top_id[b, X, Y]
                if first:
                    first = 0
                    k0 = k
                    fx = X
                    fy = Y
                elif k != k0:
                    multi = 1
                r0, r1, r2, r3 = _region(top_safe, b, X, Y, clip)
                if r0 <= r2 and r1 <= r3:
                    sx0 = ti.min(sx0, r0)
                    sy0 = ti.min(sy0, r1)
                    sx1 = ti.max(sx1, r2)
                    sy1 = ti.max(sy1, r3)
                    if r3 >= qy1:
                        if r2 >= qx1:
                            ne = 1
                        if r0 <= qx0:
                            nw = 1
                    if r1 <= qy0:
                        if r0 <= qx0:
                            sw = 1
                        if r2 >= qx1:
                            se = 1
    return ne * nw * sw * se, multi, fx, fy, sx0, sy0, sx1, sy1


@ti.func
def _stable_ok(
    heights: ti.template(), top_id: ti.template(), top_safe: ti.template(), b, x, y, a, bb, z, margin
):
    """The ``stable`` rule (:mod:`tibin.reference`, "The stable rule", steps 1-4).

    Returns ``(ok, multi, fx, fy, sx0, sy0, sx1, sy1)``: ``multi`` and ``(fx, fy)`` as
    :func:`_stable_scan`'s, ``(sx0, ...)`` the bounding box of the regions of step 5 (the cells
    with one supporter, the usable parts with several), for :func:`_stable_safe`; only ``ok``
    is defined when ``z == 0``."""
    ok = 1
    multi = 0
    fx = 0
    fy = 0
    sx0 = 0
    sy0 = 0
    sx1 = 0
    sy1 = 0
    if z > 0:
        half = _TICKS // 2
        cx = half * (2 * x + a)
        cy = half * (2 * y + bb)
        e0 = cx - margin  # the square of half-side m around the centre
        e1 = cy - margin
        e2 = cx + margin
        e3 = cy + margin
        # (A): the square passes the quadrant test against the supported cells
        ok, multi, fx, fy, sx0, sy0, sx1, sy1 = _stable_scan(
            heights, top_id, top_safe, b, x, y, a, bb, z, e0, e1, e2, e3, 0
        )
        if ok:
            if multi:
                # (B), several supporters: the square against the usable parts
                ok, _m, _fx, _fy, sx0, sy0, sx1, sy1 = _stable_scan(
                    heights, top_id, top_safe, b, x, y, a, bb, z, e0, e1, e2, e3, 1
                )
            else:  # (B), one supporter: the centre in its safe rectangle
                if top_safe[b, fx, fy, 0] > cx or cx > top_safe[b, fx, fy, 2]:
                    ok = 0
                if top_safe[b, fx, fy, 1] > cy or cy > top_safe[b, fx, fy, 3]:
                    ok = 0
    return ok, multi, fx, fy, sx0, sy0, sx1, sy1


@ti.func
def _grow(
    heights: ti.template(),
    top_safe: ti.template(),
    b,
    x,
    y,
    a,
    bb,
    z,
    clip,
    x0,
    y0,
    x1,
    y1,
    lo,
    hi,
    axis: ti.template(),
):
    """The widest sides along ``axis`` (0: ``(x0', x1')`` with ``lo <= x0' <= x0``,
    ``x1 <= x1' <= hi``, at the rows ``y0``, ``y1``; 1: ``(y0', y1')`` at the columns ``x0``,
    ``x1``) keeping the quadrant test of the rectangle's corners against the regions (the cells,
    clipped to their ``top_safe`` when ``clip``) (:mod:`tibin.reference`, step 5)."""
    c_lo, c_hi, o_lo, o_hi = y0, y1, x0, x1  # the cross sides and the sides that move
    if ti.static(axis == 1):
        c_lo, c_hi, o_lo, o_hi = x0, x1, y0, y1
    # over the regions that reach the low / the high cross side: the least low and the
    # greatest high moving side (the SW / NW ... corner conditions of the quadrant test)
    a_lo = _HUGE
    a_hi = _HUGE
    b_lo = -_HUGE
    b_hi = -_HUGE
    for i in range(a):
        for j in range(bb):
            X = x + i
            Y = y + j
            if heights[b, X, Y] == z:
                r0, r1, r2, r3 = _region(top_safe, b, X, Y, clip)
                if r0 <= r2 and r1 <= r3:
                    rc_lo, rc_hi, ro_lo, ro_hi = r1, r3, r0, r2
                    if ti.static(axis == 1):
                        rc_lo, rc_hi, ro_lo, ro_hi = r0, r2, r1, r3
                    if rc_lo <= c_lo:
                        a_lo = ti.min(a_lo, ro_lo)
                        b_lo = ti.max(b_lo, ro_hi)
                    if rc_hi >= c_hi:
                        a_hi = ti.min(a_hi, ro_lo)
                        b_hi = ti.max(b_hi, ro_hi)
    return ti.min(o_lo, ti.max(lo, ti.max(a_lo, a_hi))), ti.max(o_hi, ti.min(hi, ti.min(b_lo, b_hi)))


@ti.func
def _stable_safe(
    heights: ti.template(), top_id: ti.template(), top_safe: ti.template(), b, x, y, a, bb, z, margin
):
    """``Q_n`` = (x0, y0, x1, y1) in ticks of a box placed at footprint ``(x, y, a, bb)``
    resting at ``z``, from the state before it is placed (:mod:`tibin.reference`, "The stable
    rule", step 5; :data:`~tibin.types.EMPTY_SAFE_RECT` where ``stable`` refuses it)."""
    q0 = _TICKS * x
    q1 = _TICKS * y
    q2 = _TICKS * (x + a)
    q3 = _TICKS * (y + bb)
    if z > 0:
        ok, multi, fx, fy, sx0, sy0, sx1, sy1 = _stable_ok(
            heights, top_id, top_safe, b, x, y, a, bb, z, margin
        )
        if ok:
            # the bounding box of the regions, shrunk by m on its sides inside the footprint
            if sx0 > q0:
                sx0 += margin
            if sy0 > q1:
                sy0 += margin
            if sx1 < q2:
                sx1 -= margin
            if sy1 < q3:
                sy1 -= margin
            quad = 0
            if sx0 <= sx1 and sy0 <= sy1:
                quad, _m, _fx, _fy, _x0, _y0, _x1, _y1 = _stable_scan(
                    heights, top_id, top_safe, b, x, y, a, bb, z, sx0, sy0, sx1, sy1, multi
                )
            if quad:
                q0 = sx0
                q1 = sy0
                q2 = sx1
                q3 = sy1
            else:  # grown from the square around the centre (it passed (A) or (B))
                half = _TICKS // 2
                e0 = half * (2 * x + a) - margin
                e1 = half * (2 * y + bb) - margin
                e2 = e0 + 2 * margin
                e3 = e1 + 2 * margin
                # x then y
                ax0, ax1 = _grow(heights, top_safe, b, x, y, a, bb, z, multi, e0, e1, e2, e3, sx0, sx1, 0)
                ay0, ay1 = _grow(heights, top_safe, b, x, y, a, bb, z, multi, ax0, e1, ax1, e3, sy0, sy1, 1)
                # y then x
                by0, by1 = _grow(heights, top_safe, b, x, y, a, bb, z, multi, e0, e1, e2, e3, sy0, sy1, 1)
                bx0, bx1 = _grow(heights, top_safe, b, x, y, a, bb, z, multi, e0, by0, e2, by1, sx0, sx1, 0)
                q0 = ax0
                q1 = ay0
                q2 = ax1
                q3 = ay1
                if (bx1 - bx0) * (by1 - by0) > (ax1 - ax0) * (ay1 - ay0):  # the larger; x then y on a tie
                    q0 = bx0
                    q1 = by0
                    q2 = bx1
                    q3 = by1
                # m inside the sides that stopped short of the bounds (at a region's edge)
                if q0 > sx0:
                    q0 += margin
                if q1 > sy0:
                    q1 += margin
                if q2 < sx1:
                    q2 -= margin
                if q3 < sy1:
                    q3 -= margin
            if not multi:  # within the safe rectangle of the one supporter
                q0 = ti.max(q0, top_safe[b, fx, fy, 0])
                q1 = ti.max(q1, top_safe[b, fx, fy, 1])
                q2 = ti.min(q2, top_safe[b, fx, fy, 2])
                q3 = ti.min(q3, top_safe[b, fx, fy, 3])
        if not ok or q0 > q2 or q1 > q3:
            # (a plain assignment: `q0 = ti.static(...)` would bind a new name inside this block)
            q0 = _EMPTY_SAFE[0]
            q1 = _EMPTY_SAFE[1]
            q2 = _EMPTY_SAFE[2]
            q3 = _EMPTY_SAFE[3]
    return q0, q1, q2, q3


@ti.func
def _safe_area_at(
    heights: ti.template(), top_id: ti.template(), top_safe: ti.template(), b, x, y, a, bb, z, margin
):
    """The area in ticks^2 of the safe load rectangle ``Q_n`` (:func:`_stable_safe`) that a box
    at footprint ``x, y, a, bb`` resting at ``z`` (the footprint's maximum height) would get in
    bin ``b``; 0 where ``Q_n`` is empty (``stable`` refuses the placement)."""
    out = 0
    q0, q1, q2, q3 = _stable_safe(heights, top_id, top_safe, b, x, y, a, bb, z, margin)
    if q0 <= q2 and q1 <= q3:
        out = (q2 - q0) * (q3 - q1)
    return out


@ti.func
def _support_ok(
    heights: ti.template(), top_id: ti.template(), top_safe: ti.template(), b, x, y, a, bb, z, rule, margin
) -> ti.i32:
    ok = 1
    if rule == _STABLE:
        ok, _m, _fx, _fy, _x0, _y0, _x1, _y1 = _stable_ok(
            heights, top_id, top_safe, b, x, y, a, bb, z, margin
        )
    elif rule == _FULL:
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
