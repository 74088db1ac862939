"""Positive controls for the ``stable`` rule (issue 16): plans that ``partial`` accepts box by
box and that fall in rigid-body physics, where ``stable`` refuses exactly the box that makes
them fall.

``partial`` looks only at the cells right below a box (its centre cells supported, the
supported runs through the centre longer than half its sides), so it accepts a box on the
overhanging part of a box that is itself only partly supported; that load tips the box below.
``stable`` also asks that the load lie in the safe rectangle ``Q`` of each box below.

Each case is a short plan in the ``paper-m1`` container (40 x 30 x 20 cells, 1 cell = 1 cm)
whose boxes all rest where the engine puts them. Checked here:

* replayed in order in the NumPy reference under ``partial``, every placement is feasible and
  rests at the plan's ``z``; under ``stable`` (default margin, and margin 0: the refusal comes
  from the balance argument, not the margin) every placement but the last is feasible, and the
  last is refused; the Taichi engine says the same;
* the physics audit (SAPIEN; skipped without it), 3 mm gap, 40 solver iterations: the plan is
  not stable, the failure appears only when the refused box is spawned, the box it loads
  tilts by more than 15 degrees (20 to 120 measured) and the refused box moves by more than a
  cell (2.6 to 14 cm measured); without the refused box the plan stands (sub-millimetre
  noise).

The failures are gross, not marginal: while the cases were chosen (scratch scripts, not in the
repository), every one fell, and every plan without its last box stood, at 10, 40 and 80
solver iterations, gaps of 0.1, 1 and 3 mm, friction 0.3 and 1.0, 0.3 s spawn settling with
2 s final settling, and a 1/480 s time step.

Notation: a placement is ``(item, orientation, (x, y, z))``; its size is the item turned by the
orientation. 20 ticks per cell.
"""

from __future__ import annotations

import pytest
import torch

from tibin import kernels
from tibin.engine import PackingEngine
from tibin.reference import ReferenceBin, oriented_size
from tibin.setting import resolve_spec
from tibin.types import STABLE_MARGIN_TICKS

#: audit parameters (passed explicitly: the defaults may change)
AUDIT = dict(cell_size_m=0.01, gap_m=0.003, solver_iterations=40)

#: name -> (placements, index of the box that the refused (last) box tips)
CASES = {
    # Hand-made. A cantilever with a load on its overhang. Pillar P (6, 10, 6); slab A
    # (10, 10, 2) on it, x 10..19 over P's x 10..15: supported run 6 > 10 / 2, its centre
    # x = 15 one cell inside P's edge (x = 16); load B (4, 10, 10) wholly on A's overhang
    # (x 16..19): fully supported, so partial takes it. Q_A = x 200..318 ticks (the contact,
    # shrunk by the margin at its inner side); B's centre is at 360: stable refuses B. A + B
    # have their centre of mass at x = (200 * 15 + 400 * 18) / 600 = 17, a cell past P's edge:
    # A tips over P's edge (about 120 degrees) and B falls off (about 13 cm).
    "cantilever": (
        [((6, 10, 6), 0, (10, 10, 0)), ((10, 10, 2), 0, (10, 10, 6)), ((4, 10, 10), 0, (16, 10, 8))],
        1,
    ),
    # Hand-made. A staircase: three (12, 10, h) boxes, each shifted 5 cells along +x onto the
    # one below (supported run 7 > 12 / 2, centre one cell inside the edge below). Each box
    # is centred over its own support, but S1 + S2 have their centre of mass at
    # x = (24 * 21 + 72 * 26) / 96 = 24.75, 2.75 cells past S0's edge (x = 22). Q_S1 = x
    # 300..438 ticks, S2's centre at 520: stable refuses S2. S1 and S2 tip over S0's edge
    # (about 22 degrees, until S2's far end meets the floor); S2 moves about 2.6 cm.
    "staircase": (
        [((12, 10, 2), 0, (10, 10, 0)), ((12, 10, 2), 0, (15, 10, 2)), ((12, 10, 6), 0, (20, 10, 4))],
        1,
    ),
    # Hand-made. A diagonal overhang. Pillar (6, 6, 6); plate (10, 10, 1) on it by its 6 x 6
    # corner (runs 6 > 10 / 2 through the centre both ways), centre (15, 15) one cell inside
    # the pillar's corner (16, 16) in x and in y; load (4, 4, 10) on the plate's far corner
    # (x, y 16..19): fully supported. Q_plate = (200, 200, 318, 318), the load's centre is
    # (360, 360): stable refuses it. The centre of mass of plate + load, (16.85, 16.85), is
    # past both pillar edges: the plate tips over the pillar's corner (about 60 degrees) and
    # the load falls (about 13 cm).
    "corner": (
        [((6, 6, 6), 0, (10, 10, 0)), ((10, 10, 1), 0, (10, 10, 6)), ((4, 4, 10), 0, (16, 16, 7))],
        1,
    ),
    # Hand-made. Two supporters, one of them a cantilever tip. Pillar (6, 10, 6) at y 5..14;
    # slab A (10, 10, 1) on it overhanging along +x (x 16..19, centre x = 15); a floor box F
    # (10, 10, 7) beside A along +y (y 15..24), as high as A's top. B (4, 10, 12) at x 17..20,
    # y 7..16: on A's tip (x 17..19, y 7..14), on F (y 15..16), x = 20 unsupported over
    # y < 15. Partial: centre cells (x 18..19, y 11..12) on A, runs 3 > 4 / 2 and 10 > 10 / 2.
    # Stable (several supporters): the usable part of the contact with A is its part in Q_A
    # (x <= 318 ticks; the contact is x 340..400): empty; with F, all of it (y 300..340);
    # B's centre y = 240 is outside their hull: refused. F cannot carry B (its centre is 3
    # cells off F's edge), so A's tip must, and A tips over the pillar's edge (about 90
    # degrees); B falls towards -y (about 7 cm, 55 degrees).
    "shared": (
        [
            ((6, 10, 6), 0, (10, 5, 0)),
            ((10, 10, 1), 0, (10, 5, 6)),
            ((10, 10, 7), 0, (14, 15, 0)),
            ((4, 10, 12), 0, (17, 7, 7)),
        ],
        1,
    ),
    # Found by a search: resolve_setting(preset="paper-m1", support_rule="partial", seed=0),
    # evaluate(spec, source, make_policy("random", spec), range(4), num_bins=4, seed=0),
    # episode 0. Every box that stable refuses while every box below it (transitively) is
    # stable-accepted was cut out with the boxes it rests on, transitively (this keeps the
    # heights and the partial and stable verdicts of the full plan), and audited with and
    # without it at 10, 40 and 80 iterations (3 mm) and 40 (1 mm): placement 95 (with 35 and
    # 84) is the first that fell at all four and stood without it (32, 42, 59 and 60 before
    # it stand: stable is conservative). Orientations as packed. 84 (2, 5, 4) overhangs 35
    # (2, 5, 2) by 2 of its 5 cells along y (centre y = 9.5, edge at 10); 95 (3, 4, 5) rests
    # on 84 over x 22..23, y 9..11 (centre cells (22, 10..11) supported, runs 2 > 3 / 2 and
    # 3 > 4 / 2) with its centre at y = 11, over 84's overhang. Q_84 = y 140..198 ticks, 95's
    # centre is at 220: stable refuses 95. 84 tips over 35's edge (90 degrees) and 95 falls
    # (10 cm).
    "found-random": (
        [((5, 2, 2), 1, (22, 5, 0)), ((5, 2, 4), 1, (22, 7, 2)), ((4, 3, 5), 1, (21, 9, 6))],
        1,
    ),
}

NAMES = list(CASES)


def _spec(rule: str, margin: int = STABLE_MARGIN_TICKS):
    spec, _ = resolve_spec(preset="paper-m1", support_rule=rule, stable_margin_ticks=margin)
    return spec


def _results(placements) -> dict:
    """A ``tibin eval --out`` results dict (tibin.evaluate.results_dict) with episode 0."""
    spec = _spec("partial")
    L, W, H = spec.container_dims
    pls = [
        {"item": list(item), "orientation": o, "position": list(pos), "size": list(oriented_size(item, o))}
        for item, o, pos in placements
    ]
    volume = sum(a * b * c for a, b, c in (p["size"] for p in pls))
    return {
        "container": [L, W, H],
        "support_rule": "partial",
        "stable_margin_ticks": spec.stable_margin_ticks,
        "allow_rotation": spec.allow_rotation,
        "policy": "hand",
        "source": "tests/test_stable_physics.py",
        "seed": 0,
        "episodes": [
            {
                "index": 0,
                "utilization": volume / (L * W * H),
                "num_items": len(pls),
                "placements": pls,
                "unplaced_item": None,
            }
        ],
    }


# ====================================================================== geometry (no SAPIEN)
@pytest.mark.parametrize("name", NAMES)
def test_partial_accepts_every_box_where_the_engine_puts_it(name):
    placements, _ = CASES[name]
    ref = ReferenceBin(_spec("partial"))
    for item, o, (x, y, z) in placements:
        a, b, _ = oriented_size(item, o)
        assert int(ref.heights[x : x + a, y : y + b].max()) == z, (item, x, y, z)
        assert ref.supported(x, y, a, b, z, rule="partial")
        pl = ref.place_at(item, x, y, o)  # raises if infeasible
        assert pl.position == (x, y, z)


@pytest.mark.parametrize("margin", [STABLE_MARGIN_TICKS, 0])
@pytest.mark.parametrize("name", NAMES)
def test_stable_refuses_exactly_the_last_box(name, margin):
    placements, _ = CASES[name]
    ref = ReferenceBin(_spec("stable", margin))
    other = ReferenceBin(_spec("partial", margin))  # the same boxes placed under partial
    *before, (item, o, (x, y, z)) = placements
    for it, ori, (px, py, pz) in before:
        a, b, _ = oriented_size(it, ori)
        assert other.supported(px, py, a, b, pz, rule="stable")
        assert ref.place_at(it, px, py, ori).position == (px, py, pz)
        other.place_at(it, px, py, ori)
    a, b, _ = oriented_size(item, o)
    assert int(ref.heights[x : x + a, y : y + b].max()) == z
    assert ref.supported(x, y, a, b, z, rule="partial")  # partial would take it here too
    assert not ref.supported(x, y, a, b, z)
    assert not other.supported(x, y, a, b, z, rule="stable")
    with pytest.raises(ValueError, match="infeasible"):
        ref.place_at(item, x, y, o)


@pytest.fixture(scope="module")
def engines():
    return {rule: PackingEngine(_spec(rule), 1) for rule in ("partial", "stable")}


@pytest.mark.parametrize("name", NAMES)
def test_the_engine_agrees(engines, name):
    """The Taichi engine places every box under partial at the plan's z and refuses the last
    one under stable (the same kernels as the reference, bit for bit)."""
    placements, _ = CASES[name]
    for rule, eng in engines.items():
        eng.reset()
        for k, (item, o, (x, y, z)) in enumerate(placements):
            eng.show(torch.tensor([item], dtype=torch.int32), candidates=False)
            target = torch.tensor([[x, y, o]], dtype=torch.int32)
            if rule == "stable" and k == len(placements) - 1:
                with pytest.raises(ValueError, match="cannot be placed"):
                    eng.place_at(target)
            else:
                placed = eng.place_at(target)
                assert int(placed[0, kernels.PL_Z]) == z, (rule, k)


# ====================================================================== physics (SAPIEN)
@pytest.fixture(scope="module")
def sapien():
    return pytest.importorskip("sapien")


@pytest.mark.parametrize("name", NAMES)
def test_the_box_that_stable_refuses_makes_the_plan_fall(sapien, name):
    from tibin.audit import audit_episode

    placements, tipper = CASES[name]
    n = len(placements)
    r = audit_episode(_results(placements), 0, **AUDIT)
    shown = (name, [round(1e3 * d, 1) for d in r.displacement_m], [round(v, 1) for v in r.rotation_deg])
    assert not r.stable, shown
    assert r.failed_after == n, shown  # nothing strays before the refused box arrives
    assert r.rotation_deg[tipper] > 15.0, shown  # the box under the load tips over
    assert r.displacement_m[n - 1] > 0.01, shown  # and the refused box falls (> 1 cell)
    # the negative control: without the refused box, the plan stands
    r0 = audit_episode(_results(placements[:-1]), 0, **AUDIT)
    shown0 = (name, r0.displacement_m, r0.rotation_deg)
    assert r0.stable and r0.first_failure is None, shown0
    assert r0.max_displacement_m < 2e-3 and r0.max_rotation_deg < 1.0, shown0
