"""Each heuristic picks what its definition says, checked by brute force on the NumPy reference."""

import dataclasses

import numpy as np
import pytest
import torch

from tibin.evaluate import evaluate, summary
from tibin.features import FLAT_WEIGHTS, SAFE_WEIGHTS
from tibin.heuristics import HEURISTICS, GridScore
from tibin.items import UniformItemGenerator
from tibin.policies import make_policy
from tibin.reference import ReferenceBin, oriented_size
from tibin.types import ContainerSpec

SPEC = ContainerSpec((9, 8, 7), "partial", allow_rotation=True, max_eps=64)
SOURCE = UniformItemGenerator((1, 2, 3, 4), (1, 2, 3, 4), (1, 2, 3), seed=5, length=300)


def _heightmap_sum_after(ref: ReferenceBin, item, slot, o) -> int:
    a, b, c = oriented_size(item, o)
    x, y, _ = ref.ep_pos[slot]
    h = ref.heights.copy()
    z = h[x : x + a, y : y + b].max()
    h[x : x + a, y : y + b] = z + c
    return int(h.sum())


def _grid_priority(ref: ReferenceBin, item):
    """Over every feasible footprint that cannot slide to -x nor to -y at its resting height:
    the lowest (priority key, -DBLF score, x, y, orientation)."""
    L, W, _ = ref.spec.container_dims
    ref.see_item(item)

    def at(x, y, o):
        return ref.target_candidate(item, x, y, o)

    best = None
    for x in range(L):
        for y in range(W):
            for o in range(2):
                cd = at(x, y, o)
                if not cd.feasible:
                    continue
                left, down = at(x - 1, y, o), at(x, y - 1, o)
                if (left.feasible and left.z == cd.z) or (down.feasible and down.z == cd.z):
                    continue
                a, b, c = oriented_size(item, o)
                key = (ref.priority_key(x, y, a, b, c, cd.z), -cd.score, x, y, o)
                if best is None or key < best[0]:
                    best = (key, (x, y, o))
    return None if best is None else best[1]


def _expected(name: str, ref: ReferenceBin, item):
    """The (x, y, orientation) the heuristic must choose, by brute force over the reference."""
    if name == "dbl-grid":
        return ref.best_grid_position(item)
    if name == "grid-priority":
        return _grid_priority(ref, item)
    cands = ref.candidates(item)
    best = None
    for e in range(ref.spec.max_eps):
        for o in range(2):
            cd = cands[e][o]
            if not cd.feasible:
                continue
            x, y, _ = (int(v) for v in ref.ep_pos[e])
            key = {
                "ep-priority": (cd.key, -cd.score),
                "dblf": (-cd.score,),
                "first-fit": (int(ref.ep_birth[e]), o),
                "heightmap-min": (_heightmap_sum_after(ref, item, e, o), cd.z, x, y),
            }[name] + (e, o)
            if best is None or key < best[0]:
                best = (key, (x, y, o))
    return None if best is None else best[1]


# grid-flat and grid-safe (weighted sums of the env's features) are checked below: as dbl-grid
# with lexicographic weights, and as the argmin of their scores recomputed in float64;
# grid-room in tests/test_room.py
@pytest.mark.parametrize(
    "name", [n for n in HEURISTICS if n not in ("random", "grid-flat", "grid-safe", "grid-room")]
)
def test_heuristic_choices_match_brute_force(name):
    result = evaluate(SPEC, SOURCE, make_policy(name), [0, 1, 2], num_bins=2)
    for ep in result.episodes:
        ref = ReferenceBin(SPEC)
        seq = SOURCE.sequence(ep.index)
        for t, p in enumerate(ep.placements):
            assert p["item"] == seq[t].tolist()
            expected = _expected(name, ref, seq[t])
            assert (*p["position"][:2], p["orientation"]) == expected, (name, ep.index, t)
            pl = ref.place_at(seq[t], *expected)
            assert list(pl.position) == p["position"]
        # the episode ended because the next item fits nowhere for this policy
        assert ep.unplaced_item == seq[len(ep.placements)].tolist()
        assert _expected(name, ref, seq[len(ep.placements)]) is None
        assert ep.utilization == ref.utilization


def test_grid_score_with_lexicographic_weights_is_dbl_grid():
    """Lowest z, then x, then y (the features are z / H, x / L, y / W): deepest-bottom-left,
    which is always a bottom-left candidate, so GridScore chooses what dbl-grid does."""
    policy = GridScore({"z": 1.0, "x": 0.01, "y": 0.0001}, grid_actions=128)
    ours = evaluate(SPEC, SOURCE, policy, [0, 1, 2], num_bins=3)
    dbl = evaluate(SPEC, SOURCE, make_policy("dbl-grid"), [0, 1, 2], num_bins=3)
    assert [e.placements for e in ours.episodes] == [e.placements for e in dbl.episodes]
    assert sum(len(e.placements) for e in ours.episodes) > 30


@pytest.mark.parametrize("name, weights", [("grid-flat", FLAT_WEIGHTS), ("grid-safe", SAFE_WEIGHTS)])
@pytest.mark.parametrize("rule", ["partial", "stable"])
def test_grid_score_heuristics_pick_the_lowest_weighted_feature_sum(name, weights, rule):
    from tibin.engine import PackingEngine
    from tibin.features import FEATURE_NAMES, grid_action_features

    assert set(weights) <= set(FEATURE_NAMES)
    w = np.array([weights.get(n, 0.0) for n in FEATURE_NAMES])
    policy = make_policy(name)
    engine = PackingEngine(dataclasses.replace(SPEC, support_rule=rule), 4)
    mask = torch.ones(4, dtype=torch.bool)
    chosen = 0
    for t in range(40):
        items = torch.tensor(np.stack([SOURCE.sequence(i)[t] for i in range(4)]), dtype=torch.int32)
        engine.show(items, mask, candidates=False)
        decision = policy.act(engine, mask)
        f = grid_action_features(engine, num_features=len(FEATURE_NAMES)).numpy().astype(np.float64)
        score = np.where(f[..., 0] > 0, f @ w, np.inf)
        open_ = ~decision.closed.numpy()
        for b in np.flatnonzero(open_):
            k = [tuple(p) for p in engine.grid_pos[b].tolist()].index(tuple(decision.targets[b].tolist()))
            assert score[b, k] <= score[b].min() + 1e-4, (t, b)
            chosen += 1
        mask = mask & torch.from_numpy(open_)
        if not mask.any():
            break
        engine.place_at(decision.targets, mask)
    assert chosen > 40
    with pytest.raises(ValueError, match="unknown feature"):
        GridScore({"height": 1.0})


def test_random_is_seeded_and_feasible():
    a = evaluate(SPEC, SOURCE, make_policy("random"), [0, 1], num_bins=2, seed=3)
    b = evaluate(SPEC, SOURCE, make_policy("random"), [0, 1], num_bins=2, seed=3)
    c = evaluate(SPEC, SOURCE, make_policy("random"), [0, 1], num_bins=2, seed=4)
    assert [e.placements for e in a.episodes] == [e.placements for e in b.episodes]
    assert [e.placements for e in a.episodes] != [e.placements for e in c.episodes]
    for ep in a.episodes:  # every random choice is a feasible EP candidate: replay it
        ref = ReferenceBin(SPEC)
        for p in ep.placements:
            ref.place_at(p["item"], *p["position"][:2], p["orientation"])


def test_results_do_not_depend_on_the_number_of_bins():
    one = evaluate(SPEC, SOURCE, make_policy("ep-priority"), list(range(6)), num_bins=1)
    four = evaluate(SPEC, SOURCE, make_policy("ep-priority"), list(range(6)), num_bins=4)
    assert [e.placements for e in one.episodes] == [e.placements for e in four.episodes]


def test_heuristics_rank_as_expected_on_paper_m1():
    """A sanity floor: the paper's heuristic beats random packing by a wide margin."""
    from tibin.items import get_preset

    preset = get_preset("paper-m1")
    spec = preset.spec()
    src = preset.make_source(0)
    best = evaluate(spec, src, make_policy("ep-priority"), [0, 1], num_bins=2)
    rand = evaluate(spec, src, make_policy("random"), [0, 1], num_bins=2)
    assert summary([e.utilization for e in best.episodes])["average"] > 0.75
    assert (
        summary([e.utilization for e in best.episodes])["average"]
        > summary([e.utilization for e in rand.episodes])["average"] + 0.1
    )


def test_summary_rows():
    s = summary(list(range(100)))
    assert s["highest"] == 99 and s["lowest"] == 0
    assert s["top 5%"] == np.mean([95, 96, 97, 98, 99]) and s["bottom 5%"] == 2.0
    with pytest.raises(ValueError):
        summary([])
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("nope")


def test_tune_grid_score_search_is_deterministic(tmp_path, monkeypatch):
    """benchmarks/tune_grid_score.py --quick: the same weights twice, a JSON written atomically."""
    import importlib.util
    import json
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    monkeypatch.syspath_prepend(str(bench))  # it imports _machine from beside itself
    spec = importlib.util.spec_from_file_location("tune_grid_score", bench / "tune_grid_score.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    runs = []
    for k in range(2):
        out = tmp_path / f"r{k}.json"
        assert mod.main(["--quick", "--out", str(out)]) == 0
        runs.append(json.loads(out.read_text()))
    assert runs[0]["weights"] == runs[1]["weights"] and list(runs[0]["weights"]) == list(mod.NAMES)
    assert len(runs[0]["rounds"]) == 2 and 0 < runs[0]["held_out"]["best"] <= 100
    assert not list(tmp_path.glob("*.tmp"))


def test_cut_orders_benchmark_statistics_and_smoke(tmp_path, monkeypatch):
    """benchmarks/cut_orders.py: its order statistics on a hand-made sequence, and a tiny run."""
    import importlib.util
    import json
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    monkeypatch.syspath_prepend(str(bench))  # it imports _machine from beside itself
    spec = importlib.util.spec_from_file_location("cut_orders", bench / "cut_orders.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    seq = np.array([[2, 3, 4], [2, 3, 5], [4, 4, 4], [2, 3, 5]])
    stats = mod.order_statistics([seq], (4, 3, 9))
    # lag 1: only the first pair shares two sides; lag 2: (2,3,5)-(2,3,5) does, (2,3,4)-(4,4,4)
    # does not; lag 3: (2,3,4)-(2,3,5) does; the first layer is the first two items (6 + 6 cells)
    assert stats["lag1"] == pytest.approx(1 / 3) and stats["lag2"] == 0.5 and stats["lag3"] == 1.0
    assert stats["floor"] == 1.0 and stats["items"] == 4.0
    out = tmp_path / "orders.json"
    assert mod.main(["--sequences", "8", "--bins", "8", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    orders = ("layer", "height", "height-stable", "stack")
    assert [r["row"] for r in rows][:4] == [f"order {o}" for o in orders]
    assert all(0 < r["grid_flat"] <= 100 and r["sequences"] == 8 for r in rows)
    assert not list(tmp_path.glob("*.tmp"))
