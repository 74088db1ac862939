"""The ``stable`` support rule (issue 16, phase 1): hand-made cases, the physics oracle, and
its relations to the other rules.

Every hand-made case runs on a :class:`~tibin.reference.ReferenceBin` and on a 1-bin
:class:`~tibin.engine.PackingEngine` (grid candidates ``all``: every feasible footprint) at
once, which must agree on each feasibility and on the column tops (``top_id``, ``top_safe``).

The physics oracle (:func:`_stable_model.lp_balanced`) is a linear program over nonnegative
vertical contact forces at the corners of every contact cell, each box in force and moment
equilibrium under its weight (uniform density): it must be feasible after every placement of a
packing built under ``stable``, and it is infeasible on the cantilevered stack that ``partial``
accepts. It leaves the margin out (plain static balance).

Notation: an item is ``(l, w, h)``, placed at footprint ``(x, y)`` with orientation 0; 20 ticks
per cell, so a side at cell ``i`` is at ``20 i`` ticks.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _stable_model import Tops, lp_balanced, stable_tops
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from tibin.engine import PackingEngine
from tibin.reference import ReferenceBin
from tibin.types import EMPTY_SAFE_RECT, STABLE_MARGIN_TICKS, SUPPORT_RULES, TICKS_PER_CELL, ContainerSpec

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True, database=None)
M = STABLE_MARGIN_TICKS
_ENGINES: dict[ContainerSpec, PackingEngine] = {}


def spec_of(dims, rule: str = "stable", rotation: bool = False) -> ContainerSpec:
    return ContainerSpec(tuple(dims), rule, allow_rotation=rotation, max_eps=32)


class Twin:
    """A reference bin and a 1-bin engine placing the same boxes (``place_at``)."""

    def __init__(self, dims, rule: str = "stable"):
        self.spec = spec_of(dims, rule)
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
        top_id, top_safe = stable_tops(self.spec.container_dims, boxes)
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


def test_the_safe_rectangle_falls_back_to_the_square_around_the_centre():
    t = Twin((4, 4, 8))
    t.place((3, 2, 1), 0, 0)
    t.place((2, 1, 1), 0, 2)
    # (3, 3, 1) at (0, 0): every cell but (2, 2) is supported; bbox(S) is the footprint and its
    # corner (60, 60) fails the quadrant test, so Q = the square of half-side m around (30, 30)
    t.place((3, 3, 1), 0, 0)
    assert t.safe(0, 0) == (30 - M, 30 - M, 30 + M, 30 + M)
    assert t.feasible((1, 1, 1), 1, 1)  # centred exactly over it
    assert not t.feasible((1, 1, 1), 0, 0)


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


def test_margin_of_the_rule_is_the_constant():
    assert TICKS_PER_CELL == 20 and STABLE_MARGIN_TICKS == 2
    assert SUPPORT_RULES[:4] == ("partial", "full", "drl2021", "none") and "stable" in SUPPORT_RULES
    assert ContainerSpec().support_rule == "partial"


# =============================================================================== properties
def choose(kept, mode: str, pick):
    """One of the grid candidates ``kept``: ``pick(n)`` of those at the lowest resting height
    (``low``, dense packings), at the highest (``high``, tall stacks) or of all (``any``)."""
    if mode != "any":
        z = (min if mode == "low" else max)(g.cand.z for g in kept)
        kept = [g for g in kept if g.cand.z == z]
    return kept[pick(len(kept))]


@st.composite
def packings(draw, rule: str = "stable"):
    """A packing built under ``rule`` by random feasible choices over the whole grid."""
    dims = (draw(st.integers(2, 8)), draw(st.integers(2, 8)), draw(st.integers(2, 8)))
    ref = ReferenceBin(spec_of(dims, rule, rotation=draw(st.booleans())))
    mode = draw(st.sampled_from(["low", "high", "any"]))
    side = st.integers(1, min(4, max(dims[:2])))
    for _ in range(draw(st.integers(1, 24))):
        item = (draw(side), draw(side), draw(st.integers(1, 2)))
        kept, _ = ref.grid_candidates(item, 10**6, "all")
        if kept:
            g = choose(kept, mode, lambda n: draw(st.integers(0, n - 1)))
            ref.place_at(item, g.x, g.y, g.orientation)
    return ref


@settings(max_examples=80, **SETTINGS)
@given(ref=packings("stable"))
def test_every_stable_packing_stands(ref: ReferenceBin):
    """The physics oracle: after every placement under ``stable``, contact forces exist that hold
    every box (it does not know the rule)."""
    boxes = [(*p.position, *p.size) for p in ref.placements]
    tops = Tops(ref.spec.container_dims, boxes)
    for why in tops.whys:
        event(why)
    event(f"{sum(b[2] > 0 for b in boxes)} boxes off the floor")
    for n in range(1, len(boxes) + 1):
        assert lp_balanced(boxes[:n]), f"placement {n - 1} of {boxes} cannot stand"


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_full_support_implies_stable(data):
    """On a bin built with ``full`` placements, every ``full``-feasible placement is
    ``stable``-feasible (the rules see the same column tops: ``top_safe`` is kept by every
    rule)."""
    L, W, H = (data.draw(st.integers(2, 7), "L"), data.draw(st.integers(2, 7), "W"), 6)
    ref = ReferenceBin(spec_of((L, W, H), "full"))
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


@settings(max_examples=60, **SETTINGS)
@given(ref=packings("none"))
def test_column_tops_are_a_function_of_the_placements(ref: ReferenceBin):
    """``top_id`` / ``top_safe`` after any sequence (here under ``none``: many boxes that
    ``stable`` refuses) equal a recomputation from the list of placements."""
    boxes = [(*p.position, *p.size) for p in ref.placements]
    top_id, top_safe = stable_tops(ref.spec.container_dims, boxes)
    np.testing.assert_array_equal(ref.top_id, top_id)
    np.testing.assert_array_equal(ref.top_safe, top_safe)
    refused = sum(tuple(q) == EMPTY_SAFE_RECT for q in Tops(ref.spec.container_dims, boxes).safe)
    event("some boxes that stable refuses" if refused else "no box that stable refuses")


def test_random_stable_packings_in_the_engine_stand():
    """Bigger bins, the engine's grid candidates (``all``), random choices: the reference
    agrees at every step, every packing stands, and every case of the rule was met."""
    spec = spec_of((10, 8, 10), "stable", rotation=True)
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
        assert len(boxes) > 15 and lp_balanced(boxes)
        whys |= {w.split(",")[0] for w in Tops(spec.container_dims, boxes).whys}
        whys |= {w for w in Tops(spec.container_dims, boxes).whys if "Q" in w}
    assert {"floor", "one supporter", "2 supporters"} <= whys, whys
    assert any("cut" in w for w in whys), whys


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
