"""Item files: :class:`FileItemSource` and the ``.jsonl`` / ``.csv`` / ``.pt`` readers.

A file's sequences are validated at once line by line (row by row for ``.csv``) without
holding the file in memory (:func:`_text_lines` reads blocks of :data:`_READ_BYTES`), so a bad
file fails at once with the file, line and item named; only the selected sequences are kept,
packed in one ``int32`` array (:class:`_Packed`), their masses (when the file gives them) in a
parallel ``float64`` array.

File formats (chosen by the suffix, case-insensitive)
-----------------------------------------------------
``.jsonl``: one sequence per line, a JSON list of ``[l, w, h]``; sequence ``i`` is line
``i + 1`` (the 0-based line number is the index). Blank lines are allowed only at the end of
the file::

    [[2, 3, 4], [5, 5, 2]]
    [[3, 3, 3]]

or, with each box's mass in kg as a 4th value, ``[l, w, h, mass_kg]``::

    [[2, 3, 4, 1.5], [5, 5, 2, 0.25]]
    [[3, 3, 3, 2]]

``.csv``: one sequence per file (index 0), one item ``l,w,h`` per row, with an optional header
row (a first row none of whose fields is a number). Blank rows are skipped::

    l,w,h
    2,3,4
    5,5,2

or, with masses, rows ``l,w,h,mass_kg`` (a header of 3 or 4 fields says which the rows are)::

    l,w,h,mass_kg
    2,3,4,1.5
    5,5,2,0.25

``.pt``: the torch pickles of Zhao et al. 2021 (``Online-3D-BPP-DRL/dataset/*.pt``) and PCT:
a list of sequences (each a list of ``[x, y, z]`` or an ``(n, 3)`` tensor), or one tensor of
shape ``(N, n, 3)``; numpy arrays of numbers are accepted in place of tensors. Read with
``torch.load(path, weights_only=True)`` only (numpy's array classes allowed), so loading a file
never runs code from it: a pickle of anything else is refused with one line. Errors name
``sequence K, item J`` (both 0-based). Items of 4 values (an ``(n, 4)`` tensor, or one
``(N, n, 4)`` tensor) are ``[l, w, h, mass_kg]``, as in the text formats.

Masses
------
Boxes have uniform density unless the file gives a mass: then *every* item of the file has one
(an item without one in a file with masses, or the other way round, is refused with one line
naming the file, line and item: ``f.jsonl line 3, item 2: [1, 2, 3]: no mass, unlike line 1
(every item of a file has a mass or none has)``). A mass is a finite real number of kg,
``> 0`` and at most :data:`~tibin.items.validation.MAX_MASS_KG` (``1e4``); booleans, strings,
NaN, infinities, 0 and negatives are refused the same way. Sizes are stored exactly as without
masses (the engine sees the same ``(n, 3)`` arrays); :meth:`FileItemSource.masses` gives a
sequence's masses (None for a file without them).

``FileItemSource(path, spec, first, last)`` keeps sequences ``first..last`` (0-based,
inclusive) under their *original* indices: ``sequence(5)`` is line 6 of a ``.jsonl`` file
whatever ``first`` is; :meth:`FileItemSource.indices` lists the indices kept.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import numbers
from array import array
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tibin._io import load_weights_only
from tibin.types import ContainerSpec

from .sources import ItemSource, _check_index
from .validation import (
    _ALL_OR_NONE,
    ItemError,
    _check_item,
    _check_mass,
    _plain,
    _short_repr,
    validate_massed_items,
)

__all__ = ["FILE_SUFFIXES", "FileItemSource"]

FILE_SUFFIXES = (".jsonl", ".csv", ".pt")


class _Packed:
    """The kept sequences of an item file, one after another in one ``(N, 3)`` int32 array
    (grown by doubling), with the end of each; sequences outside ``lo..hi`` are not kept.

    A file with masses keeps them in a parallel ``(N,)`` float64 array, allocated only then
    (the loader sets :attr:`has_mass` when its first item says which kind the file is)."""

    #: items gathered before they are copied into the array together
    CHUNK = 1 << 13

    def __init__(self, lo: int, hi: float) -> None:
        self.lo, self.hi = lo, hi
        self.items = np.empty((1024, 3), dtype=np.int32)
        self.stored = 0  # rows of ``items`` in use
        self.size = 0  # items added, stored or pending
        self.pending: list[np.ndarray] = []
        self.ends = array("q")
        #: whether the file's items have masses (None until the first item is read)
        self.has_mass: bool | None = None
        self.masses: np.ndarray | None = None  # parallel to ``items``, only for a file with masses
        self.pending_masses: list[np.ndarray] = []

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
        if self.has_mass:
            masses = np.concatenate(self.pending_masses)
            self.pending_masses = []
            if len(masses) != len(rows):  # pragma: no cover - a bug, not bad input
                raise AssertionError("masses not parallel to the items")
            if self.masses is None:
                self.masses = np.empty(len(self.items), dtype=np.float64)
            elif len(self.masses) < len(self.items):
                self.masses.resize(len(self.items), refcheck=False)
            self.masses[self.stored : need] = masses
        self.stored = need

    def extend(self, rows: Any, masses: Any = None) -> None:
        """Append items (an ``(n, 3)`` array or a list of triples) to the current sequence, with
        their masses in kg (``(n,)``) when the file has masses (:attr:`has_mass`)."""
        rows = np.asarray(rows, dtype=np.int32).reshape(-1, 3)
        if (masses is not None) != bool(self.has_mass):
            raise AssertionError("masses given for some items only")  # pragma: no cover - a bug
        if masses is not None:
            masses = np.asarray(masses, dtype=np.float64).reshape(-1)
            if len(masses) != len(rows):
                raise AssertionError("one mass per item")  # pragma: no cover - a bug
            self.pending_masses.append(masses)
        self.pending.append(rows)
        self.size += len(rows)
        if self.size - self.stored >= self.CHUNK:
            self._flush()

    def end_sequence(self) -> None:
        self.ends.append(self.size)

    def add(self, index: int, seq: Any, masses: Any = None) -> None:
        """Keep sequence ``index`` (and its masses) if it is wanted."""
        if self.wants(index):
            self.extend(seq, masses)
            self.end_sequence()

    def finish(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The items (trimmed, read-only), the end of each kept sequence and the items' masses
        (trimmed, read-only; None for a file without masses)."""
        self._flush()
        self.items.resize((self.size, 3), refcheck=False)
        self.items.setflags(write=False)
        ends = np.frombuffer(self.ends, dtype=np.int64) if self.ends else np.zeros(0, dtype=np.int64)
        masses = None
        if self.has_mass:
            masses = self.masses if self.masses is not None else np.empty(0, dtype=np.float64)
            masses.resize(self.size, refcheck=False)
            masses.setflags(write=False)
        return self.items, ends, masses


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
    ``(N, 3)`` int32 array (and their masses, when the file gives them, in one ``(N,)``
    float64 array: :meth:`masses`). ``first`` and ``last`` (0-based, inclusive) keep a range, and
    ``limit`` at most that many sequences of it (``tibin eval --episodes``); kept sequences keep
    their original indices.

    Attributes:
        path: the file.
        total_sequences: sequences in the file; ``num_sequences``: sequences kept.
        first, last: the kept range.
        has_masses: whether the file gives every item's mass.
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
            sequences = _load_pt(self.path, label, spec, store)
            total = len(sequences)
            for k, (seq, masses) in enumerate(sequences):
                store.add(k, seq, masses)
            del sequences
        self.total_sequences = total
        self.first, self.last = _check_range(first, last, self.total_sequences, label)
        if limit is not None:
            self.last = min(self.last, self.first + limit - 1)
        self._items, self._ends, self._masses = store.finish()
        self.has_masses = self._masses is not None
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

    def masses(self, index: int) -> np.ndarray | None:
        """The masses in kg of sequence ``index``'s items, a new float64 ``(n,)`` array, or None
        when the file gives no masses (uniform density)."""
        start, end = self._bounds(index)
        return None if self._masses is None else self._masses[start:end].copy()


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
    decided_by = ""  # the line that said whether the file's items have masses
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
        sizes, masses = validate_massed_items(data, spec, where, store.has_mass, decided_by)
        if store.has_mass is None:
            store.has_mass, decided_by = masses is not None, f"line {number}"
        store.add(number - 1, sizes, masses)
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
    returns 1 (the number of sequences). Rows are ``l,w,h`` or ``l,w,h,mass_kg``, all alike:
    a header of 3 or 4 fields, or else the first row, says which."""
    keep = store.wants(0)
    rows: list[tuple[int, int, int]] = []
    masses: list[float] = []
    count = 0
    seen_first = False
    width: int | None = None  # fields per row: 3 (l,w,h) or 4 (l,w,h,mass_kg)
    decided_by = ""  # the row that said so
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
            if all(v is None for v in numbers_):  # header row
                if len(fields) in (3, 4):
                    width, decided_by = len(fields), f"the header (line {number})"
                    store.has_mass = width == 4
                continue
        where = f"{label} line {number}"
        if width is None and len(fields) in (3, 4):
            width, decided_by = len(fields), f"line {number}"
            store.has_mass = width == 4
        if len(fields) != width:
            if width is None:
                raise ItemError(
                    f"{where}, item {count}: expected 3 fields l,w,h or 4 fields l,w,h,mass_kg, "
                    f"got {len(fields)}: {_short_repr(line)}"
                )
            why = f" ({_ALL_OR_NONE})" if len(fields) in (3, 4) else ""
            raise ItemError(
                f"{where}, item {count}: expected {width} fields {_CSV_FIELDS[width]} like {decided_by}, "
                f"got {len(fields)}: {_short_repr(line)}{why}"
            )
        for text, value in zip(fields, numbers_):
            if value is None:
                raise ItemError(f"{where}, item {count}: {text!r} is not a number")
        item = _check_item(numbers_[:3], spec, where, count)
        mass = _check_mass(numbers_[3], numbers_, where, count) if width == 4 else None
        count += 1
        if keep:
            rows.append(item)
            if mass is not None:
                masses.append(mass)
            if len(rows) >= _CSV_CHUNK:
                store.extend(rows, masses if width == 4 else None)
                rows.clear()
                masses = []
    if not count:
        raise ItemError(f"{label}: no items (a CSV file holds one sequence, one l,w,h row per item)")
    if keep:
        store.extend(rows, masses if width == 4 else None)
        store.end_sequence()
    return 1


#: the fields of a CSV row, by their number
_CSV_FIELDS = {3: "l,w,h", 4: "l,w,h,mass_kg"}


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


def _load_pt(
    path: Path, label: str, spec: ContainerSpec, store: _Packed
) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """Every sequence of a ``.pt`` file validated, with its masses (None without); sets
    ``store.has_mass``."""
    if importlib.util.find_spec("torch") is None:
        raise ItemError(f"{label}: reading .pt files needs torch, which is not installed")
    contents = "tensors, numpy arrays and plain lists"
    data = load_weights_only(path, ItemError, f"{label}: the torch file", contents, _numpy_safe_globals())
    if hasattr(data, "shape"):
        if len(data.shape) != 3 or data.shape[-1] not in (3, 4):
            raise ItemError(
                f"{label}: expected a tensor of shape (N, n, 3) or (N, n, 4) (with masses), "
                f"got shape {tuple(data.shape)}"
            )
    data = _plain(data)
    if not isinstance(data, (list, tuple)):
        raise ItemError(
            f"{label}: expected a list of sequences or an (N, n, 3) tensor, got {type(data).__name__}"
        )
    if len(data) == 0:
        raise ItemError(f"{label}: no sequences")
    out = []
    decided_by = ""  # the sequence that said whether the file's items have masses
    for k, seq in enumerate(data):
        sizes, masses = validate_massed_items(seq, spec, f"{label} sequence {k}", store.has_mass, decided_by)
        if store.has_mass is None:
            store.has_mass, decided_by = masses is not None, f"sequence {k}"
        out.append((sizes, masses))
    return out
