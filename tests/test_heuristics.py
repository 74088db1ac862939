"""Each heuristic picks what its definition says, checked by brute force on the NumPy reference."""

import numpy as np
import pytest

from tibin.evaluate import evaluate, summary
from tibin.heuristics import HEURISTICS, make_policy
from tibin.items import UniformItemGenerator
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


@pytest.mark.parametrize("name", [n for n in HEURISTICS if n != "random"])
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
