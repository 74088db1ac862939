"""Tests of tibin.items: presets, generators, file loaders and validation."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tibin.items import (
    PRESETS,
    CutItemGenerator,
    FileItemSource,
    ItemError,
    ItemSource,
    MixedGenerator,
    Preset,
    UniformItemGenerator,
    get_preset,
    is_preset,
    load_source,
    validate_items,
)
from tibin.types import ContainerSpec

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
ZHAO = SHARED / "benchmarks" / "zhao2021"

SPEC = ContainerSpec(container_dims=(10, 10, 10), support_rule="partial", allow_rotation=True)
SPEC_NOROT = ContainerSpec(container_dims=(10, 8, 6), support_rule="partial", allow_rotation=False)


def _raises(fn, *parts: str) -> str:
    """Run ``fn``; it must raise a one-line ItemError containing every part."""
    with pytest.raises(ItemError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg, msg
    for part in parts:
        assert part in msg, (part, msg)
    return msg


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --- validate_items ------------------------------------------------------------------------------


def test_validate_items_returns_int32_array():
    arr = validate_items([[1, 2, 3], (4, 5, 6)], SPEC, "here")
    assert arr.dtype == np.int32 and arr.shape == (2, 3)
    assert arr.tolist() == [[1, 2, 3], [4, 5, 6]]


def test_validate_items_accepts_integral_floats_numpy_and_tensors():
    import torch

    assert validate_items([[2.0, 3, np.int64(4)]], SPEC, "w").tolist() == [[2, 3, 4]]
    assert validate_items(np.array([[2.0, 3.0, 4.0]]), SPEC, "w").tolist() == [[2, 3, 4]]
    assert validate_items(torch.tensor([[1, 2, 3]]), SPEC, "w").tolist() == [[1, 2, 3]]


@pytest.mark.parametrize(
    "bad",
    [math.nan, math.inf, -math.inf, 0, -1, 2.5, True, False, "3", None, np.bool_(True), 1 + 0j],
    ids=repr,
)
def test_validate_items_rejects_bad_sizes(bad):
    _raises(
        lambda: validate_items([[1, 1, 1], [2, bad, 2]], SPEC, "f.jsonl line 3"),
        "f.jsonl line 3, item 1",
        "sizes must be positive integers",
    )


@pytest.mark.parametrize("bad", [[1, 2], [1, 2, 3, 4], 5, "abc", {"l": 1}, []], ids=repr)
def test_validate_items_rejects_wrong_shape(bad):
    _raises(lambda: validate_items([bad], SPEC, "where"), "where, item 0", "expected 3 sizes")


def test_validate_items_rejects_empty_and_non_list():
    _raises(lambda: validate_items([], SPEC, "f line 2"), "f line 2", "empty")
    _raises(lambda: validate_items(7, SPEC, "f line 2"), "f line 2", "expected a list")
    _raises(lambda: validate_items({"a": 1}, SPEC, "f line 2"), "f line 2", "expected a list")


def test_item_larger_than_container():
    _raises(
        lambda: validate_items([[11, 1, 1]], SPEC, "w"),
        "item [11, 1, 1]",
        "10 x 10 x 10",
        "larger than the container",
        "every allowed orientation",
    )
    _raises(lambda: validate_items([[1, 1, 11]], SPEC, "w"), "larger than the container")
    # the exact container size fits
    assert validate_items([[10, 10, 10]], SPEC, "w").tolist() == [[10, 10, 10]]


def test_rotation_only_fit_depends_on_allow_rotation():
    item = [[7, 9, 3]]  # fits 10 x 8 only as (9, 7)
    rot = ContainerSpec(container_dims=(10, 8, 6), allow_rotation=True)
    assert validate_items(item, rot, "w").tolist() == [[7, 9, 3]]
    msg = _raises(lambda: validate_items(item, SPEC_NOROT, "w"), "larger than the container", "10 x 8 x 6")
    assert "rotation is off" in msg


# --- generators ----------------------------------------------------------------------------------


def test_generator_is_deterministic_and_order_independent():
    gen = UniformItemGenerator((1, 2, 3), (4, 5), (6,), seed=7, length=50)
    a5 = gen.sequence(5)
    gen.sequence(0), gen.sequence(9)
    again = UniformItemGenerator((1, 2, 3), (4, 5), (6,), seed=7, length=50)
    assert np.array_equal(again.sequence(5), a5)
    assert np.array_equal(gen.sequence(5), a5)
    assert not np.array_equal(gen.sequence(6), a5)
    other_seed = UniformItemGenerator((1, 2, 3), (4, 5), (6,), seed=8, length=50)
    assert not np.array_equal(other_seed.sequence(5), a5)
    assert a5.dtype == np.int32 and a5.shape == (50, 3)
    assert gen.num_sequences is None and gen.max_len == 50


def test_generator_matches_documented_recipe():
    gen = UniformItemGenerator((1, 2, 3), (4, 5), (6, 7, 8, 9), seed=3, length=100)
    blocks = [
        np.random.Generator(np.random.PCG64(np.random.SeedSequence([3, 11, j]))).integers(
            0, [3, 2, 4], size=(64, 3)
        )
        for j in range(2)
    ]
    picks = np.concatenate(blocks)[:100]
    expected = np.stack(
        [np.array(s)[picks[:, k]] for k, s in enumerate([(1, 2, 3), (4, 5), (6, 7, 8, 9)])], 1
    )
    assert np.array_equal(gen.sequence(11), expected)


def test_prefix_is_the_start_of_the_sequence():
    gen = UniformItemGenerator((1, 2, 3), (4, 5), (6, 7, 8, 9), seed=3, length=150)
    full = gen.sequence(4)
    for n in (0, 1, 63, 64, 65, 129, 150, 500):
        assert np.array_equal(gen.prefix(4, n), full[:n])
    assert gen.prefix(4, 0).shape == (0, 3) and gen.prefix(4, 0).dtype == np.int32  # no block drawn


def test_generator_uses_every_side():
    gen = UniformItemGenerator((1, 2, 3), (4, 5), (6,), seed=0, length=400)
    seq = gen.sequence(0)
    assert set(seq[:, 0].tolist()) == {1, 2, 3}
    assert set(seq[:, 1].tolist()) == {4, 5}
    assert set(seq[:, 2].tolist()) == {6}


@pytest.mark.parametrize("sides", [(), (0, 1), (-2,), (1.5,), (True,), "ab", 5], ids=repr)
def test_generator_rejects_bad_sides(sides):
    _raises(lambda: UniformItemGenerator(sides, (1,), (1,), seed=0, length=3, name="g"), "g", "sides_x")


def test_generator_rejects_bad_seed_length_index():
    _raises(lambda: UniformItemGenerator((1,), (1,), (1,), seed=-1, length=3), "seed")
    _raises(lambda: UniformItemGenerator((1,), (1,), (1,), seed=0, length=0), "length")
    gen = UniformItemGenerator((1,), (1,), (1,), seed=0, length=3)
    with pytest.raises(IndexError):
        gen.sequence(-1)
    with pytest.raises(IndexError):
        gen.sequence(1.0)
    with pytest.raises(TypeError):
        gen.indices()


def test_generator_checks_largest_item_against_spec():
    _raises(
        lambda: UniformItemGenerator((2, 11), (1,), (1,), seed=0, length=3, name="big", spec=SPEC),
        "big",
        "larger than the container",
    )


# --- presets -------------------------------------------------------------------------------------


def test_presets_exact_set_and_settings():
    assert set(PRESETS) == {"paper-m1", "paper-m2", "zhao2021", "zhao2021-cut1", "zhao2021-cut2", "pct"}
    m1, m2, zh, pct = (PRESETS[k] for k in ("paper-m1", "paper-m2", "zhao2021", "pct"))
    assert m1.container_dims == m2.container_dims == (40, 30, 20)
    assert m1.sides_x == m1.sides_y == m1.sides_z == (2, 3, 4, 5)
    assert m2.sides_x == m2.sides_y == tuple(range(4, 11)) and m2.sides_z == tuple(range(2, 7))
    assert (m1.support_rule, m1.allow_rotation, m2.support_rule, m2.allow_rotation) == (
        "partial",
        True,
        "partial",
        True,
    )
    assert zh.container_dims == (10, 10, 10) and zh.sides_x == (2, 3, 4, 5)
    assert (zh.support_rule, zh.allow_rotation) == ("drl2021", False)
    assert pct.container_dims == (10, 10, 10) and pct.sides_z == (1, 2, 3, 4, 5)
    assert (pct.support_rule, pct.allow_rotation) == ("partial", True)
    for name, order in (("zhao2021-cut1", "layer"), ("zhao2021-cut2", "stack")):
        cut = PRESETS[name]
        assert (cut.container_dims, cut.support_rule, cut.allow_rotation) == ((10, 10, 10), "drl2021", False)
        src = cut.make_source(0)
        assert isinstance(src, CutItemGenerator) and src.order == order
        assert (src.min_side, src.max_side) == ((2, 2, 2), (5, 5, 5))
    assert all(PRESETS[k].generator == "uniform" for k in ("paper-m1", "paper-m2", "zhao2021", "pct"))
    with pytest.raises(ValueError, match="cut_order"):
        replace(cut, generator="uniform")
    with pytest.raises(ValueError, match="generator must be"):
        replace(cut, generator="cut-height", cut_order=None)
    assert "reconstruction" in m1.description.lower() and "83" in m1.description
    assert "reconstruction" in m2.description.lower()
    for p in PRESETS.values():
        assert isinstance(p, Preset) and p.description and p.source_note
        spec = p.spec(max_eps=64)
        assert spec.container_dims == p.container_dims and spec.max_eps == 64
        assert spec.support_rule == p.support_rule and spec.allow_rotation == p.allow_rotation


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_sources(name):
    preset = get_preset(name)
    src = preset.make_source(seed=1)
    assert isinstance(src, ItemSource) and src.name == name
    L, W, H = preset.container_dims
    min_vol = min(preset.sides_x) * min(preset.sides_y) * min(preset.sides_z)
    seq = src.sequence(4)
    if preset.generator == "uniform":
        assert src.max_len == L * W * H // min_vol + 1
        assert seq.shape == (src.max_len, 3)
    else:  # a cut: the pieces fill the container exactly
        assert src.max_len == L * W * H // min_vol
        assert 1 <= len(seq) <= src.max_len and int(seq.prod(axis=1).sum()) == L * W * H
    for axis, sides in enumerate((preset.sides_x, preset.sides_y, preset.sides_z)):
        assert set(seq[:, axis].tolist()) <= set(sides)
    spec = preset.spec()
    assert all(spec.fits_empty(item) for item in seq[:50])
    assert np.array_equal(preset.make_source(seed=1).sequence(4), seq)
    assert not np.array_equal(preset.make_source(seed=2).sequence(4), seq)


def test_unknown_preset():
    msg = _raises(lambda: get_preset("x"), "unknown preset 'x'")
    assert msg.endswith("choose one of paper-m1, paper-m2, pct, zhao2021, zhao2021-cut1, zhao2021-cut2")


def test_load_source(tmp_path):
    gen = load_source("pct", None, seed=3)
    assert isinstance(gen, UniformItemGenerator) and gen.seed == 3
    path = _write(tmp_path, "a.jsonl", "[[1, 2, 3]]\n[[4, 4, 4]]\n")
    src = load_source(str(path), SPEC, first=1)
    assert isinstance(src, FileItemSource) and src.indices() == [1]
    _raises(lambda: load_source(str(path), None), "a.jsonl", "spec")
    _raises(lambda: load_source("paper-m3", SPEC), "paper-m3", "preset")
    _raises(lambda: load_source("pct", None, first=0), "first/last")
    # a preset's items are checked against a given spec
    _raises(
        lambda: load_source("paper-m2", ContainerSpec((8, 8, 8))), "paper-m2", "larger than the container"
    )


# --- mixes of presets ------------------------------------------------------------------------------


def test_mixed_preset_interleaves_its_parts_with_their_own_seeds():
    mix = get_preset("zhao2021-cut1+zhao2021-cut2")
    cut1, cut2 = get_preset("zhao2021-cut1"), get_preset("zhao2021-cut2")
    assert (mix.container_dims, mix.support_rule, mix.allow_rotation) == (
        cut1.container_dims,
        cut1.support_rule,
        cut1.allow_rotation,
    )
    assert mix.generator == "mix" and mix.mix == ("zhao2021-cut1", "zhao2021-cut2")
    src = mix.make_source(seed=7)
    assert isinstance(src, MixedGenerator) and src.name == "zhao2021-cut1+zhao2021-cut2"
    s1, s2 = (MixedGenerator.part_seed(7, j) for j in (0, 1))
    assert len({7, s1, s2}) == 3
    one, two = cut1.make_source(s1), cut2.make_source(s2)
    for i in range(6):  # episode i from part i % 2, its sequence i // 2
        part = one if i % 2 == 0 else two
        assert np.array_equal(src.sequence(i), part.sequence(i // 2))
        assert np.array_equal(src.prefix(i, 5), part.sequence(i // 2)[:5])
    # the parts follow a reseed; the same seed gives the same sequences
    held = src.reseeded(10_000)
    assert np.array_equal(held.sequence(3), cut2.make_source(MixedGenerator.part_seed(10_000, 1)).sequence(1))
    assert np.array_equal(mix.make_source(seed=7).sequence(5), src.sequence(5))
    assert not np.array_equal(held.sequence(5), src.sequence(5))
    assert src.max_len == max(one.max_len, two.max_len) == mix.sequence_length


def test_mixed_preset_of_uniform_sets_joins_their_sides():
    mix = get_preset("paper-m1+paper-m2")
    assert mix.sides_x == tuple(range(2, 11)) and mix.sides_z == tuple(range(2, 7))
    assert mix.sequence_length == get_preset("paper-m1").sequence_length
    src = load_source("paper-m1+paper-m2", mix.spec(), seed=1)
    assert isinstance(src, MixedGenerator)
    assert set(src.sequence(0)[:, 0].tolist()) <= set(range(2, 6))  # paper-m1's sides
    assert max(src.sequence(1)[:, 0].tolist()) > 5  # paper-m2's bigger boxes


def test_mixed_preset_bad_input():
    assert is_preset("pct") and is_preset("zhao2021+zhao2021-cut2")
    assert not is_preset("pct+x.jsonl") and not is_preset("a.jsonl") and not is_preset(None)
    _raises(lambda: get_preset("zhao2021+pct"), "zhao2021 and pct differ in support_rule")
    _raises(lambda: get_preset("paper-m1+pct"), "differ in container_dims")
    _raises(lambda: get_preset("pct+pct"), "names a preset twice")
    _raises(lambda: get_preset("pct+nope"), "unknown preset 'nope'")
    _raises(lambda: get_preset("pct+"), "unknown preset ''")
    with pytest.raises(ItemError, match="two or more seeded generators"):
        MixedGenerator([get_preset("pct").make_source(0)], seed=0)
    with pytest.raises(ValueError, match="mix must name"):
        replace(get_preset("pct"), generator="mix")


# --- JSONL ---------------------------------------------------------------------------------------


def test_jsonl_round_trip_and_range(tmp_path):
    seqs = [[[1, 2, 3]], [[2, 2, 2], [3, 3, 3]], [[10, 10, 10]], [[4, 5, 6], [1, 1, 1], [2, 1, 2]]]
    path = _write(tmp_path, "s.jsonl", "".join(json.dumps(s) + "\n" for s in seqs) + "\n  \n")
    src = FileItemSource(path, SPEC)
    assert src.num_sequences == 4 and src.max_len == 3 and src.indices() == [0, 1, 2, 3]
    assert src.name == "s.jsonl"
    for i, s in enumerate(seqs):
        arr = src.sequence(i)
        assert arr.dtype == np.int32 and arr.tolist() == s
    arr = src.sequence(0)
    arr[0, 0] = 9  # a copy: the source stays the same
    assert src.sequence(0).tolist() == seqs[0]

    part = FileItemSource(path, SPEC, first=1, last=2)
    assert part.indices() == [1, 2] and part.num_sequences == 2 and part.max_len == 2
    assert part.sequence(2).tolist() == seqs[2]
    for bad in (0, 3, 99, -1):
        with pytest.raises(IndexError):
            part.sequence(bad)
    assert FileItemSource(path, SPEC, first=3).indices() == [3]
    assert FileItemSource(path, SPEC, last=0).indices() == [0]
    _raises(lambda: FileItemSource(path, SPEC, first=4), "s.jsonl", "first=4")
    _raises(lambda: FileItemSource(path, SPEC, last=4), "s.jsonl", "last=4")
    _raises(lambda: FileItemSource(path, SPEC, first=2, last=1), "s.jsonl", "first=2")
    _raises(lambda: FileItemSource(path, SPEC, first=-1), "s.jsonl", "first")


@pytest.mark.parametrize(
    "text, parts",
    [
        ("[[1, 2, 3]]\n[[1, 2, 3], [1, 2\n", ("line 2", "malformed JSON")),
        ("[[1, 2, 3]]\n\n[[1, 2, 3]]\n", ("line 2", "blank line")),
        ("[[1, 2, 3]]\n[[1, 1, 1], [0, 1, 2]]\n", ("line 2, item 1", "[0, 1, 2]", "positive integers")),
        ("[[1, 2, 3]]\n[[1, 1, 1]]\n[[2, 2.5, 1]]\n", ("line 3, item 0", "positive integers")),
        ("[[1, 2, NaN]]\n", ("line 1, item 0", "positive integers")),
        ("[[1, 2, Infinity]]\n", ("line 1, item 0", "positive integers")),
        ("[[1, 2, -3]]\n", ("line 1, item 0", "positive integers")),
        ("[[1, 2, true]]\n", ("line 1, item 0", "positive integers")),
        ('[[1, 2, "3"]]\n', ("line 1, item 0", "positive integers")),
        ("[[1, 2]]\n", ("line 1, item 0", "expected 3 sizes")),
        ("[]\n", ("line 1", "empty")),
        ('{"a": 1}\n', ("line 1", "expected a list")),
        ("[[1, 1, 1]]\n[[1, 11, 1]]\n", ("line 2, item 0", "larger than the container")),
        ("\n\n", ("no sequences",)),
    ],
)
def test_jsonl_errors(tmp_path, text, parts):
    path = _write(tmp_path, "bad.jsonl", text)
    _raises(lambda: FileItemSource(path, SPEC), "bad.jsonl", *parts)


def test_jsonl_accepts_integral_floats_and_crlf(tmp_path):
    path = _write(tmp_path, "f.jsonl", "[[2.0, 3, 4]]\r\n[[1, 1, 1]]\r\n")
    src = FileItemSource(path, SPEC)
    assert src.sequence(0).tolist() == [[2, 3, 4]] and src.num_sequences == 2


def test_jsonl_rotation_only_fit(tmp_path):
    path = _write(tmp_path, "r.jsonl", "[[7, 9, 3]]\n")
    assert FileItemSource(path, ContainerSpec((10, 8, 6), allow_rotation=True)).sequence(0).tolist() == [
        [7, 9, 3]
    ]
    _raises(lambda: FileItemSource(path, SPEC_NOROT), "r.jsonl line 1, item 0", "larger than the container")


# --- CSV -----------------------------------------------------------------------------------------


def test_csv_round_trip(tmp_path):
    with_header = FileItemSource(_write(tmp_path, "h.csv", "l,w,h\n1,2,3\n\n 4 , 5 ,6.0\n"), SPEC)
    assert with_header.num_sequences == 1 and with_header.indices() == [0]
    assert with_header.sequence(0).tolist() == [[1, 2, 3], [4, 5, 6]] and with_header.max_len == 2
    plain = FileItemSource(_write(tmp_path, "p.csv", "1,2,3\r\n4,5,6\r\n"), SPEC)
    assert plain.sequence(0).tolist() == [[1, 2, 3], [4, 5, 6]]
    with pytest.raises(IndexError):
        plain.sequence(1)


@pytest.mark.parametrize(
    "text, parts",
    [
        ("l,w,h\n1,2,3\n1,2\n", ("line 3", "expected 3 fields")),
        ("l,w,h\n1,2,3\n1,2,3,4\n", ("line 3", "expected 3 fields")),
        ("l,w,h\n1,2,3\n1,x,3\n", ("line 3", "'x' is not a number")),
        ("1,2,3\n\n1,2,abc\n", ("line 3", "'abc' is not a number")),
        ("1,2,3\n1,2.5,3\n", ("line 2", "positive integers")),
        ("1,2,3\n1,nan,3\n", ("line 2", "positive integers")),
        ("1,2,3\n1,inf,3\n", ("line 2", "positive integers")),
        ("1,2,3\n1,0,3\n", ("line 2", "positive integers")),
        ("1,2,3\n1,-2,3\n", ("line 2", "positive integers")),
        ("1,2,3\n1,2,30\n", ("line 2", "larger than the container")),
        ("l,w,h\n", ("no items",)),
    ],
)
def test_csv_errors(tmp_path, text, parts):
    path = _write(tmp_path, "bad.csv", text)
    _raises(lambda: FileItemSource(path, SPEC), "bad.csv", *parts)


# --- .pt -----------------------------------------------------------------------------------------


def test_pt_round_trips(tmp_path):
    import torch

    seqs = [[[1, 2, 3], [4, 4, 4]], [[5, 5, 5]]]
    torch.save(seqs, tmp_path / "list.pt")
    src = FileItemSource(tmp_path / "list.pt", SPEC)
    assert src.num_sequences == 2 and src.max_len == 2
    assert [src.sequence(i).tolist() for i in range(2)] == seqs

    torch.save([torch.tensor(s) for s in seqs], tmp_path / "tensors.pt")
    assert FileItemSource(tmp_path / "tensors.pt", SPEC).sequence(0).tolist() == seqs[0]

    stacked = torch.tensor([[[1, 2, 3], [2, 2, 2]], [[3, 3, 3], [4, 4, 4]], [[5, 5, 5], [1, 1, 1]]])
    torch.save(stacked, tmp_path / "stacked.pt")
    src = FileItemSource(tmp_path / "stacked.pt", SPEC, first=1, last=2)
    assert src.indices() == [1, 2] and src.sequence(2).tolist() == stacked[2].tolist()

    torch.save(stacked.float(), tmp_path / "float.pt")
    assert FileItemSource(tmp_path / "float.pt", SPEC).sequence(0).tolist() == [[1, 2, 3], [2, 2, 2]]


def test_pt_numpy_arrays_load_with_weights_only(tmp_path):
    import torch

    # numpy arrays of numbers are allowed through weights_only=True (no unsafe fallback)
    torch.save([np.array([[1, 2, 3]]), np.array([[2, 2, 2], [3, 3, 3]])], tmp_path / "np.pt")
    src = FileItemSource(tmp_path / "np.pt", SPEC)
    assert src.sequence(1).tolist() == [[2, 2, 2], [3, 3, 3]]


def test_pt_errors(tmp_path):
    import torch

    torch.save([[[1, 2, 3]], [[1, 1, 1], [0, 1, 1]]], tmp_path / "zero.pt")
    _raises(lambda: FileItemSource(tmp_path / "zero.pt", SPEC), "zero.pt", "sequence 1, item 1", "positive")
    torch.save([[[1, 2, 3]], [[1, 1, 1], [11, 1, 1]]], tmp_path / "big.pt")
    _raises(lambda: FileItemSource(tmp_path / "big.pt", SPEC), "big.pt", "sequence 1, item 1", "larger")
    torch.save([[[1, 2, 3]], []], tmp_path / "empty_seq.pt")
    _raises(lambda: FileItemSource(tmp_path / "empty_seq.pt", SPEC), "empty_seq.pt", "sequence 1", "empty")
    torch.save(torch.ones(2, 3), tmp_path / "shape.pt")
    _raises(lambda: FileItemSource(tmp_path / "shape.pt", SPEC), "shape.pt", "(N, n, 3)")
    torch.save({"a": 1}, tmp_path / "dict.pt")
    _raises(lambda: FileItemSource(tmp_path / "dict.pt", SPEC), "dict.pt", "expected a list")
    torch.save([], tmp_path / "none.pt")
    _raises(lambda: FileItemSource(tmp_path / "none.pt", SPEC), "none.pt", "no sequences")
    (tmp_path / "junk.pt").write_bytes(b"this is not a torch file at all\n\x00\x01")
    _raises(lambda: FileItemSource(tmp_path / "junk.pt", SPEC), "junk.pt", "the torch file is not readable")
    # bytes that the unpickler rejects are a damaged file, not a refused payload
    (tmp_path / "garbage.pt").write_bytes(b"nonsense")
    garbage = tmp_path / "garbage.pt"
    _raises(lambda: FileItemSource(garbage, SPEC), "garbage.pt", "not readable: not a torch file")


# --- file-level errors ---------------------------------------------------------------------------


def test_file_level_errors(tmp_path):
    _raises(lambda: FileItemSource(tmp_path / "missing.jsonl", SPEC), "missing.jsonl", "no such file")
    _raises(
        lambda: FileItemSource(_write(tmp_path, "x.txt", "1,2,3\n"), SPEC),
        "x.txt",
        "unknown item file format",
    )
    _raises(lambda: FileItemSource(_write(tmp_path, "x", "1,2,3\n"), SPEC), "unknown item file format")
    for name in ("e.jsonl", "e.csv", "e.pt"):
        _raises(lambda name=name: FileItemSource(_write(tmp_path, name, ""), SPEC), name, "empty")
    (tmp_path / "dir.jsonl").mkdir()
    _raises(lambda: FileItemSource(tmp_path / "dir.jsonl", SPEC), "dir.jsonl", "not a regular file")
    (tmp_path / "bin.jsonl").write_bytes(b"\xff\xfe\x00[[1,2,3]]\n")
    _raises(lambda: FileItemSource(tmp_path / "bin.jsonl", SPEC), "bin.jsonl", "UTF-8")
    with pytest.raises(TypeError):
        FileItemSource(_write(tmp_path, "ok.jsonl", "[[1, 1, 1]]\n"), None)


# --- streaming loaders ---------------------------------------------------------------------------


@pytest.mark.parametrize("block", [1, 2, 3, 7, 64, 1 << 18])
def test_text_lines_cut_like_splitlines_at_any_read_size(tmp_path, monkeypatch, block):
    """The loaders read a file in blocks; its lines (and their numbers) are those of
    ``text.splitlines()`` of the whole file, whatever the block size."""
    import tibin.items.files as items

    text = "a\r\nb\rc\n\n  \r\rd\u2028e\x0bf\x85g é €\r\n\r\nlast"
    path = tmp_path / "t.jsonl"
    path.write_bytes(text.encode("utf-8"))
    monkeypatch.setattr(items, "_READ_BYTES", block)
    assert list(items._text_lines(path, "t")) == text.splitlines()
    data = b"[[1, 1, 1]]\n\r\n" + "é".encode() + b"\n\xe2\x82\n"
    path.write_bytes(data)
    with pytest.raises(UnicodeDecodeError) as whole:
        data.decode("utf-8")
    assert whole.value.start == 17  # the offset of the bad byte in the whole file, as before
    _raises(lambda: list(items._text_lines(path, "t.jsonl")), "t.jsonl: not a UTF-8 text file (byte 17)")


def test_jsonl_streams_and_keeps_only_the_selection(tmp_path, monkeypatch):
    import tibin.items.files as items

    monkeypatch.setattr(items, "_READ_BYTES", 5)  # many blocks
    monkeypatch.setattr(items._Packed, "CHUNK", 3)  # many flushes into the packed array
    rng = np.random.default_rng(0)
    seqs = [rng.integers(1, 11, size=(int(rng.integers(1, 30)), 3)).tolist() for _ in range(40)]
    path = _write(tmp_path, "s.jsonl", "".join(json.dumps(s) + "\n" for s in seqs))
    full = FileItemSource(path, SPEC)
    assert full.total_sequences == 40 and full.max_len == max(map(len, seqs))
    assert [full.sequence(i).tolist() for i in range(40)] == seqs
    part = FileItemSource(path, SPEC, first=10, last=19)
    assert part._items.dtype == np.int32 and part._items.shape == (sum(map(len, seqs[10:20])), 3)
    assert [part.sequence(i).tolist() for i in range(10, 20)] == seqs[10:20]
    assert part.prefix(12, 2).tolist() == seqs[12][:2]
    assert not part._items.flags.writeable
    few = FileItemSource(path, SPEC, first=5, limit=3)  # tibin eval --episodes 3
    assert few.indices() == [5, 6, 7] and few.last == 7 and few.total_sequences == 40
    assert few._items.shape == (sum(map(len, seqs[5:8])), 3)
    assert FileItemSource(path, SPEC, first=38, limit=10).indices() == [38, 39]
    _raises(lambda: FileItemSource(path, SPEC, limit=0), "s.jsonl", "limit")
    # a bad line after the selection still fails the file
    bad = _write(tmp_path, "b.jsonl", "[[1, 1, 1]]\n[[1, 1, 1]]\n[[1, 0, 1]]\n")
    _raises(lambda: FileItemSource(bad, SPEC, last=0), "b.jsonl line 3, item 0", "positive integers")


def test_csv_streams_rows_into_the_packed_array(tmp_path, monkeypatch):
    import tibin.items.files as items

    monkeypatch.setattr(items, "_CSV_CHUNK", 4)
    monkeypatch.setattr(items, "_READ_BYTES", 16)
    rows = np.random.default_rng(1).integers(1, 11, size=(50, 3)).tolist()
    path = _write(tmp_path, "s.csv", "l,w,h\n" + "".join(f"{a},{b},{c}\n" for a, b, c in rows))
    src = FileItemSource(path, SPEC)
    assert src.sequence(0).tolist() == rows and src._items.dtype == np.int32
    _raises(lambda: FileItemSource(path, SPEC, first=1), "s.csv", "first=1")


@pytest.mark.parametrize(
    "bad, part",
    [(True, "positive integers"), (2.5, "positive integers"), (0, "positive integers"), (11, "larger")],
)
def test_validate_items_long_sequences_take_the_numpy_path_with_the_same_errors(bad, part):
    items = [[1, 2, 3]] * 40
    arr = validate_items(items, SPEC, "f line 1")
    assert arr.dtype == np.int32 and arr.shape == (40, 3) and arr.tolist() == items
    assert validate_items([[2.0, 3, 4]] * 40, SPEC, "f").tolist() == [[2, 3, 4]] * 40  # careful path
    assert validate_items(np.full((40, 3), 2, dtype=np.int64), SPEC, "f").tolist() == [[2, 2, 2]] * 40
    broken = [list(r) for r in items]
    broken[17][1] = bad
    _raises(lambda: validate_items(broken, SPEC, "f line 1"), "f line 1, item 17", part)
    _raises(lambda: validate_items([*items, [1, 2]], SPEC, "f"), "f, item 40", "expected 3 sizes")
    _raises(lambda: validate_items([*items, [1, 2, 10**30]], SPEC, "f"), "f, item 40", "larger")


def test_validate_items_numpy_path_refuses_what_only_fits_rotated():
    items = [[1, 1, 1]] * 20 + [[7, 9, 3]]
    assert validate_items(items, ContainerSpec((10, 8, 6), allow_rotation=True), "f").shape == (21, 3)
    _raises(lambda: validate_items(items, SPEC_NOROT, "f"), "f, item 20", "it would fit rotated")


def test_jsonl_loading_holds_little_more_than_the_kept_items(tmp_path):
    """A file of many short lines used to take ~30 times its size (the whole text, its lines
    and an array per line); now the peak is a few times the file at most."""
    import tracemalloc

    rng = np.random.default_rng(0)
    path = tmp_path / "many.jsonl"
    with open(path, "w") as f:
        for _ in range(100_000):
            f.write(json.dumps(rng.integers(1, 6, size=(1, 3)).tolist()) + "\n")
    size = path.stat().st_size
    tracemalloc.start()
    try:
        src = FileItemSource(path, SPEC)
        kept, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert src.num_sequences == 100_000
    assert peak < 6 * size, (peak, size)
    assert kept < 2 * size, (kept, size)
    tracemalloc.start()
    try:
        FileItemSource(path, SPEC, first=10, last=20)
        kept, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 3 * size and kept < 100_000, (peak, kept, size)


# --- the real Zhao et al. 2021 test sets ---------------------------------------------------------


@pytest.fixture(scope="module")
def zhao_spec():
    if not ZHAO.is_dir():
        pytest.skip(f"{ZHAO} is missing")
    return get_preset("zhao2021").spec()


@pytest.mark.parametrize("name", ["rs", "cut_1", "cut_2"])
def test_zhao_files_load(zhao_spec, name):
    src = load_source(str(ZHAO / f"{name}.jsonl"), zhao_spec)
    assert src.num_sequences == 2100 and src.indices() == list(range(2100))
    seqs = [src.sequence(i) for i in src.indices()]
    if name == "rs":
        assert src.max_len == 100
        assert all(s.shape == (100, 3) for s in seqs)
        allv = np.concatenate(seqs)
        assert allv.min() >= 2 and allv.max() <= 5
    else:
        assert all(11 <= len(s) <= 48 for s in seqs)
    if name == "cut_2":
        assert all(s[-1].tolist() == [10, 10, 10] for s in seqs)
    if name == "cut_1":
        # cut from a full 10 x 10 x 10 bin: the volumes add up to 1000
        assert all(int(np.prod(s, axis=1).sum()) == 1000 for s in seqs)


# --- cut generator (Zhao et al. 2021 CUT-1 / CUT-2) ---------------------------------------------


def _check_cut(pieces: np.ndarray, container_dims, min_side, max_side, order: str) -> None:
    """The pieces tile the container, have sides in range, and come in ``order``."""
    L, W, H = container_dims
    owner = np.full((L, W, H), -1)
    for k, (x, y, z, l, w, h) in enumerate(pieces.tolist()):
        assert all(lo <= s <= hi for s, lo, hi in zip((l, w, h), min_side, max_side)), pieces[k]
        assert (owner[x : x + l, y : y + w, z : z + h] == -1).all(), "overlap"
        owner[x : x + l, y : y + w, z : z + h] = k
    assert (owner >= 0).all(), "a hole"
    heights = np.zeros((L, W), dtype=int)
    for x, y, z, l, w, h in pieces.tolist():
        if order == "stack":  # everything under it came before, nothing above it did
            assert (heights[x : x + l, y : y + w] == z).all()
        heights[x : x + l, y : y + w] = np.maximum(heights[x : x + l, y : y + w], z + h)
    if order != "stack":
        assert (np.diff(pieces[:, 2]) >= 0).all()


@pytest.mark.parametrize("order", ["layer", "height", "height-stable", "stack"])
def test_cut_generator_tiles_the_container_in_order(order):
    gen = CutItemGenerator((10, 10, 10), 2, 5, order, seed=3)
    for i in range(40):
        pieces = gen.pieces(i)
        _check_cut(pieces, (10, 10, 10), (2, 2, 2), (5, 5, 5), order)
        assert np.array_equal(gen.sequence(i), pieces[:, 3:]) and gen.sequence(i).dtype == np.int32
        assert len(pieces) <= gen.max_len == 125
    assert np.array_equal(gen.prefix(7, 5), gen.sequence(7)[:5])
    assert np.array_equal(CutItemGenerator((10, 10, 10), 2, 5, order, seed=3).pieces(5), gen.pieces(5))
    assert not np.array_equal(gen.reseeded(4).pieces(5), gen.pieces(5))
    assert gen.reseeded(4).order == order and gen.reseeded(4).seed == 4


def test_cut_orders_share_the_cut_and_differ_in_order():
    gens = [
        CutItemGenerator((10, 10, 10), 2, 5, order, seed=1) for order in ("height", "height-stable", "stack")
    ]
    for i in range(5):
        cuts = [sorted(map(tuple, g.pieces(i).tolist())) for g in gens]
        assert cuts[0] == cuts[1] == cuts[2]
    for a, b in ((0, 1), (0, 2), (1, 2)):
        assert any(not np.array_equal(gens[a].pieces(i), gens[b].pieces(i)) for i in range(5))
    # height-stable: a layer's pieces in the cut tree's order; a 20 x 5 x 2 slab can only be cut
    # in x (y and z are already in range), so that is increasing x
    slab = CutItemGenerator((20, 5, 2), (2, 5, 2), (9, 5, 2), "height-stable", seed=4)
    for i in range(5):
        assert len(slab.pieces(i)) > 1 and (np.diff(slab.pieces(i)[:, 0]) > 0).all()


def _their_layer_cut(rng, dims, lo, hi):
    """Zhao et al.'s layer cut written as their loop is (``for`` over the list it removes from
    and appends to), with the draws of ``CutItemGenerator``: the ``layer`` order's reference."""
    todo, done = [list((0, 0, 0, *dims))], []
    while todo:
        for box in todo:
            axes = [a for a in range(3) if box[3 + a] > hi]
            a = axes[int(rng.integers(len(axes)))]
            cut = int(rng.integers(1, box[3 + a] + 1))
            if cut < lo or box[3 + a] - cut < lo:
                continue
            todo.remove(box)
            first, second = list(box), list(box)
            first[3 + a], second[a], second[3 + a] = cut, box[a] + cut, box[3 + a] - cut
            for half in (first, second):
                (done if max(half[3:]) <= hi else todo).append(half)
    done = np.array(done)
    return done[np.argsort(done[:, 2], kind="stable")]


def test_layer_order_is_their_loop():
    gen = CutItemGenerator((10, 10, 10), 2, 5, "layer", seed=5)
    for i in range(30):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([5, i])))
        assert np.array_equal(gen.pieces(i), _their_layer_cut(rng, (10, 10, 10), 2, 5)), i
    # a 20 x 5 x 2 slab is cut in x only; a half that is short enough comes out at once, before
    # the pieces of a longer half cut later: the x order is not height-stable's increasing one
    slab = CutItemGenerator((20, 5, 2), (2, 5, 2), (9, 5, 2), "layer", seed=4)
    orders = [slab.pieces(i)[:, 0].tolist() for i in range(40)]
    assert all(len(o) > 1 for o in orders) and any(o != sorted(o) for o in orders)


def _lag1_equal_sides(sequences) -> float:
    """Fraction of consecutive items with at least two equal sides."""
    same = [((s[:-1] == s[1:]).sum(axis=1) >= 2) for s in sequences]
    return float(np.concatenate(same).mean())


def test_layer_order_is_as_clustered_as_their_cut_1_file():
    """Pieces of one block share sides; the file keeps them together as ``layer`` does (0.58
    of consecutive pairs share two sides), random ties (``height``) far less (0.46)."""
    path = SHARED / "benchmarks" / "zhao2021" / "cut_1.jsonl"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    spec = get_preset("zhao2021-cut1").spec()
    source = load_source(path, spec)
    file_seqs = [source.sequence(i) for i in range(400)]
    layer = get_preset("zhao2021-cut1").make_source(0)
    height = CutItemGenerator((10, 10, 10), 2, 5, "height", seed=0)
    got, want = _lag1_equal_sides([layer.sequence(i) for i in range(400)]), _lag1_equal_sides(file_seqs)
    assert abs(got - want) < 0.03, (got, want)
    assert _lag1_equal_sides([height.sequence(i) for i in range(400)]) < want - 0.07


@given(
    dims=st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)),
    lo=st.integers(1, 3),
    extra=st.integers(0, 3),
    order=st.sampled_from(["layer", "height", "stack"]),
    seed=st.integers(0, 1000),
)
@settings(max_examples=60, deadline=None)
def test_cut_generator_property(dims, lo, extra, order, seed):
    hi = 2 * lo - 1 + extra
    assume(min(dims) >= lo)
    order = order if seed % 3 else "height-stable"
    gen = CutItemGenerator(dims, lo, hi, order, seed=seed)
    _check_cut(gen.pieces(seed % 7), dims, (lo,) * 3, (hi,) * 3, order)


@pytest.mark.parametrize("name", ["zhao2021-cut1", "zhao2021-cut2"])
def test_cut_positions_replay_to_a_full_bin_under_the_presets_rule(name):
    """Placed where they were cut, in sequence order, every piece is feasible under
    ``drl2021``, rests at its cut height, and the bin ends 100 % full."""
    from tibin.reference import ReferenceBin

    preset = get_preset(name)
    gen = preset.make_source(seed=9)
    for i in range(5):
        ref = ReferenceBin(preset.spec())
        for x, y, z, l, w, h in gen.pieces(i).tolist():
            placed = ref.place_at(np.array([l, w, h]), x, y, 0)
            assert placed.position == (x, y, z)
        assert int((ref.heights == 10).sum()) == 100


def test_cut_generator_bad_input():
    _raises(lambda: CutItemGenerator((10, 10, 10), 2, 5, "random", seed=0, name="c"), "c", "order")
    _raises(lambda: CutItemGenerator((10, 10, 10), 3, 4, "height", seed=0), "cannot cut", "max_side >= 2")
    _raises(lambda: CutItemGenerator((10, 1, 10), 2, 5, "height", seed=0), "axis 1", "cannot cut")
    _raises(lambda: CutItemGenerator((10, 10), 2, 5, "height", seed=0), "container_dims")
    _raises(lambda: CutItemGenerator((10, 10, 10), 0, 5, "height", seed=0), "min_side")
    _raises(lambda: CutItemGenerator((10, 10, 10), 2, 5, "height", seed=-1), "seed")
    spec = ContainerSpec(container_dims=(10, 10, 4), support_rule="drl2021", allow_rotation=False)
    _raises(lambda: CutItemGenerator((10, 10, 10), 2, 5, "stack", seed=0, spec=spec), "largest item")


@pytest.mark.skipif(not (ZHAO / "cut_1.jsonl").is_file(), reason="shared/benchmarks not beside the repo")
@pytest.mark.parametrize("k", [1, 2])
def test_cut_presets_match_the_statistics_of_zhaos_test_files(k):
    """Pieces per sequence and side frequencies of the generator against cut_{k}.jsonl."""
    spec = get_preset(f"zhao2021-cut{k}").spec()
    files = FileItemSource(ZHAO / f"cut_{k}.jsonl", spec)
    file_seqs = [
        s[(s < 10).all(axis=1)] for s in (files.sequence(i) for i in files.indices())
    ]  # no [10, 10, 10]
    gen = get_preset(f"zhao2021-cut{k}").make_source(seed=0)
    gen_seqs = [gen.sequence(i) for i in range(2000)]
    assert abs(np.mean([len(s) for s in file_seqs]) - np.mean([len(s) for s in gen_seqs])) < 0.5
    for axis in range(3):
        f = np.bincount(np.concatenate(file_seqs)[:, axis], minlength=6)[2:] / sum(map(len, file_seqs))
        g = np.bincount(np.concatenate(gen_seqs)[:, axis], minlength=6)[2:] / sum(map(len, gen_seqs))
        assert np.abs(f - g).max() < 0.02, (axis, f, g)
