"""Room for large boxes (``room_share``) and ``grid-room``: the kernel against the NumPy
definition, on random maps and on bins packed from random sequences; its properties; the
heuristic's choice."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tibin import kernels
from tibin.engine import PackingEngine
from tibin.evaluate import evaluate
from tibin.heuristics import GridFlat, GridRoom
from tibin.reference import room_share, room_share_after, room_sides
from tibin.setting import resolve_setting, resolve_spec
from tibin.types import ContainerSpec


def _plateaus(rng, L, W, H):
    """A height map with flat regions (random rectangles raised to random heights)."""
    h = np.zeros((L, W), dtype=np.int64)
    for _ in range(int(rng.integers(0, 6))):
        x, y = rng.integers(0, L), rng.integers(0, W)
        h[x : x + int(rng.integers(1, L + 1)), y : y + int(rng.integers(1, W + 1))] = rng.integers(0, H + 1)
    return h


@pytest.mark.parametrize("rotation", [True, False])
def test_room_share_kernel_matches_the_reference(rotation):
    """Random containers (square and not, odd sides), maps with plateaus, footprints along the
    walls, tops below the current heights, rows that are not valid, and rows of other bins."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        L, W, H = (int(v) for v in rng.integers(1, 10, 3))
        n, k = 3, 6
        eng = PackingEngine(ContainerSpec((L, W, H), allow_rotation=rotation), n)
        h = np.stack([_plateaus(rng, L, W, H) for _ in range(n)])
        eng.state.heights.copy_(torch.as_tensor(h, dtype=torch.int32))
        a, b = rng.integers(1, L + 1, (n, k)), rng.integers(1, W + 1, (n, k))
        x, y = rng.integers(0, L - a + 1), rng.integers(0, W - b + 1)
        top = rng.integers(0, H + 1, (n, k))
        valid = rng.random((n, k)) < 0.8
        args = [torch.as_tensor(t) for t in (x, y, a, b, top, valid)]
        share = eng.room_share(*args)
        for i in range(n):
            for j in range(k):
                want = room_share_after(h[i], x[i, j], y[i, j], a[i, j], b[i, j], top[i, j], H, rotation)
                assert float(share[i, j]) == pytest.approx(want if valid[i, j] else 0.0, abs=1e-6)
        rows = torch.tensor([2, 0])
        again = eng.room_share(*(t[[2, 0]] for t in args), bins=rows)
        assert torch.equal(again, share[[2, 0]])


def test_room_share_of_bins_packed_from_random_sequences():
    """The shares ``grid-room`` ranks, against the definition on the engine's own height maps."""
    setting = resolve_setting(preset="pct", support_rule="stable", seed=5, limit=4)
    spec = setting.spec
    eng = PackingEngine(spec, 4)
    res = evaluate(spec, setting.source, GridFlat(), range(4), num_bins=4, seed=5)
    checked = 0
    for ep in res.episodes:
        heights = np.zeros(spec.container_dims[:2], dtype=np.int64)
        for p in ep.placements[:12]:
            x, y, z = p["position"]
            a, b, c = p["size"]
            want = room_share_after(heights, x, y, a, b, z + c, spec.z_len, True)
            eng.state.heights[0].copy_(torch.as_tensor(heights, dtype=torch.int32))
            t = [torch.tensor([[v]]) for v in (x, y, a, b, z + c, True)]
            assert float(eng.room_share(*t, bins=torch.tensor([0]))[0, 0]) == pytest.approx(want, abs=1e-6)
            heights[x : x + a, y : y + b] = z + c
            checked += 1
    assert checked >= 40


@settings(max_examples=40, deadline=None)
@given(
    L=st.integers(1, 8),
    W=st.integers(1, 8),
    H=st.integers(1, 8),
    rotation=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_room_share_properties(L, W, H, rotation, seed):
    """In [0, 1]; an empty bin has all the room, a full one none; filling the bin level by level
    (flat maps) never adds room; the turned footprints only add room."""
    rng = np.random.default_rng(seed)
    h = _plateaus(rng, L, W, H)
    s = room_share(h, H, rotation)
    assert 0.0 <= s <= 1.0
    assert room_share(np.zeros((L, W)), H, rotation) == 1.0
    assert room_share(np.full((L, W), H), H, rotation) == 0.0
    levels = [room_share(np.full((L, W), z), H, rotation) for z in range(H + 1)]
    assert levels == sorted(levels, reverse=True)
    assert room_share(h, H, True) >= room_share(h, H, False)


def test_room_share_by_hand():
    # 4 x 2 x 2: boxes of sides 1..2, 1..1, 1..1 -> 1x1x1 (volume 1) and 2x1x1 (volume 2)
    assert room_sides((4, 2, 2)) == (2, 1, 1)
    h = np.array([[1, 2], [2, 2], [2, 1], [2, 2]])
    # the 1x1 cells at height 1 take a 1-high box; no flat 2x1 spot along x at height <= 1,
    # but turned (1 x 2) the 2x1 box needs a flat 1x2 spot: none at height <= 1 either
    assert room_share(h, 2, False) == pytest.approx(1 / 3)
    h2 = np.array([[1, 1], [2, 2], [2, 2], [2, 2]])  # a flat 1 x 2 spot at height 1
    assert room_share(h2, 2, False) == pytest.approx(1 / 3)
    assert room_share(h2, 2, True) == 1.0  # the 2x1 box fits turned


def test_grid_room_takes_the_candidate_with_the_most_room_then_grid_flat():
    spec, _ = resolve_spec(preset="pct", support_rule="stable")
    setting = resolve_setting(preset="pct", support_rule="stable", seed=3, limit=6)
    B = 6
    eng = PackingEngine(spec, B)
    eng.reset()
    room, flat = GridRoom(), GridFlat()
    for step in range(10):
        items = torch.as_tensor(
            np.stack([setting.source.sequence(i)[step] for i in range(B)]), dtype=torch.int32
        )
        eng.show(items)
        mask = torch.ones(B, dtype=torch.bool)
        d = room.act(eng, mask)
        feas = eng.grid_cand[..., kernels.CAND_FEASIBLE] > 0
        pos = eng.grid_pos
        it = eng.items[:, None, :].expand(-1, pos.shape[1], -1)
        turned = pos[..., 2] == 1
        a = torch.where(turned, it[..., 1], it[..., 0])
        b = torch.where(turned, it[..., 0], it[..., 1])
        share = eng.room_share(
            pos[..., 0].clamp(min=0),
            pos[..., 1].clamp(min=0),
            a,
            b,
            eng.grid_cand[..., kernels.CAND_Z] + it[..., 2],
            feas,
        )
        flat_d = flat.act(eng, mask)
        for i in range(B):
            if d.closed[i]:
                continue
            k = int(((pos[i] == d.targets[i]).all(-1) & feas[i]).nonzero()[0, 0])
            assert float(share[i, k]) == float(share[i][feas[i]].max())
            kf = int(((pos[i] == flat_d.targets[i]).all(-1) & feas[i]).nonzero()[0, 0])
            if float(share[i, kf]) == float(share[i, k]):  # grid-flat's choice has the most room too
                assert kf == k
        eng.place_at(d.targets, mask)
