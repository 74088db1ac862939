"""The setting of a run: container, support rule, rotation and item source, resolved in one place.

Every entry point (the gym env, ``tibin eval``, training, the robot task, the benchmarks) turns
its options into a :class:`Setting` with :func:`resolve_setting` (or the container alone with
:func:`resolve_spec`), so one option means the same everywhere and every default lives here:

- no preset and no item file: :data:`DEFAULT_PRESET`;
- a preset gives the container, the support rule and the rotation; explicit options override
  each of them;
- an item file needs a container: from ``container_dims`` or from a preset given with it
  (the preset then sets the container, rule and rotation; the file the items);
- without a preset the rule is :data:`DEFAULT_SUPPORT_RULE` and rotation is on;
- :data:`DEFAULT_MAX_EPS` extreme-point slots, :data:`DEFAULT_GRID_ACTIONS` grid actions;
- the ``stable`` rule's margin :data:`DEFAULT_STABLE_MARGIN_TICKS` (a preset does not set it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from .items import FileItemSource, ItemSource, Preset, get_preset, is_preset, load_source
from .types import DEFAULT_MAX_EPS, STABLE_MARGIN_TICKS, ContainerSpec

__all__ = [
    "DEFAULT_PRESET",
    "DEFAULT_SUPPORT_RULE",
    "DEFAULT_MAX_EPS",
    "DEFAULT_GRID_ACTIONS",
    "DEFAULT_STABLE_MARGIN_TICKS",
    "ROBOT_SUPPORT_RULE",
    "Setting",
    "resolve_spec",
    "resolve_setting",
]

DEFAULT_PRESET = "paper-m1"
"""The setting when neither a preset nor an item file is named: the HHPPO paper's Model 1."""

DEFAULT_SUPPORT_RULE = "partial"
"""The support rule without a preset (paper Eq. 1-3; :data:`tibin.types.SUPPORT_RULES`)."""

DEFAULT_STABLE_MARGIN_TICKS = STABLE_MARGIN_TICKS
"""The ``stable`` rule's margin in ticks (20 per cell) when none is given
(:attr:`tibin.types.ContainerSpec.stable_margin_ticks`; chosen by the physics sweep, see
:data:`tibin.types.STABLE_MARGIN_TICKS`)."""

DEFAULT_GRID_ACTIONS = 128
"""Grid actions per bin by default. Measured along grid-priority packings: ``bottom-left``
selects at most 75 footprints on paper-m1 (mean 43), 33 on paper-m2, 10 on zhao2021;
``corners`` up to 181 on paper-m1 (mean 99) and 22 on zhao2021."""

ROBOT_SUPPORT_RULE = "stable"
"""The rule the robot task plans with unless one is given: ``stable`` (static stability with the
load of every box above, margin :data:`tibin.types.STABLE_MARGIN_TICKS`). Measured
(docs/robot.md): with the clearance a robot needs between neighbours, the paper's ``partial``
stacks lean and topple (``paper-m1`` seed 0 fails at box 108); ``stable`` plans stand in physics
(benchmarks/README.md, ``stability_sweep.py``) and the robot executes ``grid-flat``'s ``stable``
bins of seeds 0-3 as planned, 81.6-87.3 % full, where ``full`` bins hold 65-74 %."""


@dataclass(frozen=True)
class Setting:
    """A resolved setting: the container and its rules, where the items come from, a name."""

    spec: ContainerSpec
    source: ItemSource
    name: str
    """the preset's name or the item file's base name (results files and tables show it)"""


def resolve_spec(
    preset: str | None = None,
    container_dims=None,
    support_rule: str | None = None,
    allow_rotation: bool | None = None,
    max_eps: int = DEFAULT_MAX_EPS,
    default_support_rule: str | None = None,
    stable_margin_ticks: int | None = None,
) -> tuple[ContainerSpec, Preset | None]:
    """The container spec of ``preset`` (``None``: only explicit options) with each given
    option overriding it, and the preset. ``default_support_rule`` replaces the preset's rule
    when ``support_rule`` is None (the robot task plans with :data:`ROBOT_SUPPORT_RULE`).
    ``stable_margin_ticks``: the ``stable`` rule's margin (``None``:
    :data:`DEFAULT_STABLE_MARGIN_TICKS`)."""
    base = get_preset(preset) if preset is not None else None
    if base is None and container_dims is None:
        raise ValueError("give a preset or a container (container_dims / --container L W H)")
    if support_rule is None:
        support_rule = default_support_rule or (base.support_rule if base else DEFAULT_SUPPORT_RULE)
    if allow_rotation is None:
        allow_rotation = base.allow_rotation if base else True
    if stable_margin_ticks is None:
        stable_margin_ticks = DEFAULT_STABLE_MARGIN_TICKS
    spec = ContainerSpec(
        tuple(container_dims) if container_dims is not None else base.container_dims,
        support_rule,
        allow_rotation=allow_rotation,
        max_eps=max_eps,
        stable_margin_ticks=stable_margin_ticks,
    )
    return spec, base


def resolve_setting(
    preset: str | None = None,
    items: str | os.PathLike | ItemSource | None = None,
    container_dims=None,
    support_rule: str | None = None,
    allow_rotation: bool | None = None,
    max_eps: int = DEFAULT_MAX_EPS,
    seed: int = 0,
    first: int | None = None,
    last: int | None = None,
    default_support_rule: str | None = None,
    limit: int | None = None,
    stable_margin_ticks: int | None = None,
) -> Setting:
    """The :class:`Setting` of these options (the rules in the module docstring).

    ``items``: an item file (``.jsonl``, ``.csv``, ``.pt``; ``first`` / ``last`` select its
    sequences, ``limit`` keeps at most that many), a preset name, or an
    :class:`~tibin.items.ItemSource`; ``None`` uses the preset's generator seeded with ``seed``.
    ``stable_margin_ticks``: as :func:`resolve_spec`. Bad options raise ``ValueError`` (one line)."""
    if items is not None and preset is None and container_dims is None:
        if is_preset(items):
            preset, items = items, None
        else:
            raise ValueError("an item file needs a container (container_dims / --container L W H)")
    if items is None and preset is None:
        preset = DEFAULT_PRESET
    spec, base = resolve_spec(
        preset,
        container_dims,
        support_rule,
        allow_rotation,
        max_eps,
        default_support_rule,
        stable_margin_ticks,
    )
    if items is None:
        if first is not None or last is not None:
            raise ValueError("first / last (--first / --last) select sequences of an item file")
        return Setting(spec, base.make_source(int(seed), spec=spec), base.name)
    if isinstance(items, ItemSource):
        return Setting(spec, items, type(items).__name__)
    source = load_source(items, spec, seed=int(seed), first=first, last=last, limit=limit)
    if isinstance(source, FileItemSource) and source.num_sequences == 0:
        raise ValueError(f"{items}: no sequences")
    return Setting(spec, source, os.path.basename(str(items)))
