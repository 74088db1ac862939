"""``footprint_measures``: the action features' three measures in one launch, each the same as
asked alone (the alone ones are checked against the NumPy reference in ``test_env``,
``test_stable`` and ``test_room``), 0 where not valid or not asked for; its scratch kept
across shapes; bad arguments refused."""

import itertools

import numpy as np
import pytest
import torch

from tibin import kernels
from tibin.engine import PackingEngine
from tibin.reference import room_share_after, surface_change
from tibin.setting import resolve_spec

ALL = kernels.MEASURE_SURFACE | kernels.MEASURE_SAFE | kernels.MEASURE_ROOM
FIELDS = {
    kernels.MEASURE_SURFACE: (kernels.MS_GAP, kernels.MS_BUMP),
    kernels.MEASURE_SAFE: (kernels.MS_SAFE_AREA,),
    kernels.MEASURE_ROOM: (kernels.MS_ROOM,),
}


def _packed(n, steps, seed):
    """A ``pct`` engine under ``stable`` with ``n`` bins packed by deepest-bottom-left grid
    placements of random items (so the safe rectangles of the boxes below are real)."""
    spec, _ = resolve_spec(preset="pct", support_rule="stable")
    eng = PackingEngine(spec, n)
    eng.reset()
    rng = np.random.default_rng(seed)
    live = torch.ones(n, dtype=torch.bool)
    for _ in range(steps):
        items = torch.as_tensor(rng.integers(1, 6, (n, 3)), dtype=torch.int32)
        eng.show(items, live, candidates=False)
        target = eng.best_grid_positions(live)
        live &= target[:, 0] >= 0
        if not live.any():
            break
        eng.place_at(target, live)
    return eng, rng


def _random_records(eng, rng, n, K):
    """In-container footprints resting on their highest cell, some not valid."""
    L, W, H = eng.spec.container_dims
    h = eng.state.heights.numpy()
    foot = np.zeros((n, K, kernels.NUM_FP_FIELDS), dtype=np.int32)
    for r, k in itertools.product(range(n), range(K)):
        a, b = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        x, y = int(rng.integers(0, L - a + 1)), int(rng.integers(0, W - b + 1))
        z = int(h[r, x : x + a, y : y + b].max())
        foot[r, k] = (x, y, a, b, z, min(H, z + int(rng.integers(1, 6))), rng.random() < 0.85)
    return torch.as_tensor(foot)


def test_all_measures_at_once_equal_each_alone_and_the_reference():
    n, K = 4, 12
    eng, rng = _packed(n, 18, seed=3)
    H = eng.spec.z_len
    h = eng.state.heights.numpy()
    for _ in range(3):
        foot = _random_records(eng, rng, n, K)
        every = eng.footprint_measures(foot, ALL)
        valid = foot[..., kernels.FP_VALID].bool()
        assert (every[~valid] == 0).all()
        for bit, fields in FIELDS.items():
            alone = eng.footprint_measures(foot, bit)
            assert torch.equal(alone[..., list(fields)], every[..., list(fields)])
            others = [f for f in range(kernels.NUM_MS_FIELDS) if f not in fields]
            assert (alone[..., others] == 0).all()
        for r, k in itertools.product(range(n), range(K)):
            x, y, a, b, z, top, ok = (int(v) for v in foot[r, k])
            if not ok:
                continue
            gap, bump = surface_change(h[r], x, y, a, b, top, H)
            assert every[r, k, kernels.MS_GAP] == gap and every[r, k, kernels.MS_BUMP] == bump
            want = room_share_after(h[r], x, y, a, b, top, H, True)
            assert float(every[r, k, kernels.MS_ROOM]) == pytest.approx(want, abs=1e-6)
        area = eng.safe_area(*(foot[..., f] for f in (0, 1, 2, 3, 4)), valid)
        assert torch.equal(area.to(torch.float32), every[..., kernels.MS_SAFE_AREA])
        assert (area[valid] > 0).any()  # the safe rectangles are not all empty
        rows = torch.tensor([3, 1])
        assert torch.equal(eng.footprint_measures(foot[[3, 1]], ALL, rows), every[[3, 1]])


def test_the_room_scratch_follows_the_shapes():
    """The room's scratch is kept between calls and made anew when the shape changes: the
    measures do not depend on what was measured before."""
    eng, rng = _packed(3, 10, seed=4)
    feet = [_random_records(eng, rng, 3, K) for K in (6, 2, 9, 6)]
    fresh = []
    for foot in feet:
        e2, _ = _packed(3, 10, seed=4)
        fresh.append(e2.footprint_measures(foot, ALL))
    for foot, want in zip(feet, fresh):
        assert torch.equal(eng.footprint_measures(foot, ALL), want)
    kept = eng._room_best.data_ptr()  # a call that does not measure the room keeps its scratch
    eng.footprint_measures(feet[1], kernels.MEASURE_SURFACE | kernels.MEASURE_SAFE)
    assert eng._room_best.data_ptr() == kept
    one = eng.footprint_measures(feet[0][2:3], kernels.MEASURE_ROOM, torch.tensor([2]))
    assert torch.equal(one, fresh[0][2:3] * torch.tensor([0, 0, 0, 1.0]))


def test_bad_arguments_are_refused():
    eng, rng = _packed(2, 3, seed=5)
    foot = _random_records(eng, rng, 2, 4)
    for which in (0, 8, -1):
        with pytest.raises(ValueError, match="MEASURE_"):
            eng.footprint_measures(foot, which)
    for bad in (foot[..., :6], foot[:1], foot[0]):
        with pytest.raises(ValueError, match="foot must have shape"):
            eng.footprint_measures(bad, ALL)
    with pytest.raises(ValueError, match="one shape"):
        eng.room_share(*(foot[..., f] for f in range(5)), foot[:1, :, 6])
