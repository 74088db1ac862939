"""Engine snapshots: ``state_dict`` / ``load_state_dict`` restore a bin mid-episode exactly.

A second engine loaded with a snapshot of the first one, part way through random episodes,
continues bit for bit like the first (every tensor equal after every later step), under every
support rule, with HHPPO actions and with grid actions; bad snapshots are refused and change
nothing.
"""

import numpy as np
import pytest
import torch

from tibin.engine import PackingEngine, init_taichi
from tibin.types import SUPPORT_RULES, ContainerSpec


def _assert_same(a: PackingEngine, b: PackingEngine, where: str) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), f"{k} differs {where}"


def _step(eng: PackingEngine, items: np.ndarray, actions: np.ndarray, alive: np.ndarray, grid: bool):
    m = torch.as_tensor(alive)
    if grid:
        eng.show(torch.as_tensor(items), m, candidates=False)
        count = eng.show_grid(m)
        targets, _ = eng.grid_targets(torch.as_tensor(actions.astype(np.int64)))
        alive &= count.numpy() > 0
        if alive.any():
            eng.place_at(targets, torch.as_tensor(alive))
    else:
        feasible = eng.show(torch.as_tensor(items), m).numpy()
        alive &= feasible > 0
        if alive.any():
            eng.place(torch.as_tensor(actions), torch.as_tensor(alive))


@pytest.mark.parametrize("rule", SUPPORT_RULES)
@pytest.mark.parametrize("grid", [False, True])
def test_a_loaded_snapshot_continues_bit_for_bit(rule, grid):
    init_taichi("cpu")
    spec = ContainerSpec((10, 8, 6), support_rule=rule, allow_rotation=True)
    B, K = 8, 16
    kw = dict(grid_actions=K, grid_selection="corners") if grid else {}
    rng = np.random.default_rng(7)
    first = PackingEngine(spec, B, **kw)
    alive = np.ones(B, dtype=bool)
    for _ in range(6):
        items = rng.integers(1, 5, (B, 3)).astype(np.int32)
        _step(first, items, rng.integers(0, K if grid else 6, B).astype(np.int32), alive, grid)
    # the current items shown, not placed yet: the snapshot holds their candidates too
    items = rng.integers(1, 5, (B, 3)).astype(np.int32)
    if grid:
        first.show(torch.as_tensor(items), torch.as_tensor(alive), candidates=False)
        first.show_grid(torch.as_tensor(alive))
    else:
        first.show(torch.as_tensor(items), torch.as_tensor(alive))
    snapshot = first.state_dict()
    second = PackingEngine(spec, B, **kw)
    second.load_state_dict(snapshot)
    _assert_same(first, second, "right after loading")
    assert int(first.num_items.sum()) > B, "the snapshot is of a bin with boxes in it"
    # the snapshot is a copy: stepping the first engine does not change it
    before = {k: v.clone() for k, v in snapshot.items()}
    alive2 = alive.copy()
    for step in range(8):
        actions = rng.integers(0, K if grid else 6, B).astype(np.int32)
        items = rng.integers(1, 5, (B, 3)).astype(np.int32)
        for eng, al in ((first, alive), (second, alive2)):
            m = torch.as_tensor(al)
            if grid:
                targets, _ = eng.grid_targets(torch.as_tensor(actions.astype(np.int64)))
                live = al & (eng.grid_count.numpy() > 0)
                if live.any():
                    eng.place_at(targets, torch.as_tensor(live))
                al &= live
            else:
                live = al & (eng.any_feasible.numpy() > 0)
                if live.any():
                    eng.place(torch.as_tensor(actions), torch.as_tensor(live))
                al &= live
            m = torch.as_tensor(al)
            if grid:
                eng.show(torch.as_tensor(items), m, candidates=False)
                eng.show_grid(m)
            else:
                eng.show(torch.as_tensor(items), m)
        assert (alive == alive2).all()
        _assert_same(first, second, f"after {step + 1} more steps")
        if grid:
            assert torch.equal(first.footprint_heights(), second.footprint_heights())
    assert all(torch.equal(before[k], snapshot[k]) for k in before)


def test_bad_snapshots_are_refused_and_change_nothing():
    init_taichi("cpu")
    spec = ContainerSpec((10, 8, 6), support_rule="stable", allow_rotation=True)
    eng = PackingEngine(spec, 2)
    eng.show(torch.tensor([[2, 3, 2], [4, 4, 1]], dtype=torch.int32))
    eng.place(torch.tensor([0, 0], dtype=torch.int32))
    good = eng.state_dict()
    other = PackingEngine(spec, 2)
    empty = other.state_dict()

    def refused(state, match):
        with pytest.raises(ValueError, match=match):
            other.load_state_dict(state)
        for k, v in other.state_dict().items():
            assert torch.equal(v, empty[k]), f"{k} changed by a refused load"

    refused({k: v for k, v in good.items() if k != "heights"}, r"missing \['heights'\]")
    refused({**good, "junk": torch.zeros(1)}, r"unknown \['junk'\]")
    refused({**good, "heights": good["heights"][:1]}, "'heights'.*this engine's is")
    refused({**good, "grid": good["grid"].to(torch.int32)}, "'grid'.*int32")
    refused([1, 2], "a dict of tensors")
    grid_engine = PackingEngine(spec, 2, grid_actions=8)
    refused(grid_engine.state_dict(), "unknown")
    three_bins = PackingEngine(spec, 3)
    refused(three_bins.state_dict(), "this engine's is")


def test_a_state_without_grid_candidates_loads_into_an_engine_with_them():
    """``state_dict(grid=False)`` has the same keys whether grid actions were enabled or not (the
    robot task's state); loaded, the grid candidates are unshown until the next ``show_grid``,
    which then gives the snapshot's engine's candidates."""
    init_taichi("cpu")
    spec = ContainerSpec((10, 8, 6), support_rule="stable", allow_rotation=True)
    first = PackingEngine(spec, 2, grid_actions=8)
    items = torch.tensor([[2, 3, 2], [4, 4, 1]], dtype=torch.int32)
    first.show(items)
    first.place(torch.tensor([0, 1], dtype=torch.int32))
    first.show(items)
    first.show_grid()
    plain = first.state_dict(grid=False)
    assert plain.keys() == PackingEngine(spec, 2).state_dict().keys()
    second = PackingEngine(spec, 2, grid_actions=8)
    second.show(items)
    second.show_grid()  # stale candidates of an empty bin: cleared by the load
    second.load_state_dict(plain)
    assert int(second.grid_count.sum()) == 0 and bool((second.grid_pos == -1).all())
    second.show_grid()
    _assert_same(first, second, "after show_grid")
    PackingEngine(spec, 2).load_state_dict(plain)  # and into an engine without grid actions


def test_a_snapshot_of_some_bins_is_those_bins_state():
    """``state_dict(bins=idx)`` is ``state_dict()`` indexed by ``idx`` (repeats and order kept),
    and it loads into an engine of ``len(idx)`` bins."""
    init_taichi("cpu")
    spec = ContainerSpec((10, 8, 6), support_rule="stable", allow_rotation=True)
    eng = PackingEngine(spec, 4, grid_actions=16, grid_selection="corners")
    rng = np.random.default_rng(3)
    alive = np.ones(4, dtype=bool)
    for _ in range(5):
        items = rng.integers(1, 5, (4, 3)).astype(np.int32)
        _step(eng, items, rng.integers(0, 16, 4).astype(np.int32), alive, True)
    idx = torch.tensor([2, 0, 2])
    whole, some = eng.state_dict(grid=False), eng.state_dict(grid=False, bins=idx)
    assert whole.keys() == some.keys()
    for k in whole:
        assert torch.equal(some[k], whole[k][idx]), k
    three = PackingEngine(spec, 3, grid_actions=16, grid_selection="corners")
    three.load_state_dict(some)
    assert torch.equal(three.state.heights[1], eng.state.heights[0])
    assert torch.equal(three.state.heights[2], eng.state.heights[2])
    assert int(eng.num_items.sum()) > 4  # bins with boxes in them


def test_a_snapshot_loads_into_chosen_bins():
    """``load_state_dict(state, bins=idx)`` gives bin ``b`` the state's bin ``idx[b]`` (a state
    of another number of bins, repeats allowed): the same as loading the state indexed by
    ``idx``, bit for bit, and the engine steps on from it as that one does. Bad ``bins`` are
    refused in one line and change nothing."""
    init_taichi("cpu")
    spec = ContainerSpec((10, 8, 6), support_rule="stable", allow_rotation=True)
    kw = dict(grid_actions=16, grid_selection="corners")
    src = PackingEngine(spec, 3, **kw)
    rng = np.random.default_rng(5)
    alive = np.ones(3, dtype=bool)
    for _ in range(6):
        _step(src, rng.integers(1, 5, (3, 3)).astype(np.int32), rng.integers(0, 16, 3), alive, True)
    state = src.state_dict(grid=False)
    idx = torch.tensor([2, 2, 0, 1, 2])
    gathered, indexed = PackingEngine(spec, 5, **kw), PackingEngine(spec, 5, **kw)
    gathered.load_state_dict(state, bins=idx)
    indexed.load_state_dict({k: v[idx] for k, v in state.items()})
    _assert_same(gathered, indexed, "after the load")
    alive = np.ones(5, dtype=bool)
    for _ in range(3):
        items, actions = rng.integers(1, 5, (5, 3)).astype(np.int32), rng.integers(0, 16, 5)
        _step(gathered, items, actions, alive.copy(), True)
        _step(indexed, items, actions, alive, True)
        _assert_same(gathered, indexed, "after a step")
    assert int(gathered.num_items.sum()) > int(src.num_items[idx].sum())  # it did place boxes
    before = gathered.state_dict()
    for bad, match in (
        (torch.tensor([0, 1, 2]), r"bins must have shape \(5,\)"),
        (torch.tensor([0, 1, 2, 3, 0]), r"bins must be integers in 0..2"),
        (torch.tensor([0.0, 1, 2, 0, 0]), "integer dtype"),
    ):
        with pytest.raises(ValueError, match=match):
            gathered.load_state_dict(state, bins=bad)
    with pytest.raises(ValueError, match="'heights'.*past the bin axis"):
        gathered.load_state_dict({**state, "heights": state["heights"][:, :4]}, bins=idx)
    for k, v in gathered.state_dict().items():
        assert torch.equal(v, before[k]), f"{k} changed by a refused load"
