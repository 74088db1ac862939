"""Measures of candidate placements, all in one launch: :func:`footprint_measures`.

A decision of a grid-action agent measures its ``K`` candidates (the action features): the
surface change around each footprint (:mod:`.surface`), the ``stable`` rule's safe load
rectangle (:mod:`.support`) and the room left for large boxes (:mod:`.room`). One kernel
computes the ones asked for: at one bin a decision is a few launches, and each costs more in
Taichi's Python-side argument handling (about 10 us per array) than its loops do.

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .layout import (
    F32_3,
    FP_A,
    FP_B,
    FP_TOP,
    FP_VALID,
    FP_X,
    FP_Y,
    FP_Z,
    I32_1,
    I32_3,
    I32_4,
    MEASURE_ROOM,
    MEASURE_SAFE,
    MEASURE_SURFACE,
    MS_BUMP,
    MS_GAP,
    MS_ROOM,
    MS_SAFE_AREA,
    NUM_MS_FIELDS,
    _keep,
)
from .room import _room_share_at
from .support import _safe_area_at
from .surface import _surface_change_at


@ti.kernel
def footprint_measures(
    bins: I32_1,
    heights: I32_3,
    top_id: I32_3,
    top_safe: I32_4,
    foot: I32_3,
    best: I32_4,
    container_height: ti.i32,
    margin: ti.i32,
    room_a: ti.i32,
    room_b: ti.i32,
    room_c: ti.i32,
    allow_rotation: ti.i32,
    which: ti.i32,
    out: F32_3,
):
    """Per row ``r`` and candidate ``k`` with ``foot[r, k, FP_VALID]``: the measures ``which``
    (``MEASURE_*`` bits) of the footprint record ``foot[r, k]`` (``(n, K, NUM_FP_FIELDS)``,
    fields ``FP_*``) in bin ``bins[r]``, written to ``out[r, k]`` (``(n, K, NUM_MS_FIELDS)``,
    fields ``MS_*``; 0 where not valid or not asked for):

    - ``MEASURE_SURFACE``: ``MS_GAP`` and ``MS_BUMP``, how setting the footprint to ``FP_TOP``
      changes the gap volume and the bumpiness (:func:`tibin.reference.surface_change`);
    - ``MEASURE_SAFE``: ``MS_SAFE_AREA``, the area in ticks^2 of the ``stable`` rule's safe load
      rectangle of a box resting at ``FP_Z`` (:meth:`tibin.reference.ReferenceBin.safe_rect`,
      whatever the engine's rule; ``margin`` in ticks);
    - ``MEASURE_ROOM``: ``MS_ROOM``, the room share for the boxes of sides ``1..room_a``,
      ``1..room_b``, ``1..room_c`` once the footprint is at ``FP_TOP``
      (:func:`tibin.reference.room_share_after`); ``best`` ``(n, K, TA, TB)`` is its scratch
      (``TA, TB >= room_a, room_b``, both ``>= max(room_a, room_b)`` with ``allow_rotation``).
    """
    _keep(out)
    _keep(best)
    H = container_height
    for r, k in ti.ndrange(foot.shape[0], foot.shape[1]):
        for f in ti.static(range(NUM_MS_FIELDS)):
            out[r, k, f] = 0.0
        if foot[r, k, FP_VALID]:
            b = bins[r]
            x = foot[r, k, FP_X]
            y = foot[r, k, FP_Y]
            a = foot[r, k, FP_A]
            bb = foot[r, k, FP_B]
            if which & MEASURE_SURFACE:
                dg, db = _surface_change_at(heights, b, x, y, a, bb, foot[r, k, FP_TOP], H)
                out[r, k, MS_GAP] = dg
                out[r, k, MS_BUMP] = db
            if which & MEASURE_SAFE:
                z = foot[r, k, FP_Z]
                out[r, k, MS_SAFE_AREA] = _safe_area_at(heights, top_id, top_safe, b, x, y, a, bb, z, margin)
            if which & MEASURE_ROOM:
                t = foot[r, k, FP_TOP]
                share = _room_share_at(
                    heights, best, r, k, b, x, y, a, bb, t, H, room_a, room_b, room_c, allow_rotation
                )
                out[r, k, MS_ROOM] = share
