"""Item sources: presets, seeded generators, file loaders and item validation.

An *item sequence* is an ``(n, 3)`` ``int32`` array of boxes ``[l, w, h]`` in container cells
(see :mod:`tibin.types` for the axes). An :class:`ItemSource` hands out sequences by a 0-based
*index*; ``sequence(i)`` is a pure function of the source's configuration and ``i`` (the same
index always gives the same array, whatever was asked before), so episode ``i`` of any run is
reproducible on its own.

One concept per module (this package re-exports their public names):

- :mod:`tibin.items.validation`: :class:`ItemError` and :func:`validate_items`, the checks of
  one item and of a sequence;
- :mod:`tibin.items.sources`: the base classes :class:`ItemSource` and :class:`SeededGenerator`;
- :mod:`tibin.items.generators`: :class:`UniformItemGenerator`, :class:`CutItemGenerator`
  (:data:`CUT_ORDERS`) and :class:`MixedGenerator`;
- :mod:`tibin.items.files`: :class:`FileItemSource` and the ``.jsonl`` / ``.csv`` / ``.pt``
  readers;
- :mod:`tibin.items.presets`: :class:`Preset`, :data:`PRESETS`, :func:`get_preset`,
  :func:`is_preset` and :func:`load_source`.

Sources
-------
- :class:`UniformItemGenerator`: unlimited seeded sequences; each side of each item is drawn
  independently and uniformly from its own set of sizes, in seeded blocks of 64 items, so the
  first items of an episode are drawn without drawing the rest (:meth:`ItemSource.prefix`).
- :class:`CutItemGenerator`: unlimited seeded sequences of the pieces of a full container cut
  into boxes (Zhao et al. 2021's CUT-1 / CUT-2 data), in a bottom-to-top or a stacking order.
  Both generators are :class:`SeededGenerator` s (``reseeded(seed)``).
- :class:`MixedGenerator`: interleaves seeded generators (sequence ``i`` from part
  ``i % k``); ``get_preset("a+b")`` mixes presets that share the container, rule and rotation.
- :class:`FileItemSource`: sequences read from a file (formats below), validated at once line
  by line (row by row for ``.csv``) without holding the file in memory, so a bad file fails at
  once with the file, line and item named; only the selected sequences are kept, packed in
  one ``int32`` array.
- :data:`PRESETS`: named settings (container, support rule, rotation, item sizes); see
  :func:`get_preset` and :func:`load_source`.

Every item must be a finite positive integer triple that fits an *empty* container in some
allowed orientation (the rules: :mod:`tibin.items.validation`). Problems raise
:class:`ItemError` with one line such as
``rs.jsonl line 3, item 2: [0, 1, 2]: sizes must be positive integers``.

File formats (chosen by the suffix, case-insensitive; details: :mod:`tibin.items.files`)
-----------------------------------------------------------------------------------------
``.jsonl``: one sequence per line, a JSON list of ``[l, w, h]``; sequence ``i`` is line
``i + 1``. ``.csv``: one sequence per file, one item ``l,w,h`` per row, with an optional
header row. ``.pt``: the torch pickles of Zhao et al. 2021 and PCT (a list of sequences or one
``(N, n, 3)`` tensor), read with ``torch.load(path, weights_only=True)`` only, so loading a file
never runs code from it. An item may give its mass in kg as a 4th value (``[l, w, h, mass_kg]``,
rows ``l,w,h,mass_kg``, ``(n, 4)`` tensors), for every item of the file or none, ``> 0`` and at
most :data:`MAX_MASS_KG`; without masses boxes have uniform density.
:meth:`ItemSource.masses` gives a sequence's masses (None: uniform density); the engine never
sees them (``sequence`` and ``prefix`` are the same ``(n, 3)`` sizes), results files record them
(``mass_kg``) and the physics audit simulates them.

Presets and their provenance
----------------------------
- ``paper-m1``: the HHPPO paper's Model 1 setting. Container 400 x 300 x 200 cm at 10 cm cells =
  ``(40, 30, 20)`` (paper Table 1); ``partial`` support (paper Eq. 1-3), rotation on. The item
  table (Table 2) did not survive in our copy of the paper: the sides uniform in ``{2, 3, 4, 5}``
  on every axis are a *reconstruction*, chosen so that the reported ~455 items fill the reported
  ~83 % (mean item volume 3.5**3 = 42.9 cells; 455 items = 81 % of 24000 cells).
- ``paper-m2``: the paper's Model 2 setting, same container; ``l, w`` in ``{4..10}``, ``h`` in
  ``{2..6}``; ``partial``, rotation on. A reconstruction of Table 5 (lost as well), chosen so
  that the reported ~80 items give the reported ~65 % (mean item 7 * 7 * 4 = 196 cells).
- ``zhao2021``: Zhao et al., "Online 3D Bin Packing with Constrained Deep Reinforcement
  Learning", AAAI 2021, random-sequence (RS) setting: bin ``(10, 10, 10)``, sides in ``{2..5}``
  (64 types), their stability rule (``drl2021``), no rotation. Their public test sets are in
  ``shared/benchmarks/zhao2021/`` (see its README).
- ``zhao2021-cut1`` / ``zhao2021-cut2``: the same bin, rule and sides, CUT-1 / CUT-2: the
  sequences of :class:`CutItemGenerator` (``layer`` / ``stack`` order), which match their
  test files ``cut_1.jsonl`` / ``cut_2.jsonl``: 26.2 pieces per sequence against 26.3, the same
  side frequencies, the same order statistics and ``grid-flat`` scores
  (``python benchmarks/cut_orders.py``). The files' CUT-2 sequences end with a
  ``[10, 10, 10]`` that never fits; a generated sequence just ends (so does the episode).
- ``pct``: PCT (Zhao, Yu, Xu, "Learning Efficient Online 3D Bin Packing on Packing
  Configuration Trees", ICLR 2022), setting 1: bin ``(10, 10, 10)``, sides in ``{1..5}``
  (125 types), stability (``partial`` here) and 2 orientations (rotation on).

Presets of one setting mix with ``+`` (``zhao2021-cut1+zhao2021-cut2``); how, and how long a
preset's sequences are: :mod:`tibin.items.presets`.
"""

from .files import FILE_SUFFIXES, FileItemSource
from .generators import CUT_ORDERS, CutItemGenerator, MixedGenerator, UniformItemGenerator
from .presets import PRESET_GENERATORS, PRESETS, Preset, get_preset, is_preset, load_source
from .sources import ItemSource, SeededGenerator
from .validation import MAX_MASS_KG, ItemError, validate_items, validate_massed_items

__all__ = [
    "ItemError",
    "validate_items",
    "validate_massed_items",
    "MAX_MASS_KG",
    "ItemSource",
    "SeededGenerator",
    "UniformItemGenerator",
    "CUT_ORDERS",
    "PRESET_GENERATORS",
    "CutItemGenerator",
    "MixedGenerator",
    "FileItemSource",
    "Preset",
    "PRESETS",
    "get_preset",
    "is_preset",
    "load_source",
]
