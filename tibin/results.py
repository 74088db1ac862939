"""Reading and validating ``tibin eval --out`` results files.

:func:`load_results` reads a results file and :func:`validate_results` checks it against the
schema that :func:`tibin.evaluate.results_dict` writes (see docs/usage.md). The plots, the HTML
viewer and the physics audit (:mod:`tibin.viewer`, :mod:`tibin.audit`) use
them; this module imports neither matplotlib nor torch.

What is checked (every problem is one ``ValueError`` line that starts with the file name and
names the field, e.g. ``r.json: container[0]: must be a whole number of cells, got 10.5``):

* ``container``: 3 whole numbers of cells in ``1..MAX_CONTAINER_SIDE`` (1024);
* ``support_rule``, ``policy``, ``source``: strings, ``allow_rotation``: a bool,
  ``stable_margin_ticks``: an integer in ``0..MAX_STABLE_MARGIN_TICKS`` (each optional);
* ``episodes``: a non-empty list; each with an integer ``index`` in ``0..2**53 - 1`` (unique),
  ``utilization`` a finite fraction in ``[0, 1]``, ``num_items`` the number of placements,
  ``unplaced_item`` null or 3 positive whole numbers;
* each placement: ``item`` 3 positive whole numbers, ``orientation`` 0 or 1, ``size`` the item
  turned by its orientation (or the other way: both are accepted), ``position`` 3 whole numbers
  ``>= 0``, and the box inside the container; ``mass_kg`` (optional: an item file's mass of the
  box) a finite number of kg, ``> 0`` and at most
  :data:`~tibin.items.validation.MAX_MASS_KG` (``1e4``, as in item files).

Whole numbers may be written ``2.0``; booleans, strings, NaN and infinities are refused.
Unknown keys are ignored; overlapping boxes are *not* checked (the audit refuses them).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import reprlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .items.validation import MAX_MASS_KG
from .types import MAX_CONTAINER_SIDE, MAX_STABLE_MARGIN_TICKS

__all__ = ["load_results", "validate_results", "MAX_EPISODE_INDEX", "JSON_MEMORY_FACTOR"]

#: largest episode index (the HTML viewer's JavaScript counts exactly up to 2**53 - 1)
MAX_EPISODE_INDEX = 2**53 - 1

#: Python objects of a parsed results file take about 6 times its size (measured), plus the text
JSON_MEMORY_FACTOR = 8

_META_TYPES = {"support_rule": str, "allow_rotation": bool, "policy": str, "source": str}


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    """A finite real number (huge integers included: they are finite), not a bool."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return False
    if isinstance(v, numbers.Integral):
        return True
    try:
        return math.isfinite(v)
    except (OverflowError, TypeError, ValueError):
        return False


def _is_whole(v: Any) -> bool:
    return _is_num(v) and (isinstance(v, numbers.Integral) or float(v).is_integer())


def _num(x: Any) -> str:
    """``x`` for a message: integers as they are (huge ones shortened), floats with ``g``."""
    if isinstance(x, numbers.Integral):
        x = int(x)
        if x.bit_length() > 64:
            return f"{'-' if x < 0 else ''}<an integer of {x.bit_length()} bits>"
        return str(x)
    try:
        return f"{float(x):g}"
    except (TypeError, ValueError, OverflowError):
        return _short(x)


def _fmt(v: Sequence) -> str:
    return "[" + ", ".join(_num(x) for x in v) + "]"


_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxlist = 6
_REPR.maxdict = 4
_REPR.maxstring = 40
_REPR.maxother = 40


def _short(v: Any, limit: int = 60) -> str:
    try:
        s = json.dumps(v, default=repr) if not isinstance(v, str) else repr(v)
        if len(s) > 10 * limit:
            raise ValueError
    except (TypeError, ValueError, RecursionError, OverflowError):
        try:
            s = _REPR.repr(v)
        except Exception:  # a value that cannot even be shown: say what it is
            s = f"a {type(v).__name__}"
    s = " ".join(s.split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _triple(v: Any, where: str, low: int, high: float | None = None) -> Sequence:
    """``v`` must be a list of 3 whole numbers in ``low..high`` (cells)."""
    if not (isinstance(v, list | tuple) and len(v) == 3 and all(_is_num(x) for x in v)):
        raise ValueError(f"{where}: expected a list of 3 numbers, got {_short(v)}")
    for i, x in enumerate(v):
        if not _is_whole(x):
            raise ValueError(f"{where}[{i}]: must be a whole number of cells, got {_num(x)}")
    if any(x < low for x in v):
        raise ValueError(f"{where}: all 3 values must be {'> 0' if low == 1 else '>= 0'}, got {_fmt(v)}")
    if high is not None:
        for i, x in enumerate(v):
            if x > high:
                raise ValueError(f"{where}[{i}]: must be at most {_num(high)} cells, got {_num(x)}")
    return v


def validate_results(results: Any, name: str = "results") -> dict:
    """Check ``results`` against the ``tibin eval --out`` schema (module docstring); return it
    unchanged.

    Raises a one-line :class:`ValueError` that starts with ``name`` (the file name) and says
    which field is wrong and how.
    """

    def fail(msg: str) -> None:
        raise ValueError(f"{name}: {msg}")

    if not isinstance(results, dict):
        fail(f"top level must be a JSON object, got {type(results).__name__}")
    for key in ("container", "episodes"):
        if key not in results:
            fail(f"missing key {key!r} at top level")
    try:
        cont = _triple(results["container"], "container", 1, MAX_CONTAINER_SIDE)
        for key, typ in _META_TYPES.items():
            if key in results and results[key] is not None and not isinstance(results[key], typ):
                fail(f"{key!r} must be {typ.__name__}, got {_short(results[key])}")
        m = results.get("stable_margin_ticks")
        if m is not None and not (_is_int(m) and 0 <= m <= MAX_STABLE_MARGIN_TICKS):
            fail(f"'stable_margin_ticks' must be an integer in 0..{MAX_STABLE_MARGIN_TICKS}, got {_short(m)}")
        episodes = results["episodes"]
        if not isinstance(episodes, list):
            fail(f"'episodes' must be a list, got {type(episodes).__name__}")
        if not episodes:
            fail("'episodes' is empty")
        seen: dict[int, int] = {}
        for e, ep in enumerate(episodes):
            _validate_episode(ep, e, cont, seen)
    except ValueError as err:
        msg = " ".join(str(err).split())
        if not msg.startswith(f"{name}: "):
            msg = f"{name}: {msg}"
        raise ValueError(msg) from None
    return results


def _validate_episode(ep: Any, e: int, cont: Sequence, seen: dict[int, int]) -> None:
    where = f"episodes[{e}]"
    if not isinstance(ep, dict):
        raise ValueError(f"{where}: must be an object, got {type(ep).__name__}")
    for key in ("index", "utilization", "num_items", "placements"):
        if key not in ep:
            raise ValueError(f"{where}: missing key {key!r}")
    index = ep["index"]
    if not (_is_int(index) and 0 <= index <= MAX_EPISODE_INDEX):
        raise ValueError(f"{where}.index: must be an integer in 0..{MAX_EPISODE_INDEX}, got {_short(index)}")
    if index in seen:
        raise ValueError(f"{where}.index: index {index} already used by episodes[{seen[index]}]")
    seen[index] = e
    where = f"episodes[{e}] (index {index})"
    u = ep["utilization"]
    if not _is_num(u):
        raise ValueError(f"{where}.utilization: must be a number, got {_short(u)}")
    if not -1e-9 <= u <= 1 + 1e-6:
        raise ValueError(f"{where}.utilization: must be a fraction in [0, 1], got {_num(u)}")
    placements = ep["placements"]
    if not isinstance(placements, list):
        raise ValueError(f"{where}.placements: must be a list, got {type(placements).__name__}")
    n = ep["num_items"]
    if not (_is_int(n) and n >= 0):
        raise ValueError(f"{where}.num_items: must be an integer >= 0, got {_short(n)}")
    if n != len(placements):
        raise ValueError(f"{where}.num_items: {_num(n)} is not the number of placements ({len(placements)})")
    unplaced = ep.get("unplaced_item")
    if unplaced is not None:
        _triple(unplaced, f"{where}.unplaced_item", 1)
    for p, pl in enumerate(placements):
        pw = f"{where}.placements[{p}]"
        if not isinstance(pl, dict):
            raise ValueError(f"{pw}: must be an object, got {type(pl).__name__}")
        for key in ("item", "orientation", "position", "size"):
            if key not in pl:
                raise ValueError(f"{pw}: missing key {key!r}")
        item = _triple(pl["item"], f"{pw}.item", 1)
        pos = _triple(pl["position"], f"{pw}.position", 0)
        size = _triple(pl["size"], f"{pw}.size", 1)
        if not (_is_int(pl["orientation"]) and pl["orientation"] in (0, 1)):
            raise ValueError(f"{pw}.orientation: must be 0 or 1, got {_short(pl['orientation'])}")
        if list(size) not in ([item[0], item[1], item[2]], [item[1], item[0], item[2]]):
            raise ValueError(
                f"{pw}: size {_fmt(size)} is not item {_fmt(item)} rotated about the vertical axis"
            )
        if any(pos[i] + size[i] > cont[i] for i in range(3)):
            raise ValueError(
                f"{pw}: box at position {_fmt(pos)} with size {_fmt(size)} "
                f"lies outside the container {_fmt(cont)}"
            )
        if "mass_kg" in pl:
            m = pl["mass_kg"]
            if not _is_num(m):
                raise ValueError(f"{pw}.mass_kg: must be a finite number of kg, got {_short(m)}")
            if not 0 < m <= MAX_MASS_KG:
                raise ValueError(f"{pw}.mass_kg: must be > 0 and at most {MAX_MASS_KG:g} kg, got {_num(m)}")


def load_results(path: str | os.PathLike) -> dict:
    """Read a ``tibin eval --out`` JSON file and validate it (see :func:`validate_results`).

    Every problem (unreadable file, bad JSON, a file too big for the memory, schema violation)
    is a one-line ``ValueError`` that starts with the file name.
    """
    from .memory import format_bytes, require_memory

    path = Path(path)
    name = str(path)
    try:
        if path.is_dir():
            raise ValueError(f"{name}: is a folder, not a results file")
        size = path.stat().st_size
        require_memory(JSON_MEMORY_FACTOR * size, f"reading {name} ({format_bytes(size)})")
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ValueError(f"{name}: cannot read file: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{name}: not UTF-8 text (byte {err.start})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{name}: not valid JSON: {err.msg} (line {err.lineno}, column {err.colno})"
        ) from None
    except RecursionError:
        raise ValueError(f"{name}: not valid JSON: nested too deeply") from None
    except ValueError as err:  # e.g. an integer of more than 4300 digits
        raise ValueError(f"{name}: not valid JSON: {' '.join(str(err).split())}") from None
    del text
    return validate_results(data, name)
