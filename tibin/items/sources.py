"""The base classes of item sources: :class:`ItemSource` and :class:`SeededGenerator`.

An :class:`ItemSource` hands out ``(n, 3)`` ``int32`` item sequences by a 0-based *index*;
``sequence(i)`` is a pure function of the source's configuration and ``i`` (the same index
always gives the same array, whatever was asked before), so episode ``i`` of any run is
reproducible on its own; ``masses(i)`` gives its items' masses in kg when the source has them
(item files may), None otherwise (uniform density). A :class:`SeededGenerator` is an unlimited
source whose sequences are a function of ``(seed, i)``, and ``reseeded(seed)`` gives the same
generator with another seed. The sources themselves: :mod:`tibin.items.generators` and
:mod:`tibin.items.files`.
"""

from __future__ import annotations

import abc
import numbers
from typing import Any

import numpy as np

__all__ = ["ItemSource", "SeededGenerator"]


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

    def masses(self, index: int) -> np.ndarray | None:
        """The masses in kg of sequence ``index``'s items, a float64 ``(n,)`` array parallel to
        :meth:`sequence`, or None: boxes of uniform density (what this default says; an item
        file that gives masses overrides it, :meth:`tibin.items.FileItemSource.masses`).
        The engine never sees masses; results files and the physics audit use them."""
        return None

    def indices(self) -> list[int]:
        """All valid indices of a finite source (TypeError for an unlimited one)."""
        if self.num_sequences is None:
            raise TypeError(f"{self.name}: an unlimited generator has no list of indices")
        return list(range(self.num_sequences))

    def __repr__(self) -> str:
        cls = type(self).__name__
        return f"{cls}(name={self.name!r}, num_sequences={self.num_sequences}, max_len={self.max_len})"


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
