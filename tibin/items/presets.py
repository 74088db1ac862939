"""Presets: :class:`Preset`, :data:`PRESETS`, :func:`get_preset`, :func:`is_preset` and
:func:`load_source` (a preset's generator or an item file, by name).

The presets and their provenance are listed in :mod:`tibin.items`.

Presets of one container, support rule and rotation mix with ``+``: ``zhao2021-cut1+zhao2021-cut2``
(:func:`get_preset`) interleaves their generators, half the episodes each, so one agent can be
trained on both item sets (``scripts/train_taichi.py --preset zhao2021-cut1+zhao2021-cut2``).

A uniform preset's generator draws ``volume // min_item_volume + 1`` items per sequence: no bin
can take more than ``volume // min_item_volume`` items, plus one for the item that closes the bin.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tibin.types import DEFAULT_MAX_EPS, ContainerSpec

from .files import FILE_SUFFIXES, FileItemSource
from .generators import CUT_ORDERS, CutItemGenerator, MixedGenerator, UniformItemGenerator
from .sources import ItemSource, SeededGenerator
from .validation import ItemError

__all__ = ["PRESET_GENERATORS", "Preset", "PRESETS", "get_preset", "is_preset", "load_source"]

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

    def spec(self, max_eps: int = DEFAULT_MAX_EPS) -> ContainerSpec:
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
    limit: int | None = None,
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
    return FileItemSource(path, spec_or_none, first=first, last=last, limit=limit)
