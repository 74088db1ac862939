"""Item validation: :class:`ItemError` and :func:`validate_items` (and the check of one item).

Every item must be a finite positive integer triple (``2.0`` is accepted as ``2``; ``2.5``,
NaN, inf, 0, negatives, booleans and strings are not) and must fit an *empty* container in some
allowed orientation (:meth:`tibin.types.ContainerSpec.fits_empty`). Problems raise
:class:`ItemError` with one line such as
``rs.jsonl line 3, item 2: [0, 1, 2]: sizes must be positive integers`` (lines are 1-based,
items and ``.pt`` sequences are 0-based).

Sequences of :data:`_FAST_MIN_ITEMS` items or more are first checked all at once with numpy;
only a sequence that fails (or holds what only the careful path accepts, integral floats) is
checked item by item, which names the problem.

An item file may also give each box's mass in kg, as a 4th value ``[l, w, h, mass_kg]``
(:func:`validate_massed_items`): every item of a file has one or none has, and a mass is a
finite real number in ``(0, MAX_MASS_KG]`` (not a bool or a string), e.g.
``rs.jsonl line 3, item 2: [1, 2, 3, 0]: mass must be > 0 kg, got 0`` or
``rs.jsonl line 3, item 0: [1, 2, 3]: no mass, unlike line 1 (every item of a file has a mass
or none has)``.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

from tibin.types import ContainerSpec

__all__ = ["ItemError", "validate_items", "validate_massed_items", "MAX_MASS_KG"]

_BAD_SIZE = "sizes must be positive integers"

#: heaviest box an item file may give, in kg: 10 t, ten times a fully loaded pallet, far above
#: any box a packing cell or its robot handles; a larger value is a unit slip or garbage (and
#: would give the physics audit densities far outside what its solver is tuned for)
MAX_MASS_KG = 1e4

#: what every item of a file must share (shown in the error when items mix)
_ALL_OR_NONE = "every item of a file has a mass or none has"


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


def _check_mass(value: Any, item: Any, where: str, j: int | None = None) -> float:
    """The mass ``value`` (kg) of ``item`` as a float; ItemError unless it is a finite real
    number in ``(0, MAX_MASS_KG]`` (not a bool or a string)."""
    at = f"{_at(where, j)}: {_short_repr(item)}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ItemError(f"{at}: mass must be a number of kg, got {_short_repr(value)}")
    if isinstance(value, numbers.Integral):  # huge integers: compared exactly, never overflow
        value = int(value)
        if value <= 0:
            raise ItemError(f"{at}: mass must be > 0 kg, got {value}")
        if value > MAX_MASS_KG:
            raise ItemError(f"{at}: mass must be at most {MAX_MASS_KG:g} kg, got {value:.6g}")
        return float(value)
    try:
        f = float(value)
    except (OverflowError, ValueError):
        f = math.nan
    if not math.isfinite(f):
        raise ItemError(f"{at}: mass must be a finite number of kg, got {f}")
    if f <= 0:
        raise ItemError(f"{at}: mass must be > 0 kg, got {f:g}")
    if f > MAX_MASS_KG:
        raise ItemError(f"{at}: mass must be at most {MAX_MASS_KG:g} kg, got {f:g}")
    return f


def validate_massed_items(
    items: Any, spec: ContainerSpec, where: str, has_mass: bool | None = None, decided_by: str = ""
) -> tuple[np.ndarray, np.ndarray | None]:
    """Check a sequence of ``[l, w, h]`` or ``[l, w, h, mass_kg]`` items: the sizes as an
    ``(n, 3)`` int32 array (exactly as :func:`validate_items` gives them) and the masses as a
    float64 ``(n,)`` array, or None when the items have no mass.

    ``has_mass`` says whether every item must have a mass (True) or none may (False), because
    ``decided_by`` (e.g. ``"line 1"``) decided it for the file; None: the first item decides
    for the sequence. Items that mix raise one :class:`ItemError` naming the item. Items
    without masses take :func:`validate_items`'s fast path.
    """
    items = _plain(items)
    if not isinstance(items, (list, tuple)):
        raise ItemError(f"{where}: expected a list of [l, w, h] items, got {_short_repr(items)}")
    if len(items) == 0:
        raise ItemError(f"{where}: empty item sequence")
    if has_mass is None:
        first = _plain(items[0])
        _check_shape(first, where, 0)
        has_mass, decided_by = len(first) == 4, "item 0"
    if not has_mass:
        try:
            return validate_items(items, spec, where), None
        except ItemError:
            _check_shapes(items, where, False, decided_by)  # a mass where none belongs, named
            raise
    plain = _check_shapes(items, where, True, decided_by)
    sizes = validate_items([item[:3] for item in plain], spec, where)
    masses = np.empty(len(plain), dtype=np.float64)
    for j, item in enumerate(plain):
        masses[j] = _check_mass(item[3], item, where, j)
    return sizes, masses


def _check_shape(item: Any, where: str, j: int) -> None:
    if not isinstance(item, (list, tuple)) or len(item) not in (3, 4):
        raise ItemError(
            f"{_at(where, j)}: {_short_repr(item)}: expected 3 sizes [l, w, h] or 3 sizes and a "
            "mass [l, w, h, mass_kg]"
        )


def _check_shapes(items: list | tuple, where: str, has_mass: bool, decided_by: str) -> list:
    """The items as lists or tuples of 4 values (``has_mass``) or 3; ItemError naming the
    first item of another length (one of the other kind: the items mix)."""
    plain = []
    for j, item in enumerate(items):
        item = _plain(item)
        _check_shape(item, where, j)
        if (len(item) == 4) != has_mass:
            raise ItemError(
                f"{_at(where, j)}: {_short_repr(item)}: {'a mass' if has_mass is False else 'no mass'}, "
                f"unlike {decided_by} ({_ALL_OR_NONE})"
            )
        plain.append(item)
    return plain
