"""Cell states, record field indices, the ndarray argument types and the Vulkan ``_keep`` marks
shared by every kernel.

See :mod:`tibin.kernels` for the conventions (shapes, masks, no ``ti.init``).
"""

import taichi as ti

from .. import types as _types

# cell states (tibin.types)
_UNSUP = 0
_SUP = 1
_OCC = 2
_BIG = 1 << 20  # tibin.reference.BIG
_BONUS = _types.DBLF_NEIGHBOUR_BONUS  # paper 2.3.2
_PEN_ORI = _types.PENALTY_OTHER_ORIENTATION  # paper Eq. 7
_PEN_POINT = _types.PENALTY_OTHER_POINT  # paper Eq. 7

# support rules (tibin.types.SUPPORT_RULES order)
_PARTIAL = 0
_FULL = 1
_DRL2021 = 2
_NONE = 3
_STABLE = 4
# the stable rule's integer geometry (tibin.types; the margin is a kernel argument)
_TICKS = _types.TICKS_PER_CELL
_EMPTY_SAFE = _types.EMPTY_SAFE_RECT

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

# footprint records of candidate placements: foot[r, k, field] (kernels.footprint_measures)
FP_X = 0
FP_Y = 1
FP_A = 2  # side along x
FP_B = 3  # side along y
FP_Z = 4  # resting height (the footprint's maximum)
FP_TOP = 5  # height of the box's top: FP_Z + its height
FP_VALID = 6  # 0: not measured (the measures are 0)
NUM_FP_FIELDS = 7

# footprint measures: out[r, k, field]; the MEASURE_* bits ask for them
MS_GAP = 0  # change of the gap volume (surface)
MS_BUMP = 1  # change of the bumpiness (surface)
MS_SAFE_AREA = 2  # the stable rule's safe load rectangle, ticks^2 (safe)
MS_ROOM = 3  # room share for large boxes (room)
NUM_MS_FIELDS = 4
MEASURE_SURFACE = 1
MEASURE_SAFE = 2
MEASURE_ROOM = 4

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

U8_1 = ti.types.ndarray(dtype=ti.u8, ndim=1)
I8_4 = ti.types.ndarray(dtype=ti.i8, ndim=4)
I32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
I32_2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
I32_3 = ti.types.ndarray(dtype=ti.i32, ndim=3)
I32_4 = ti.types.ndarray(dtype=ti.i32, ndim=4)
F32_2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
F32_3 = ti.types.ndarray(dtype=ti.f32, ndim=3)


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
    top_id: ti.template(),
    top_safe: ti.template(),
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
    _keep(top_id)
    _keep(top_safe)


__all__ = [n for n in dir() if n.isupper() and not n.startswith("_")]
