"""Hand-built bins whose candidates, keys, actions, support and extreme points were worked out on paper.

Every case is built twice: on a :class:`~tibin.reference.ReferenceBin` and on a 1-bin
:class:`~tibin.engine.PackingEngine`, by the same placements at chosen extreme points, and both
must give the numbers computed by hand in the comments (and agree with each other on the whole
state after every step).

Notation: an item is ``(l, w, h)``; a placement at EP ``(x, y)`` with oriented size ``(a, b, c)``
rests at ``z``; ``init(x, y, z) = (L - x) + (W - y) + (H - z)``; a "+3" cell is an empty cell
with an occupied face neighbour. ``min_h[p, q] <= c`` means a seen item fits ``p x q``.

How the engine is steered to a chosen EP: after ``show`` it uses the natural HHPPO action when
one of the 6 actions points at that (slot, orientation); otherwise it writes that slot into
``engine.action_slot`` of action 0 or 1 (orientation 0 or 1) before ``place``, i.e. it drives
``place_items`` through action 0..1 with a chosen slot. The support-rule cases (5) set the height
map directly: on the reference through ``heights``, on the engine through ``state.heights``
(the candidate kernel reads only heights, column scores, EPs and ``min_h``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tibin import kernels as K
from tibin.engine import PackingEngine
from tibin.reference import (
    PENALTY_OTHER_ORIENTATION,
    PENALTY_OTHER_POINT,
    Candidate,
    ReferenceBin,
)
from tibin.types import ContainerSpec

_ENGINES: dict[ContainerSpec, PackingEngine] = {}


def engine_for(spec: ContainerSpec) -> PackingEngine:
    eng = _ENGINES.get(spec)
    if eng is None:
        eng = _ENGINES[spec] = PackingEngine(spec, 1)
    eng.reset()
    return eng


def as_array(cands) -> np.ndarray:
    return np.array([[[c.feasible, c.z, c.waste, c.key, c.score] for c in row] for row in cands])


class Twin:
    """A reference bin and a 1-bin engine driven by the same steps, compared after each one."""

    def __init__(self, dims, rule: str = "partial", rotation: bool = False, max_eps: int = 16):
        self.spec = ContainerSpec(tuple(dims), rule, allow_rotation=rotation, max_eps=max_eps)
        self.ref = ReferenceBin(self.spec)
        self.eng = engine_for(self.spec)
        self.compare_state()

    # ----------------------------------------------------------------- inspection
    def eps(self) -> dict[int, tuple[int, int, int]]:
        """Live EPs ``{slot: (x, y, z)}``, identical in both."""
        ref = {int(e): tuple(int(v) for v in self.ref.ep_pos[e]) for e in np.flatnonzero(self.ref.ep_valid)}
        st = self.eng.state
        valid = st.ep_valid[0].numpy()
        eng = {int(e): tuple(int(v) for v in st.ep_pos[0, e]) for e in np.flatnonzero(valid)}
        assert ref == eng
        return ref

    def slot(self, x: int, y: int) -> int:
        found = [e for e, p in self.eps().items() if p[:2] == (x, y)]
        assert len(found) == 1, f"no live EP at ({x}, {y}): {self.eps()}"
        return found[0]

    def last_slots(self) -> list[int]:
        assert self.ref.last_slots == self.eng.state.last_slots[0].tolist()
        return list(self.ref.last_slots)

    def compare_state(self) -> None:
        ref, st = self.ref, self.eng.state
        np.testing.assert_array_equal(ref.grid, st.grid[0].numpy())
        np.testing.assert_array_equal(ref.heights, st.heights[0].numpy())
        np.testing.assert_array_equal(ref.score, st.score[0].numpy())
        np.testing.assert_array_equal(np.cumsum(ref.score, axis=2), st.colsum[0, :, :, 1:].numpy())
        np.testing.assert_array_equal(ref.min_h, st.min_h[0].numpy())
        self.eps()
        self.last_slots()
        stats = st.stats[0].tolist()
        assert stats[K.ST_NUM_ITEMS] == ref.num_items
        assert stats[K.ST_VOLUME] == ref.placed_volume
        assert stats[K.ST_WASTE] == ref.total_waste
        assert stats[K.ST_EP_OVERFLOW] == ref.ep_overflow

    # ----------------------------------------------------------------- steps
    def show(self, item):
        """Show ``item`` to both; candidates, action slots and feasibility must agree."""
        cands = self.ref.candidates(item)
        feasible = int(self.eng.show(torch.tensor([item], dtype=torch.int32))[0])
        np.testing.assert_array_equal(as_array(cands), self.eng.cand[0].numpy())
        np.testing.assert_array_equal(self.ref.min_h, self.eng.state.min_h[0].numpy())
        slots = self.ref.action_slots(cands)
        assert slots == self.eng.action_slot[0].tolist()
        assert self.ref.action_feasible(cands, slots) == [bool(v) for v in self.eng.action_feasible[0]]
        assert self.ref.any_feasible(cands) == bool(feasible)
        return cands

    def candidate(self, item, x: int, y: int, o: int = 0) -> Candidate:
        """Show ``item``; its candidate at the EP ``(x, y)`` with orientation ``o``."""
        return self.show(item)[self.slot(x, y)][o]

    def action_slots(self, item) -> list[int]:
        cands = self.show(item)
        return self.ref.action_slots(cands)

    def place(self, item, x: int, y: int, o: int = 0):
        """Place ``item`` at the EP ``(x, y)`` with orientation ``o`` in both."""
        cands = self.show(item)
        slot = self.slot(x, y)
        assert cands[slot][o].feasible, f"{item} at ({x}, {y}) o={o} is infeasible"
        act_slot = self.eng.action_slot[0].tolist()
        act_feas = self.eng.action_feasible[0].tolist()
        natural = [a for a in range(6) if a % 2 == o and act_slot[a] == slot and act_feas[a]]
        action = natural[0] if natural else o
        if not natural:  # steer action `o` (kind 0) to the chosen slot
            self.eng.action_slot[0, action] = slot
            self.eng.action_feasible[0, action] = 1
        pl = self.ref.place(item, slot, o, 0, kind=action // 2)
        self._place_engine(action, pl)
        return pl

    def act(self, item, action: int):
        """Take the HHPPO ``action`` (with the fallback) in both; the reference's Placement."""
        cands = self.show(item)
        slot, o, penalty = self.ref.resolve(action, cands, self.ref.action_slots(cands))
        pl = self.ref.place(item, slot, o, penalty, kind=action // 2)
        self._place_engine(action, pl)
        return pl

    def _place_engine(self, action: int, pl) -> None:
        rec = self.eng.place(torch.tensor([action], dtype=torch.int32))[0].tolist()
        want = [pl.slot, pl.orientation, *pl.position, *pl.size, pl.waste, pl.score, pl.penalty, pl.kind]
        assert rec == want
        self.compare_state()


# =============================================================================== (1)-(3) keys
def test_key_0_flush_against_wall_and_neighbour():
    # Container 4 x 4 x 3, no rotation. A = (2, 4, 1) at the origin: front point dropped
    # (y + b = 4 = W), right point (2, 0, 0), upper (0, 0, 1).
    t = Twin((4, 4, 3))
    t.place((2, 4, 1), 0, 0)
    assert sorted(t.eps().values()) == [(0, 0, 1), (2, 0, 0)]
    # B = (2, 4, 2) at (2, 0, 0): x + a = 4 = L so rx = 0, y + b = 4 = W so ry = 0: both residuals
    # empty -> key 0 (B touches the +x wall, the +y wall and A on its -x side).
    cd = t.candidate((2, 4, 2), 2, 0)
    assert (cd.feasible, cd.z, cd.waste, cd.key) == (True, 0, 0, 0)
    # The same B on top of A at (0, 0, 1): rx = 2 (columns x = 2, 3 have height 0 <= 1), ry = 0.
    # rx >= ry: x-residual 2 x (4 + 0) = 2 x 4, c = 2; A (2, 4, 1) was seen: min_h[2, 4] = 1 <= 2,
    # available -> key 1.
    cd = t.candidate((2, 4, 2), 0, 0)
    assert (cd.feasible, cd.z, cd.key) == (True, 1, 1)
    # with the reference's helper directly
    assert t.ref.priority_key(2, 0, 2, 4, 2, 0) == 0
    assert t.ref.priority_key(0, 0, 2, 4, 2, 1) == 1


@pytest.mark.parametrize("seen", [True, False])
def test_key_1_gap_fits_a_seen_item(seen: bool):
    # Container 6 x 4 x 3, no rotation. Optionally show S = (1, 4, 1) first (not placed):
    # min_h[p, q] = 1 for p >= 1, q >= 4.
    # A = (5, 4, 1) at the origin: rx = 1 (column strip x = 5 is empty), ry = 0 (y + b = W).
    # rx >= ry: x-residual 1 x (4 + 0) = 1 x 4, y-residual 5 x 0 (empty); c = 1.
    #   with S seen: min_h[1, 4] = 1 <= 1 -> available -> key 1
    #   without:     A itself (5 x 4) does not fit 1 x 4 -> wasted 1 * 4 * 1 = 4 -> key 5
    t = Twin((6, 4, 3))
    if seen:
        t.show((1, 4, 1))
        assert t.ref.min_h[1, 4] == 1 and t.ref.min_h[1, 3] > 1
    cd = t.candidate((5, 4, 1), 0, 0)
    assert cd.feasible and cd.key == (1 if seen else 5)
    pl = t.place((5, 4, 1), 0, 0)
    assert pl.position == (0, 0, 0)
    # the residual 1 x 4 is there: S now fits the right point exactly with key 0
    if seen:
        assert t.candidate((1, 4, 1), 5, 0).key == 0


def test_key_bounded_by_a_higher_column():
    # Container 6 x 4 x 3, no rotation.
    #   A = (2, 4, 1) at (0, 0): EPs right (2, 0, 0), upper (0, 0, 1).
    #   T = (1, 4, 3) at (2, 0): a wall of height 3 at x = 2; its upper point is dropped (z + c = H).
    # X = (1, 3, 1) at (0, 0, 1) (on A): rx: x = 1 has height 1 <= 1, x = 2 has 3 > 1 -> rx = 1;
    # ry: row y = 3 over x = 0 has height 1 -> ry = 1. rx >= ry: x-residual 1 x (3 + 1) = 1 x 4,
    # y-residual 1 x 1; c = 1. Seen: A, T, X (1 x 3 is the smallest footprint): 1 x 4 available
    # (X fits, h 1 <= 1), 1 x 1 fits nothing -> wasted 1 * 1 * 1 -> key 2.
    t = Twin((6, 4, 3))
    t.place((2, 4, 1), 0, 0)
    t.place((1, 4, 3), 2, 0)
    assert sorted(t.eps().values()) == [(0, 0, 1), (3, 0, 0)]
    cd = t.candidate((1, 3, 1), 0, 0)
    assert (cd.feasible, cd.z, cd.key) == (True, 1, 2)


@pytest.mark.parametrize(
    "shown, key",
    [
        # Container 6 x 4 x 3, no rotation. A = (4, 3, 2) at the origin:
        # rx = 2 (strips x = 4, 5 over y 0..2 are empty), ry = 1 (row y = 3 over x 0..3).
        # rx >= ry: the corner 2 x 1 goes to the x-residual: x-res 2 x (3 + 1) = 2 x 4,
        # y-res 4 x 1; c = 2. A (4 x 3) fits neither.
        ([], 1 + 2 * 4 * 2 + 4 * 1 * 2),  # both wasted: 1 + 16 + 8 = 25
        ([(4, 1, 1)], 1 + 2 * 4 * 2),  # 4 x 1 available (S = 4 x 1 fits): 1 + 16 = 17
        # S = (2, 4, 1) fits 2 x 4 but not 4 x 1: 1 + 8 = 9. Without the corner transfer
        # (2 x 3 and 4 x 1) it would be 1 + 12 + 8 = 21; with the corner on y (2 x 3, 6 x 1) 25.
        ([(2, 4, 1)], 1 + 4 * 1 * 2),
        ([(2, 4, 1), (4, 1, 1)], 1),  # both available
        ([(2, 4, 3)], 25),  # fits 2 x 4 but is taller than c = 2: not available
    ],
)
def test_key_wasted_corner_to_x_when_rx_ge_ry(shown, key):
    t = Twin((6, 4, 3))
    for item in shown:
        t.show(item)
    assert t.candidate((4, 3, 2), 0, 0).key == key
    t.place((4, 3, 2), 0, 0)


@pytest.mark.parametrize(
    "shown, key",
    [
        # Container 4 x 6 x 3, no rotation. A = (3, 4, 2) at the origin:
        # rx = 1 (strip x = 3 over y 0..3), ry = 2 (rows y = 4, 5 over x 0..2).
        # rx < ry: the corner 1 x 2 goes to the y-residual: x-res 1 x 4, y-res (3 + 1) x 2 = 4 x 2;
        # c = 2. A fits neither.
        ([], 1 + 1 * 4 * 2 + 4 * 2 * 2),  # 1 + 8 + 16 = 25
        # S = (4, 2, 1) fits 4 x 2, not 1 x 4: 1 + 8 = 9. Corner on x instead (1 x 6, 3 x 2): 25;
        # no corner (1 x 4, 3 x 2): 1 + 8 + 12 = 21.
        ([(4, 2, 1)], 1 + 1 * 4 * 2),
        ([(1, 4, 2)], 1 + 4 * 2 * 2),  # 1 x 4 available only: 17
    ],
)
def test_key_wasted_corner_to_y_when_rx_lt_ry(shown, key):
    t = Twin((4, 6, 3))
    for item in shown:
        t.show(item)
    assert t.candidate((3, 4, 2), 0, 0).key == key


def test_key_tie_rx_eq_ry_gives_corner_to_x():
    # Container 5 x 5 x 3, no rotation. A = (3, 3, 2) at the origin: rx = ry = 2.
    # rx >= ry: x-res 2 x (3 + 2) = 2 x 5, y-res 3 x 2, c = 2. S = (2, 5, 1) fits 2 x 5 only:
    # key 1 + 3 * 2 * 2 = 13 (corner on y instead: 2 x 3 and 5 x 2, both wasted: 1 + 12 + 20 = 33).
    t = Twin((5, 5, 3))
    t.show((2, 5, 1))
    assert t.candidate((3, 3, 2), 0, 0).key == 13


def test_key_uses_rotated_seen_items():
    # Container 6 x 4 x 3 WITH rotation. A = (4, 3, 2) as in the rx >= ry case: x-res 2 x 4,
    # y-res 4 x 1. S = (1, 4, 1) seen: rotated it is 4 x 1, so 4 x 1 is available; 2 x 4 is
    # available too (S unrotated, 1 x 4 fits 2 x 4) -> key 1. (Without rotation: key 1 + 8 = 9.)
    t = Twin((6, 4, 3), rotation=True)
    t.show((1, 4, 1))
    assert t.ref.min_h[4, 1] == 1
    assert t.candidate((4, 3, 2), 0, 0, o=0).key == 1
    t2 = Twin((6, 4, 3), rotation=False)
    t2.show((1, 4, 1))
    assert t2.candidate((4, 3, 2), 0, 0).key == 9


# =============================================================================== (4) best other
def _three_blocks(dims, rule: str) -> Twin:
    """Container 6 x 6 x 3, no rotation: A = (2, 2, 2) at the origin, B = (2, 2, 1) at its right
    point, C = (2, 2, 1) at A's front point.

    After A: slot 0 front (0, 2, 0), 1 right (2, 0, 0), 2 upper (0, 0, 2).
    B at slot 1 (2, 0, 0): slot 1 dropped. front starts at (2, 2), slides along -x over the empty
    (1, 2), (0, 2) to (0, 2, 0) = slot 0 (merged). right (4, 0, 0) takes slot 1, upper (2, 0, 1)
    slot 3.
    C at slot 0 (0, 2, 0): slot 0 dropped. front (0, 4, 0) takes slot 0; right starts at (2, 2),
    cannot slide to (2, 1) (B, height 1 > 0): (2, 2, 0) slot 4; upper (0, 2, 1) slot 5.
    Live: 0 (0,4,0)  1 (4,0,0)  2 (0,0,2)  3 (2,0,1)  4 (2,2,0)  5 (0,2,1); last slots [0, 4].
    """
    t = Twin(dims, rule)
    t.place((2, 2, 2), 0, 0)
    assert t.eps() == {0: (0, 2, 0), 1: (2, 0, 0), 2: (0, 0, 2)}
    t.place((2, 2, 1), 2, 0)
    assert t.eps() == {0: (0, 2, 0), 1: (4, 0, 0), 2: (0, 0, 2), 3: (2, 0, 1)}
    assert t.last_slots() == [0, 1]
    t.place((2, 2, 1), 0, 2)
    assert t.eps() == {0: (0, 4, 0), 1: (4, 0, 0), 2: (0, 0, 2), 3: (2, 0, 1), 4: (2, 2, 0), 5: (0, 2, 1)}
    assert t.last_slots() == [0, 4]
    return t


def test_best_other_highest_score_among_equal_keys():
    # X = (2, 2, 1); the "other" slots are 1, 2, 3, 5 (0 and 4 are the last front / right).
    # All keys are 1 (every residual is >= 2 x 2 and X itself fits it):
    #   slot 2 (0,0,2) on A: rx = 4, ry = 4 -> 4 x 6 and 2 x 4.
    #   slot 3 (2,0,1) on B: rx = 2, ry = 4 -> 2 x 2 and 4 x 4.  slot 5 mirrored: 4 x 4 and 2 x 2.
    #   slot 1 (4,0,0): rx = 0, ry = 4 -> 2 x 4.
    # Scores, init = (6 - x) + (6 - y) + (3 - z):
    #   slot 2, z = 2: 13 + 12 + 12 + 11, all +3 (A below)            = 60
    #   slot 3, z = 1: 12 + 11 + 11 + 10, all +3 (B below)            = 56
    #   slot 5, z = 1: mirror image of slot 3                         = 56
    #   slot 1, z = 0: 11 + 10 + 10 + 9, +3 on (4,0), (4,1) (B at x=3) = 46
    # -> best other = slot 2.
    t = _three_blocks((6, 6, 3), "partial")
    cands = t.show((2, 2, 1))
    got = {e: (cands[e][0].key, cands[e][0].score) for e in (1, 2, 3, 5)}
    assert got == {1: (1, 46), 2: (1, 60), 3: (1, 56), 5: (1, 56)}
    assert t.action_slots((2, 2, 1)) == [0, 0, 4, 4, 2, -1]  # o 1: no rotation, no 'other'
    pl = t.act((2, 2, 1), 4)
    assert (pl.slot, pl.position, pl.penalty, pl.kind) == (2, (0, 0, 2), 0, 2)


def test_best_other_lowest_slot_among_equal_key_and_score():
    # X = (2, 2, 2): slot 2 (0,0,2) is infeasible (z + c = 4 > 3).
    #   slot 3 (2,0,1): z = 1, key 1 (2 x 2, 4 x 4; min_h = 1 from B). Score:
    #     z = 1: 12 + 11 + 11 + 10, all +3 (B below)  = 56
    #     z = 2: 11 + 10 + 10 + 9, no neighbour        = 40  -> 96
    #   slot 5 (0,2,1): the mirror image (L = W, A symmetric): key 1, 96.
    #   slot 1 (4,0,0): z = 0: 11 + 10 + 10 + 9 + 3 + 3 = 46; z = 1: 10 + 9 + 9 + 8 = 36 -> 82.
    # -> tie of slots 3 and 5 on (key 1, score 96): the lower slot, 3.
    t = _three_blocks((6, 6, 3), "partial")
    cands = t.show((2, 2, 2))
    assert not cands[2][0].feasible
    got = {e: (cands[e][0].key, cands[e][0].score) for e in (1, 3, 5)}
    assert got == {1: (1, 82), 3: (1, 96), 5: (1, 96)}
    assert t.action_slots((2, 2, 2)) == [0, 0, 4, 4, 3, -1]
    pl = t.act((2, 2, 2), 4)
    assert (pl.slot, pl.position) == (3, (2, 0, 1))


def test_best_other_lowest_key_beats_higher_score():
    # Support rule "none" (so that long items may overhang). Y = (2, 6, 1):
    #   slot 1 (4,0,0): x + a = 6 = L -> rx = 0; y + b = 6 = W -> ry = 0: key 0.
    #     score z = 0: x = 4: 11+10+9+8+7+6 = 51, x = 5: 10+9+8+7+6+5 = 45, +3 on (4,0), (4,1)
    #     (B at x = 3)                                                         -> 102
    #   slot 2 (0,0,2): z = 2 (A), waste 2*2*(2-1) + 2*2*2 = 12 cells; rx = 4, ry = 0:
    #     x-res 4 x 6, Y fits -> key 1. score z = 2: x = 0: 13+12+11+10+9+8 = 63, x = 1: 57,
    #     +3 on the 4 cells above A                                            -> 132
    #   slot 3 (2,0,1): z = 1, rx = 2 -> 2 x 6, key 1. score z = 1: 57 + 51 + 4 * 3 -> 120
    #   slot 5 (0,2,1): y + b = 8 > 6, infeasible.
    # -> best other = slot 1 (key 0) despite the lowest score.
    t = _three_blocks((6, 6, 3), "none")
    cands = t.show((2, 6, 1))
    got = {e: (cands[e][0].feasible, cands[e][0].key, cands[e][0].score) for e in (1, 2, 3, 5)}
    assert got == {1: (True, 0, 102), 2: (True, 1, 132), 3: (True, 1, 120), 5: (False, 0, 0)}
    assert cands[2][0].waste == 12
    assert t.action_slots((2, 6, 1))[4] == 1
    pl = t.act((2, 6, 1), 4)
    assert (pl.slot, pl.position, pl.penalty) == (1, (4, 0, 0), 0)


def test_best_other_excludes_last_front_and_right():
    # After A, B, C (partial), X = (2, 2, 3): only the floor EPs fit (z + 3 <= 3): slots 0, 1, 4.
    # All keys 1 (slot 4: rx = ry = 2 -> 2 x 4, 2 x 2; slot 1: 2 x 4; slot 0 (0,4,0): rx = 4,
    # ry = 0 -> 4 x 2; min_h[2, 2] = 1). Scores, init = (6 - x) + (6 - y) + (3 - z):
    #   slot 4 (2,2,0): z 0: 11 + 10 + 10 + 9, +3 on (2,2) (B and C), (3,2) (B), (2,3) (C) = 49;
    #                   z 1: 10 + 9 + 9 + 8 = 36 (B, C are 1 high); z 2: 9 + 8 + 8 + 7 = 32 -> 117
    #   slot 1 (4,0,0): z 0: 46 (as before); z 1: 36; z 2: 32                             -> 114
    #   slot 0 (0,4,0): z 0: 11 + 10 + 10 + 9, +3 on (0,4), (1,4) (C) = 46; 36; 32          -> 114
    # Slot 4 is the best candidate, but it is the last right point and slot 0 the last front
    # point: the "other" action takes slot 1.
    t = _three_blocks((6, 6, 3), "partial")
    cands = t.show((2, 2, 3))
    feasible = [e for e in range(len(cands)) if cands[e][0].feasible]
    assert feasible == [0, 1, 4]
    assert [(cands[e][0].key, cands[e][0].score) for e in feasible] == [(1, 114), (1, 114), (1, 117)]
    assert t.action_slots((2, 2, 3)) == [0, 0, 4, 4, 1, -1]
    pl = t.act((2, 2, 3), 4)
    assert (pl.slot, pl.position, pl.penalty) == (1, (4, 0, 0), 0)


# =============================================================================== (5) support
def _heightmap_candidate(dims, rule: str, hmap, item, x: int = 0, y: int = 0) -> Candidate:
    """The candidate of ``item`` (orientation 0) at EP ``(x, y)`` over the hand-made height map
    ``hmap`` (shape ``(L, W)``), from the reference and from the engine (which must agree)."""
    spec = ContainerSpec(tuple(dims), rule, allow_rotation=False, max_eps=4)
    hmap = np.asarray(hmap, dtype=np.int32)
    ref = ReferenceBin(spec)
    ref.heights[...] = hmap
    ref.ep_pos[0] = (x, y, hmap[x, y])
    cd = ref.candidates(item)[0][0]
    eng = engine_for(spec)
    eng.state.heights[0] = torch.from_numpy(hmap)
    eng.state.ep_pos[0, 0] = torch.tensor([x, y, int(hmap[x, y])], dtype=torch.int32)
    eng.show(torch.tensor([item], dtype=torch.int32))
    assert eng.cand[0, 0, 0].tolist() == [cd.feasible, cd.z, cd.waste, cd.key, cd.score]
    a, b, c = item
    z = int(hmap[x : x + a, y : y + b].max())
    assert z + c <= dims[2]  # so that feasibility is the support rule alone
    assert ref.supported(x, y, a, b, z) == cd.feasible
    return cd


def _row(cells: str) -> np.ndarray:
    """'1110' -> heights [[1], [1], [1], [0]] of a container one cell wide."""
    return np.array([[int(v)] for v in cells])


@pytest.mark.parametrize(
    "cells, ok",
    [
        # 4 wide (a even): centre cells x = 1, 2; feasible iff both supported and the supported
        # run through them has L_space >= 3 (a / 2 = 2 < L_space, strict).
        ("1111", True),
        ("1110", True),  # 3 of 4: run x 0..2, L_space 3
        ("0111", True),  # 3 of 4: run x 1..3
        ("0110", False),  # 2 of 4: L_space 2, 4 < 4 fails
        ("1011", False),  # centre cell x = 1 unsupported (3 of 4 but not through the centre)
        ("1101", False),  # centre cell x = 2 unsupported
    ],
)
def test_partial_support_four_wide(cells: str, ok: bool):
    # W = 1: b = 1, centre column y = 0, W_space = 1 and 1 < 2 always holds.
    cd = _heightmap_candidate((4, 1, 3), "partial", _row(cells), (4, 1, 1))
    assert cd.feasible == ok
    if ok:
        assert (cd.z, cd.waste) == (1, cells.count("0"))


@pytest.mark.parametrize(
    "cells, ok",
    [
        # 5 wide (a odd): one centre cell x = 2; needs L_space >= 3 (5 < 2 * L_space).
        ("01110", True),
        ("11100", True),
        ("00111", True),
        ("00110", False),  # run x 2..3: L_space 2, 5 < 4 fails
        ("11011", False),  # centre unsupported although 4 of 5 are
        # 3 wide: centre x = 1, needs L_space >= 2
        ("110", True),
        ("011", True),
        ("010", False),
    ],
)
def test_partial_support_odd_width(cells: str, ok: bool):
    L = len(cells)
    assert _heightmap_candidate((L, 1, 3), "partial", _row(cells), (L, 1, 1)).feasible == ok


def _grid(rows: list[str]) -> np.ndarray:
    """Rows listed by y (top line y = 0), characters by x: heights[x, y]."""
    return np.array([[int(c) for c in r] for r in rows]).T


@pytest.mark.parametrize(
    "rows, ok",
    [
        # 4 x 4 item, centre cells x in {1, 2}, y in {1, 2}. L_space = min over the centre rows
        # y = 1, 2 of the run along x through x = 1..2; W_space likewise along y over x = 1, 2.
        (["0110", "1111", "1111", "0110"], True),  # runs 4 and 4
        (["0000", "1110", "1110", "0000"], False),  # L_space 3, but W_space 2: 4 < 4 fails
        (["0110", "1110", "1110", "0000"], True),  # L 3, W 3 (y 0..2 in columns 1, 2)
        (["0110", "1110", "0110", "0110"], False),  # row y = 2 has run 2: L_space = min(3, 2)
        (["0110", "1110", "1110", "0110"], True),  # both centre rows have run 3
        (["1111", "1111", "1101", "1111"], False),  # centre cell (2, 2) unsupported
    ],
)
def test_partial_support_two_dimensional(rows, ok):
    assert _heightmap_candidate((4, 4, 3), "partial", _grid(rows), (4, 4, 1)).feasible == ok


def test_partial_support_mixed_odd_even():
    # 3 x 4 item: centre x = 1 (odd), y = 1, 2 (even). Centre column x = 1: run along y must be
    # >= 3; centre rows y = 1, 2: runs along x >= 2.
    rows_ok = ["010", "110", "110", "000"]  # x=1 column y 0..2 (3); rows 1, 2: x 0..1 (2)
    rows_bad = ["000", "110", "110", "000"]  # column run 2: 4 < 4 fails
    rows_bad2 = ["010", "110", "010", "000"]  # row y = 2 run 1: 3 < 2 fails
    assert _heightmap_candidate((3, 4, 3), "partial", _grid(rows_ok), (3, 4, 1)).feasible
    assert not _heightmap_candidate((3, 4, 3), "partial", _grid(rows_bad), (3, 4, 1)).feasible
    assert not _heightmap_candidate((3, 4, 3), "partial", _grid(rows_bad2), (3, 4, 1)).feasible


def test_partial_support_built_by_placements():
    # The "1110" case built by placements, in a 4 x 1 x 3 container: P1 = (2, 1, 1) at the origin
    # (right point (2, 0, 0), upper (0, 0, 1)), P2 = (1, 1, 1) at (2, 0) -> heights [1, 1, 1, 0].
    # X = (4, 1, 1) at (0, 0, 1): z = 1, supported x 0..2, centre x 1, 2 -> feasible, waste 1.
    # The other maps above are set by hand: in a 1-wide container most of them (e.g. "0110", a low
    # cell at the footprint's corner) cannot be built by placements with an EP at that corner.
    t = Twin((4, 1, 3))
    t.place((2, 1, 1), 0, 0)
    t.place((1, 1, 1), 2, 0)
    cd = t.candidate((4, 1, 1), 0, 0)
    assert (cd.feasible, cd.z, cd.waste) == (True, 1, 1)
    t.place((4, 1, 1), 0, 0)
    assert t.ref.total_waste == 1


def test_full_support():
    assert _heightmap_candidate((3, 3, 3), "full", _grid(["111", "111", "111"]), (3, 3, 1)).feasible
    assert not _heightmap_candidate((3, 3, 3), "full", _grid(["111", "111", "110"]), (3, 3, 1)).feasible
    assert not _heightmap_candidate((3, 3, 3), "full", _grid(["111", "101", "111"]), (3, 3, 1)).feasible


@pytest.mark.parametrize(
    "rows, ok, why",
    [
        # s = share of footprint cells at the max height m = z; rm = max of the 4 corner heights,
        # at least 3 corners must be at rm.
        # branch 1, s > 0.95: 9 x 9 with the 4 corners at 0, the rest at 1: rm = 0 != z = 1, so
        # only branch 1 can hold: 77 / 81 = 0.9506 > 0.95 (7700 > 7695).
        (["011111110"] + ["111111111"] * 7 + ["011111110"], True, "s > 0.95 with rm != z"),
        # the same on 8 x 8: 60 / 64 = 0.9375: fails (rm != z rules out branches 2, 3)
        (["01111110"] + ["11111111"] * 6 + ["01111110"], False, "s <= 0.95 and rm != z"),
        # branch 2: 3 x 3, one corner low: rm = z = 1, 3 corners, s = 8/9 = 0.889 > 0.85
        (["111", "111", "110"], True, "3 corners, s > 0.85"),
        # 4 x 5 (a = 4 along x, b = 5 along y), one corner + 2 edge cells low: s = 17/20 = 0.85,
        # not > 0.85 (1700 > 1700 false); only 3 corners so branch 3 is out -> fails
        (["1111", "1111", "0111", "0111", "1110"], False, "3 corners, s = 0.85 exactly"),
        # branch 3: all 4 corners at z, s = 5/9 = 0.556 > 0.5
        (["101", "010", "101"], True, "4 corners, s > 0.5"),
        # 4 x 2: 4 corners at z, the 4 others low: s = 4/8 = 0.5, not > 0.5 -> fails
        (["1001", "1001"], False, "4 corners, s = 0.5 exactly"),
        # fewer than 3 corners at the max fails even with s > 0.95: 7 x 7, two corners at 0:
        # s = 47/49 = 0.959 but only 2 corners at rm = 1
        (["0111110"] + ["1111111"] * 6, False, "2 corners at rm, s > 0.95"),
        # two corners at 0, z = 1: rm = 1 with 2 corners -> fails
        (["011", "111", "110"], False, "2 corners at rm"),
        # branch 2 needs rm == z: 4 x 7, three corners at 1, one at 0, the rest at z = 2:
        # rm = 1 != z, s = 24/28 = 0.857 > 0.85 but branch 2 is out, branch 1 needs > 0.95
        (["1221"] + ["2222"] * 5 + ["1220"], False, "3 corners at rm < z, s > 0.85"),
        # 3 corners at rm = 1 but s = 6/9 = 0.667: branch 2 needs > 0.85, branch 3 needs 4 corners
        (["111", "000", "110"], False, "3 corners, s too low"),
    ],
)
def test_drl2021_support(rows, ok: bool, why: str):
    hmap = _grid(rows)
    L, W = hmap.shape
    cd = _heightmap_candidate((L, W, 3), "drl2021", hmap, (L, W, 1))
    assert cd.feasible == ok, why
    if ok:
        assert cd.z == 1 and cd.waste == int((hmap == 0).sum())


# =============================================================================== (6) EPs
def test_ep_front_slides_along_minus_x():
    # Container 6 x 6 x 3. A = (2, 2, 1) at the origin -> 0 front (0,2,0), 1 right (2,0,0),
    # 2 upper (0,0,1).
    # B = (2, 3, 1) at (2, 0): front starts at (2, 3) (height 0 <= 0) and slides along -x over
    # (1, 3), (0, 3) (height 0) to (0, 3, 0). right (4, 0, 0), upper (2, 0, 1).
    t = Twin((6, 6, 3))
    t.place((2, 2, 1), 0, 0)
    assert t.eps() == {0: (0, 2, 0), 1: (2, 0, 0), 2: (0, 0, 1)}
    t.place((2, 3, 1), 2, 0)
    # slot 1 (2,0,0) is dropped (its column rose) and reused first, by the front point
    assert t.eps() == {0: (0, 2, 0), 1: (0, 3, 0), 2: (0, 0, 1), 3: (4, 0, 0), 4: (2, 0, 1)}
    assert t.last_slots() == [1, 3]


def test_ep_front_slide_stops_at_a_higher_column():
    # A as above; B = (2, 1, 1) at (2, 0): front starts at (2, 1) (height 0 <= 0); (1, 1) has
    # height 1 (A) > 0, so it stays at (2, 1, 0).
    t = Twin((6, 6, 3))
    t.place((2, 2, 1), 0, 0)
    t.place((2, 1, 1), 2, 0)
    assert t.eps() == {0: (0, 2, 0), 1: (2, 1, 0), 2: (0, 0, 1), 3: (4, 0, 0), 4: (2, 0, 1)}
    assert t.last_slots() == [1, 3]


def test_ep_right_slides_along_minus_y_and_stops():
    # A = (2, 2, 1) at the origin; C = (3, 2, 1) at its front point (0, 2): right starts at
    # (3, 2) and slides along -y over (3, 1), (3, 0) (height 0) to (3, 0, 0).
    t = Twin((6, 6, 3))
    t.place((2, 2, 1), 0, 0)
    t.place((3, 2, 1), 0, 2)
    # slot 0 (0,2,0) dropped; front (0,4,0) reuses it; right (3,0,0) new slot 3; upper (0,2,1) 4
    assert t.eps() == {0: (0, 4, 0), 1: (2, 0, 0), 2: (0, 0, 1), 3: (3, 0, 0), 4: (0, 2, 1)}
    # C' = (1, 2, 1) instead: right starts at (1, 2); (1, 1) has height 1 (A) > 0: stays (1, 2, 0)
    t = Twin((6, 6, 3))
    t.place((2, 2, 1), 0, 0)
    t.place((1, 2, 1), 0, 2)
    assert t.eps() == {0: (0, 4, 0), 1: (2, 0, 0), 2: (0, 0, 1), 3: (1, 2, 0), 4: (0, 2, 1)}
    assert t.last_slots() == [0, 3]


def test_ep_projection_down_drop_inside_and_merge():
    # A = (2, 2, 1) at the origin; U = (2, 3, 1) at its upper point (0, 0, 1) (overhangs y = 2,
    # partial: centre (x 0..1, y 1) supported, W_space 2 > 3/2).
    #   dropped: the upper point (0, 0, 1) (its column rose to 2) and the front point (0, 2, 0)
    #   (column (0, 2) rose to 2: it is under U).
    #   front: starts at (0, 3), height 0 <= 1, projected down onto the floor: (0, 3, 0).
    #   right: starts at (2, 0), height 0 <= 1, no slide (y = 0), down: (2, 0, 0) = A's right point
    #   -> merged into slot 1.
    #   upper: (0, 0, 2).
    t = Twin((6, 6, 3))
    t.place((2, 2, 1), 0, 0)
    t.place((2, 3, 1), 0, 0)
    assert t.eps() == {0: (0, 3, 0), 1: (2, 0, 0), 2: (0, 0, 2)}
    assert t.last_slots() == [0, 1]
    assert t.ref.total_waste == 2  # (0, 2, 0) and (1, 2, 0) under U


def test_ep_dropped_at_walls_and_higher_columns():
    # Container 4 x 4 x 3. A = (1, 2, 1) at the origin: 0 front (0,2,0), 1 right (1,0,0),
    # 2 upper (0,0,1).
    # T = (2, 2, 3) at (0, 2): front dropped (y + b = 4 = W), upper dropped (z + c = 3 = H);
    # right starts at (2, 2) and slides along -y to (2, 0, 0): new slot 0 (slot 0 was freed).
    # B = (1, 2, 1) at (1, 0): front starts at (1, 2), height 3 (T) > 0: dropped; right (2, 0, 0)
    # duplicates slot 0: merged; upper (1, 0, 1) takes slot 1 (B's own, freed).
    # R = (2, 2, 1) at (2, 0): right dropped (x + a = 4 = L); front starts at (2, 2), cannot
    # slide onto (1, 2) (T, height 3): (2, 2, 0) in slot 0; upper (2, 0, 1) in slot 3.
    t = Twin((4, 4, 3))
    t.place((1, 2, 1), 0, 0)
    assert t.eps() == {0: (0, 2, 0), 1: (1, 0, 0), 2: (0, 0, 1)}
    t.place((2, 2, 3), 0, 2)
    assert t.eps() == {0: (2, 0, 0), 1: (1, 0, 0), 2: (0, 0, 1)}
    assert t.last_slots() == [-1, 0]
    t.place((1, 2, 1), 1, 0)
    assert t.eps() == {0: (2, 0, 0), 1: (1, 0, 1), 2: (0, 0, 1)}
    assert t.last_slots() == [-1, 0]
    t.place((2, 2, 1), 2, 0)
    assert t.eps() == {0: (2, 2, 0), 1: (1, 0, 1), 2: (0, 0, 1), 3: (2, 0, 1)}
    assert t.last_slots() == [0, -1]


def test_ep_overflow_loses_points():
    # max_eps = 4. A = (1, 1, 1) at the origin: slots 0 (0,1,0), 1 (1,0,0), 2 (0,0,1).
    # B = (1, 1, 1) at (1, 0): slot 1 dropped; front (1, 1) slides to (0, 1) -> merged slot 0;
    # right (2, 0, 0) -> slot 1; upper (1, 0, 1) -> slot 3. C = (1, 1, 1) at (2, 0): slot 1
    # dropped; front slides from (2, 1) to (0, 1): merged; right (3, 0, 0) -> slot 1; upper
    # (2, 0, 1): no free slot -> lost, ep_overflow = 1.
    t = Twin((6, 6, 3), max_eps=4)
    t.place((1, 1, 1), 0, 0)
    t.place((1, 1, 1), 1, 0)
    assert t.eps() == {0: (0, 1, 0), 1: (2, 0, 0), 2: (0, 0, 1), 3: (1, 0, 1)}
    t.place((1, 1, 1), 2, 0)
    assert t.eps() == {0: (0, 1, 0), 1: (3, 0, 0), 2: (0, 0, 1), 3: (1, 0, 1)}
    assert t.ref.ep_overflow == 1 and int(t.eng.ep_overflow[0]) == 1


# =============================================================================== (7) fallback
def test_fallback_other_orientation_penalty_5():
    # Container 4 x 2 x 3 with rotation, empty bin (all three actions point at the origin,
    # slot 0). Item (2, 3, 1): orientation 0 is 2 x 3 (y 3 > 2), orientation 1 is 3 x 2: fits.
    # Action 0 (front, o 0): infeasible, action 1 feasible -> slot 0, o 1, penalty 5.
    t = Twin((4, 2, 3), rotation=True)
    assert t.action_slots((2, 3, 1)) == [0, 0, 0, 0, -1, 0]
    pl = t.act((2, 3, 1), 0)
    assert (pl.slot, pl.orientation, pl.size, pl.penalty) == (0, 1, (3, 2, 1), PENALTY_OTHER_ORIENTATION)
    # Action 4 (other, o 0) on an empty bin: no feasible o-0 point, so slot -1; action 5 feasible
    t2 = Twin((4, 2, 3), rotation=True)
    pl = t2.act((2, 3, 1), 4)
    assert (pl.slot, pl.orientation, pl.penalty, pl.kind) == (0, 1, 5, 2)


def test_fallback_nearest_point_penalty_10_same_orientation_first():
    # Container 6 x 6 x 3 with rotation. A = (4, 2, 1) at the origin: 0 front (0,2,0),
    # 1 right (4,0,0), 2 upper (0,0,1). X = (3, 3, 1) (square: both orientations alike):
    #   slot 0 (0,2,0): fits on the floor; slot 1 (4,0,0): x 4 + 3 > 6, infeasible either way;
    #   slot 2 (0,0,1): z = 1, centre (1, 1) supported, L_space 3, W_space 2 (y 0..1): feasible.
    # Action 2 (right, o 0) and 3 (right, o 1) are infeasible -> penalty 10, nearest to the right
    # point (4, 0, 0): slot 0 at d^2 = 16 + 4 = 20, slot 2 at 16 + 1 = 17 -> slot 2, with the
    # action's own orientation first (o 1 for action 3 although o 0 ties on key and score).
    for action, o in [(2, 0), (3, 1)]:
        t = Twin((6, 6, 3), rotation=True)
        t.place((4, 2, 1), 0, 0)
        assert t.eps() == {0: (0, 2, 0), 1: (4, 0, 0), 2: (0, 0, 1)}
        cands = t.show((3, 3, 1))
        assert [cands[1][k].feasible for k in (0, 1)] == [False, False]
        assert cands[2][0] == cands[2][1] and cands[2][0].feasible
        pl = t.act((3, 3, 1), action)
        assert (pl.slot, pl.orientation, pl.position, pl.penalty) == (2, o, (0, 0, 1), PENALTY_OTHER_POINT)


def test_fallback_without_a_point_uses_last_position():
    # Container 4 x 4 x 3, no rotation. A = (2, 4, 1) at the origin: front dropped (y + b = W),
    # so the last front slot is -1; 0 right (2,0,0), 1 upper (0,0,1); last position (0, 0, 0).
    # X = (2, 4, 1): slot 0 fits (key 0), slot 1 on A fits (key 1: x-res 2 x 4, A fits).
    # Action 0 (front): slot -1, action 1 likewise -> penalty 10, nearest to the last position
    # (0,0,0): slot 1 (0,0,1) d^2 = 1 beats slot 0 (2,0,0) d^2 = 4, although its key is worse.
    t = Twin((4, 4, 3))
    t.place((2, 4, 1), 0, 0)
    assert t.last_slots() == [-1, 0]
    cands = t.show((2, 4, 1))
    assert (cands[0][0].key, cands[1][0].key) == (0, 1)
    pl = t.act((2, 4, 1), 0)
    assert (pl.slot, pl.position, pl.penalty) == (1, (0, 0, 1), PENALTY_OTHER_POINT)


def test_fallback_equal_distance_lowest_key():
    # Container 4 x 5 x 3, no rotation. A = (2, 2, 2) at the origin: 0 front (0,2,0),
    # 1 right (2,0,0), 2 upper (0,0,2). X = (2, 2, 2): slot 2 infeasible (2 + 2 > 3), so action 4
    # (other) has no point (-1) and action 5 (o 1, no rotation) neither -> penalty 10, nearest to
    # the last position (0,0,0): slots 0 and 1 both at d^2 = 4.
    #   slot 0 (0,2,0): rx = 2, ry = 1 -> x-res 2 x 3 (X fits), y-res 2 x 1 (nothing fits,
    #     wasted 2 * 1 * 2 = 4) -> key 5
    #   slot 1 (2,0,0): rx = 0, ry = 3 -> y-res (2 + 0) x 3, X fits -> key 1
    #   scores: both 68 + 4 * 3 = 80 (init sums 28 + 20 + 20 and 12 + 36 + 20, +3 on the 4 cells
    #   touching A) -> the key decides: slot 1, although slot 0 is lower.
    t = Twin((4, 5, 3))
    t.place((2, 2, 2), 0, 0)
    assert t.eps() == {0: (0, 2, 0), 1: (2, 0, 0), 2: (0, 0, 2)}
    cands = t.show((2, 2, 2))
    assert [(c[0].feasible, c[0].key, c[0].score) for c in cands[:3]] == [
        (True, 5, 80),
        (True, 1, 80),
        (False, 0, 0),
    ]
    assert t.action_slots((2, 2, 2))[4:] == [-1, -1]
    pl = t.act((2, 2, 2), 4)
    assert (pl.slot, pl.position, pl.penalty) == (1, (2, 0, 0), PENALTY_OTHER_POINT)
