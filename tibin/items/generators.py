"""The seeded item generators: :class:`UniformItemGenerator`, :class:`CutItemGenerator` and
:class:`MixedGenerator` (all :class:`~tibin.items.sources.SeededGenerator` s, unlimited).

- :class:`UniformItemGenerator`: each side of each item is drawn independently and uniformly
  from its own set of sizes. Sequence ``i`` is made of blocks of 64 items; block ``j`` uses
  ``np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, i, j])))``, so the first
  items of an episode are drawn without drawing the rest (:meth:`ItemSource.prefix`).
- :class:`CutItemGenerator`: the pieces of a full container cut into boxes (Zhao et al. 2021's
  CUT-1 / CUT-2 data), in one of the orders :data:`CUT_ORDERS` (bottom-to-top or stacking).
- :class:`MixedGenerator`: interleaves seeded generators (sequence ``i`` from part
  ``i % k``); ``get_preset("a+b")`` (:mod:`tibin.items.presets`) builds one.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np

from tibin.types import ContainerSpec

from .sources import SeededGenerator, _check_index
from .validation import ItemError, _check_item, _short_repr

__all__ = ["UniformItemGenerator", "CUT_ORDERS", "CutItemGenerator", "MixedGenerator"]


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
        n = max(0, min(int(n), self.length))
        if n == 0:  # no block to draw (np.concatenate of none would raise)
            return np.empty((0, 3), dtype=np.int32)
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
