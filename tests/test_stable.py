"""The ``stable`` support rule (issue 16): hand-made cases, the physics oracle, and its
relations to the other rules, at several margins (``ContainerSpec.stable_margin_ticks``).

Every hand-made case runs on a :class:`~tibin.reference.ReferenceBin` and on a 1-bin
:class:`~tibin.engine.PackingEngine` (grid candidates ``all``: every feasible footprint) at
once, which must agree on each feasibility and on the column tops (``top_id``, ``top_safe``),
and on the independent model of :mod:`_stable_model`.

The physics oracle (:func:`_stable_model.lp_balanced`) is a linear program over nonnegative
vertical contact forces at the corners of every contact cell, each box in force and moment
equilibrium under its weight (uniform density): it must be feasible after every placement of a
packing built under ``stable``, and it is infeasible on the cantilevered stack that ``partial``
accepts. It leaves the margin out (plain static balance).

Notation: an item is ``(l, w, h)``, placed at footprint ``(x, y)`` with orientation 0; 20 ticks
per cell, so a side at cell ``i`` is at ``20 i`` ticks.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from _stable_model import Tops, lp_balanced, stable_tops
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from tibin import kernels
from tibin.engine import PackingEngine
from tibin.reference import (
    ReferenceBin,
    cell_rects,
    centre_ticks,
    quadrant_test,
    rect_area,
    rect_empty,
    rect_inside,
)
from tibin.types import (
    EMPTY_SAFE_RECT,
    MAX_STABLE_MARGIN_TICKS,
    STABLE_MARGIN_TICKS,
    SUPPORT_RULES,
    TICKS_PER_CELL,
    ContainerSpec,
    SpecError,
)

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True, database=None)
M = STABLE_MARGIN_TICKS
#: ``TIBIN_STABLE_EXAMPLES=10`` runs the property tests on 10 times as many examples (CI: 1)
SCALE = int(os.environ.get("TIBIN_STABLE_EXAMPLES", "1"))
MARGINS = (0, STABLE_MARGIN_TICKS, 5)
"""The margins the property tests run at (ticks): none, the default, a quarter cell."""
_ENGINES: dict[ContainerSpec, PackingEngine] = {}


def spec_of(dims, rule: str = "stable", rotation: bool = False, margin: int = M) -> ContainerSpec:
    return ContainerSpec(tuple(dims), rule, allow_rotation=rotation, max_eps=32, stable_margin_ticks=margin)


class Twin:
    """A reference bin and a 1-bin engine placing the same boxes (``place_at``)."""

    def __init__(self, dims, rule: str = "stable", margin: int = M):
        self.spec = spec_of(dims, rule, margin=margin)
        self.ref = ReferenceBin(self.spec)
        L, W, _ = self.spec.container_dims
        eng = _ENGINES.get(self.spec)
        if eng is None:
            eng = _ENGINES[self.spec] = PackingEngine(
                self.spec, 1, grid_actions=2 * L * W, grid_selection="all"
            )
        eng.reset()
        self.eng = eng

    def feasible(self, item, x: int, y: int) -> bool:
        """Whether ``item`` may go at ``(x, y)``: the reference and the engine's grid agree."""
        ref = self.ref.target_candidate(item, x, y, 0).feasible
        self.ref.see_item(item)
        self.eng.show(torch.tensor([item], dtype=torch.int32), candidates=False)
        n = int(self.eng.show_grid()[0])
        eng = [x, y, 0] in self.eng.grid_pos[0, :n].tolist()
        assert ref == eng, f"reference {ref}, engine {eng}"
        return ref

    def place(self, item, x: int, y: int) -> None:
        assert self.feasible(item, x, y), f"{item} at ({x}, {y}) refused"
        self.ref.place_at(item, x, y, 0)
        self.eng.place_at(torch.tensor([[x, y, 0]], dtype=torch.int32))
        np.testing.assert_array_equal(self.ref.heights, self.eng.state.heights[0].numpy())
        np.testing.assert_array_equal(self.ref.top_id, self.eng.state.top_id[0].numpy())
        np.testing.assert_array_equal(self.ref.top_safe, self.eng.state.top_safe[0].numpy())
        boxes = self.boxes()
        top_id, top_safe = stable_tops(self.spec.container_dims, boxes, self.spec.stable_margin_ticks)
        np.testing.assert_array_equal(self.ref.top_id, top_id)
        np.testing.assert_array_equal(self.ref.top_safe, top_safe)

    def safe(self, i: int, j: int) -> tuple[int, ...]:
        return tuple(int(v) for v in self.ref.top_safe[i, j])

    def boxes(self) -> list[tuple[int, ...]]:
        return [(*p.position, *p.size) for p in self.ref.placements]


# =============================================================================== hand-made cases
def test_a_centred_box_on_a_box_is_accepted():
    t = Twin((8, 4, 8))
    t.place((4, 4, 1), 0, 0)
    assert t.safe(0, 0) == (0, 0, 80, 80)  # on the floor: Q = the footprint
    assert int(t.ref.top_id[0, 0]) == 0 and int(t.ref.top_id[5, 0]) == -1
    assert t.safe(5, 0) == (0, 0, 160, 80)  # an empty column: the whole container
    t.place((2, 2, 1), 1, 1)
    # fully supported by one box: Q = the footprint, within the supporter's
    assert t.safe(1, 1) == (20, 20, 60, 60) and int(t.ref.top_id[1, 1]) == 1
    assert lp_balanced(t.boxes())


def test_a_centre_over_an_edge_is_refused():
    t = Twin((8, 4, 8))
    t.place((2, 4, 1), 0, 0)
    # (4, 4, 1) at (0, 0): supported over x 0..1, its centre x = 2 cells = 40 ticks lies on the
    # support's edge: the point 40 + m has no support corner east of it, (A) refuses
    assert not t.feasible((4, 4, 1), 0, 0)
    # (3, 4, 1): centre at 30 ticks, 10 inside the edge: accepted; Q = the supported part
    # (x 0..40) shrunk by m on its side inside the footprint (x = 40)
    t.place((3, 4, 1), 0, 0)
    assert t.safe(0, 0) == (0, 0, 40 - M, 80)


def _cantilever(rule: str) -> Twin:
    """A = (5, 2, 1) on the floor, B = (5, 2, 1) on it at x = 2: B overhangs A by 40 %."""
    t = Twin((8, 2, 8), rule)
    t.place((5, 2, 1), 0, 0)
    t.place((5, 2, 1), 2, 0)
    return t


def test_a_cantilevered_stack_is_refused_by_stable_and_accepted_by_partial():
    t = _cantilever("stable")
    # B rests on A over x 2..4 (40..100 ticks; 100 is inside B's footprint): Q_B = 40..98
    assert t.safe(2, 0) == (40, 0, 100 - M, 40)
    assert lp_balanced(t.boxes())
    # C = (2, 2, 3) on B's overhang (x 5..6, centre 120 ticks outside Q_B): refused
    assert not t.feasible((2, 2, 3), 5, 0)
    # the same C on B over A (centre 70): accepted
    assert t.feasible((2, 2, 3), 2, 0)
    p = _cantilever("partial")
    assert not p.ref.supported(5, 0, 2, 2, 2, rule="stable")
    p.place((2, 2, 3), 5, 0)  # partial takes it: C is fully supported by B
    # and it topples: B's weight 10 at x 4.5, C's 12 at x 6, their resultant at 5.32 > 5
    assert not lp_balanced(p.boxes())
    assert p.ref.top_safe[5, 0].tolist() == list(EMPTY_SAFE_RECT)  # stable would have refused C


def test_a_bridge_is_accepted_and_so_is_a_box_centred_on_it():
    t = Twin((8, 2, 8))
    t.place((2, 2, 1), 0, 0)
    t.place((2, 2, 1), 4, 0)
    assert not t.ref.supported(0, 0, 6, 2, 1, rule="partial")  # its centre cells are unsupported
    t.place((6, 2, 1), 0, 0)  # two supporters, each contact inside the supporter's Q
    assert t.safe(0, 0) == (0, 0, 120, 40)  # bbox(S) = the footprint: nothing shrunk
    t.place((2, 2, 1), 2, 0)  # centred on the bridge (60 ticks): one supporter, in its Q
    assert lp_balanced(t.boxes())


def test_a_load_stays_within_the_safe_rectangle_of_every_box_below():
    """A box's safe rectangle is cut to its one supporter's: a load on a fully supported box can
    still topple the box under that one."""
    t = Twin((4, 1, 10))
    t.place((2, 1, 1), 0, 0)  # A
    t.place((3, 1, 1), 0, 0)  # B overhangs A by a third: Q_B = 0..38 ticks
    t.place((3, 1, 1), 0, 0)  # C fully on B: its footprint 0..60, cut to Q_B
    assert t.safe(0, 0) == (0, 0, 40 - M, 20)
    # D = (1, 1, 7) on C at x = 2 (centre 50 ticks): refused, and rightly so: the resultant of
    # B, C and D on A's edge at x = 2 cells is (3 * 1.5 + 3 * 1.5 + 7 * 2.5) / 13 = 2.04
    assert not t.feasible((1, 1, 7), 2, 0)
    assert not lp_balanced(t.boxes() + [(2, 0, 3, 1, 1, 7)])
    assert lp_balanced(t.boxes() + [(2, 0, 3, 1, 1, 6)])  # (2.0: on the edge, it just stands)


def test_a_shared_load_on_an_overhang_is_refused():
    """Several supporters: each contact must lie in its supporter's safe rectangle."""
    t = _cantilever("stable")
    t.place((1, 2, 2), 7, 0)  # a post beside B's tip, as high as B's top
    # D = (2, 2, 1) at x 6..7: on B's tip (x 6, 120..140 ticks, outside Q_B = 40..98) and on
    # the post: refused although its centre (140) is well supported
    assert not t.feasible((2, 2, 1), 6, 0)
    # on B over A (x 3..4) and nothing else: fine
    assert t.feasible((2, 2, 1), 3, 0)


def test_the_safe_rectangle_grows_from_the_square_around_the_centre():
    """Two supporters whose cells make an L: the bounding box's corner (60, 60) fails the
    quadrant test, so ``Q`` grows from the square around the centre (until issue 16's phase 2 it
    stayed that square, 4 ticks wide, and the box carried nothing off its centre)."""
    t = Twin((4, 4, 12))
    t.place((3, 2, 1), 0, 0)
    t.place((2, 1, 1), 0, 2)
    # (3, 3, 1) at (0, 0): every cell but (2, 2) is supported. Grown x then y: x to 0..60 at
    # the rows 27..33, then y to 0..40 (the column x = 60 has cells up to y = 40 only); y then
    # x gives 0..40 x 0..60, the same area: x then y is kept, and its side y = 40, stopped at
    # the edge of the cells inside the footprint, is kept m inside it
    t.place((3, 3, 1), 0, 0)
    assert t.safe(0, 0) == (0, 0, 60, 40 - M)
    # heavy boxes anywhere over the two rows now stand on it (the old square refused them)
    for item, x, y in [((1, 1, 9), 0, 0), ((1, 1, 9), 2, 1), ((3, 2, 9), 0, 0), ((2, 1, 9), 1, 1)]:
        assert t.feasible(item, x, y), (item, x, y)
        assert lp_balanced(t.boxes() + [(x, y, 2, *item)])
    assert t.feasible((1, 1, 1), 1, 1)  # centred exactly over it, as before
    # the third row is out of Q (one rectangle: a conservative spot), though it would stand
    assert not t.feasible((1, 1, 9), 0, 2)
    assert lp_balanced(t.boxes() + [(0, 2, 2, 1, 1, 9)])


def test_with_several_supporters_only_the_safe_part_of_a_contact_carries():
    """A box on B's overhang (outside Q_B) and on a post: only its contact within Q_B and the
    post carry it. Until issue 16's phase 2 each whole contact had to lie in its supporter's Q,
    so this was refused."""
    t = _cantilever("stable")  # B (5, 2, 1) at x 2..6 on A (x 0..4): Q_B = 40..98 ticks
    t.place((1, 2, 2), 7, 0)  # a post beside B's tip, as high as B's top
    # n = (5, 2, 1) at x 3..7: on B over x 3..6 (60..140: not inside Q_B) and on the post
    assert not rect_inside((60, 0, 140, 40), t.safe(3, 0))
    t.place((5, 2, 1), 3, 0)
    # its usable parts: 60..98 on B, 140..160 on the post; their hull spans the footprint
    assert t.safe(3, 0) == (60, 0, 160, 40)
    assert lp_balanced(t.boxes())
    for x in range(3, 8):  # a heavy box anywhere on it: B still takes loads only within Q_B
        assert t.feasible((1, 2, 5), x, 0)
        assert lp_balanced(t.boxes() + [(x, 0, 3, 1, 2, 5)]), x
    without_post = _cantilever("stable")
    assert not without_post.feasible((5, 2, 1), 3, 0)


def _overhang_with_post() -> Twin:
    """A (5, 2, 1) on the floor, B (5, 2, 1) on it at x 2..6 (Q_B = 40..98 ticks) and a post
    (2, 2, 2) at x 7..8, as high as B."""
    t = Twin((9, 2, 12))
    t.place((5, 2, 1), 0, 0)
    t.place((5, 2, 1), 2, 0)
    t.place((2, 2, 2), 7, 0)
    return t


class _Unclipped(ReferenceBin):
    """A wrong variant of ``stable``: with several supporters, every supported cell counts whole
    (no usable parts: no (B) test of its own, ``Q`` from the plain cells)."""

    def _stable_regions(self, x, y, a, b, z):
        cells = self._support_cells(x, y, a, b, z)
        ids = self.top_id[cells[:, 0], cells[:, 1]]
        if (ids == ids[0]).all():
            return super()._stable_regions(x, y, a, b, z)
        m = self.spec.stable_margin_ticks
        cx, cy = centre_ticks(x, y, a, b)
        rects = cell_rects(cells)
        return (rects, False) if quadrant_test((cx - m, cy - m, cx + m, cy + m), rects) else None


def test_the_usable_parts_are_needed():
    """What the safe parts of the contacts keep out: a box resting on B's tip and on the post
    carries a heavy load toward B's tip; the variant that counts whole contacts takes both, and
    the stack topples."""
    t = _overhang_with_post()
    # D = (3, 2, 1) at x 6..8: on B's tip (x 6, 120..140, outside Q_B) and on the post; its
    # centre (150) well inside the post: accepted, Q_D = the post's part, shrunk at x = 140
    t.place((3, 2, 1), 6, 0)
    assert t.safe(6, 0) == (140 + M, 0, 180, 40)
    # E = (1, 2, 9) on D over B's tip (centre 130): refused, and rightly: D and E lean on B's
    # tip with more than B's weight can hold over A's edge
    assert not t.feasible((1, 2, 9), 6, 0)
    assert not lp_balanced(t.boxes() + [(6, 0, 3, 1, 2, 9)])
    assert t.feasible((1, 2, 9), 7, 0) and lp_balanced(t.boxes() + [(7, 0, 3, 1, 2, 9)])
    # the variant: Q_D = D's footprint, so it takes E there; and D = (2, 2, 1) at x 6..7
    # (its centre on the post's edge) that stable refuses, with E on it: both stacks topple
    for d in ((3, 2, 1), (2, 2, 1)):
        wrong = _Unclipped(t.spec)
        for box in t.boxes()[:3]:
            wrong.place_at(box[3:], box[0], box[1], 0)
        assert wrong.target_candidate(d, 6, 0, 0).feasible
        wrong.place_at(d, 6, 0, 0)
        assert wrong.target_candidate((1, 2, 9), 6, 0, 0).feasible
        assert not lp_balanced([(*p.position, *p.size) for p in wrong.placements] + [(6, 0, 3, 1, 2, 9)])
    t2 = _overhang_with_post()
    assert not t2.feasible((2, 2, 1), 6, 0)


def test_the_quadrant_test_is_conservative_near_diagonal_hull_edges():
    """(2, 2, 1) on two 1 x 1 boxes at (0, 0) and (1, 1): its centre is their shared corner,
    inside their convex hull with room to spare, but the point (22, 18) ticks (the centre + (m,
    -m)) has no support corner in its SE quadrant: refused, on purpose."""
    t = Twin((4, 4, 8))
    t.place((1, 1, 1), 0, 0)
    t.place((1, 1, 1), 1, 1)
    assert not t.feasible((2, 2, 1), 0, 0)
    assert lp_balanced(t.boxes() + [(0, 0, 1, 2, 2, 1)])  # physically it would stand


def test_many_supporters_are_fine():
    """A 3 x 3 box on nine 1 x 1 boxes: nine supporters, each contact inside its Q (no cap on
    the number of supporters: see the reference docstring)."""
    t = Twin((4, 4, 8))
    for i in range(3):
        for j in range(3):
            t.place((1, 1, 1), i, j)
    t.place((3, 3, 1), 0, 0)
    assert t.safe(0, 0) == (0, 0, 60, 60)


def test_a_box_that_stable_refused_carries_nothing():
    """Placed under ``none``, an overhanging box gets the empty safe rectangle: ``stable``
    refuses every load on it, even a centred one."""
    ref = ReferenceBin(spec_of((8, 4, 8), "none"))
    ref.place_at((2, 4, 1), 0, 0, 0)
    ref.place_at((6, 4, 1), 0, 0, 0)  # centre at 60 ticks, support up to 40
    assert ref.top_safe[0, 0].tolist() == list(EMPTY_SAFE_RECT)
    assert not ref.supported(1, 1, 2, 2, 2, rule="stable")


def test_the_margin_is_a_spec_setting():
    # the default margin covers the robot's 3 mm clearance (1.5 mm per side) at 1 cm cells (the sweep)
    assert TICKS_PER_CELL == 20 and STABLE_MARGIN_TICKS == 3 and MAX_STABLE_MARGIN_TICKS == 10
    assert SUPPORT_RULES[:4] == ("partial", "full", "drl2021", "none") and "stable" in SUPPORT_RULES
    assert ContainerSpec().support_rule == "partial"
    assert ContainerSpec().stable_margin_ticks == STABLE_MARGIN_TICKS
    assert ContainerSpec(stable_margin_ticks=0).stable_margin_ticks == 0
    assert ContainerSpec(stable_margin_ticks=10).stable_margin_ticks == 10
    assert type(ContainerSpec(stable_margin_ticks=np.int64(5)).stable_margin_ticks) is int
    assert ContainerSpec(stable_margin_ticks=3) != ContainerSpec(stable_margin_ticks=4)
    for bad in (-1, 11, 2.5, "2", True, None, float("nan")):
        with pytest.raises(SpecError, match=r"stable_margin_ticks must be an integer in 0\.\.10") as err:
            ContainerSpec(stable_margin_ticks=bad)
        assert "\n" not in str(err.value)
    # every default lives in tibin.setting: None is the default margin, a preset does not set it
    from tibin.setting import DEFAULT_STABLE_MARGIN_TICKS, resolve_setting, resolve_spec

    assert DEFAULT_STABLE_MARGIN_TICKS == STABLE_MARGIN_TICKS
    assert resolve_spec("paper-m1")[0].stable_margin_ticks == STABLE_MARGIN_TICKS
    assert resolve_spec("paper-m1", stable_margin_ticks=None)[0].stable_margin_ticks == STABLE_MARGIN_TICKS
    spec = resolve_setting("paper-m1", support_rule="stable", stable_margin_ticks=5).spec
    assert (spec.support_rule, spec.stable_margin_ticks, spec.container_dims) == ("stable", 5, (40, 30, 20))
    with pytest.raises(SpecError, match="stable_margin_ticks"):
        resolve_spec(container_dims=(4, 4, 4), stable_margin_ticks=11)


def test_the_margin_decides_a_centre_on_the_support_edge():
    """A centre exactly over the edge of the support: it just stands (plain static balance), so
    margin 0 takes it; any margin refuses it."""
    for margin in MARGINS:
        t = Twin((8, 4, 8), margin=margin)
        t.place((2, 4, 1), 0, 0)
        assert t.feasible((4, 4, 1), 0, 0) == (margin == 0)
        assert lp_balanced(t.boxes() + [(0, 0, 1, 4, 4, 1)])
    # and the safe rectangle keeps m inside the support's side within the footprint
    for margin in MARGINS:
        t = Twin((8, 4, 8), margin=margin)
        t.place((2, 4, 1), 0, 0)
        t.place((3, 4, 1), 0, 0)
        assert t.safe(0, 0) == (0, 0, 40 - margin, 80)


def test_a_grown_safe_rectangle_keeps_the_margin_inside_where_its_growth_stopped():
    """Found by the physics sweep (paper-m1, ``random``, episode 3 at 3 mm: boxes 150, 166, 192,
    193, moved here by -7 cells in x and -20 in y and +2 in x): box C (3 x 3) rests on a 2 x 2
    post A and on a 2 x 4 post B whose cells under C reach one row further; C's safe rectangle
    grows from the square around its centre and stops at A's edge y = 40 inside C's footprint.
    A box D on C alone, its centre on that edge, was taken (a 5 x 4 box on 9 of its 20 cells:
    with 1.5 mm of clearance per side its centre was 0.2 mm inside the real hull, and the stack
    fell). Now C's rectangle keeps the margin inside that side: D is refused unless margin 0."""
    for margin in MARGINS:
        t = Twin((8, 6, 16), margin=margin)
        t.place((4, 4, 3), 2, 0)  # the base
        t.place((2, 2, 3), 2, 0)  # A: x 2..4, y 0..2
        t.place((2, 4, 3), 4, 0)  # B: x 4..6, y 0..4
        t.place((3, 3, 3), 2, 0)  # C: x 2..5, y 0..3, on A and B
        assert t.safe(2, 0)[3] == 40 - margin  # stopped at A's edge, m inside it
        assert t.feasible((5, 4, 5), 0, 0) == (margin == 0)  # D: centre (50, 40), on C alone
        assert lp_balanced(t.boxes() + [(0, 0, 9, 5, 4, 5)])  # it balances without clearance


def test_the_margin_is_a_kernel_argument():
    """Engines of any margin share the compiled kernels: the margin is a scalar argument (a
    new margin compiles nothing)."""
    compiled = [kernels.footprint_heights, kernels.evaluate_candidates, kernels.place_at, kernels.place_items]

    def run(margin: int) -> list[int]:
        eng = PackingEngine(spec_of((6, 6, 6), margin=margin), 2, grid_actions=8)
        for _ in range(2):
            eng.show(torch.tensor([[2, 2, 1], [3, 2, 1]], dtype=torch.int32))
            eng.show_grid()
            eng.place(torch.tensor([0, 4]))
            eng.show(torch.tensor([[2, 2, 1], [2, 3, 1]], dtype=torch.int32))
            eng.show_grid()
            eng.place_at(eng.grid_targets()[0])
        return [len(k._primal.compiled_kernels) for k in compiled]

    first = run(MARGINS[0])
    assert all(n >= 1 for n in first)
    for margin in (*MARGINS[1:], MAX_STABLE_MARGIN_TICKS):
        assert run(margin) == first, margin


# =============================================================================== properties
def choose(kept, mode: str, pick):
    """One of the grid candidates ``kept``: ``pick(n)`` of those at the lowest resting height
    (``low``, dense packings), at the highest (``high``, tall stacks) or of all (``any``)."""
    if mode != "any":
        z = (min if mode == "low" else max)(g.cand.z for g in kept)
        kept = [g for g in kept if g.cand.z == z]
    return kept[pick(len(kept))]


@st.composite
def packings(draw, rule: str = "stable", margin: int = M):
    """A packing built under ``rule`` by random feasible choices over the whole grid."""
    dims = (draw(st.integers(2, 8)), draw(st.integers(2, 8)), draw(st.integers(2, 8)))
    ref = ReferenceBin(spec_of(dims, rule, rotation=draw(st.booleans()), margin=margin))
    mode = draw(st.sampled_from(["low", "high", "any"]))
    side = st.integers(1, min(4, max(dims[:2])))
    for _ in range(draw(st.integers(1, 24))):
        item = (draw(side), draw(side), draw(st.integers(1, 2)))
        kept, _ = ref.grid_candidates(item, 10**6, "all")
        if kept:
            g = choose(kept, mode, lambda n: draw(st.integers(0, n - 1)))
            ref.place_at(item, g.x, g.y, g.orientation)
    return ref


@pytest.mark.parametrize("margin", MARGINS)
@settings(max_examples=80 * SCALE, **SETTINGS)
@given(data=st.data())
def test_every_stable_packing_stands(margin: int, data):
    """The physics oracle: after every placement under ``stable``, contact forces exist that hold
    every box (it does not know the rule); and with a heavy load anywhere in a box's safe
    rectangle too."""
    ref = data.draw(packings("stable", margin), "packing")
    boxes = [(*p.position, *p.size) for p in ref.placements]
    tops = Tops(ref.spec.container_dims, boxes, margin)
    for why in tops.whys:
        event(why)
    event(f"{sum(b[2] > 0 for b in boxes)} boxes off the floor")
    for n in range(1, len(boxes) + 1):
        assert lp_balanced(boxes[:n]), f"placement {n - 1} of {boxes} cannot stand"
    # the claim itself: a box takes any load through its safe rectangle. A load 50 times the
    # whole packing's mass at each corner of Q of one box (drawn): the packing still stands
    k = data.draw(st.integers(0, max(len(boxes) - 1, 0)), "loaded box")
    q = tops.safe[k] if boxes else EMPTY_SAFE_RECT
    if tuple(q) != EMPTY_SAFE_RECT:
        heavy = 50.0 * sum(b[3] * b[4] * b[5] for b in boxes)
        for px, py in ((q[0], q[1]), (q[2], q[1]), (q[0], q[3]), (q[2], q[3])):
            assert lp_balanced(boxes, [(k, px, py, heavy)]), f"box {k} of {boxes}: load at {(px, py)}"


@pytest.mark.parametrize("margin", (0, MAX_STABLE_MARGIN_TICKS))
@settings(max_examples=60 * SCALE, **SETTINGS)
@given(data=st.data())
def test_full_support_implies_stable(margin: int, data):
    """On a bin built with ``full`` placements, every ``full``-feasible placement is
    ``stable``-feasible (the rules see the same column tops: ``top_safe`` is kept by every
    rule), at any margin."""
    L, W, H = (data.draw(st.integers(2, 7), "L"), data.draw(st.integers(2, 7), "W"), 6)
    ref = ReferenceBin(spec_of((L, W, H), "full", margin=margin))
    for _ in range(data.draw(st.integers(1, 14), "items")):
        item = (data.draw(st.integers(1, L), "l"), data.draw(st.integers(1, W), "w"), 1)
        options = []
        for x in range(L - item[0] + 1):
            for y in range(W - item[1] + 1):
                z = int(ref.heights[x : x + item[0], y : y + item[1]].max())
                if z + 1 <= H and ref.supported(x, y, item[0], item[1], z):
                    assert ref.supported(x, y, item[0], item[1], z, rule="stable"), (x, y, item)
                    options.append((x, y))
        if options:
            x, y = options[data.draw(st.integers(0, len(options) - 1), "choice")]
            ref.place_at(item, x, y, 0)
            event("stacked" if ref.placements[-1].position[2] > 0 else "floor")


@pytest.mark.parametrize("margin", MARGINS)
@pytest.mark.parametrize("rule", ["none", "stable"])
@settings(max_examples=60 * SCALE, **SETTINGS)
@given(data=st.data())
def test_column_tops_are_a_function_of_the_placements(rule: str, margin: int, data):
    """``top_id`` / ``top_safe`` after any sequence (under ``none``: many boxes that ``stable``
    refuses; under ``stable``: many safe rectangles grown and contacts cut) equal a
    recomputation from the list of placements by the independent model."""
    ref = data.draw(packings(rule, margin), "packing")
    boxes = [(*p.position, *p.size) for p in ref.placements]
    top_id, top_safe = stable_tops(ref.spec.container_dims, boxes, margin)
    np.testing.assert_array_equal(ref.top_id, top_id)
    np.testing.assert_array_equal(ref.top_safe, top_safe)
    tops = Tops(ref.spec.container_dims, boxes, margin)
    refused = sum(tuple(q) == EMPTY_SAFE_RECT for q in tops.safe)
    event("some boxes that stable refuses" if refused else "no box that stable refuses")
    for why in tops.whys:
        event(why)


@pytest.mark.parametrize("margin", MARGINS)
def test_random_stable_packings_in_the_engine_stand(margin: int):
    """Bigger bins, the engine's grid candidates (``all``), random choices: the reference
    agrees at every step, every packing stands, and every case of the rule was met."""
    spec = spec_of((10, 8, 10), "stable", rotation=True, margin=margin)
    B = 6
    eng = PackingEngine(spec, B, grid_actions=160, grid_selection="all")
    refs = [ReferenceBin(spec) for _ in range(B)]
    rng = np.random.default_rng(5)
    live = np.ones(B, dtype=bool)
    modes = ["low", "high", "any"] * 2
    for _ in range(150):
        items = rng.integers(1, 5, (B, 3)).astype(np.int32)
        items[:, 2] = rng.integers(1, 3, B)
        m = torch.as_tensor(live)
        eng.show(torch.as_tensor(items), m, candidates=False)
        count = eng.show_grid(m).numpy()
        target = torch.zeros((B, 3), dtype=torch.int32)
        for b in np.flatnonzero(live):
            kept, _ = refs[b].grid_candidates(items[b], 160, "all")
            assert len(kept) == count[b]
            assert [[g.x, g.y, g.orientation] for g in kept] == eng.grid_pos[b, : count[b]].tolist()
            if not count[b]:
                live[b] = False
                continue
            g = choose(kept, modes[b], lambda n: int(rng.integers(n)))
            target[b] = torch.tensor([g.x, g.y, g.orientation])
            refs[b].place_at(items[b], g.x, g.y, g.orientation)
        if not live.any():
            break
        eng.place_at(target, torch.as_tensor(live))
        for b in np.flatnonzero(live):
            np.testing.assert_array_equal(refs[b].top_safe, eng.state.top_safe[b].numpy())
    whys = set()
    for ref in refs:
        boxes = [(*p.position, *p.size) for p in ref.placements]
        assert len(boxes) > 10 and lp_balanced(boxes)
        tops = Tops(spec.container_dims, boxes, margin)
        whys |= {part.strip() for w in tops.whys for part in w.split(",")}
    assert {"floor", "one supporter", "2 supporters", "3 supporters"} <= whys, whys
    assert {"Q cut by the supporter's", "contacts cut", "Q grown"} <= whys, whys


@pytest.mark.parametrize("rule", ["stable", "partial"])
def test_the_safe_share_feature_matches_the_reference(rule: str):
    """The ``safe_share`` action feature of every grid candidate (the safe load rectangle the
    placed box would get, over its footprint) equals the reference's ``safe_rect`` on random
    packings, under ``stable`` and under ``partial`` (where it is 0 for the candidates that
    ``stable`` refuses), with 1-cell items; and it is not constant (floor, cut, refused)."""
    from tibin.features import FEATURE_NAMES, grid_action_features

    spec = spec_of((9, 7, 10), rule, rotation=True)
    B, K = 3, 126
    eng = PackingEngine(spec, B, grid_actions=K, grid_selection="all")
    refs = [ReferenceBin(spec) for _ in range(B)]
    rng = np.random.default_rng(11)
    live = np.ones(B, dtype=bool)
    col = FEATURE_NAMES.index("safe_share")
    seen = set()
    for _ in range(60):
        items = rng.integers(1, 5, (B, 3)).astype(np.int32)
        items[:, 2] = rng.integers(1, 3, B)
        m = torch.as_tensor(live)
        eng.show(torch.as_tensor(items), m, candidates=False)
        count = eng.show_grid(m).numpy()
        full = grid_action_features(eng)
        share = full[..., col]
        # a model that reads the first 14 features gets those, without the safe area measured
        asked, measure = [], eng.footprint_measures

        def recorded(foot, which, bins=None, asked=asked, measure=measure):
            asked.append(which)
            return measure(foot, which, bins)

        eng.footprint_measures = recorded
        assert torch.equal(grid_action_features(eng, num_features=col), full[..., :col])
        assert asked == [kernels.MEASURE_SURFACE]
        del eng.footprint_measures
        target = torch.zeros((B, 3), dtype=torch.int32)
        for b in np.flatnonzero(live):
            kept, _ = refs[b].grid_candidates(items[b], K, "all")
            assert len(kept) == count[b]
            for k, g in enumerate(kept):
                a, bb = (items[b, 0], items[b, 1]) if g.orientation == 0 else (items[b, 1], items[b, 0])
                q = refs[b].safe_rect(g.x, g.y, int(a), int(bb), g.cand.z)
                want = 0.0 if rect_empty(q) else rect_area(q) / (a * bb * TICKS_PER_CELL**2)
                assert share[b, k].item() == pytest.approx(want), (b, k, g, q)
                seen.add(
                    "floor" if g.cand.z == 0 else "refused" if want == 0 else "cut" if want < 1 else "whole"
                )
            assert (share[b, count[b] :] == 0).all()
            if not count[b]:
                live[b] = False
                continue
            g = choose(kept, "any", lambda n: int(rng.integers(n)))
            target[b] = torch.tensor([g.x, g.y, g.orientation])
            refs[b].place_at(items[b], g.x, g.y, g.orientation)
        if not live.any():
            break
        eng.place_at(target, torch.as_tensor(live))
    assert {"floor", "cut", "whole"} <= seen and ("refused" in seen) == (rule == "partial"), seen


@pytest.mark.parametrize("rule", ["partial", "none"])
def test_the_oracle_is_not_vacuous(rule):
    """Random tall packings under ``partial`` (and ``none``) do not all stand: the oracle can
    say no where ``stable`` does not let it (test_every_stable_packing_stands)."""
    spec = spec_of((8, 8, 10), rule, rotation=True)
    fallen = 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        ref = ReferenceBin(spec)
        for _ in range(60):
            item = (int(rng.integers(1, 5)), int(rng.integers(1, 5)), int(rng.integers(1, 3)))
            kept, _ = ref.grid_candidates(item, 10**6, "all")
            if not kept:
                break
            g = choose(kept, "high", lambda n, rng=rng: int(rng.integers(n)))
            ref.place_at(item, g.x, g.y, g.orientation)
        fallen += not lp_balanced([(*p.position, *p.size) for p in ref.placements])
    assert fallen >= 2
