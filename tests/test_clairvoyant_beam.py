"""``benchmarks/clairvoyant_beam.py``: width 1 is the greedy agent itself (the same episodes,
the same utilization as ``tibin.evaluate``), a wider beam places its items in a bin the rule
accepts, and bad input is one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_benchmark_outputs import _load

from tibin.evaluate import evaluate
from tibin.policies import make_policy
from tibin.setting import resolve_setting


@pytest.fixture()
def beam(monkeypatch):
    return _load("clairvoyant_beam", monkeypatch)


def test_width_one_is_the_greedy_agent(beam, tmp_path):
    out = tmp_path / "b.json"
    argv = ["--widths", "1", "2", "--episodes", "3", "--seed", "123", "--out", str(out)]
    assert beam.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    setting = resolve_setting(preset="pct", support_rule="stable", seed=123)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    res = evaluate(setting.spec, setting.source, agent, range(3), num_bins=3)
    np.testing.assert_allclose(rows[0]["utilization"], [100 * e.utilization for e in res.episodes])
    assert rows[0]["paired"] == 0 and len(rows[1]["utilization"]) == 3


def test_the_beams_bin_is_one_the_reference_builds(beam):
    """Each surviving width-4 bin's placements replayed in the NumPy reference under ``stable``:
    each is feasible there (``place_at`` raises otherwise), they are the sequence's first
    ``depth`` items, and the next item fits nowhere in any of them when the beam ends."""
    from tibin.engine import PackingEngine
    from tibin.reference import ReferenceBin

    setting = resolve_setting(preset="pct", support_rule="stable", seed=7)
    agent = make_policy("pretrained:pct-stable", setting.spec)
    grid, selection = agent.grid_options
    engine = PackingEngine(setting.spec, 4 * grid)
    engine.enable_grid(grid, selection)
    for e in range(2):
        seq = np.asarray(setting.source.sequence(e))
        depth, paths = beam.beam_episode(engine, agent.model, seq, 4, 5.0)
        assert 1 <= depth < len(seq) and paths.shape[1:] == (depth, 3) and len(paths) >= 1
        assert len({p.tobytes() for p in paths}) == len(paths)  # distinct bins
        for path in paths:
            ref = ReferenceBin(setting.spec)
            for item, (x, y, o) in zip(seq[:depth], path):
                ref.place_at(item, int(x), int(y), int(o))
            assert ref.utilization == pytest.approx(np.prod(seq[:depth], axis=1).sum() / setting.spec.volume)
            assert ref.best_grid_position(seq[depth]) is None


def test_bad_input_is_one_line(beam, capsys):
    for argv, message in (
        (["--policy", "grid-flat", "--episodes", "1"], "grid-flat is not a grid-action agent"),
        (["--policy", "pretrained:pct", "--episodes", "1"], "not stable"),  # trained under partial
        (["--widths", "0"], "--widths must be >= 1"),
    ):
        with pytest.raises(SystemExit) as exc:
            beam.main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err and "Traceback" not in err, (argv, err)
