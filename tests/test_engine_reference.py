"""The Taichi engine equals the NumPy reference bit for bit on random sequences.

Every support rule (``stable`` too, and its column tops ``top_id`` / ``top_safe`` under every
rule, at several margins ``stable_margin_ticks``), rotation on and off, ``num_bins`` 1 and 64,
random (often infeasible) HHPPO actions so that every fallback path runs, and a small
``max_eps`` so that EP overflow happens.
"""

import numpy as np
import pytest
import torch

from tibin import kernels as K
from tibin.engine import PackingEngine, init_taichi
from tibin.reference import ReferenceBin
from tibin.types import MAX_STABLE_MARGIN_TICKS, STABLE_MARGIN_TICKS, SUPPORT_RULES, ContainerSpec

CONFIGS = [
    # (container_dims, allow_rotation, sides, max_eps)
    ((10, 8, 6), True, (1, 2, 3, 4), 24),
    ((9, 11, 7), False, (2, 3, 5), 12),
    ((6, 6, 8), True, (1, 2, 3), 6),  # tiny max_eps: overflow
]


def _candidates_array(cands) -> np.ndarray:
    return np.array([[[c.feasible, c.z, c.waste, c.key, c.score] for c in row] for row in cands])


def _run(spec: ContainerSpec, num_bins: int, sides, seed: int) -> dict:
    """Pack one episode per bin with random items and actions; compare after every step."""
    init_taichi("cpu")
    rng = np.random.default_rng(seed)
    eng = PackingEngine(spec, num_bins)
    refs = [ReferenceBin(spec) for _ in range(num_bins)]
    alive = np.ones(num_bins, dtype=bool)
    overflow = 0
    steps = 0
    while alive.any():
        items = rng.choice(sides, (num_bins, 3)).astype(np.int32)
        actions = rng.integers(0, 6, num_bins).astype(np.int32)
        any_feasible = eng.show(torch.as_tensor(items), torch.as_tensor(alive)).numpy().copy()
        plans = {}
        for b in np.flatnonzero(alive):
            ref = refs[b]
            cands = ref.candidates(items[b])
            np.testing.assert_array_equal(_candidates_array(cands), eng.cand[b].numpy(), err_msg=f"bin {b}")
            slots = ref.action_slots(cands)
            assert slots == eng.action_slot[b].tolist()
            assert ref.action_feasible(cands, slots) == [bool(v) for v in eng.action_feasible[b]]
            assert ref.action_ranks(cands, slots) == eng.action_rank[b].tolist()
            assert ref.any_feasible(cands) == bool(any_feasible[b])
            assert sum(c.feasible for row in cands for c in row) == int(eng.num_feasible[b])
            assert (ref.min_h == eng.state.min_h[b].numpy()).all()
            if any_feasible[b]:
                plans[b] = ref.resolve(int(actions[b]), cands, slots)
            else:
                alive[b] = False
        if not alive.any():
            break
        # where place() will put each item, asked first (nothing placed; -1 rows where masked off)
        resolved = eng.resolve(torch.as_tensor(actions), torch.as_tensor(alive)).numpy().copy()
        assert (resolved[~alive] == -1).all()
        placed = eng.place(torch.as_tensor(actions), torch.as_tensor(alive)).numpy()
        steps += 1
        for b, (slot, orientation, penalty) in plans.items():
            fields = (K.PL_X, K.PL_Y, K.PL_ORI, K.PL_Z, K.PL_PENALTY)
            assert resolved[b].tolist() == [int(placed[b, f]) for f in fields], f"bin {b}"
            ref = refs[b]
            pl = ref.place(items[b], slot, orientation, penalty, kind=int(actions[b]) // 2)
            record = [pl.slot, pl.orientation, *pl.position, *pl.size, pl.waste, pl.score]
            assert record + [pl.penalty, pl.kind] == placed[b].tolist()
            _assert_same_state(ref, eng, b)
            stats = eng.state.stats[b].tolist()
            assert stats[K.ST_NUM_ITEMS] == ref.num_items
            assert stats[K.ST_VOLUME] == ref.placed_volume
            assert stats[K.ST_WASTE] == ref.total_waste
            assert stats[K.ST_EP_OVERFLOW] == ref.ep_overflow
            assert ref.floor_free_cells() == int(eng.floor_free_cells()[b])
    overflow = sum(r.ep_overflow for r in refs)
    penalties = sum(p.penalty > 0 for r in refs for p in r.placements)
    items = [r.num_items for r in refs]
    return {"steps": steps, "overflow": overflow, "penalties": penalties, "items": items}


@pytest.mark.parametrize("rule", SUPPORT_RULES)
@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_engine_equals_reference_one_bin(rule, config):
    dims, rot, sides, max_eps = CONFIGS[config]
    spec = ContainerSpec(dims, rule, allow_rotation=rot, max_eps=max_eps)
    for seed in range(4):
        out = _run(spec, 1, sides, seed=100 * config + seed)
        assert out["steps"] > 0


@pytest.mark.parametrize("rule", SUPPORT_RULES)
def test_engine_equals_reference_64_bins(rule):
    dims, rot, sides, max_eps = CONFIGS[0]
    spec = ContainerSpec(dims, rule, allow_rotation=rot, max_eps=max_eps)
    out = _run(spec, 64, sides, seed=7)
    # the random actions exercise the fallback; 64 different sequences ran
    assert out["penalties"] > 0
    assert len(set(out["items"])) > 3


@pytest.mark.parametrize("margin", [0, 5, MAX_STABLE_MARGIN_TICKS])
def test_engine_equals_reference_at_other_margins(margin):
    """The stable rule's margin is a kernel argument: every config, 8 bins, at margins other
    than the default (and ``none``, whose column tops use the margin too, at 5)."""
    for config, (dims, rot, sides, max_eps) in enumerate(CONFIGS):
        spec = ContainerSpec(dims, "stable", allow_rotation=rot, max_eps=max_eps, stable_margin_ticks=margin)
        assert _run(spec, 8, sides, seed=50 + 10 * config + margin)["steps"] > 0
    dims, rot, sides, max_eps = CONFIGS[0]
    spec = ContainerSpec(dims, "none", allow_rotation=rot, max_eps=max_eps, stable_margin_ticks=5)
    assert _run(spec, 4, sides, seed=3)["steps"] > 0


def test_overflow_is_counted_identically():
    dims, rot, sides, max_eps = CONFIGS[2]
    spec = ContainerSpec(dims, "none", allow_rotation=rot, max_eps=4)
    total = sum(_run(spec, 8, sides, seed=s)["overflow"] for s in range(3))
    assert total > 0, "max_eps=4 should overflow: the check above compared the counters"


def test_paper_sized_container_agrees():
    """One long episode on the paper's 40 x 30 x 20 container (a few hundred placements)."""
    spec = ContainerSpec((40, 30, 20), "partial", allow_rotation=True, max_eps=256)
    out = _run(spec, 1, (2, 3, 4, 5), seed=3)
    assert out["steps"] > 100


def _assert_same_state(ref: ReferenceBin, eng: PackingEngine, b: int) -> None:
    st = eng.state
    np.testing.assert_array_equal(ref.grid, st.grid[b].numpy())
    np.testing.assert_array_equal(ref.heights, st.heights[b].numpy())
    np.testing.assert_array_equal(ref.score, st.score[b].numpy())
    np.testing.assert_array_equal(ref.ep_valid, st.ep_valid[b].numpy())
    live = ref.ep_valid == 1
    np.testing.assert_array_equal(ref.ep_pos[live], st.ep_pos[b].numpy()[live])
    np.testing.assert_array_equal(ref.ep_birth[live], st.ep_birth[b].numpy()[live])
    assert ref.last_slots == st.last_slots[b].tolist()
    # the column tops of the stable rule, kept by every rule
    np.testing.assert_array_equal(ref.top_id, st.top_id[b].numpy())
    np.testing.assert_array_equal(ref.top_safe, st.top_safe[b].numpy())
    assert st.stats[b, K.ST_VOLUME] == ref.placed_volume and st.stats[b, K.ST_WASTE] == ref.total_waste


@pytest.mark.parametrize(
    "rule, margin", [(rule, STABLE_MARGIN_TICKS) for rule in SUPPORT_RULES] + [("stable", 0), ("stable", 5)]
)
def test_grid_placements_equal_reference(rule, margin):
    """Deepest-bottom-left over the whole grid (best_grid_positions + place_at), 8 bins."""
    init_taichi("cpu")
    spec = ContainerSpec((9, 7, 6), rule, allow_rotation=True, max_eps=32, stable_margin_ticks=margin)
    rng = np.random.default_rng(11)
    B = 8
    eng = PackingEngine(spec, B)
    refs = [ReferenceBin(spec) for _ in range(B)]
    alive = np.ones(B, dtype=bool)
    while alive.any():
        items = rng.choice((1, 2, 3, 4), (B, 3)).astype(np.int32)
        eng.show(torch.as_tensor(items), torch.as_tensor(alive))
        target = eng.best_grid_positions(torch.as_tensor(alive)).numpy()
        for b in np.flatnonzero(alive):
            refs[b].candidates(items[b])
            best = refs[b].best_grid_position(items[b])
            if best is None:
                assert target[b].tolist() == [-1, -1, -1]
                alive[b] = False
            else:
                assert target[b].tolist() == list(best)
        if not alive.any():
            break
        placed = eng.place_at(torch.as_tensor(target), torch.as_tensor(alive)).numpy()
        for b in np.flatnonzero(alive):
            pl = refs[b].place_at(items[b], *target[b].tolist())
            record = [pl.slot, pl.orientation, *pl.position, *pl.size, pl.waste, pl.score]
            assert record + [pl.penalty, pl.kind] == placed[b].tolist()
            _assert_same_state(refs[b], eng, b)
    assert min(r.num_items for r in refs) > 3


def test_infeasible_place_at_changes_nothing():
    init_taichi("cpu")
    spec = ContainerSpec((6, 6, 6), "full", allow_rotation=False, max_eps=16)
    eng = PackingEngine(spec, 2)
    eng.show(torch.tensor([[2, 2, 2], [2, 2, 2]], dtype=torch.int32))
    eng.place_at(torch.tensor([[0, 0, 0], [0, 0, 0]], dtype=torch.int32))
    eng.show(torch.tensor([[3, 3, 1], [2, 2, 2]], dtype=torch.int32))
    before = {k: v.clone() for k, v in vars(eng.state).items()}
    # bin 0: (1, 1) overhangs the 2 x 2 box (full support fails); bin 1 would be fine
    with pytest.raises(ValueError, match="bin 0.*cannot be placed"):
        eng.place_at(torch.tensor([[1, 1, 0], [2, 0, 0]], dtype=torch.int32))
    for k, v in vars(eng.state).items():
        assert torch.equal(v, before[k]), k
    with pytest.raises(ValueError, match="bin 1"):
        eng.place_at(torch.tensor([[2, 0, 0], [5, 0, 0]], dtype=torch.int32))  # bin 1 outside
    with pytest.raises(ValueError, match="bin 0"):
        eng.place_at(torch.tensor([[2, 0, 1], [2, 0, 0]], dtype=torch.int32))  # rotation off
    placed = eng.place_at(torch.tensor([[2, 0, 0], [2, 0, 0]], dtype=torch.int32))
    assert placed[:, K.PL_Z].tolist() == [0, 0] and placed[:, K.PL_KIND].tolist() == [-1, -1]
