"""The support rules (paper Eq. 1-3 ``partial``, ``full``, ``drl2021``, ``none``) of a footprint at
height ``z``.

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import _DRL2021, _FULL, _PARTIAL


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
