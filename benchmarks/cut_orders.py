"""Which cut order matches Zhao et al.'s CUT-1 / CUT-2 test files: statistics and ``grid-flat``.

A cut sequence's difficulty depends on the order of its pieces, not only on the pieces: the
same cuts sent with ties in the cut tree's order (``height-stable``) are far easier than with
random ties (``height``). This script puts every order of :class:`tibin.items.CutItemGenerator`
next to the two test files (``shared/benchmarks/zhao2021/cut_{1,2}.jsonl``), on

- **order statistics**, for lags 1, 2 and 3: the fraction of items ``i`` and ``i + lag`` that
  have at least two equal sides (pieces cut from one block share sides, so this measures how
  much the order keeps them together); ``floor``: the same at lag 1 within the first layer
  (the leading items whose footprints cover the floor exactly); ``items``: pieces per sequence;
- **difficulty**: the mean utilization of ``grid-flat`` with 32 ``corners`` candidates (the
  prior of ``pretrained:zhao2021-cut1``), in the presets' setting (10 x 10 x 10, ``drl2021``,
  no rotation), with its standard error.

Generated rows use sequences ``0..N-1`` of item seed 0 (``--sequences N``); file rows use the
file's first ``N`` sequences, without the ``[10, 10, 10]`` that ends each CUT-2 sequence (it
never fits). The file sequences are read in place from ``shared/``, never copied.

Usage::

    python benchmarks/cut_orders.py                  # 2,000 sequences per row (~2 min)
    python benchmarks/cut_orders.py --quick          # 100 sequences per row (smoke run)

The JSON goes to ``--out`` (atomically), the table to stdout.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

# _machine is beside this script and sets up the checkout
from _machine import DEFAULT_SHARED, add_outputs, check_outputs, machine_info

from tibin._io import write_json_atomic
from tibin.evaluate import evaluate
from tibin.heuristics import GridFlat
from tibin.items import CUT_ORDERS, CutItemGenerator, FileItemSource
from tibin.setting import resolve_spec

DEFAULT_OUT = Path("benchmarks/results/cut_orders.json")
LAGS = (1, 2, 3)
CUBE = (10, 10, 10)  # the item that ends every CUT-2 sequence of the file (it never fits)


def order_statistics(sequences: list[np.ndarray], container_dims) -> dict[str, float]:
    """Lag-``k`` two-equal-sides fractions, the same within the first layer, pieces per sequence."""
    floor_area = int(container_dims[0] * container_dims[1])
    out: dict[str, float] = {}
    for lag in LAGS:
        hits = pairs = 0
        for s in sequences:
            same = (s[:-lag] == s[lag:]).sum(axis=1) >= 2
            hits += int(same.sum())
            pairs += len(same)
        out[f"lag{lag}"] = hits / max(pairs, 1)
    hits = pairs = 0
    for s in sequences:
        area = np.cumsum(s[:, 0] * s[:, 1])
        k = int(np.searchsorted(area, floor_area)) + 1  # items of the first layer
        first = s[:k]
        same = (first[:-1] == first[1:]).sum(axis=1) >= 2
        hits += int(same.sum())
        pairs += len(same)
    out["floor"] = hits / max(pairs, 1)
    out["items"] = float(np.mean([len(s) for s in sequences]))
    return out


class _Sequences:
    """A plain list of sequences as an item source for :func:`tibin.evaluate.evaluate`."""

    def __init__(self, name: str, sequences: list[np.ndarray]):
        self.name = name
        self._sequences = sequences
        self.num_sequences = len(sequences)

    def sequence(self, index: int) -> np.ndarray:
        return self._sequences[index]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", type=int, default=2000, help="sequences per row")
    ap.add_argument("--quick", action="store_true", help="100 sequences per row")
    ap.add_argument("--bins", type=int, default=250, help="episodes packed in parallel")
    ap.add_argument("--shared", type=Path, default=DEFAULT_SHARED)
    add_outputs(ap, DEFAULT_OUT)
    args = ap.parse_args(argv)
    check_outputs(args, ap)
    n = 100 if args.quick else args.sequences
    if n < 1:
        print("error: --sequences must be >= 1", file=sys.stderr)
        return 2

    import taichi as ti

    ti.init(arch=ti.cpu, log_level=ti.WARN)
    spec, _ = resolve_spec("zhao2021-cut1")
    rows: list[tuple[str, list[np.ndarray]]] = []
    for order in CUT_ORDERS:
        gen = CutItemGenerator(spec.container_dims, 2, 5, order, seed=0, spec=spec)
        rows.append((f"order {order}", [gen.sequence(i) for i in range(n)]))
    for k in (1, 2):
        path = args.shared / "benchmarks" / "zhao2021" / f"cut_{k}.jsonl"
        if not path.is_file():
            print(f"note: {path} not found, its row is skipped", file=sys.stderr)
            continue
        source = FileItemSource(path, spec)
        seqs = []
        for i in range(min(n, source.total_sequences)):
            s = source.sequence(i)
            seqs.append(s[:-1] if len(s) and tuple(s[-1]) == CUBE else s)
        rows.append((f"file cut_{k}.jsonl", seqs))

    results = []
    header = "| row | lag 1 | lag 2 | lag 3 | floor | items | grid-flat (corners 32) |"
    print(header + "\n" + "| --- " * 6 + "| ---: |", flush=True)
    for name, seqs in rows:
        t0 = time.perf_counter()
        stats = order_statistics(seqs, spec.container_dims)
        res = evaluate(spec, _Sequences(name, seqs), GridFlat(32, "corners"), range(len(seqs)), args.bins)
        util = np.array([e.utilization for e in res.episodes]) * 100
        stats.update(
            grid_flat=float(util.mean()),
            grid_flat_sem=float(util.std() / np.sqrt(len(util))),
            sequences=len(seqs),
            seconds=time.perf_counter() - t0,
        )
        results.append({"row": name, **stats})
        print(
            f"| {name} | {stats['lag1']:.3f} | {stats['lag2']:.3f} | {stats['lag3']:.3f} | "
            f"{stats['floor']:.3f} | {stats['items']:.2f} | "
            f"{stats['grid_flat']:.1f} % +- {stats['grid_flat_sem']:.1f} |",
            flush=True,
        )
    path = write_json_atomic(args.out, {"machine": machine_info(), "sequences": n, "rows": results})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
