"""Item sources: presets, seeded generators, file loaders and item validation.

An *item sequence* is an ``(n, 3)`` ``int32`` array of boxes ``[l, w, h]`` in container cells
(see :mod:`tibin.types` for the axes). An :class:`ItemSource` hands out sequences by a 0-based
*index*; ``sequence(i)`` is a pure function of the source's configuration and ``i`` (the same
index always gives the same array, whatever was asked before), so episode ``i`` of any run is
reproducible on its own.

Sources
-------
- :class:`UniformItemGenerator`: unlimited seeded sequences; each side of each item is drawn
  independently and uniformly from its own set of sizes. Sequence ``i`` is made of blocks of
  64 items; block ``j`` uses
  ``np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, i, j])))``, so the first
  items of an episode are drawn without drawing the rest (:meth:`ItemSource.prefix`).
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

Every item must be a finite positive integer triple (``2.0`` is accepted as ``2``; ``2.5``,
NaN, inf, 0, negatives, booleans and strings are not) and must fit an *empty* container in some
allowed orientation (:meth:`tibin.types.ContainerSpec.fits_empty`). Problems raise
:class:`ItemError` with one line such as
``rs.jsonl line 3, item 2: [0, 1, 2]: sizes must be positive integers`` (lines are 1-based,
items and ``.pt`` sequences are 0-based).

File formats (chosen by the suffix, case-insensitive)
-----------------------------------------------------
``.jsonl``: one sequence per line, a JSON list of ``[l, w, h]``; sequence ``i`` is line
``i + 1`` (the 0-based line number is the index). Blank lines are allowed only at the end of
the file::

    [[2, 3, 4], [5, 5, 2]]
    [[3, 3, 3]]

``.csv``: one sequence per file (index 0), one item ``l,w,h`` per row, with an optional header
row (a first row none of whose fields is a number). Blank rows are skipped::

    l,w,h
    2,3,4
    5,5,2

``.pt``: the torch pickles of Zhao et al. 2021 (``Online-3D-BPP-DRL/dataset/*.pt``) and PCT:
a list of sequences (each a list of ``[x, y, z]`` or an ``(n, 3)`` tensor), or one tensor of
shape ``(N, n, 3)``; numpy arrays of numbers are accepted in place of tensors. Read with
``torch.load(path, weights_only=True)`` only (numpy's array classes allowed), so loading a file
never runs code from it: a pickle of anything else is refused with one line. Errors name
``sequence K, item J`` (both 0-based).

``FileItemSource(path, spec, first, last)`` keeps sequences ``first..last`` (0-based,
inclusive) under their *original* indices: ``sequence(5)`` is line 6 of a ``.jsonl`` file
whatever ``first`` is; :meth:`FileItemSource.indices` lists the indices kept.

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

Presets of one container, support rule and rotation mix with ``+``: ``zhao2021-cut1+zhao2021-cut2``
(:func:`get_preset`) interleaves their generators, half the episodes each, so one agent can be
trained on both item sets (``scripts/train_taichi.py --preset zhao2021-cut1+zhao2021-cut2``).

A uniform preset's generator draws ``volume // min_item_volume + 1`` items per sequence: no bin
can take more than ``volume // min_item_volume`` items, plus one for the item that closes the bin.
"""

from __future__ import annotations

import abc
import csv
import json
import math
import numbers
import pickle
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from tibin.types import ContainerSpec

__all__ = [
    "ItemError",
    "validate_items",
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

FILE_SUFFIXES = (".jsonl", ".csv", ".pt")
_BAD_SIZE = "sizes must be positive integers"


class ItemError(ValueError):
    """Bad items, item files or presets (the message is one line naming where)."""

    def __init__(self, message: str) -> None:
        super().__init__(_one_line(message))


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _short_repr(value: Any, limit: int = 80) -> str:
    text = _one_line(repr(value))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _plain(obj: Any) -> Any:
    """Tensors and numpy arrays (anything with ``tolist`` that is not a list) to Python lists."""
    if isinstance(obj, (list, tuple, str, bytes)):
        return obj
    tolist = getattr(obj, "tolist", None)
    if callable(tolist) and hasattr(obj, "shape"):
        return tolist()
    return obj


def _size(value: Any) -> int | None:
    """``value`` as a positive int, or None when it is not a finite positive integer."""
    if type(value) is int:  # fast path (JSON, tolist)
        return value if value > 0 else None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return None
    if isinstance(value, numbers.Integral):
        value = int(value)
        return value if value > 0 else None
    f = float(value)
    if not math.isfinite(f) or f != int(f) or f <= 0:
        return None
    return int(f)


def _at(where: str, j: int | None) -> str:
    return where if j is None else f"{where}, item {j}"


def _check_item(item: Any, spec: ContainerSpec, where: str, j: int | None = None) -> tuple[int, int, int]:
    """One item as ``(l, w, h)`` ints; ``where`` names it (``file line 3``, plus ``, item J``
    when ``j`` is given: the name is only built for an error)."""
    item = _plain(item)
    if not isinstance(item, (list, tuple)) or len(item) != 3:
        raise ItemError(f"{_at(where, j)}: {_short_repr(item)}: expected 3 sizes [l, w, h]")
    sizes = [_size(v) for v in item]
    if None in sizes:
        raise ItemError(f"{_at(where, j)}: {_short_repr(item)}: {_BAD_SIZE}")
    l, w, h = sizes
    if not spec.fits_empty((l, w, h)):
        L, W, H = spec.container_dims
        hint = ""
        if not spec.allow_rotation and h <= H and w <= L and l <= W:
            hint = " (it would fit rotated, but rotation is off)"
        raise ItemError(
            f"{_at(where, j)}: item [{l}, {w}, {h}] is larger than the container {L} x {W} x {H} "
            f"in every allowed orientation{hint}"
        )
    return l, w, h


#: sequences at least this long are first checked all at once with numpy (:func:`_fast_items`)
_FAST_MIN_ITEMS = 8


def _fast_items(items: list | tuple, spec: ContainerSpec) -> np.ndarray | None:
    """``items`` as an ``(n, 3)`` int32 array when every value is a plain (or numpy signed)
    integer and every item is valid, checked with numpy; None otherwise, and the item-by-item
    check of :func:`validate_items` then finds (and names) the problem, or accepts what only it
    accepts (integral floats)."""
    if len(items) < _FAST_MIN_ITEMS:
        return None
    try:
        obj = np.array(items, dtype=object)
    except Exception:  # ragged or odd input: the careful path says what is wrong
        return None
    if obj.ndim != 2 or obj.shape[1] != 3:
        return None
    flat = obj.ravel()
    for t in set(map(type, flat)):  # bool is not int here: True must not pass as 1
        if t is not int and not (isinstance(t, type) and issubclass(t, np.signedinteger)):
            return None
    try:
        a = flat.astype(np.int64).reshape(-1, 3)
    except (OverflowError, ValueError, TypeError):
        return None
    L, W, H = spec.container_dims
    l, w, h = a[:, 0], a[:, 1], a[:, 2]
    upright = (l <= L) & (w <= W)
    if spec.allow_rotation:
        upright |= (w <= L) & (l <= W)
    if not ((a > 0).all() and (upright & (h <= H)).all()):
        return None
    return a.astype(np.int32)


def validate_items(items: Any, spec: ContainerSpec, where: str) -> np.ndarray:
    """Check a sequence of ``[l, w, h]`` and return it as an ``(n, 3)`` int32 array.

    ``where`` prefixes every error (e.g. ``"rs.jsonl line 3"``); an item's 0-based index is
    added after it. Accepts lists, tuples, numpy arrays and torch tensors.
    """
    items = _plain(items)
    if not isinstance(items, (list, tuple)):
        raise ItemError(f"{where}: expected a list of [l, w, h] items, got {_short_repr(items)}")
    if len(items) == 0:
        raise ItemError(f"{where}: empty item sequence")
    fast = _fast_items(items, spec)
    if fast is not None:
        return fast
    out = np.empty((len(items), 3), dtype=np.int32)
    for j, item in enumerate(items):
        out[j] = _check_item(item, spec, where, j)
    return out


def _check_index(index: Any, what: str) -> int:
    if isinstance(index, (bool, np.bool_)) or not isinstance(index, numbers.Integral):
        raise IndexError(f"{what}: sequence index must be an integer, got {index!r}")
    index = int(index)
    if index < 0:
        raise IndexError(f"{what}: sequence index must be >= 0, got {index}")
    return index


class ItemSource(abc.ABC):
    """Hands out item sequences by 0-based index.

    Attributes:
        name: a short label (preset name or file name).
        num_sequences: how many sequences there are, or None for an unlimited generator.
        max_len: upper bound of ``len(sequence(i))`` for every index.
    """

    name: str
    num_sequences: int | None
    max_len: int

    @abc.abstractmethod
    def sequence(self, index: int) -> np.ndarray:
        """Sequence ``index`` as a new ``(n, 3)`` int32 array (same index -> same values)."""

    def prefix(self, index: int, n: int) -> np.ndarray:
        """The first ``n`` items of sequence ``index`` (all of it when it is shorter)."""
        return self.sequence(index)[:n]

    def indices(self) -> list[int]:
        """All valid indices of a finite source (TypeError for an unlimited one)."""
        if self.num_sequences is None:
            raise TypeError(f"{self.name}: an unlimited generator has no list of indices")
        return list(range(self.num_sequences))

    def __repr__(self) -> str:
        cls = type(self).__name__
        return f"{cls}(name={self.name!r}, num_sequences={self.num_sequences}, max_len={self.max_len})"


def _check_sides(sides: Any, axis: str, name: str) -> tuple[int, ...]:
    try:
        values = list(sides)
    except TypeError:
        raise ItemError(f"{name}: sides_{axis} must be a non-empty tuple of ints, got {sides!r}") from None
    if not values:
        raise ItemError(f"{name}: sides_{axis} must be a non-empty tuple of ints, got {sides!r}")
    clean = []
    for v in values:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral) or int(v) <= 0:
            raise ItemError(f"{name}: sides_{axis} must hold positive ints, got {_short_repr(sides)}")
        clean.append(int(v))
    return tuple(clean)


class SeededGenerator(ItemSource):
    """An unlimited source whose sequence ``i`` is a pure function of ``(seed, i)``.

    Attributes:
        seed: the item seed; :meth:`reseeded` gives the same generator with another one (the
            env's ``reset(seed=...)`` and the held-out evaluations use it).
    """

    seed: int

    @abc.abstractmethod
    def reseeded(self, seed: int) -> SeededGenerator:
        """The same generator with another seed."""


def _check_seed(seed: Any, name: str) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral) or int(seed) < 0:
        raise ItemError(f"{name}: seed must be an integer >= 0, got {seed!r}")
    return int(seed)


class UniformItemGenerator(SeededGenerator):
    """Unlimited seeded sequences of ``length`` items, each side uniform over its own set.

    Sequence ``i`` is the first ``length`` items of blocks ``j = 0, 1, ...`` of
    :data:`BLOCK_LEN` items; block ``j`` draws ``rng.integers(0, [nx, ny, nz], size=(64, 3))``
    with ``rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, i, j])))``
    and maps the indices through ``sides_x``, ``sides_y``, ``sides_z``. Blocks let
    :meth:`prefix` draw an episode's first items only (most bins close long before ``length``).
    If ``spec`` is given, the largest possible item is checked to fit an empty container (so
    every item does).
    """

    BLOCK_LEN = 64

    def __init__(
        self,
        sides_x: tuple[int, ...],
        sides_y: tuple[int, ...],
        sides_z: tuple[int, ...],
        seed: int,
        length: int,
        name: str = "uniform",
        spec: ContainerSpec | None = None,
    ) -> None:
        self.name = str(name)
        self.sides_x = _check_sides(sides_x, "x", self.name)
        self.sides_y = _check_sides(sides_y, "y", self.name)
        self.sides_z = _check_sides(sides_z, "z", self.name)
        seed = _check_seed(seed, self.name)
        if (
            isinstance(length, (bool, np.bool_))
            or not isinstance(length, numbers.Integral)
            or int(length) < 1
        ):
            raise ItemError(f"{self.name}: length must be an integer >= 1, got {length!r}")
        self.seed = int(seed)
        self.length = int(length)
        self.num_sequences = None
        self.max_len = self.length
        self._tables = [np.asarray(s, dtype=np.int32) for s in (self.sides_x, self.sides_y, self.sides_z)]
        self._counts = np.array([len(s) for s in self._tables], dtype=np.int64)
        if spec is not None:
            biggest = (max(self.sides_x), max(self.sides_y), max(self.sides_z))
            _check_item(list(biggest), spec, f"{self.name}: largest item")

    def reseeded(self, seed: int) -> UniformItemGenerator:
        return UniformItemGenerator(
            self.sides_x, self.sides_y, self.sides_z, seed=seed, length=self.length, name=self.name
        )

    def sequence(self, index: int) -> np.ndarray:
        return self.prefix(index, self.length)

    def prefix(self, index: int, n: int) -> np.ndarray:
        index = _check_index(index, self.name)
        n = min(int(n), self.length)
        num_blocks = -(-n // self.BLOCK_LEN)
        picks = np.concatenate(
            [
                np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, index, j]))).integers(
                    0, self._counts, size=(self.BLOCK_LEN, 3)
                )
                for j in range(num_blocks)
            ]
        )[:n]
        out = np.empty((n, 3), dtype=np.int32)
        for axis in range(3):
            out[:, axis] = self._tables[axis][picks[:, axis]]
        return out


#: Orders of :class:`CutItemGenerator` (Zhao et al. 2021, section "Data"): ``layer`` is their
#: CUT-1 (the pieces by the height of their bottom face, ties in the order their layer cut makes
#: them); ``height`` the same with ties in random order; ``height-stable`` with ties in the cut
#: tree's order (the lower half of each cut first); ``stack`` their CUT-2 (a piece comes only
#: once every piece under it has come; a random one of those).
CUT_ORDERS = ("layer", "height", "height-stable", "stack")


def _check_cut_sides(value: Any, name: str, what: str) -> tuple[int, int, int]:
    values = [value] * 3 if isinstance(value, numbers.Integral) and not isinstance(value, bool) else value
    try:
        sides = tuple(values)
    except TypeError:
        sides = ()
    if len(sides) != 3 or not all(
        isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) and int(v) > 0 for v in sides
    ):
        raise ItemError(f"{name}: {what} must be a positive int or 3 positive ints, got {_short_repr(value)}")
    return tuple(int(v) for v in sides)


def _split(box: tuple[int, ...], axis: int, cut: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Box ``[x, y, z, l, w, h]`` cut ``cut`` cells from its low end on ``axis``: (lower, upper)."""
    first, second = list(box), list(box)
    first[3 + axis] = cut
    second[axis] += cut
    second[3 + axis] = box[3 + axis] - cut
    return tuple(first), tuple(second)


class CutItemGenerator(SeededGenerator):
    """Unlimited seeded sequences of the pieces of a full container cut into boxes.

    Zhao et al. 2021's CUT-1 / CUT-2 data (their ``envs/bpp0/mdCreator.py`` and
    ``cutCreator.py``, re-implemented): the container is cut recursively, and every piece that
    is longer than ``max_side`` on some axis is split on one of those axes (chosen uniformly) at
    a uniform position that leaves both halves at least ``min_side`` long, until every side lies
    in ``[min_side, max_side]``. The pieces' volumes sum to the container's, so a perfect packing
    exists. ``order`` sorts them:

    - ``layer`` (CUT-1, their ``MDlayerBoxCreator``): the cut works through a list of the
      pieces still too long, front to back and round after round. A cut position is drawn
      uniformly along the whole side and a draw that leaves a half shorter than ``min_side``
      is refused (the piece waits for the next visit, and draws its axis again). Pieces come
      out in the order the cut finishes them (the halves of a cut together when both are short
      enough), then sorted by the height of their bottom face with ties kept in that order.
      The refusals favour the longer axes, so the cut itself differs a little from the other
      orders'. This is the order
      that matches their test file ``cut_1.jsonl``: ``grid-flat`` (32 ``corners`` candidates)
      packs 71.4 % of 2,000 ``layer`` sequences and of the file's first 2,000, 67.7 % of
      ``height``'s and 76.3 % of ``height-stable``'s (``python benchmarks/cut_orders.py``);
    - ``height``: by the height of their bottom face, ties in random order;
    - ``height-stable``: the same, ties in the cut's order (the leaves of the cut tree from the
      lower half of each cut to the upper): pieces cut from one block come together;
    - ``stack`` (CUT-2): repeatedly a random piece among those whose whole bottom face rests
      on the floor or on pieces already sent.

    Sequence ``i`` uses ``np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed,
    i])))``. :meth:`pieces` gives the positions too (the packing the pieces came from). No piece
    is rotated. A sequence ends with its last piece (the env then ends the episode).
    """

    def __init__(
        self,
        container_dims: tuple[int, int, int],
        min_side: int | tuple[int, int, int],
        max_side: int | tuple[int, int, int],
        order: str,
        seed: int,
        name: str = "cut",
        spec: ContainerSpec | None = None,
    ) -> None:
        self.name = str(name)
        self.container_dims = _check_cut_sides(container_dims, self.name, "container_dims")
        self.min_side = _check_cut_sides(min_side, self.name, "min_side")
        self.max_side = _check_cut_sides(max_side, self.name, "max_side")
        if order not in CUT_ORDERS:
            raise ItemError(f"{self.name}: order must be one of {', '.join(CUT_ORDERS)}, got {order!r}")
        self.order = order
        for axis, (dim, lo, hi) in enumerate(zip(self.container_dims, self.min_side, self.max_side)):
            if dim < lo or (dim > hi and hi < 2 * lo - 1):
                # a side longer than hi must split into two sides >= lo: hi + 1 >= 2 lo
                raise ItemError(
                    f"{self.name}: axis {axis}: cannot cut {dim} into sides in [{lo}, {hi}] "
                    f"(needs container side >= min_side, and max_side >= 2 * min_side - 1 to cut it)"
                )
        self.seed = _check_seed(seed, self.name)
        self.num_sequences = None
        L, W, H = self.container_dims
        self.max_len = (L * W * H) // int(np.prod(self.min_side))
        if spec is not None:
            biggest = [min(d, hi) for d, hi in zip(self.container_dims, self.max_side)]
            _check_item(biggest, spec, f"{self.name}: largest item")

    def reseeded(self, seed: int) -> CutItemGenerator:
        return CutItemGenerator(
            self.container_dims, self.min_side, self.max_side, self.order, seed=seed, name=self.name
        )

    def pieces(self, index: int) -> np.ndarray:
        """Sequence ``index`` with its cut positions: ``(n, 6)`` int32 rows ``[x, y, z, l, w, h]``."""
        index = _check_index(index, self.name)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, index])))
        if self.order == "layer":
            boxes = self._layer_cut(rng)
            return boxes[np.argsort(boxes[:, 2], kind="stable")]
        lo, hi = self.min_side, self.max_side
        todo = [(0, 0, 0, *self.container_dims)]
        done: list[tuple[int, ...]] = []
        while todo:
            box = todo.pop()
            long_axes = [a for a in range(3) if box[3 + a] > hi[a]]
            if not long_axes:
                done.append(box)
                continue
            a = long_axes[int(rng.integers(len(long_axes)))]
            side = box[3 + a]
            cut = int(rng.integers(lo[a], side - lo[a] + 1))
            first, second = _split(box, a, cut)
            todo += [second, first]
        boxes = np.array(done, dtype=np.int32)  # the leaves of the cut tree, lower halves first
        if self.order != "height-stable":
            boxes = boxes[rng.permutation(len(boxes))]
        if self.order == "stack":
            return self._stack_order(boxes, rng)
        return boxes[np.argsort(boxes[:, 2], kind="stable")]

    def _layer_cut(self, rng: np.random.Generator) -> np.ndarray:
        """The pieces of the ``layer`` cut, ``(n, 6)`` rows in the order the cut finishes them."""
        lo, hi = self.min_side, self.max_side
        container = (0, 0, 0, *self.container_dims)
        if all(d <= h for d, h in zip(self.container_dims, hi)):
            return np.array([container], dtype=np.int32)
        todo = [container]  # pieces still too long on some axis
        done: list[tuple[int, ...]] = []
        while todo:  # a round: the list front to back; halves still too long join its end
            i = 0
            while i < len(todo):
                box = todo[i]
                long_axes = [a for a in range(3) if box[3 + a] > hi[a]]
                a = long_axes[int(rng.integers(len(long_axes)))]
                side = box[3 + a]
                cut = int(rng.integers(1, side + 1))
                if lo[a] <= cut <= side - lo[a]:
                    del todo[i]
                    for half in _split(box, a, cut):
                        fits = all(half[3 + k] <= hi[k] for k in range(3))
                        (done if fits else todo).append(half)
                # skip one: after a cut, the next piece moved into slot i (their loop, which
                # iterates over the list it removes from, does the same)
                i += 1
        return np.array(done, dtype=np.int32)

    @staticmethod
    def _stack_order(boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``boxes`` in a random order in which each one comes after all the boxes it rests on."""
        x, y, z, l, w, h = boxes.T[:, :, None]  # (n, 1) each; [k, j] compares box k with box j
        rests_on = (
            (z == (boxes[:, 2] + boxes[:, 5])[None])
            & (x < (boxes[:, 0] + boxes[:, 3])[None])
            & (boxes[:, 0][None] < x + l)
            & (y < (boxes[:, 1] + boxes[:, 4])[None])
            & (boxes[:, 1][None] < y + w)
        )  # (n, n): box k rests on box j
        waiting = rests_on.sum(axis=1)
        sent = np.zeros(len(boxes), dtype=bool)
        out = []
        for _ in range(len(boxes)):
            ready = np.flatnonzero((waiting == 0) & ~sent)  # never empty: the lowest box is ready
            k = int(ready[rng.integers(len(ready))])
            sent[k] = True
            waiting -= rests_on[:, k]
            out.append(k)
        return boxes[out]

    def sequence(self, index: int) -> np.ndarray:
        return np.ascontiguousarray(self.pieces(index)[:, 3:])


class MixedGenerator(SeededGenerator):
    """Interleaves ``k >= 2`` seeded generators: sequence ``i`` is part ``i % k``'s sequence
    ``i // k``, so any ``k`` consecutive episodes hold one of each part.

    Part ``j`` runs with seed ``SeedSequence([seed, j]).generate_state(1)[0]`` (the parts never
    share a random stream, even when they are the same generator); :meth:`reseeded` reseeds
    them all that way.
    """

    def __init__(self, parts: list[SeededGenerator], seed: int, name: str = "mix") -> None:
        self.name = str(name)
        parts = list(parts)
        if len(parts) < 2 or not all(isinstance(p, SeededGenerator) for p in parts):
            raise ItemError(f"{self.name}: a mix needs two or more seeded generators, got {parts!r}")
        self.seed = _check_seed(seed, self.name)
        self.parts = [p.reseeded(self.part_seed(self.seed, j)) for j, p in enumerate(parts)]
        self.num_sequences = None
        self.max_len = max(p.max_len for p in self.parts)

    @staticmethod
    def part_seed(seed: int, j: int) -> int:
        """The seed of part ``j`` of a mix seeded with ``seed``."""
        return int(np.random.SeedSequence([seed, j]).generate_state(1)[0])

    def reseeded(self, seed: int) -> MixedGenerator:
        return MixedGenerator(self.parts, seed=seed, name=self.name)

    def _part(self, index: int) -> tuple[SeededGenerator, int]:
        """The part that holds sequence ``index`` of the mix, and its index there."""
        index = _check_index(index, self.name)
        return self.parts[index % len(self.parts)], index // len(self.parts)

    def sequence(self, index: int) -> np.ndarray:
        part, i = self._part(index)
        return part.sequence(i)

    def prefix(self, index: int, n: int) -> np.ndarray:
        part, i = self._part(index)
        return part.prefix(i, n)


class _Packed:
    """The kept sequences of an item file, one after another in one ``(N, 3)`` int32 array
    (grown by doubling), with the end of each; sequences outside ``lo..hi`` are not kept."""

    #: items gathered before they are copied into the array together
    CHUNK = 1 << 13

    def __init__(self, lo: int, hi: float) -> None:
        self.lo, self.hi = lo, hi
        self.items = np.empty((1024, 3), dtype=np.int32)
        self.stored = 0  # rows of ``items`` in use
        self.size = 0  # items added, stored or pending
        self.pending: list[np.ndarray] = []
        self.ends = array("q")

    def wants(self, index: int) -> bool:
        return self.lo <= index <= self.hi

    def _flush(self) -> None:
        if not self.pending:
            return
        rows = self.pending[0] if len(self.pending) == 1 else np.concatenate(self.pending)
        self.pending = []
        need = self.stored + len(rows)
        if need > len(self.items):
            self.items.resize((max(need, 2 * len(self.items)), 3), refcheck=False)
        self.items[self.stored : need] = rows
        self.stored = need

    def extend(self, rows: Any) -> None:
        """Append items (an ``(n, 3)`` array or a list of triples) to the current sequence."""
        rows = np.asarray(rows, dtype=np.int32).reshape(-1, 3)
        self.pending.append(rows)
        self.size += len(rows)
        if self.size - self.stored >= self.CHUNK:
            self._flush()

    def end_sequence(self) -> None:
        self.ends.append(self.size)

    def add(self, index: int, seq: Any) -> None:
        """Keep sequence ``index`` if it is wanted."""
        if self.wants(index):
            self.extend(seq)
            self.end_sequence()

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """The items (trimmed, read-only) and the end of each kept sequence."""
        self._flush()
        self.items.resize((self.size, 3), refcheck=False)
        self.items.setflags(write=False)
        ends = np.frombuffer(self.ends, dtype=np.int64) if self.ends else np.zeros(0, dtype=np.int64)
        return self.items, ends


def _wanted(first: Any, last: Any, limit: int | None) -> tuple[int, float]:
    """The range of sequences to keep while reading, before the file's length is known (bad
    ``first`` / ``last`` keep nothing: :func:`_check_range` refuses them after the reading)."""

    def ok(v: Any) -> bool:
        return v is None or (
            not isinstance(v, (bool, np.bool_)) and isinstance(v, numbers.Integral) and int(v) >= 0
        )

    if not (ok(first) and ok(last)):
        return 1, 0
    lo = 0 if first is None else int(first)
    hi: float = math.inf if last is None else int(last)
    if limit is not None:
        hi = min(hi, lo + limit - 1)
    return lo, hi


class FileItemSource(ItemSource):
    """Sequences loaded from a ``.jsonl``, ``.csv`` or ``.pt`` file (see the module docstring).

    Every sequence of the file is read and validated against ``spec`` at construction, one
    line (``.csv``: one row) at a time; only the kept ones stay in memory, packed in one
    ``(N, 3)`` int32 array. ``first`` and ``last`` (0-based, inclusive) keep a range, and
    ``limit`` at most that many sequences of it (``tibin eval --episodes``); kept sequences keep
    their original indices.

    Attributes:
        path: the file.
        total_sequences: sequences in the file; ``num_sequences``: sequences kept.
        first, last: the kept range.
    """

    def __init__(
        self,
        path: str | Path,
        spec: ContainerSpec,
        first: int | None = None,
        last: int | None = None,
        limit: int | None = None,
    ) -> None:
        if not isinstance(spec, ContainerSpec):
            raise TypeError(f"spec must be a ContainerSpec, got {type(spec).__name__}")
        self.path = Path(path)
        self.spec = spec
        self.name = self.path.name
        label = str(path)
        suffix = self.path.suffix.lower()
        if suffix not in FILE_SUFFIXES:
            raise ItemError(
                f"{label}: unknown item file format {self.path.suffix or '(no suffix)'!r}; "
                f"use one of {', '.join(FILE_SUFFIXES)}"
            )
        if not self.path.exists():
            raise ItemError(f"{label}: no such file")
        if not self.path.is_file():
            raise ItemError(f"{label}: not a regular file")
        try:
            size = self.path.stat().st_size
        except OSError as exc:
            raise ItemError(f"{label}: cannot read: {exc.strerror or exc}") from None
        if size == 0:
            raise ItemError(f"{label}: file is empty")
        if limit is not None and (
            isinstance(limit, (bool, np.bool_)) or not isinstance(limit, numbers.Integral) or int(limit) < 1
        ):
            raise ItemError(f"{label}: limit must be an integer >= 1, got {limit!r}")
        limit = None if limit is None else int(limit)
        store = _Packed(*_wanted(first, last, limit))
        if suffix == ".jsonl":
            total = _load_jsonl(self.path, label, spec, store)
        elif suffix == ".csv":
            total = _load_csv(self.path, label, spec, store)
        else:
            sequences = _load_pt(self.path, label, spec)
            total = len(sequences)
            for k, seq in enumerate(sequences):
                store.add(k, seq)
            del sequences
        self.total_sequences = total
        self.first, self.last = _check_range(first, last, self.total_sequences, label)
        if limit is not None:
            self.last = min(self.last, self.first + limit - 1)
        self._items, self._ends = store.finish()
        self.num_sequences = self.last - self.first + 1
        if len(self._ends) != self.num_sequences:  # pragma: no cover - a bug, not bad input
            raise AssertionError(f"{label}: kept {len(self._ends)} sequences, not {self.num_sequences}")
        self.max_len = int(np.diff(self._ends, prepend=0).max())

    def indices(self) -> list[int]:
        """The kept original 0-based indices, ``first..last``."""
        return list(range(self.first, self.last + 1))

    def _bounds(self, index: int) -> tuple[int, int]:
        index = _check_index(index, self.name)
        if not self.first <= index <= self.last:
            raise IndexError(
                f"{self.name}: sequence index {index} is out of range; this source holds "
                f"{self.first}..{self.last} (file has {self.total_sequences})"
            )
        j = index - self.first
        return (int(self._ends[j - 1]) if j else 0), int(self._ends[j])

    def sequence(self, index: int) -> np.ndarray:
        start, end = self._bounds(index)
        return self._items[start:end].copy()

    def prefix(self, index: int, n: int) -> np.ndarray:
        start, end = self._bounds(index)
        return self._items[start : min(end, start + max(0, int(n)))].copy()


def _check_range(first: Any, last: Any, total: int, label: str) -> tuple[int, int]:
    def as_index(value: Any, what: str, default: int) -> int:
        if value is None:
            return default
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or int(value) < 0:
            raise ItemError(f"{label}: {what} must be an integer >= 0, got {value!r}")
        return int(value)

    lo = as_index(first, "first", 0)
    hi = as_index(last, "last", total - 1)
    if lo >= total:
        raise ItemError(
            f"{label}: first={lo} is past the end (the file has {total} sequences, 0..{total - 1})"
        )
    if hi >= total:
        raise ItemError(
            f"{label}: last={hi} is past the end (the file has {total} sequences, 0..{total - 1})"
        )
    if lo > hi:
        raise ItemError(f"{label}: first={lo} is after last={hi}")
    return lo, hi


#: bytes read at a time by :func:`_text_lines`
_READ_BYTES = 1 << 18


def _text_lines(path: Path, label: str) -> Iterator[str]:
    """The lines of the UTF-8 text file ``path``, one at a time, cut exactly as
    ``text.splitlines()`` cuts the whole text (``\\n``, ``\\r\\n``, ``\\r`` and the other
    Unicode line breaks) but without reading the whole file."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise ItemError(f"{label}: cannot read: {exc.strerror or exc}") from None
    with f:
        offset = 0  # of ``block`` in the file
        pieces: list[bytes] = []  # the start of a line longer than one read
        while True:
            try:
                chunk = f.read(_READ_BYTES)
            except OSError as exc:
                raise ItemError(f"{label}: cannot read: {exc.strerror or exc}") from None
            if chunk:
                # cut after the last b"\n": no UTF-8 character and no "\r\n" spans the cut
                cut = chunk.rfind(b"\n") + 1
                if not cut:
                    pieces.append(chunk)
                    continue
                block = b"".join([*pieces, chunk[:cut]])
                pieces = [chunk[cut:]] if cut < len(chunk) else []
            else:
                block = b"".join(pieces)
                pieces = []
                if not block:
                    return
            try:
                text = block.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise ItemError(f"{label}: not a UTF-8 text file (byte {offset + exc.start})") from None
            offset += len(block)
            del block
            yield from text.splitlines()
            if not chunk:
                return


def _load_jsonl(path: Path, label: str, spec: ContainerSpec, store: _Packed) -> int:
    """Validate every line, keep the wanted sequences in ``store``; the number of sequences."""
    total = 0
    blank = None  # the first blank line after the last sequence seen
    for number, line in enumerate(_text_lines(path, label), start=1):
        if not line.strip():
            if blank is None:
                blank = number
            continue
        if blank is not None:
            raise ItemError(
                f"{label} line {blank}: blank line (each line is one sequence; blank lines are only "
                "allowed at the end)"
            )
        where = f"{label} line {number}"
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ItemError(f"{where}: malformed JSON: {exc.msg} (column {exc.colno})") from None
        except RecursionError:
            raise ItemError(f"{where}: malformed JSON: nested too deeply") from None
        except ValueError as exc:  # e.g. an integer of more than 4300 digits
            raise ItemError(f"{where}: malformed JSON: {exc}") from None
        store.add(number - 1, validate_items(data, spec, where))
        del data
        total = number
    if total == 0:
        raise ItemError(f"{label}: no sequences (only blank lines)")
    return total


def _parse_number(text: str) -> int | float | None:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return None


#: CSV rows validated before they are moved into the packed array
_CSV_CHUNK = 4096


def _load_csv(path: Path, label: str, spec: ContainerSpec, store: _Packed) -> int:
    """Validate every row of the one sequence of a CSV file, keep it in ``store`` if wanted;
    returns 1 (the number of sequences)."""
    keep = store.wants(0)
    rows: list[tuple[int, int, int]] = []
    count = 0
    seen_first = False
    for number, line in enumerate(_text_lines(path, label), start=1):
        if not line.strip():
            continue
        try:
            fields = [f.strip() for f in next(csv.reader([line]))]
        except csv.Error as exc:
            raise ItemError(f"{label} line {number}: malformed CSV: {exc}") from None
        numbers_ = [_parse_number(f) for f in fields]
        if not seen_first:
            seen_first = True
            if all(v is None for v in numbers_):
                continue  # header row
        where = f"{label} line {number}"
        if len(fields) != 3:
            raise ItemError(
                f"{where}, item {count}: expected 3 fields l,w,h, got {len(fields)}: {_short_repr(line)}"
            )
        for text, value in zip(fields, numbers_):
            if value is None:
                raise ItemError(f"{where}, item {count}: {text!r} is not a number")
        item = _check_item(numbers_, spec, where, count)
        count += 1
        if keep:
            rows.append(item)
            if len(rows) >= _CSV_CHUNK:
                store.extend(rows)
                rows.clear()
    if not count:
        raise ItemError(f"{label}: no items (a CSV file holds one sequence, one l,w,h row per item)")
    if keep:
        store.extend(rows)
        store.end_sequence()
    return 1


def _numpy_safe_globals() -> list:
    """What ``weights_only=True`` may rebuild besides tensors: numpy arrays and scalars of
    numeric dtypes (their pickles name these functions and classes; none runs code from the
    file). Files written with numpy 1.x name ``numpy.core``, numpy 2 names ``numpy._core``."""
    core = np._core if hasattr(np, "_core") else np.core
    allowed: list = [np.ndarray, np.dtype]
    for name in ("_reconstruct", "scalar"):
        fn = getattr(core.multiarray, name)
        allowed += [fn, (fn, f"numpy.core.multiarray.{name}"), (fn, f"numpy._core.multiarray.{name}")]
    for code in "?bBhHiIlLqQefdg":  # bool, integer and float dtypes (never object)
        allowed.append(type(np.dtype(code)))
    return allowed


def _load_pt(path: Path, label: str, spec: ContainerSpec) -> list[np.ndarray]:
    try:
        import torch
    except ImportError:
        raise ItemError(f"{label}: reading .pt files needs torch, which is not installed") from None

    def failure(exc: BaseException) -> ItemError:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return ItemError(f"{label}: cannot read torch file: {type(exc).__name__}: {first_line}")

    try:
        with torch.serialization.safe_globals(_numpy_safe_globals()):
            data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ItemError(
            f"{label}: holds objects other than tensors, numpy arrays and plain lists: refused "
            "(loading it could run code from the file)"
        ) from None
    except Exception as exc:  # any failure of a pickle means a bad file
        raise failure(exc) from None
    if hasattr(data, "shape"):
        if len(data.shape) != 3 or data.shape[-1] != 3:
            raise ItemError(f"{label}: expected a tensor of shape (N, n, 3), got shape {tuple(data.shape)}")
    data = _plain(data)
    if not isinstance(data, (list, tuple)):
        raise ItemError(
            f"{label}: expected a list of sequences or an (N, n, 3) tensor, got {type(data).__name__}"
        )
    if len(data) == 0:
        raise ItemError(f"{label}: no sequences")
    return [validate_items(seq, spec, f"{label} sequence {k}") for k, seq in enumerate(data)]


#: the generators a :class:`Preset` can name
PRESET_GENERATORS = ("uniform", "cut", "mix")


@dataclass(frozen=True)
class Preset:
    """A named setting: container, placement rules and the item size sets of its generator."""

    name: str
    container_dims: tuple[int, int, int]
    support_rule: str
    allow_rotation: bool
    sides_x: tuple[int, ...]
    sides_y: tuple[int, ...]
    sides_z: tuple[int, ...]
    description: str
    source_note: str
    generator: str = "uniform"
    """``uniform`` (:class:`UniformItemGenerator` over the side sets) or ``cut``
    (:class:`CutItemGenerator`: the container cut into sides from ``min(sides)`` to
    ``max(sides)`` per axis, sent in ``cut_order``)"""
    cut_order: str | None = None
    """the order of the pieces of a ``cut`` generator, one of :data:`CUT_ORDERS`"""
    mix: tuple[str, ...] = ()
    """the presets a ``mix`` interleaves (:class:`MixedGenerator`; see :func:`get_preset`)"""

    def __post_init__(self):
        if self.generator not in PRESET_GENERATORS:
            raise ValueError(f"generator must be one of {PRESET_GENERATORS}, got {self.generator!r}")
        if (self.generator == "mix") != bool(self.mix):
            raise ValueError(f"mix must name two or more presets for a mix, else be empty; got {self.mix!r}")
        if (self.generator == "cut") != (self.cut_order in CUT_ORDERS):
            raise ValueError(
                f"cut_order must be one of {CUT_ORDERS} for a cut, else None; got {self.cut_order!r}"
            )

    def spec(self, max_eps: int = 256) -> ContainerSpec:
        """The preset's :class:`ContainerSpec`."""
        return ContainerSpec(
            container_dims=self.container_dims,
            support_rule=self.support_rule,
            allow_rotation=self.allow_rotation,
            max_eps=max_eps,
        )

    @property
    def min_item_volume(self) -> int:
        return min(self.sides_x) * min(self.sides_y) * min(self.sides_z)

    @property
    def sequence_length(self) -> int:
        """The generator's sequence length: ``volume // min_item_volume + 1`` (more than any bin
        can take) for ``uniform``; at most ``volume // min_item_volume`` for a cut."""
        if self.generator == "mix":
            return max(get_preset(name).sequence_length for name in self.mix)
        L, W, H = self.container_dims
        return (L * W * H) // self.min_item_volume + (self.generator == "uniform")

    def make_source(self, seed: int, spec: ContainerSpec | None = None) -> SeededGenerator:
        """The preset's seeded generator (items checked to fit ``spec``, default the preset's)."""
        spec = spec if spec is not None else self.spec()
        if self.generator == "mix":
            parts = [get_preset(name).make_source(0, spec=spec) for name in self.mix]
            return MixedGenerator(parts, seed=seed, name=self.name)
        if self.generator == "cut":
            sides = (self.sides_x, self.sides_y, self.sides_z)
            return CutItemGenerator(
                self.container_dims,
                min_side=tuple(min(s) for s in sides),
                max_side=tuple(max(s) for s in sides),
                order=self.cut_order,
                seed=seed,
                name=self.name,
                spec=spec,
            )
        return UniformItemGenerator(
            self.sides_x,
            self.sides_y,
            self.sides_z,
            seed=seed,
            length=self.sequence_length,
            name=self.name,
            spec=spec,
        )


#: the Zhao 2021 RS setting; its CUT-1 / CUT-2 presets differ only in the generator
_ZHAO2021_RS = Preset(
    name="zhao2021",
    container_dims=(10, 10, 10),
    support_rule="drl2021",
    allow_rotation=False,
    sides_x=tuple(range(2, 6)),
    sides_y=tuple(range(2, 6)),
    sides_z=tuple(range(2, 6)),
    description=(
        "Zhao et al. 2021 random sequences (RS): 10x10x10 bin, sides in {2..5} (64 types), "
        "their stability rule, no rotation."
    ),
    source_note="Zhao et al., Online 3D Bin Packing with Constrained Deep Reinforcement "
    "Learning, AAAI 2021 (RS setting); test sets in shared/benchmarks/zhao2021/",
)

PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            name="paper-m1",
            container_dims=(40, 30, 20),
            support_rule="partial",
            allow_rotation=True,
            sides_x=(2, 3, 4, 5),
            sides_y=(2, 3, 4, 5),
            sides_z=(2, 3, 4, 5),
            description=(
                "HHPPO paper, Model 1: 400x300x200 cm container at 10 cm cells, sides uniform in "
                "{2..5} cells on every axis. Reconstruction: the paper's Table 2 did not survive; "
                "chosen so that ~455 items fill ~83 %."
            ),
            source_note="container: paper Table 1; item sizes: reconstruction (paper Table 2 lost)",
        ),
        Preset(
            name="paper-m2",
            container_dims=(40, 30, 20),
            support_rule="partial",
            allow_rotation=True,
            sides_x=tuple(range(4, 11)),
            sides_y=tuple(range(4, 11)),
            sides_z=tuple(range(2, 7)),
            description=(
                "HHPPO paper, Model 2: same container, l, w in {4..10}, h in {2..6} cells. "
                "Reconstruction of the lost Table 5, chosen so that ~80 items fill ~65 %."
            ),
            source_note="container: paper Table 1; item sizes: reconstruction (paper Table 5 lost)",
        ),
        Preset(
            name="pct",
            container_dims=(10, 10, 10),
            support_rule="partial",
            allow_rotation=True,
            sides_x=tuple(range(1, 6)),
            sides_y=tuple(range(1, 6)),
            sides_z=tuple(range(1, 6)),
            description=(
                "PCT setting 1: 10x10x10 bin, sides in {1..5} (125 types), stability, 2 orientations."
            ),
            source_note="Zhao, Yu, Xu, Learning Efficient Online 3D Bin Packing on Packing "
            "Configuration Trees, ICLR 2022 (setting 1)",
        ),
        _ZHAO2021_RS,
        *(
            replace(
                _ZHAO2021_RS,
                name=f"zhao2021-cut{k}",
                description=(
                    f"Zhao et al. 2021 CUT-{k}: a 10x10x10 bin cut into sides in {{2..5}}, the pieces "
                    + ("by the height of their bottom" if k == 1 else "in a stacking order")
                    + " (100 % is possible); their stability rule, no rotation."
                ),
                source_note="Zhao et al., Online 3D Bin Packing with Constrained Deep Reinforcement "
                f"Learning, AAAI 2021 (CUT-{k} setting); test set shared/benchmarks/zhao2021/cut_{k}.jsonl",
                generator="cut",
                cut_order=order,
            )
            for k, order in ((1, "layer"), (2, "stack"))
        ),
    )
}


def get_preset(name: str) -> Preset:
    """The preset called ``name`` (ItemError naming the choices if there is none).

    ``"a+b"`` (two or more names joined by ``+``) is the mix of presets ``a`` and ``b``: their
    container, support rule and rotation (which must agree), their side sets joined, and a
    :class:`MixedGenerator` of their generators (episode ``i`` from part ``i % k``).
    """
    if isinstance(name, str) and "+" in name:
        return _mixed_preset(name)
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ItemError(f"unknown preset {name!r}; choose one of {', '.join(sorted(PRESETS))}") from None


def _mixed_preset(name: str) -> Preset:
    names = name.split("+")
    if len(names) != len(set(names)):
        raise ItemError(f"preset mix {name!r} names a preset twice")
    parts = []
    for part in names:
        if part not in PRESETS:
            raise ItemError(
                f"preset mix {name!r}: unknown preset {part!r}; choose from {', '.join(sorted(PRESETS))}"
            )
        parts.append(PRESETS[part])
    first = parts[0]
    for p in parts[1:]:
        for key in ("container_dims", "support_rule", "allow_rotation"):
            if getattr(p, key) != getattr(first, key):
                raise ItemError(
                    f"preset mix {name!r}: {first.name} and {p.name} differ in {key} "
                    f"({getattr(first, key)} vs {getattr(p, key)}); only presets of one setting mix"
                )

    def joined(axis: str) -> tuple[int, ...]:
        return tuple(sorted({s for p in parts for s in getattr(p, f"sides_{axis}")}))

    return Preset(
        name=name,
        container_dims=first.container_dims,
        support_rule=first.support_rule,
        allow_rotation=first.allow_rotation,
        sides_x=joined("x"),
        sides_y=joined("y"),
        sides_z=joined("z"),
        description=f"a mix of {', '.join(names)}: episode i from preset i % {len(names)} of that list",
        source_note="; ".join(p.source_note for p in parts),
        generator="mix",
        mix=tuple(names),
    )


def is_preset(name: Any) -> bool:
    """Whether ``name`` names a preset or a ``+`` mix of presets (see :func:`get_preset`)."""
    return isinstance(name, str) and (
        name in PRESETS or ("+" in name and all(n in PRESETS for n in name.split("+")))
    )


def load_source(
    path_or_preset: str | Path,
    spec_or_none: ContainerSpec | None,
    seed: int = 0,
    first: int | None = None,
    last: int | None = None,
) -> ItemSource:
    """A preset's generator (seeded with ``seed``) or a :class:`FileItemSource` for a path.

    For a preset, ``spec_or_none`` (if given) is the container its items are checked against,
    and ``first`` / ``last`` must be None (they select lines of a file). A path needs a spec.
    """
    text = str(path_or_preset)
    if is_preset(text):
        if first is not None or last is not None:
            raise ItemError(f"preset {text!r}: first/last select sequences of an item file, not of a preset")
        return get_preset(text).make_source(seed, spec=spec_or_none)
    path = Path(text)
    if path.suffix.lower() not in FILE_SUFFIXES and not path.exists():
        raise ItemError(
            f"{text!r} is neither a preset ({', '.join(sorted(PRESETS))}) nor an item file "
            f"({', '.join(FILE_SUFFIXES)})"
        )
    if spec_or_none is None:
        raise ItemError(f"{text}: an item file needs a container spec to validate its items against")
    return FileItemSource(path, spec_or_none, first=first, last=last)
