"""Taichi kernels over many bins at once (the semantics are defined in :mod:`tibin.reference`).

Every kernel takes ``ti.types.ndarray`` arguments: the engine passes torch tensors, which Taichi
reads and writes in place (zero-copy on CPU and CUDA). There is no ``ti.init`` and no field here:
the caller initialises Taichi with the arch of its choice (see :func:`tibin.engine.init_taichi`).

Shapes use ``B`` bins, ``E`` extreme point slots, ``L x W x H`` cells. Masks are uint8 ``(B,)``;
a bin whose mask is 0 is not touched. Taichi's ``and`` does not short-circuit by default, so
bounds are checked with nested ``if`` before every neighbour read.

One concept per module:

- :mod:`.layout`: cell states, record field indices (``CAND_*``, ``PL_*``, ``ST_*``), array types,
  the Vulkan read marks (``_keep``);
- :mod:`.state`: ``reset_bins``, ``see_items``;
- :mod:`.support`: the support rules of a footprint, the safe load rectangle of the ``stable``
  rule and its area for candidate placements;
- :mod:`.candidates`: ``evaluate_candidates`` (the extreme points' candidates), ``select_actions``;
- :mod:`.placement`: ``place_items`` (HHPPO actions), ``resolve_actions`` (where they would go),
  ``place_at`` (target positions);
- :mod:`.grid`: ``footprint_heights``, ``best_grid_positions``, ``grid_candidates``;
- :mod:`.surface`: how a footprint changes the height map around it;
- :mod:`.room`: the room for large boxes a footprint leaves (``grid-room``'s measure);
- :mod:`.measures`: ``footprint_measures``: the surface change, the safe load rectangle's area
  and the room of candidate placements in one launch (the action features).
"""

from .candidates import evaluate_candidates, select_actions
from .grid import best_grid_positions, footprint_heights, grid_candidates
from .layout import *  # noqa: F403  (the public constants)
from .layout import __all__ as _layout_all
from .measures import footprint_measures
from .placement import place_at, place_items, resolve_actions
from .state import reset_bins, see_items

__all__ = [
    *_layout_all,
    "reset_bins",
    "see_items",
    "evaluate_candidates",
    "select_actions",
    "place_items",
    "resolve_actions",
    "place_at",
    "best_grid_positions",
    "footprint_heights",
    "footprint_measures",
    "grid_candidates",
]
