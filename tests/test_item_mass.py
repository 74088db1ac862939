"""Item files that give each box's mass (``[l, w, h, mass_kg]``), and where the masses go.

Masses load next to the sizes (which stay bit for bit what the same file without masses
gives), bad masses and files that mix items with and without a mass are one-line
:class:`~tibin.items.ItemError` s naming the file, line and item (and exit status 2 from the
command line), results files record each placement's ``mass_kg`` and
:func:`tibin.results.validate_results` checks it, and the physics audit builds boxes of those
masses.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tibin.cli import main
from tibin.items import (
    MAX_MASS_KG,
    FileItemSource,
    ItemError,
    MixedGenerator,
    UniformItemGenerator,
)
from tibin.results import load_results, validate_results
from tibin.types import ContainerSpec

SPEC = ContainerSpec(container_dims=(10, 10, 10), support_rule="partial", allow_rotation=True)
SPEC_ARGS = ["--container", "10", "10", "10"]

SIZES = [[[2, 3, 4], [5, 5, 2], [1, 1, 1]], [[3, 3, 3]], [[4, 2, 2], [2, 2, 6]]]
MASSES = [[1.5, 0.25, 7], [2.0], [1e-3, MAX_MASS_KG]]


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _jsonl(sizes, masses=None) -> str:
    if masses is None:
        return "".join(json.dumps(seq) + "\n" for seq in sizes)
    return "".join(json.dumps([[*s, m] for s, m in zip(seq, ms)]) + "\n" for seq, ms in zip(sizes, masses))


def _raises(fn, *parts: str) -> str:
    """Run ``fn``; it must raise a one-line ItemError containing every part."""
    with pytest.raises(ItemError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg, msg
    for part in parts:
        assert part in msg, (part, msg)
    return msg


def _same_sizes(a: FileItemSource, b: FileItemSource) -> None:
    assert a.indices() == b.indices() and a.max_len == b.max_len
    for k in a.indices():
        x, y = a.sequence(k), b.sequence(k)
        assert x.dtype == y.dtype == np.int32 and x.shape == y.shape
        assert x.tobytes() == y.tobytes()
        for n in (0, 1, 2, 100):
            assert a.prefix(k, n).tobytes() == b.prefix(k, n).tobytes()


# --- loading ---------------------------------------------------------------------------------


def test_jsonl_masses_load_and_sizes_are_bit_equal(tmp_path):
    massed = FileItemSource(_write(tmp_path, "m.jsonl", _jsonl(SIZES, MASSES)), SPEC)
    plain = FileItemSource(_write(tmp_path, "p.jsonl", _jsonl(SIZES)), SPEC)
    _same_sizes(massed, plain)
    assert massed.has_masses and not plain.has_masses
    for k, ms in enumerate(MASSES):
        got = massed.masses(k)
        assert got.dtype == np.float64 and got.shape == (len(SIZES[k]),)
        assert got.tolist() == [float(m) for m in ms]
        assert plain.masses(k) is None
    got = massed.masses(0)
    got[0] = 99.0  # a copy: the source is not changed
    assert massed.masses(0)[0] == 1.5
    with pytest.raises(IndexError):
        massed.masses(3)


def test_kept_range_keeps_the_masses_of_its_sequences(tmp_path):
    path = _write(tmp_path, "m.jsonl", _jsonl(SIZES, MASSES))
    part = FileItemSource(path, SPEC, first=1, last=2)
    assert part.indices() == [1, 2]
    assert part.masses(1).tolist() == [2.0] and part.masses(2).tolist() == [1e-3, MAX_MASS_KG]
    with pytest.raises(IndexError):
        part.masses(0)


def test_many_items_keep_masses_parallel_to_sizes(tmp_path):
    """More items than one packing chunk (8192) and than the first array (1024)."""
    rng = np.random.default_rng(0)
    sizes = [rng.integers(1, 6, size=(n, 3)).tolist() for n in (5000, 3, 7000)]
    masses = [np.round(rng.uniform(0.01, 50, size=len(s)), 3).tolist() for s in sizes]
    massed = FileItemSource(_write(tmp_path, "m.jsonl", _jsonl(sizes, masses)), SPEC)
    plain = FileItemSource(_write(tmp_path, "p.jsonl", _jsonl(sizes)), SPEC)
    _same_sizes(massed, plain)
    for k in range(3):
        assert massed.masses(k).tolist() == masses[k]
    rows = "".join(f"{l},{w},{h},{m}\n" for (l, w, h), m in zip(sizes[2], masses[2]))
    csv_src = FileItemSource(_write(tmp_path, "m.csv", "l,w,h,mass_kg\n" + rows), SPEC)
    assert csv_src.sequence(0).tobytes() == plain.sequence(2).tobytes()
    assert csv_src.masses(0).tolist() == masses[2]


def test_csv_masses_load_with_and_without_header(tmp_path):
    plain = FileItemSource(_write(tmp_path, "p.csv", "l,w,h\n2,3,4\n5,5,2\n1,1,1\n"), SPEC)
    for name, text in [
        ("h.csv", "l,w,h,mass_kg\n2,3,4,1.5\n\n 5 , 5 ,2.0, 0.25\n1,1,1,7\n"),
        ("n.csv", "2,3,4,1.5\r\n5,5,2,0.25\r\n1,1,1,7\r\n"),
    ]:
        src = FileItemSource(_write(tmp_path, name, text), SPEC)
        _same_sizes(src, plain)
        assert src.has_masses and src.masses(0).tolist() == [1.5, 0.25, 7.0]
    assert plain.masses(0) is None


def test_pt_with_masses(tmp_path):
    torch = pytest.importorskip("torch")
    stacked = torch.tensor([[[2, 3, 4, 1.5], [5, 5, 2, 0.25]], [[1, 1, 1, 3], [2, 2, 2, 4]]])
    torch.save(stacked, tmp_path / "s.pt")
    src = FileItemSource(tmp_path / "s.pt", SPEC)
    assert src.sequence(0).tolist() == [[2, 3, 4], [5, 5, 2]] and src.sequence(0).dtype == np.int32
    assert src.masses(0).tolist() == [1.5, 0.25] and src.masses(1).tolist() == [3.0, 4.0]
    torch.save([torch.tensor([[2.0, 3, 4, 1]]), torch.tensor([[2.0, 3, 4]])], tmp_path / "mix.pt")
    _raises(
        lambda: FileItemSource(tmp_path / "mix.pt", SPEC), "mix.pt sequence 1, item 0", "unlike sequence 0"
    )
    torch.save(torch.ones(2, 3, 5), tmp_path / "five.pt")
    _raises(lambda: FileItemSource(tmp_path / "five.pt", SPEC), "five.pt", "(N, n, 4)")


def test_other_sources_have_uniform_density():
    gen = UniformItemGenerator((1, 2), (1, 2), (1, 2), seed=0, length=5, spec=SPEC)
    assert gen.masses(0) is None
    assert MixedGenerator([gen, gen.reseeded(1)], seed=0).masses(3) is None


# --- bad masses ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, parts",
    [
        ("[[1, 2, 3, 0]]\n", ("line 1, item 0", "mass must be > 0 kg, got 0")),
        ("[[1, 2, 3, 1], [1, 1, 1, -1]]\n", ("line 1, item 1", "mass must be > 0 kg, got -1")),
        ("[[1, 2, 3, 1]]\n[[1, 2, 3, -0.5]]\n", ("line 2, item 0", "> 0 kg, got -0.5")),
        ("[[1, 2, 3, NaN]]\n", ("line 1, item 0", "finite", "nan")),
        ("[[1, 2, 3, Infinity]]\n", ("line 1, item 0", "finite", "inf")),
        ("[[1, 2, 3, -Infinity]]\n", ("line 1, item 0", "finite")),
        ("[[1, 2, 3, 1e400]]\n", ("line 1, item 0", "finite")),
        ("[[1, 2, 3, true]]\n", ("line 1, item 0", "mass must be a number", "True")),
        ('[[1, 2, 3, "3"]]\n', ("line 1, item 0", "mass must be a number", "'3'")),
        ("[[1, 2, 3, null]]\n", ("line 1, item 0", "mass must be a number")),
        ("[[1, 2, 3, [1]]]\n", ("line 1, item 0", "mass must be a number")),
        ("[[1, 2, 3, 10000.5]]\n", ("line 1, item 0", "at most 10000 kg")),
        (f"[[1, 2, 3, {'9' * 40}]]\n", ("line 1, item 0", "at most 10000 kg")),
        # mixing items with and without a mass
        ("[[1, 2, 3, 1]]\n[[1, 1, 1]]\n", ("line 2, item 0", "no mass, unlike line 1", "a mass or none")),
        ("[[1, 2, 3]]\n[[1, 1, 1], [2, 2, 2, 5]]\n", ("line 2, item 1", "a mass, unlike line 1")),
        ("[[1, 2, 3, 1], [1, 2, 3, 2], [1, 1, 1]]\n", ("line 1, item 2", "no mass, unlike item 0")),
        ("[[1, 2, 3], [1, 1, 1, 2]]\n", ("line 1, item 1", "a mass, unlike item 0")),
        ("[[1, 2, 3, 1, 2]]\n", ("line 1, item 0", "expected 3 sizes")),
        # sizes are still checked
        ("[[1, 2, 0, 1]]\n", ("line 1, item 0", "positive integers")),
        ("[[1, 2, 11, 1]]\n", ("line 1, item 0", "larger than the container")),
    ],
)
def test_jsonl_bad_masses(tmp_path, text, parts):
    path = _write(tmp_path, "bad.jsonl", text)
    msg = _raises(lambda: FileItemSource(path, SPEC), "bad.jsonl line ", *parts)
    assert msg.startswith(str(path) + " line "), msg


def test_mixing_is_refused_outside_the_kept_range_too(tmp_path):
    path = _write(tmp_path, "mix.jsonl", "[[1, 2, 3, 1]]\n[[1, 1, 1, 2]]\n[[1, 1, 1]]\n")
    _raises(lambda: FileItemSource(path, SPEC, first=0, last=0), "mix.jsonl line 3, item 0", "unlike line 1")


@pytest.mark.parametrize(
    "text, parts",
    [
        ("l,w,h,mass_kg\n1,2,3,1\n1,2,3,0\n", ("line 3, item 1", "> 0 kg, got 0")),
        ("1,2,3,-1\n", ("line 1, item 0", "> 0 kg, got -1")),
        ("1,2,3,1\n1,2,3,nan\n", ("line 2, item 1", "finite", "nan")),
        ("1,2,3,NaN\n", ("line 1, item 0", "finite")),
        ("1,2,3,inf\n", ("line 1, item 0", "finite", "inf")),
        ("1,2,3,1e5\n", ("line 1, item 0", "at most 10000 kg")),
        ("1,2,3,true\n", ("line 1, item 0", "'true' is not a number")),
        ("1,2,3,\n", ("line 1, item 0", "'' is not a number")),
        # mixing
        ("l,w,h,mass_kg\n1,2,3\n", ("line 2, item 0", "expected 4 fields l,w,h,mass_kg like the header")),
        (
            "l,w,h\n1,2,3\n1,2,3,4\n",
            ("line 3, item 1", "expected 3 fields l,w,h like the header", "a mass or none"),
        ),
        (
            "1,2,3,4\n1,2,3\n",
            ("line 2, item 1", "expected 4 fields l,w,h,mass_kg like line 1", "a mass or none"),
        ),
        ("1,2,3\n\n1,2,3,4\n", ("line 3, item 1", "expected 3 fields l,w,h like line 1")),
        ("1,2,3,4,5\n", ("line 1, item 0", "expected 3 fields l,w,h or 4 fields l,w,h,mass_kg, got 5")),
    ],
)
def test_csv_bad_masses(tmp_path, text, parts):
    path = _write(tmp_path, "bad.csv", text)
    _raises(lambda: FileItemSource(path, SPEC), "bad.csv line ", *parts)


# --- the command line ------------------------------------------------------------------------


def _eval_argv(path: Path, *more: str) -> list[str]:
    return ["eval", "--items", str(path), *SPEC_ARGS, "--policy", "ep-priority", "--episodes", "1", *more]


@pytest.mark.parametrize(
    "text, expected",
    [
        ("[[1, 2, 3, 0]]\n", "bad.jsonl line 1, item 0: [1, 2, 3, 0]: mass must be > 0 kg, got 0"),
        ("[[1, 2, 3, NaN]]\n", "bad.jsonl line 1, item 0"),
        ("[[1, 2, 3, 1]]\n[[1, 1, 1]]\n", "bad.jsonl line 2, item 0: [1, 1, 1]: no mass, unlike line 1"),
    ],
)
def test_cli_bad_mass_is_one_line_status_2(case_dir, capsys, text, expected):
    path = _write(case_dir, "bad.jsonl", text)
    capsys.readouterr()
    rc = main(_eval_argv(path))
    cap = capsys.readouterr()
    lines = cap.err.splitlines()
    assert rc == 2, (rc, cap.err)
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("tibin: error: "), lines[0]
    assert expected in lines[0], (expected, lines[0])
    assert "Traceback" not in cap.err + cap.out
    assert "tibin eval:" not in cap.out  # no work started
    assert sorted(p.name for p in case_dir.iterdir()) == ["bad.jsonl"]


def test_cli_bad_mass_in_a_real_process_prints_no_traceback(case_dir):
    path = _write(case_dir, "bad.csv", "l,w,h,mass_kg\n1,2,3,nan\n")
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "TIBIN_MEMORY_LIMIT_BYTES": str(8 << 30)}
    proc = subprocess.run(
        [sys.executable, "-m", "tibin.cli", *_eval_argv(path)],
        cwd=case_dir,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("tibin: error: "), proc.stderr
    assert "bad.csv line 2, item 0" in lines[0] and "finite" in lines[0], lines[0]


# --- results files ---------------------------------------------------------------------------


def test_results_record_each_placements_mass(case_dir, capsys):
    massed = _write(case_dir, "m.jsonl", _jsonl(SIZES, MASSES))
    plain = _write(case_dir, "p.jsonl", _jsonl(SIZES))
    out_m, out_p = case_dir / "m.json", case_dir / "p.json"
    more = ["--bins", "2", "--quiet"]
    argv_m = ["eval", "--items", str(massed), *SPEC_ARGS, "--policy", "ep-priority", "--episodes", "3"]
    argv_p = ["eval", "--items", str(plain), *SPEC_ARGS, "--policy", "ep-priority", "--episodes", "3"]
    assert main([*argv_m, *more, "--out", str(out_m)]) == 0, capsys.readouterr().err
    assert main([*argv_p, *more, "--out", str(out_p)]) == 0, capsys.readouterr().err
    got, base = load_results(out_m), load_results(out_p)  # load_results validates them
    validate_results(got, "m.json")
    placed = 0
    for ep, ep0 in zip(got["episodes"], base["episodes"]):
        k = ep["index"]
        assert ep["num_items"] > 0
        for j, (pl, pl0) in enumerate(zip(ep["placements"], ep0["placements"], strict=True)):
            assert pl["item"] == SIZES[k][j]  # placement j is item j of the sequence
            assert pl["mass_kg"] == float(MASSES[k][j])
            assert "mass_kg" not in pl0
            assert {key: v for key, v in pl.items() if key != "mass_kg"} == pl0  # the engine ignores mass
            placed += 1
        assert ep["utilization"] == ep0["utilization"]
    assert placed == sum(map(len, SIZES))


def test_evaluate_records_masses_in_placement_order(tmp_path):
    from tibin.evaluate import evaluate, results_dict
    from tibin.policies import make_policy

    rng = np.random.default_rng(1)
    sizes = [rng.integers(2, 6, size=(40, 3)).tolist() for _ in range(3)]
    masses = [rng.uniform(0.1, 9, size=40).tolist() for _ in range(3)]
    src = FileItemSource(_write(tmp_path, "m.jsonl", _jsonl(sizes, masses)), SPEC)
    result = evaluate(SPEC, src, make_policy("ep-priority"), [0, 1, 2], num_bins=2)
    data = validate_results(results_dict(SPEC, src.name, result, 0), "r")
    for ep in data["episodes"]:
        k = ep["index"]
        assert 0 < ep["num_items"] < 40  # a proper prefix: the bin filled up
        assert [pl["mass_kg"] for pl in ep["placements"]] == masses[k][: ep["num_items"]]
        assert [pl["item"] for pl in ep["placements"]] == sizes[k][: ep["num_items"]]


def _results(mass_kg) -> dict:
    pl = {"item": [2, 2, 2], "orientation": 0, "position": [0, 0, 0], "size": [2, 2, 2], "mass_kg": mass_kg}
    return {
        "container": [10, 10, 10],
        "episodes": [
            {"index": 0, "utilization": 0.008, "num_items": 1, "placements": [pl], "unplaced_item": None}
        ],
    }


@pytest.mark.parametrize(
    "mass, expected",
    [
        (0, "must be > 0 and at most 10000 kg, got 0"),
        (-1.5, "got -1.5"),
        (float("nan"), "must be a finite number of kg, got NaN"),
        (float("inf"), "must be a finite number of kg"),
        (True, "must be a finite number of kg, got true"),
        ("3", "must be a finite number of kg, got '3'"),
        (None, "must be a finite number of kg, got null"),
        (2e4, "at most 10000 kg, got 20000"),
    ],
)
def test_validate_results_refuses_bad_masses(mass, expected):
    with pytest.raises(ValueError) as info:
        validate_results(_results(mass), "r.json")
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith("r.json: episodes[0] (index 0).placements[0].mass_kg: "), msg
    assert expected in msg, msg


def test_validate_results_accepts_good_masses_and_none_given():
    for mass in (1e-6, 1, 2.5, MAX_MASS_KG):
        validate_results(_results(mass), "r.json")
    data = _results(1.0)
    del data["episodes"][0]["placements"][0]["mass_kg"]
    validate_results(data, "r.json")


def test_cli_refuses_a_results_file_with_a_bad_mass(case_dir, capsys):
    path = case_dir / "r.json"
    path.write_text(json.dumps(_results(0)))
    assert main(["view", str(path)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("tibin: error: ") and "mass_kg" in lines[0], lines


# --- the physics audit -----------------------------------------------------------------------


def _plan(boxes) -> dict:
    """A results dict with episode 0 holding ``boxes`` = [(position, size, mass_kg or None)]."""
    placements = []
    for pos, size, mass in boxes:
        pl = {"item": list(size), "orientation": 0, "position": list(pos), "size": list(size)}
        if mass is not None:
            pl["mass_kg"] = mass
        placements.append(pl)
    ep = {"index": 0, "utilization": 0.0, "num_items": len(placements), "placements": placements}
    return {"container": [10, 10, 10], "support_rule": "none", "episodes": [ep]}


def test_audit_density_is_mass_over_the_simulated_volume():
    from tibin.audit import _densities, _half_sizes, _params

    p = _params({"cell_size_m": 0.02, "gap_m": 0.001, "density_kg_m3": 300.0})
    size = np.array([[2.0, 3.0, 4.0], [1.0, 1.0, 1.0]])
    half = _half_sizes(size, p)
    assert half.tolist() == [[0.0195, 0.0295, 0.04], [0.0095, 0.0095, 0.01]]
    dens = _densities(half, np.array([1.2, math.nan]), p)
    volume = (0.04 - 0.001) * (0.06 - 0.001) * 0.08  # the gap makes the box narrower in x, y
    assert dens[0] == pytest.approx(1.2 / volume, rel=1e-12)
    assert dens[1] == 300.0


def test_audit_builds_boxes_of_the_given_masses(monkeypatch):
    sapien = pytest.importorskip("sapien")
    from tibin import audit

    scenes = []
    make_scene = audit._make_scene

    def keep(*args):
        scenes.append(make_scene(*args))
        return scenes[-1]

    monkeypatch.setattr(audit, "_make_scene", keep)
    plan = _plan([((0, 0, 0), (2, 2, 2), 0.5), ((4, 0, 0), (2, 3, 1), 3.0), ((0, 5, 0), (2, 2, 2), None)])
    r = audit.audit_episode(plan, 0, settle_s=0.0, spawn_settle_s=0.0)
    assert r.num_boxes == 3
    masses = {}
    for entity in scenes[0].entities:
        comp = entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
        if comp is not None:
            masses[entity.name] = comp.mass
    gap, cell = audit.DEFAULTS["cell_size_m"] * 0.01, audit.DEFAULTS["cell_size_m"]
    uniform = audit.DEFAULTS["density_kg_m3"] * (2 * cell - gap) ** 2 * 2 * cell
    assert masses == {
        "box0": pytest.approx(0.5, rel=1e-5),
        "box1": pytest.approx(3.0, rel=1e-5),
        "box2": pytest.approx(uniform, rel=1e-5),
    }
