"""Property tests of the Taichi engine against an independent model of the bin.

Hypothesis draws small containers (up to 8 x 8 x 6), a support rule, the ``stable`` rule's margin
(0, 2, 5 or 10 ticks; the column tops use it under every rule), rotation on or off, a small
``max_eps`` (so that EP overflow happens too), item sequences and HHPPO actions, and drives a
:class:`~tibin.engine.PackingEngine`. After every ``show`` the candidates are recomputed from an
occupancy grid rebuilt from the placement records alone (never from the engine's heights), and
after every ``place`` the whole state is checked against that occupancy: no overlap,
containment, the support rule, top-down resting, utilization, the 3-state grid, the heights,
the waste, the extreme points, the DBLF score grid and its column prefix sums, and the column
tops of the ``stable`` rule (``top_id``, ``top_safe``), under every rule.

The support rules, the priority key, ``min_h`` and the score grid are implemented here again,
from the definitions in the :mod:`tibin.reference` docstring, written differently on purpose
(run-length groups, rationals, numpy shifts): they share no code with the reference. The
``stable`` rule's model is :mod:`_stable_model` (the column tops rebuilt from the boxes).
"""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import pytest
import torch
from _stable_model import Tops, stable_tops
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.errors import InvalidArgument

from tibin import kernels as K
from tibin.engine import PackingEngine
from tibin.reference import ReferenceBin
from tibin.types import EMPTY_SUPPORTED, EMPTY_UNSUPPORTED, OCCUPIED, SUPPORT_RULES, ContainerSpec, SpecError

BONUS = 3  # DBLF neighbour bonus (paper 2.3.2)
BIG = 1 << 20  # min_h entry for "no seen item fits"
STATE_FIELDS = ("grid", "heights", "score", "colsum", "ep_pos", "ep_valid", "min_h", "last_slots")
STATE_FIELDS += ("last_pos", "stats", "top_id", "top_safe")

_ENGINES: dict[tuple[ContainerSpec, int], PackingEngine] = {}


def note(what: str) -> None:
    """``hypothesis.event`` (shown by ``--hypothesis-show-statistics``); a no-op outside @given."""
    try:
        event(what)
    except InvalidArgument:
        pass


def engine_for(spec: ContainerSpec, num_bins: int) -> PackingEngine:
    """One engine per (spec, num_bins), reused across examples (reset before each use)."""
    key = (spec, num_bins)
    eng = _ENGINES.get(key)
    if eng is None:
        eng = _ENGINES[key] = PackingEngine(spec, num_bins)
    eng.reset()
    return eng


# --------------------------------------------------------------------------- independent model
def oriented(item, o: int) -> tuple[int, int, int]:
    l, w, h = (int(v) for v in item)
    return (l, w, h) if o == 0 else (w, l, h)


def heights_of(occ: np.ndarray) -> np.ndarray:
    """Top of the highest occupied cell of each column (0 for an empty column)."""
    levels = np.arange(1, occ.shape[2] + 1, dtype=np.int64)
    return (occ * levels).max(axis=2).astype(np.int64)


def grid_of(occ: np.ndarray) -> np.ndarray:
    below = np.ones_like(occ)  # the floor supports z == 0
    below[:, :, 1:] = occ[:, :, :-1]
    return np.where(occ, OCCUPIED, np.where(below, EMPTY_SUPPORTED, EMPTY_UNSUPPORTED))


def score_of(occ: np.ndarray) -> np.ndarray:
    L, W, H = occ.shape
    x, y, z = np.meshgrid(np.arange(L), np.arange(W), np.arange(H), indexing="ij")
    init = (L - x) + (W - y) + (H - z)
    touch = np.zeros_like(occ)
    for axis in range(3):
        n = occ.shape[axis]
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, n - 1), slice(1, n)
        touch[tuple(lo)] |= occ[tuple(hi)]  # neighbour at +1 along axis
        touch[tuple(hi)] |= occ[tuple(lo)]  # neighbour at -1 along axis
    return np.where(occ, 0, np.where(touch, init + BONUS, init))


def centre_cells(n: int) -> list[int]:
    return [n // 2] if n % 2 == 1 else [n // 2 - 1, n // 2]


def run_containing(line: np.ndarray, cells: list[int]) -> int:
    """Length of the run of True values of ``line`` that contains every index in ``cells``."""
    pos = 0
    for value, group in itertools.groupby(line.tolist()):
        n = len(list(group))
        if value and pos <= min(cells) and max(cells) < pos + n:
            return n
        pos += n
    raise AssertionError("the centre cells are not in one supported run")


def support_ok(hmap: np.ndarray, x: int, y: int, a: int, b: int, z: int, rule: str, tops: Tops) -> bool:
    """The support rule; ``stable`` reads the column tops ``tops`` (rebuilt from the boxes)."""
    foot = hmap[x : x + a, y : y + b]
    sup = foot == z
    if rule == "none":
        return True
    if rule == "stable":
        assert (tops.heights == hmap).all()
        return tops.check(x, y, a, b)[0]
    if rule == "full":
        return bool(sup.all())
    share = Fraction(int(sup.sum()), a * b)
    if rule == "drl2021":
        corners = [int(foot[i, j]) for i in (0, a - 1) for j in (0, b - 1)]
        rm = max(corners)
        at_max = corners.count(rm)
        if at_max < 3:
            return False
        return (
            share > Fraction(95, 100)
            or (rm == z and at_max == 3 and share > Fraction(85, 100))
            or (rm == z and at_max == 4 and share > Fraction(1, 2))
        )
    assert rule == "partial"
    cx, cy = centre_cells(a), centre_cells(b)
    if not all(sup[i, j] for i in cx for j in cy):
        return False
    l_space = min(run_containing(sup[:, j], cx) for j in cy)
    w_space = min(run_containing(sup[i, :], cy) for i in cx)
    return Fraction(a, 2) < l_space and Fraction(b, 2) < w_space


def leading_true(flags: np.ndarray) -> int:
    return int(np.argmin(flags)) if not flags.all() else len(flags)


class BinModel:
    """What a bin must be, rebuilt from the placement records only."""

    def __init__(self, spec: ContainerSpec):
        self.spec = spec
        L, W, H = spec.container_dims
        self.occ = np.zeros((L, W, H), dtype=bool)
        self.boxes: list[tuple[int, ...]] = []
        self.seen: list[tuple[int, int, int]] = []
        self.eps: dict[tuple[int, int], int] = {(0, 0): 0}  # live EP (x, y) -> z
        self.eps_exact = True  # False once the engine overflowed its EP slots
        # (x, y) of the last item's front and right points (None: not generated); in an empty
        # bin both are the origin's slot
        self.last: tuple = ((0, 0), (0, 0))

    @property
    def heights(self) -> np.ndarray:
        return heights_of(self.occ)

    def min_h(self) -> np.ndarray:
        L, W, _ = self.spec.container_dims
        p, q = np.meshgrid(np.arange(L + 1), np.arange(W + 1), indexing="ij")
        out = np.full((L + 1, W + 1), BIG, dtype=np.int64)
        for item in self.seen:
            for o in range(self.spec.num_orientations):
                a, b, c = oriented(item, o)
                out = np.where((a <= p) & (b <= q), np.minimum(out, c), out)
        return out

    def key(self, hmap, min_h, x, y, a, b, c, z) -> int:
        rx = leading_true(hmap[x + a :, y : y + b].max(axis=1, initial=0) <= z)
        ry = leading_true(hmap[x : x + a, y + b :].max(axis=0, initial=0) <= z)
        if rx >= ry:
            residuals = [(rx, b + ry), (a, ry)]
        else:
            residuals = [(rx, b), (a + rx, ry)]
        nonempty = [(p, q) for p, q in residuals if p * q > 0]
        wasted = [p * q * c for p, q in nonempty if min_h[p, q] > c]
        if wasted:
            return 1 + sum(wasted)
        return 1 if nonempty else 0

    def candidate(self, item, x, y, o, hmap, min_h, score, tops):
        """(feasible, z, waste, key, score) of ``item`` with orientation ``o`` at column (x, y)."""
        L, W, H = self.spec.container_dims
        if o >= self.spec.num_orientations:
            return (0, 0, 0, 0, 0)
        a, b, c = oriented(item, o)
        if x + a > L or y + b > W:
            return (0, 0, 0, 0, 0)
        foot = hmap[x : x + a, y : y + b]
        z = int(foot.max())
        if z + c > H or not support_ok(hmap, x, y, a, b, z, self.spec.support_rule, tops):
            return (0, 0, 0, 0, 0)
        waste = int((z - foot).sum())
        s = int(score[x : x + a, y : y + b, z : z + c].sum())
        return (1, z, waste, self.key(hmap, min_h, x, y, a, b, c, z), s)

    def place(self, x, y, z, a, b, c) -> None:
        self.occ[x : x + a, y : y + b, z : z + c] = True
        self.boxes.append((x, y, z, a, b, c))
        hmap = self.heights
        L, W, H = self.spec.container_dims
        self.eps = {p: ez for p, ez in self.eps.items() if hmap[p] == ez}
        front = right = None
        py = y + b
        if py < W and hmap[x, py] <= z:
            px = x
            while px > 0 and hmap[px - 1, py] <= z:
                px -= 1
            front = (px, py)
        px = x + a
        if px < L and hmap[px, y] <= z:
            py = y
            while py > 0 and hmap[px, py - 1] <= z:
                py -= 1
            right = (px, py)
        upper = (x, y) if z + c < H else None
        for p in (front, right, upper):
            if p is not None:
                self.eps.setdefault(p, int(hmap[p]))
        self.last = (front, right)


# --------------------------------------------------------------------------- the checks
def check_show(eng: PackingEngine, b: int, model: BinModel, item, any_feasible: int) -> np.ndarray:
    """After ``show``: candidates, actions and ``any_feasible`` of bin ``b``; returns cand[b]."""
    spec = model.spec
    s = eng.state
    min_h = model.min_h()
    np.testing.assert_array_equal(s.min_h[b].numpy(), min_h, err_msg="min_h")
    hmap, score = model.heights, score_of(model.occ)
    tops = Tops(spec.container_dims, model.boxes, spec.stable_margin_ticks)
    ep_pos, ep_valid = s.ep_pos[b].numpy(), s.ep_valid[b].numpy()
    cand = eng.cand[b].numpy().copy()
    expected = np.zeros_like(cand)
    for e in np.flatnonzero(ep_valid):
        x, y, _ = (int(v) for v in ep_pos[e])
        for o in range(2):
            expected[e, o] = model.candidate(item, x, y, o, hmap, min_h, score, tops)
    np.testing.assert_array_equal(cand, expected, err_msg=f"candidates of item {item}")
    if not spec.allow_rotation:
        assert not cand[:, 1, K.CAND_FEASIBLE].any()
    # the bin closes exactly when no (EP, orientation) candidate is feasible
    assert any_feasible == int(expected[:, :, K.CAND_FEASIBLE].any())
    # actions: front, right, best other (lowest key, highest score, lowest slot)
    front, right = (int(v) for v in s.last_slots[b])
    excluded = set() if int(s.stats[b, K.ST_NUM_ITEMS]) == 0 else {front, right}
    for o in range(2):
        others = [
            (cand[e, o, K.CAND_KEY], -cand[e, o, K.CAND_SCORE], e)
            for e in range(len(cand))
            if cand[e, o, K.CAND_FEASIBLE] and e not in excluded
        ]
        best = min(others)[2] if others else -1
        assert eng.action_slot[b].tolist()[o::2] == [front, right, best]
    for act, slot in enumerate(eng.action_slot[b].tolist()):
        feasible = slot >= 0 and cand[slot, act % 2, K.CAND_FEASIBLE]
        assert int(eng.action_feasible[b, act]) == int(feasible)
    return cand


def check_place(eng, b, model: BinModel, item, action, cand, ep_before, last_pos_before) -> None:
    """After ``place``: the record of bin ``b`` (checked, then applied to the model), the state."""
    spec = model.spec
    L, W, H = spec.container_dims
    rec = [int(v) for v in eng.placed[b]]
    slot, o = rec[K.PL_SLOT], rec[K.PL_ORI]
    x, y, z, a, b_, c = rec[K.PL_X : K.PL_C + 1]
    # the action's resolution (paper Eq. 7)
    kind, want = divmod(action, 2)
    act_slot = eng.action_slot[b].tolist()
    act_feas = eng.action_feasible[b].tolist()
    assert rec[K.PL_KIND] == kind
    if act_feas[action]:
        assert (slot, o, rec[K.PL_PENALTY]) == (act_slot[action], want, 0)
    elif act_feas[kind * 2 + 1 - want]:
        assert (slot, o, rec[K.PL_PENALTY]) == (act_slot[kind * 2 + 1 - want], 1 - want, 5)
    else:
        assert rec[K.PL_PENALTY] == 10
        s = act_slot[action]
        ref = ep_before[1][s] if s >= 0 else last_pos_before
        ranks = {
            (e, oo): (
                int(((ep_before[1][e].astype(np.int64) - ref) ** 2).sum()),
                int(oo != want),
                cand[e, oo, K.CAND_KEY],
                -cand[e, oo, K.CAND_SCORE],
            )
            for e in range(len(cand))
            for oo in range(2)
            if cand[e, oo, K.CAND_FEASIBLE]
        }
        assert min(ranks, key=lambda k: (*ranks[k], *k)) == (slot, o)
    # the placement itself
    assert o in range(spec.num_orientations), "orientation 1 used without rotation"
    assert (a, b_, c) == oriented(item, o)
    assert ep_before[0][slot] == 1, "placed at a dead EP slot"
    assert tuple(ep_before[1][slot][:2]) == (x, y)
    assert 0 <= x and x + a <= L and 0 <= y and y + b_ <= W and 0 <= z and z + c <= H, "containment"
    hmap = model.heights
    foot = hmap[x : x + a, y : y + b_]
    assert z == foot.max(), "the item must rest at the max height of its footprint (top-down)"
    tops = Tops(spec.container_dims, model.boxes, spec.stable_margin_ticks)
    assert support_ok(hmap, x, y, a, b_, z, spec.support_rule, tops), "support rule violated"
    assert not model.occ[x : x + a, y : y + b_, z : z + c].any(), "overlap"
    assert rec[K.PL_WASTE] == int((z - foot).sum())
    assert rec[K.PL_SCORE] == int(score_of(model.occ)[x : x + a, y : y + b_, z : z + c].sum())
    model.place(x, y, z, a, b_, c)
    check_state(eng, b, model)
    note(f"penalty {rec[K.PL_PENALTY]}")
    note(f"{spec.support_rule} waste>0" if rec[K.PL_WASTE] else f"{spec.support_rule} waste=0")
    if int(eng.ep_overflow[b]):
        note("ep overflow")


def check_state(eng: PackingEngine, b: int, model: BinModel) -> None:
    spec = model.spec
    L, W, H = spec.container_dims
    s = eng.state
    # occupancy rebuilt from the records (each cell at most once), and equal to the grid
    count = np.zeros((L, W, H), dtype=np.int64)
    for x, y, z, a, bb, c in model.boxes:
        count[x : x + a, y : y + bb, z : z + c] += 1
    assert count.max(initial=0) <= 1, "two boxes share a cell"
    occ = count == 1
    assert (occ == model.occ).all()
    grid = s.grid[b].numpy()
    np.testing.assert_array_equal(grid == OCCUPIED, occ, err_msg="occupancy")
    np.testing.assert_array_equal(grid, grid_of(occ), err_msg="3-state grid")
    hmap = heights_of(occ)
    np.testing.assert_array_equal(s.heights[b].numpy(), hmap, err_msg="heights")
    # counters, utilization, waste
    volume = sum(a * bb * c for *_, a, bb, c in model.boxes)
    stats = s.stats[b].tolist()
    assert stats[K.ST_NUM_ITEMS] == len(model.boxes)
    assert stats[K.ST_VOLUME] == volume
    assert float(eng.utilization[b]) == volume / spec.volume
    below = np.arange(H)[None, None, :] < hmap[:, :, None]
    assert int(eng.total_waste[b]) == int((below & ~occ).sum()), "waste != empty cells under the heights"
    assert s.last_pos[b].tolist() == (list(model.boxes[-1][:3]) if model.boxes else [0, 0, 0])
    # DBLF score grid and its column prefix sums
    score = s.score[b].numpy()
    np.testing.assert_array_equal(score, score_of(occ), err_msg="DBLF score grid")
    colsum = s.colsum[b].numpy()
    np.testing.assert_array_equal(colsum[:, :, 0], 0)
    np.testing.assert_array_equal(colsum[:, :, 1:], np.cumsum(score, axis=2), err_msg="colsum")
    # column tops of the stable rule, kept under every rule
    top_id, top_safe = stable_tops(spec.container_dims, model.boxes, spec.stable_margin_ticks)
    np.testing.assert_array_equal(s.top_id[b].numpy(), top_id, err_msg="top_id")
    np.testing.assert_array_equal(s.top_safe[b].numpy(), top_safe, err_msg="top_safe")
    # extreme points
    live = np.flatnonzero(s.ep_valid[b].numpy())
    pos = s.ep_pos[b].numpy()[live]
    assert ((pos[:, 0] >= 0) & (pos[:, 0] < L) & (pos[:, 1] >= 0) & (pos[:, 1] < W)).all()
    assert ((pos[:, 2] >= 0) & (pos[:, 2] < H)).all()
    assert (pos[:, 2] == hmap[pos[:, 0], pos[:, 1]]).all(), "live EP not on its column top"
    xy = [tuple(p[:2]) for p in pos.tolist()]
    assert len(set(xy)) == len(xy), f"duplicate EPs {sorted(xy)}"
    if stats[K.ST_EP_OVERFLOW] > 0:
        model.eps_exact = False
    if model.eps_exact:
        assert {p: z for p, z in zip(xy, pos[:, 2].tolist())} == model.eps
        slots = {p: int(e) for p, e in zip(xy, live)}
        expected = [-1 if p is None else slots[p] for p in model.last]
        assert s.last_slots[b].tolist() == expected, "front/right slots"


def snapshot(eng: PackingEngine) -> dict[str, np.ndarray]:
    return {f: getattr(eng.state, f).numpy().copy() for f in STATE_FIELDS}


# --------------------------------------------------------------------------- strategies
@st.composite
def specs(draw) -> ContainerSpec:
    dims = (draw(st.integers(1, 8)), draw(st.integers(1, 8)), draw(st.integers(1, 6)))
    return ContainerSpec(
        container_dims=dims,
        support_rule=draw(st.sampled_from(SUPPORT_RULES)),
        allow_rotation=draw(st.booleans()),
        max_eps=draw(st.sampled_from([4, 6, 64])),
        stable_margin_ticks=draw(st.sampled_from([2, 0, 5, 10])),
    )


def items_for(spec: ContainerSpec, max_size: int):
    """Mostly small items (so that bins fill up), sometimes any size up to the longer side."""
    L, W, H = spec.container_dims
    side = st.one_of(st.integers(1, max(1, max(L, W) // 2)), st.integers(1, max(L, W)))
    height = st.one_of(st.integers(1, max(1, H // 2)), st.integers(1, H))
    return st.lists(st.tuples(side, side, height), min_size=1, max_size=max_size)


# derandomize: the same examples on every run (CI); database=None: nothing written to .hypothesis/
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True, database=None)


# --------------------------------------------------------------------------- tests
def run_one_bin(spec: ContainerSpec, items, actions) -> BinModel:
    """Drive a 1-bin engine through ``items`` / ``actions``, checking everything at every step."""
    eng = engine_for(spec, 1)
    model = BinModel(spec)
    check_state(eng, 0, model)
    for item, action in zip(items, actions):
        item = tuple(int(v) for v in item)
        model.seen.append(item)
        any_feasible = int(eng.show(torch.tensor([item], dtype=torch.int32))[0])
        cand = check_show(eng, 0, model, item, any_feasible)
        if not any_feasible:
            note(f"closed after {len(model.boxes)} items")
            break  # the bin is closed
        ep_before = (eng.state.ep_valid[0].numpy().copy(), eng.state.ep_pos[0].numpy().copy())
        last_pos = eng.state.last_pos[0].numpy().astype(np.int64)
        eng.place(torch.tensor([int(action)], dtype=torch.int32))
        check_place(eng, 0, model, item, int(action), cand, ep_before, last_pos)
    return model


@settings(max_examples=375, **SETTINGS)  # 75 per support rule on average
@given(spec=specs(), data=st.data())
def test_one_bin_invariants(spec: ContainerSpec, data):
    items = data.draw(items_for(spec, 20), label="items")
    actions = data.draw(st.lists(st.integers(0, 5), min_size=len(items), max_size=len(items)), "actions")
    run_one_bin(spec, items, actions)


@pytest.mark.parametrize("rotation", [True, False])
@pytest.mark.parametrize("rule", SUPPORT_RULES)
def test_one_bin_long_episodes(rule: str, rotation: bool):
    """Deep packings (many small items, the bin fills up): waste, overflow, closing all happen."""
    rng = np.random.default_rng(SUPPORT_RULES.index(rule) * 2 + rotation)
    placed = closed = 0
    for dims, max_eps in [((8, 8, 6), 64), ((7, 5, 6), 8), ((8, 6, 4), 4)]:
        spec = ContainerSpec(dims, rule, allow_rotation=rotation, max_eps=max_eps)
        for _ in range(3):
            items = np.stack([rng.integers(1, 4, 60), rng.integers(1, 5, 60), rng.integers(1, 4, 60)], 1)
            model = run_one_bin(spec, items, rng.integers(0, 6, 60))
            placed += len(model.boxes)
            closed += len(model.boxes) < 60
    assert placed > 50 and closed > 0


@settings(max_examples=75, **SETTINGS)
@given(spec=specs(), data=st.data())
def test_four_bins_different_sequences(spec: ContainerSpec, data):
    """Four bins with their own items and actions; closed bins are masked out and untouched."""
    B = 4
    eng = engine_for(spec, B)
    models = [BinModel(spec) for _ in range(B)]
    seqs = [data.draw(items_for(spec, 14), label=f"items {b}") for b in range(B)]
    acts = [
        data.draw(st.lists(st.integers(0, 5), min_size=14, max_size=14), f"actions {b}") for b in range(B)
    ]
    alive = np.array([True] * B)
    for step in range(max(map(len, seqs))):
        alive &= np.array([step < len(sq) for sq in seqs])
        if not alive.any():
            break
        items = np.array([sq[min(step, len(sq) - 1)] for sq in seqs], dtype=np.int32)
        before = snapshot(eng)
        cand_before = eng.cand.numpy().copy()
        any_feasible = eng.show(torch.as_tensor(items), torch.as_tensor(alive)).numpy().copy()
        after = snapshot(eng)
        for f in STATE_FIELDS:
            if f != "min_h":  # show() only records the items seen
                np.testing.assert_array_equal(before[f], after[f], err_msg=f"show() changed {f}")
        np.testing.assert_array_equal(before["min_h"][~alive], after["min_h"][~alive])
        np.testing.assert_array_equal(cand_before[~alive], eng.cand.numpy()[~alive])
        cands = {}
        for b in np.flatnonzero(alive):
            models[b].seen.append(tuple(items[b]))
            cands[b] = check_show(eng, b, models[b], tuple(items[b]), int(any_feasible[b]))
            if not any_feasible[b]:
                note(f"bin closed after {len(models[b].boxes)} items")
                alive[b] = False
        if not alive.any():
            break
        ep_before = {b: (after["ep_valid"][b], after["ep_pos"][b]) for b in cands}
        actions = np.array([a[step] for a in acts], dtype=np.int32)
        eng.place(torch.as_tensor(actions), torch.as_tensor(alive))
        after_place = snapshot(eng)
        for f in STATE_FIELDS:
            np.testing.assert_array_equal(after[f][~alive], after_place[f][~alive], err_msg=f)
        for b in np.flatnonzero(alive):
            last_pos = after["last_pos"][b].astype(np.int64)
            check_place(eng, b, models[b], tuple(items[b]), int(actions[b]), cands[b], ep_before[b], last_pos)


@settings(max_examples=15, **SETTINGS)
@given(
    spec=specs(),
    data=st.data(),
    mask=st.lists(st.booleans(), min_size=4, max_size=4),
)
def test_reset_by_mask_leaves_other_bins_untouched(spec: ContainerSpec, data, mask):
    B = 4
    eng = engine_for(spec, B)
    fresh = snapshot(eng)
    items = data.draw(items_for(spec, 6), label="items")
    for step, item in enumerate(items):
        feasible = eng.show(torch.tensor([item] * B, dtype=torch.int32))
        if not bool(feasible.all()):
            break
        eng.place(torch.tensor([(step + b) % 6 for b in range(B)], dtype=torch.int32))
    before = snapshot(eng)
    eng.reset(np.array(mask))
    after = snapshot(eng)
    m = np.array(mask)
    for f in STATE_FIELDS:
        np.testing.assert_array_equal(after[f][~m], before[f][~m], err_msg=f"reset touched {f}")
        np.testing.assert_array_equal(after[f][m], fresh[f][m], err_msg=f"reset left {f}")
    for b in np.flatnonzero(m):
        check_state(eng, b, BinModel(spec))


# --------------------------------------------------------------------------- fixed engine bugs
def test_score_of_a_large_item_does_not_overflow():
    # 200 x 200 x 200 container, the item fills it: S_score = sum of init over all cells
    # = 3 * 200 * 200 * (1 + 2 + ... + 200) = 3 * 40000 * 20100 = 2_412_000_000 > 2**31 - 1.
    # The engine keeps scores in int32, so ContainerSpec refuses containers whose largest
    # possible S_score would not fit; the largest accepted one sums exactly.
    with pytest.raises(SpecError, match="too large"):
        ContainerSpec((200, 200, 200), "none", allow_rotation=False, max_eps=4)
    spec = ContainerSpec((120, 120, 100), "none", allow_rotation=False, max_eps=4)
    L, W, H = spec.container_dims
    eng = PackingEngine(spec, 1)
    eng.show(torch.tensor([[L, W, H]], dtype=torch.int32))
    assert int(eng.cand[0, 0, 0, K.CAND_FEASIBLE]) == 1
    expected = int(ReferenceBin(spec).init_scores.astype(np.int64).sum())
    assert int(eng.cand[0, 0, 0, K.CAND_SCORE]) == expected


def test_place_after_reset_without_show_is_refused():
    # A = (2, 2, 2) at the origin; show A again: its best other point is the upper point (0, 0, 2)
    # (candidate z = 2). reset() empties the bin but leaves that candidate, action_slot and
    # any_feasible = 1 in place, so place(4) is accepted and puts a 2 x 2 x 2 item at z = 2 over
    # an empty floor (heights 4, cells z 0..1 empty but not counted as waste).
    spec = ContainerSpec((4, 4, 4), "partial", allow_rotation=False, max_eps=8)
    eng = PackingEngine(spec, 1)
    item = torch.tensor([[2, 2, 2]], dtype=torch.int32)
    eng.show(item)
    eng.place(torch.tensor([4], dtype=torch.int32))
    eng.show(item)
    assert eng.action_slot[0, 4] == 2 and eng.cand[0, 2, 0, K.CAND_Z] == 2
    eng.reset()
    try:
        eng.place(torch.tensor([4], dtype=torch.int32))
    except ValueError:
        return  # refused, as for a closed bin: the expected behaviour
    rec = eng.placed[0].tolist()
    raise AssertionError(f"place() after reset() without show() was accepted: record {rec}")
