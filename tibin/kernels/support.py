"""The support rules (paper Eq. 1-3 ``partial``, ``full``, ``drl2021``, ``none``, and ``stable``)
of a footprint at height ``z``, and the safe load rectangle of a box (the ``stable`` rule's
``top_safe``).

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import _DRL2021, _EMPTY_SAFE, _FULL, _MARGIN, _PARTIAL, _STABLE, _TICKS


@ti.func
def _stable_scan(heights: ti.template(), top_id: ti.template(), b, x, y, a, bb, z, qx0, qy0, qx1, qy1):
    """One pass over the supported cells of footprint ``(x, y, a, bb)`` at ``z`` (> 0).

    Returns ``(quad, multi, fx, fy, sx0, sy0, sx1, sy1)``: ``quad`` 1 when the four corners of
    the rectangle ``(qx0, qy0, qx1, qy1)`` (ticks) pass the quadrant test against the supported
    cells (its NE quadrant checked at ``(qx1, qy1)``, NW at ``(qx0, qy1)``, SW at ``(qx0, qy0)``,
    SE at ``(qx1, qy0)``: a cell corner in the quadrant of the far corner is in that of all
    four; and the corner of cell ``(X, Y)`` furthest into the NE quadrant is ``(T (X + 1),
    T (Y + 1))``, ...), ``multi`` 1 when the cells have more than one ``top_id``, ``(fx, fy)``
    the first supported cell in ``(i, j)`` order, ``(sx0, sy0, sx1, sy1)`` their bounding box
    in ticks."""
    ne = 0
    nw = 0
    sw = 0
    se = 0
    multi = 0
    first = 1
    k0 = 0
    fx = 0
    fy = 0
    sx0 = 0
    sy0 = 0
    sx1 = 0
    sy1 = 0
    for i in range(a):
        for j in range(bb):
            X = x + i
            Y = y + j
            if heights[b, X, Y] == z:
                k = top_id[b, X, Y]
                lo_x = _TICKS * X
                lo_y = _TICKS * Y
                hi_x = lo_x + _TICKS
                hi_y = lo_y + _TICKS
                if first:
                    first = 0
                    k0 = k
                    fx = X
                    fy = Y
                    sx0 = lo_x
                    sy0 = lo_y
                    sx1 = hi_x
                    sy1 = hi_y
                else:
                    if k != k0:
                        multi = 1
                    sx0 = ti.min(sx0, lo_x)
                    sy0 = ti.min(sy0, lo_y)
                    sx1 = ti.max(sx1, hi_x)
                    sy1 = ti.max(sy1, hi_y)
                if hi_y >= qy1:
                    if hi_x >= qx1:
                        ne = 1
                    if lo_x <= qx0:
                        nw = 1
                if lo_y <= qy0:
                    if lo_x <= qx0:
                        sw = 1
                    if hi_x >= qx1:
                        se = 1
    return ne * nw * sw * se, multi, fx, fy, sx0, sy0, sx1, sy1


@ti.func
def _stable_ok(heights: ti.template(), top_id: ti.template(), top_safe: ti.template(), b, x, y, a, bb, z):
    """The ``stable`` rule (:mod:`tibin.reference`, "The stable rule", steps 1-4).

    Returns ``(ok, multi, fx, fy, sx0, sy0, sx1, sy1)`` (:func:`_stable_scan`'s, for the safe
    rectangle of :func:`_stable_safe`; only ``ok`` is defined when ``z == 0``)."""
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
        # (A): the square of half-side m around the centre passes the quadrant test
        ok, multi, fx, fy, sx0, sy0, sx1, sy1 = _stable_scan(
            heights, top_id, b, x, y, a, bb, z, cx - _MARGIN, cy - _MARGIN, cx + _MARGIN, cy + _MARGIN
        )
        if ok:
            # (B): one supporter: the centre in its safe rectangle; several: every supported
            # cell in the safe rectangle of its column (= each R_k inside its Q_k)
            if multi:
                for i in range(a):
                    for j in range(bb):
                        X = x + i
                        Y = y + j
                        if heights[b, X, Y] == z:
                            if top_safe[b, X, Y, 0] > _TICKS * X:
                                ok = 0
                            if top_safe[b, X, Y, 1] > _TICKS * Y:
                                ok = 0
                            if top_safe[b, X, Y, 2] < _TICKS * (X + 1):
                                ok = 0
                            if top_safe[b, X, Y, 3] < _TICKS * (Y + 1):
                                ok = 0
            else:
                if top_safe[b, fx, fy, 0] > cx or cx > top_safe[b, fx, fy, 2]:
                    ok = 0
                if top_safe[b, fx, fy, 1] > cy or cy > top_safe[b, fx, fy, 3]:
                    ok = 0
    return ok, multi, fx, fy, sx0, sy0, sx1, sy1


@ti.func
def _stable_safe(heights: ti.template(), top_id: ti.template(), top_safe: ti.template(), b, x, y, a, bb, z):
    """``Q_n`` = (x0, y0, x1, y1) in ticks of a box placed at footprint ``(x, y, a, bb)``
    resting at ``z``, from the state before it is placed (:mod:`tibin.reference`, "The stable
    rule", step 5; :data:`~tibin.types.EMPTY_SAFE_RECT` where ``stable`` refuses it)."""
    q0 = _TICKS * x
    q1 = _TICKS * y
    q2 = _TICKS * (x + a)
    q3 = _TICKS * (y + bb)
    if z > 0:
        ok, multi, fx, fy, sx0, sy0, sx1, sy1 = _stable_ok(heights, top_id, top_safe, b, x, y, a, bb, z)
        if ok:
            # bbox(S), shrunk by m on its sides inside the footprint
            if sx0 > q0:
                sx0 += _MARGIN
            if sy0 > q1:
                sy0 += _MARGIN
            if sx1 < q2:
                sx1 -= _MARGIN
            if sy1 < q3:
                sy1 -= _MARGIN
            quad = 0
            if sx0 <= sx1 and sy0 <= sy1:
                quad, _m, _fx, _fy, _x0, _y0, _x1, _y1 = _stable_scan(
                    heights, top_id, b, x, y, a, bb, z, sx0, sy0, sx1, sy1
                )
            if quad:
                q0 = sx0
                q1 = sy0
                q2 = sx1
                q3 = sy1
            else:  # the square of half-side m around the centre (it passed (A))
                half = _TICKS // 2
                cx = half * (2 * x + a)
                cy = half * (2 * y + bb)
                q0 = cx - _MARGIN
                q1 = cy - _MARGIN
                q2 = cx + _MARGIN
                q3 = cy + _MARGIN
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
def _support_ok(
    heights: ti.template(), top_id: ti.template(), top_safe: ti.template(), b, x, y, a, bb, z, rule
) -> ti.i32:
    ok = 1
    if rule == _STABLE:
        ok, _m, _fx, _fy, _x0, _y0, _x1, _y1 = _stable_ok(heights, top_id, top_safe, b, x, y, a, bb, z)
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
