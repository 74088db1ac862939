"""tibin.viewer: results-file validation, PNG plots, and the self-contained HTML viewer.

The headless-browser tests need Chromium (Debian: ``apt-get install chromium``) and are skipped
without it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tibin.viewer import PLOT_NAMES, load_results, plot_results, validate_results, write_viewer
from tibin.viewer.plots import VIEWS, _box_polygons, _toward_eye, paint_order

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------
# synthetic results
# --------------------------------------------------------------------------------------------
def _placement(item, orientation, position):
    l, w, h = item
    size = [l, w, h] if orientation == 0 else [w, l, h]
    return {"item": list(item), "orientation": orientation, "position": list(position), "size": size}


def _episode(index, container, placements, unplaced=None):
    vol = sum(p["size"][0] * p["size"][1] * p["size"][2] for p in placements)
    return {
        "index": index,
        "utilization": vol / float(np.prod(container)),
        "num_items": len(placements),
        "placements": placements,
        "unplaced_item": unplaced,
    }


def small_results() -> dict:
    """3 episodes (indices 0, 5, 7) in a 10x10x10 container."""
    c = [10, 10, 10]
    ep0 = [
        _placement([5, 10, 4], 0, [0, 0, 0]),
        _placement([10, 5, 3], 1, [5, 0, 0]),
        _placement([4, 4, 4], 0, [0, 0, 4]),
        _placement([3, 2, 5], 1, [6, 6, 3]),
    ]
    ep5 = [_placement([10, 10, 2], 0, [0, 0, 0]), _placement([2, 3, 2], 0, [0, 0, 2])]
    ep7 = [
        _placement([4, 6, 3], 1, [0, 0, 0]),
        _placement([4, 4, 4], 0, [6, 0, 0]),
        _placement([5, 5, 5], 0, [0, 5, 0]),
    ]
    return {
        "container": c,
        "support_rule": "full",
        "allow_rotation": True,
        "policy": "ep-priority",
        "source": "synthetic",
        "seed": 3,  # unknown keys are ignored
        "summary": {"average": 0.5},
        "episodes": [
            _episode(0, c, ep0, unplaced=[6, 6, 6]),
            _episode(5, c, ep5, unplaced=[9, 9, 9]),
            _episode(7, c, ep7),
        ],
    }


def grid_results(n_boxes: int = 400) -> dict:
    """One 40x30x20 episode of ``n_boxes`` 4x3x2 boxes stacked in a grid, layer by layer."""
    c = [40, 30, 20]
    pl = []
    for z in range(0, 20, 2):
        for y in range(0, 30, 3):
            for x in range(0, 40, 4):
                if len(pl) < n_boxes:
                    o = len(pl) % 2
                    pl.append(_placement([4, 3, 2] if o == 0 else [3, 4, 2], o, [x, y, z]))
    return {
        "container": c,
        "support_rule": "full",
        "allow_rotation": True,
        "policy": "grid",
        "source": "synthetic",
        "episodes": [_episode(0, c, pl), _episode(1, c, pl[: n_boxes // 2])],
    }


def dense_results(seed: int = 0) -> dict:
    """A dense greedy packing (lowest, then most back-left position) of random 1-4 sized items.

    Dense packings have boxes that hide each other in cycles, which the painter's order must cut.
    """
    c = [16, 12, 10]
    rng = np.random.default_rng(seed)
    hm = np.zeros(c[:2], dtype=np.int64)
    pl, unplaced = [], None
    while unplaced is None:
        item = [int(v) for v in rng.integers(1, 5, size=3)]
        best = None
        for o in (0, 1):
            a, b = (item[0], item[1]) if o == 0 else (item[1], item[0])
            for x in range(c[0] - a + 1):
                for y in range(c[1] - b + 1):
                    z = int(hm[x : x + a, y : y + b].max())
                    if z + item[2] <= c[2] and (best is None or (z, x + y, x) < best[0]):
                        best = ((z, x + y, x), o, x, y, z)
        if best is None:
            unplaced = item
            break
        _, o, x, y, z = best
        p = _placement(item, o, [x, y, z])
        hm[x : x + p["size"][0], y : y + p["size"][1]] = z + item[2]
        pl.append(p)
    return {"container": c, "policy": "greedy", "episodes": [_episode(0, c, pl, unplaced=unplaced)]}


def _write(tmp_path: Path, data, name: str = "results.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


# --------------------------------------------------------------------------------------------
# load_results / validate_results
# --------------------------------------------------------------------------------------------
def test_load_results_roundtrip(tmp_path):
    data = small_results()
    assert load_results(_write(tmp_path, data)) == data


def _drop(key):
    def f(d):
        del d[key]

    return f


def _set(path, value):
    def f(d):
        obj = d
        for k in path[:-1]:
            obj = obj[k]
        obj[path[-1]] = value

    return f


def _del_placement_key(d):
    del d["episodes"][0]["placements"][1]["size"]


BAD = {
    "missing container": (_drop("container"), "missing key 'container'"),
    "missing episodes": (_drop("episodes"), "missing key 'episodes'"),
    "missing placement key": (_del_placement_key, "episodes[0] (index 0).placements[1]: missing key 'size'"),
    "missing episode key": (lambda d: d["episodes"][2].pop("utilization"), "missing key 'utilization'"),
    "container type": (_set(["container"], "10x10x10"), "container: expected a list of 3 numbers"),
    "container length": (_set(["container"], [10, 10]), "container: expected a list of 3 numbers"),
    "utilization type": (_set(["episodes", 1, "utilization"], "0.5"), "utilization: must be a number"),
    "utilization range": (_set(["episodes", 1, "utilization"], 55.0), "must be a fraction in [0, 1]"),
    "index type": (_set(["episodes", 0, "index"], "0"), "episodes[0].index: must be an integer"),
    "duplicate index": (_set(["episodes", 2, "index"], 5), "index 5 already used by episodes[1]"),
    "num_items type": (_set(["episodes", 0, "num_items"], 4.5), "num_items: must be an integer"),
    "allow_rotation type": (_set(["allow_rotation"], "yes"), "'allow_rotation' must be bool"),
    "episodes type": (_set(["episodes"], {"0": []}), "'episodes' must be a list"),
    "no episodes": (_set(["episodes"], []), "'episodes' is empty"),
    "orientation": (_set(["episodes", 0, "placements", 0, "orientation"], 2), "orientation: must be 0 or 1"),
    "position type": (_set(["episodes", 0, "placements", 0, "position"], [0, "a", 0]), "position: expected"),
    "negative position": (_set(["episodes", 0, "placements", 0, "position"], [-1, 0, 0]), "must be >= 0"),
    "outside x": (
        _set(["episodes", 2, "placements", 1, "position"], [7, 0, 0]),
        "box at position [7, 0, 0] with size [4, 4, 4] lies outside the container [10, 10, 10]",
    ),
    "outside z": (
        _set(["episodes", 0, "placements", 2, "position"], [0, 0, 7]),
        "lies outside the container",
    ),
    "size not a rotation": (
        _set(["episodes", 0, "placements", 2, "size"], [4, 2, 4]),
        "size [4, 2, 4] is not item [4, 4, 4] rotated",
    ),
    "unplaced type": (_set(["episodes", 0, "unplaced_item"], "none"), "unplaced_item: expected"),
    "top level list": (lambda d: None, "top level must be a JSON object"),
    # types and ranges of every field the plots, the viewer and the audit use
    "container 1e308": (_set(["container"], [1e308, 10, 10]), "container[0]: must be at most 1024 cells"),
    "container 10.5": (_set(["container"], [10, 10.5, 10]), "container[1]: must be a whole number of cells"),
    "container 0": (_set(["container"], [10, 10, 0]), "container: all 3 values must be > 0"),
    "container negative": (_set(["container"], [-10, 10, 10]), "container: all 3 values must be > 0"),
    "container bool": (_set(["container"], [10, True, 10]), "container: expected a list of 3 numbers"),
    "container string": (_set(["container"], [10, 10, "10"]), "container: expected a list of 3 numbers"),
    "container NaN": (_set(["container"], [10, float("nan"), 10]), "container: expected a list of 3 numbers"),
    "container inf": (_set(["container"], [10, 10, float("inf")]), "container: expected a list of 3 numbers"),
    "container huge int": (_set(["container"], [10**40, 10, 10]), "container[0]: must be at most 1024"),
    "position huge": (
        _set(["episodes", 0, "placements", 0, "position"], [0, 1e300, 0]),
        "placements[0]: box at position [0, 1e+300, 0] with size [5, 10, 4] lies outside",
    ),
    "position huge int": (
        _set(["episodes", 0, "placements", 0, "position"], [0, 0, 10**30]),
        "lies outside the container",
    ),
    "position fraction": (
        _set(["episodes", 0, "placements", 0, "position"], [0, 0.5, 0]),
        "placements[0].position[1]: must be a whole number of cells, got 0.5",
    ),
    "size fraction": (
        _set(["episodes", 0, "placements", 0, "size"], [5, 10, 4.5]),
        "placements[0].size[2]: must be a whole number of cells",
    ),
    "item NaN": (_set(["episodes", 0, "placements", 0, "item"], [5, float("nan"), 4]), "item: expected"),
    "utilization NaN": (_set(["episodes", 1, "utilization"], float("nan")), "utilization: must be a number"),
    "utilization bool": (_set(["episodes", 1, "utilization"], True), "utilization: must be a number"),
    "index bool": (_set(["episodes", 0, "index"], False), "episodes[0].index: must be an integer"),
    "index negative": (_set(["episodes", 0, "index"], -1), "episodes[0].index: must be an integer in 0.."),
    "index huge": (_set(["episodes", 0, "index"], 2**60), "episodes[0].index: must be an integer in 0.."),
    "num_items mismatch": (
        _set(["episodes", 2, "num_items"], 2),
        "num_items: 2 is not the number of placements (3)",
    ),
    "unplaced fraction": (
        _set(["episodes", 0, "unplaced_item"], [1, 2, 2.5]),
        "unplaced_item[2]: must be a whole",
    ),
    "policy type": (_set(["policy"], 3), "'policy' must be str"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_load_results_errors_are_one_line_and_name_the_file(tmp_path, case):
    mutate, expected = BAD[case]
    data = small_results()
    mutate(data)
    if case == "top level list":
        data = [data]
    path = _write(tmp_path, data, name=f"bad {case.replace(' ', '_')}.json")
    with pytest.raises(ValueError) as err:
        load_results(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg, msg
    assert expected in msg, msg


def test_load_results_bad_json_and_missing_file(tmp_path):
    path = _write(tmp_path, '{"container": [10, 10, 10], "episodes": [}', name="broken.json")
    with pytest.raises(ValueError, match=r"broken\.json: not valid JSON: .*line 1") as err:
        load_results(path)
    assert "\n" not in str(err.value)
    missing = tmp_path / "nope.json"
    with pytest.raises(ValueError, match=r"nope\.json: cannot read file"):
        load_results(missing)


def test_load_results_refuses_nested_json_huge_integers_and_folders(tmp_path):
    deep = _write(tmp_path, "[" * 100_000 + "]" * 100_000, name="deep.json")
    with pytest.raises(ValueError, match=r"deep\.json: not valid JSON: nested too deeply$"):
        load_results(deep)
    big = _write(tmp_path, '{"container": [' + "9" * 5000 + ", 1, 1]}", name="big.json")
    with pytest.raises(ValueError, match=r"big\.json: not valid JSON: Exceeds the limit"):
        load_results(big)
    with pytest.raises(ValueError, match=r"is a folder, not a results file"):
        load_results(tmp_path)


def test_load_results_refuses_a_file_too_big_for_the_memory(tmp_path, monkeypatch):
    path = _write(tmp_path, small_results())
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(path.stat().st_size))
    with pytest.raises(ValueError, match=r"reading .*results\.json .* needs .* of memory"):
        load_results(path)


def test_results_module_is_the_one_source_and_imports_no_plotting():
    """The validation lives in tibin.results; tibin.viewer re-exports it, and the audit uses it
    without importing the viewer."""
    import tibin.results
    import tibin.viewer
    import tibin.viewer.plots

    assert tibin.viewer.validate_results is tibin.results.validate_results
    assert tibin.viewer.load_results is tibin.results.load_results
    assert tibin.viewer.plots.validate_results is tibin.results.validate_results
    code = (
        "import sys, tibin.results, tibin.audit as a\n"
        "a._validated({'container': [2, 2, 2], 'episodes': [{'index': 0, 'utilization': 0.0,"
        " 'num_items': 0, 'placements': []}]})\n"
        "print(sorted(m for m in ('matplotlib', 'torch', 'taichi', 'tibin.viewer') if m in sys.modules))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TI_SKIP_VERSION_CHECK": "ON"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", (proc.stdout, proc.stderr)


def test_validate_results_allows_overlap_null_unplaced_and_float_cells():
    data = small_results()
    data["episodes"][1]["placements"][1]["position"] = [0, 0, 0]  # overlaps box 0: not checked
    data["episodes"][2]["placements"][0]["position"] = [0.0, 0.0, 0.0]
    data["episodes"][2].pop("unplaced_item")
    data["extra"] = {"anything": [1, 2, 3]}
    assert validate_results(data) is data
    with pytest.raises(ValueError, match=r"^results: missing key 'container'"):
        validate_results({"episodes": []})


# --------------------------------------------------------------------------------------------
# painter's order
# --------------------------------------------------------------------------------------------
def _order(boxes, eye):
    return [i for i, cell in paint_order(boxes, eye)]


def test_paint_order_back_to_front():
    low, high = ([0, 0, 0], [2, 2, 2]), ([0, 0, 2], [2, 2, 2])
    assert _order([high, low], (0.3, 0.2, 0.9)) == [1, 0]  # from above: the lower box first
    assert _order([low, high], (0.3, 0.2, -0.9)) == [1, 0]  # from below: the upper box first
    left, right = ([0, 0, 0], [2, 2, 2]), ([2, 0, 0], [2, 2, 2])
    assert _order([right, left], (0.9, 0.1, 0.3)) == [1, 0]
    assert _order([left, right], (-0.9, 0.1, 0.3)) == [1, 0]
    # a tall box in front of (lower y) two stacked flat ones, seen from -y: drawn last
    tall, flat0, flat1 = ([0, 0, 0], [4, 1, 4]), ([0, 1, 0], [4, 3, 1]), ([0, 1, 1], [4, 3, 1])
    order = _order([tall, flat0, flat1], (0.2, -0.9, 0.4))
    assert order[-1] == 0 and order.index(1) < order.index(2)
    assert paint_order([], (1, 1, 1)) == []
    # three boxes that hide each other in a cycle are cut along each other's planes
    cyc = [([32, 0, 7], [3, 3, 5]), ([30, 0, 12], [4, 4, 2]), ([34, 3, 8], [2, 5, 5])]
    out = paint_order(cyc, _toward_eye(28, -58))
    assert all(piece is not None for _, piece in out) and {i for i, _ in out} == {0, 1, 2}
    assert len(out) < 20  # a few pieces, not unit cells


def _painted_owner_vs_ray(boxes, eye, n_rays, seed=0):
    """(misses, hits): sample rays where the last drawn quad is not the nearest box's."""
    eye = np.asarray(eye, float) / np.linalg.norm(eye)
    owners = []
    for i, piece in paint_order(boxes, eye):  # mirror _box_polygons' output, one owner per quad
        lo = boxes[i][0]
        hi = [lo[a] + boxes[i][1][a] for a in range(3)]
        for a in range(3):
            if piece is None:
                owners.append(i)
                continue
            plo, phi = piece
            if (phi[a] != hi[a]) if eye[a] > 0 else (plo[a] != lo[a]):
                continue
            owners.append(i)
            b, c = [x for x in range(3) if x != a]
            edges = (plo[c] == lo[c], phi[b] == hi[b], phi[c] == hi[c], plo[b] == lo[b])
            owners.extend([-1] * sum(edges))
    quads = _box_polygons(boxes, eye, [(0.5, 0.5, 0.5, 1.0)] * len(boxes))[0]
    assert len(quads) == len(owners)
    owners = np.array(owners)
    q = np.array(quads, float)[owners >= 0]
    owners = owners[owners >= 0]
    r = np.cross([0.0, 0.0, 1.0], eye)
    r /= np.linalg.norm(r)
    u = np.cross(eye, r)
    q2 = np.stack([q @ r, q @ u], -1)
    a, b = q2, np.roll(q2, -1, axis=1)
    lo = np.array([bx[0] for bx in boxes], float)
    hi = lo + np.array([bx[1] for bx in boxes], float)
    rng = np.random.default_rng(seed)
    misses = hits = 0
    for p in rng.uniform(0, 1, (n_rays, 3)) * hi.max(axis=0):
        o = p + eye * 1000
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / -eye, (hi - o) / -eye
        tmin = np.nanmax(np.minimum(t1, t2), 1)
        tmax = np.nanmin(np.maximum(t1, t2), 1)
        hit = np.flatnonzero(tmax > tmin + 1e-4)
        if len(hit) == 0:
            continue
        pt = np.array([p @ r, p @ u])
        cr = (b[..., 0] - a[..., 0]) * (pt[1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (pt[0] - a[..., 0])
        inside = np.flatnonzero(np.all(cr > 1e-6, 1) | np.all(cr < -1e-6, 1))
        if len(inside) == 0:
            continue
        hits += 1
        misses += int(owners[inside[-1]] != hit[np.argmin(tmin[hit])])
    return misses, hits


@pytest.mark.parametrize("view", ["from top", "from bottom", "steep", "low side"])
def test_paint_order_matches_ray_casting_on_a_dense_packing(view):
    elev, azim = {**VIEWS, "steep": (65.0, 15.0), "low side": (6.0, 200.0)}[view]
    eye = _toward_eye(elev, azim)
    ep = dense_results()["episodes"][0]
    boxes = [(p["position"], p["size"]) for p in ep["placements"]]
    assert len(boxes) > 50
    assert any(piece is not None for _, piece in paint_order(boxes, eye)), "no cycle: test data too easy"
    misses, hits = _painted_owner_vs_ray(boxes, eye, n_rays=3000)
    assert hits > 1000
    assert misses <= 1, f"{misses} of {hits} sample rays see the wrong box"


# --------------------------------------------------------------------------------------------
# PNG plots
# --------------------------------------------------------------------------------------------
def _check_png(path: Path, min_w: int = 400, min_h: int = 250) -> None:
    from matplotlib import image

    img = image.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4), img.shape
    h, w = img.shape[:2]
    assert h >= min_h and w >= min_w, img.shape
    rgb = img[..., :3].reshape(-1, 3)
    assert not np.all(rgb == rgb[0]), f"{path.name} is a single colour"
    packed = np.round(rgb[::7] * 255).astype(np.int64) @ np.array([65536, 256, 1])
    assert len(np.unique(packed)) > 50, path.name


def test_plot_results_writes_pngs(tmp_path):
    data = small_results()
    paths = plot_results(data, tmp_path / "plots", prefix="run1_")
    assert [p.name for p in paths] == [f"run1_{n}" for n in PLOT_NAMES]
    for p in paths:
        assert p.is_file() and p.stat().st_size > 10_000, p
        _check_png(p)
    assert not list((tmp_path / "plots").glob("*.tmp*")), "temporary files left behind"
    # the 3D panels carry box colours (viridis is saturated; the axes and text are grey)
    from matplotlib import image

    for name in ("run1_best_bin.png", "run1_worst_bin.png"):
        rgb = image.imread(tmp_path / "plots" / name)[..., :3]
        sat = rgb.max(axis=2) - rgb.min(axis=2)
        assert (sat > 0.15).mean() > 0.05, name


def test_plot_results_single_episode_and_empty_bin(tmp_path):
    data = small_results()
    data["episodes"] = [_episode(3, data["container"], [], unplaced=[11, 1, 1])]  # nothing fitted
    paths = plot_results(data, tmp_path)
    assert [p.name for p in paths] == list(PLOT_NAMES)
    for p in paths:
        assert p.is_file()


def test_plot_results_large_bin_is_fast(tmp_path):
    data = grid_results(400)
    t0 = time.perf_counter()
    paths = plot_results(data, tmp_path)
    elapsed = time.perf_counter() - t0
    assert len(paths) == len(PLOT_NAMES)
    _check_png(tmp_path / "best_bin.png")
    # 2 figures x 2 panels x 400 boxes; a few seconds on a laptop, generous bound for slow CI
    assert elapsed < 30.0, f"plot_results took {elapsed:.1f} s for 400 boxes"


def test_plot_results_refuses_a_bin_too_big_to_paint_before_writing(tmp_path, monkeypatch):
    """The painter's order of n boxes needs about 24 n^2 bytes: refused, with one line, before
    any file is written."""
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(2 * 10**6))
    with pytest.raises(ValueError, match=r"the 3D figure of episode 0 \(400 boxes"):
        plot_results(grid_results(400), tmp_path / "plots")
    assert not (tmp_path / "plots").exists()


def test_import_is_light_and_plotting_leaves_pyplot_alone(tmp_path):
    """Importing tibin.viewer imports no matplotlib; plotting never imports pyplot / sets a backend."""
    code = (
        "import sys, json\n"
        "import tibin.viewer as v\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported at import time'\n"
        f"data = json.loads({json.dumps(json.dumps(small_results()))})\n"
        f"v.plot_results(data, {str(tmp_path)!r})\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
        "print('ok')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TI_SKIP_VERSION_CHECK": "ON"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


# --------------------------------------------------------------------------------------------
# HTML viewer
# --------------------------------------------------------------------------------------------
def _embedded(html: str) -> dict:
    m = re.search(r'<script type="application/json" id="tibin-data">(.*?)</script>', html, re.S)
    assert m, "no embedded data"
    return json.loads(m.group(1))


def test_write_viewer_is_self_contained(tmp_path):
    data = small_results()
    out = write_viewer(data, 7, tmp_path / "sub" / "ep7.html")
    assert out == tmp_path / "sub" / "ep7.html" and out.is_file()
    assert not list(out.parent.glob("*.tmp*"))
    html = out.read_text(encoding="utf-8")
    emb = _embedded(html)
    assert emb["container"] == [10, 10, 10]
    assert emb["episode"]["index"] == 7
    assert emb["episode"]["placements"] == data["episodes"][2]["placements"]
    assert '<canvas id="scene" data-boxes-drawn="0"' in html
    # nothing fetched at view time
    assert not re.search(r"https?://", html), "the page references a URL"
    assert not re.search(r"<script[^>]*\ssrc=", html, re.I)
    assert not re.search(r"<link\b", html, re.I)
    assert "@import" not in html and "url(" not in html
    for control in ('id="step"', 'id="prev"', 'id="next"', 'id="play"', 'id="info"'):
        assert control in html


def test_write_viewer_selects_by_index_and_lists_available(tmp_path):
    data = small_results()
    emb = _embedded(write_viewer(data, 5, tmp_path / "a.html").read_text())
    assert emb["episode"]["placements"] == data["episodes"][1]["placements"]
    with pytest.raises(ValueError, match=r"no episode with index 1; available indices: 0, 5, 7") as err:
        write_viewer(data, 1, tmp_path / "b.html")
    assert "\n" not in str(err.value)
    assert not (tmp_path / "b.html").exists()
    data["episodes"] = [_episode(i, data["container"], []) for i in (0, 1, 2, 3, 9)]
    with pytest.raises(ValueError, match=r"available indices: 0-3, 9$"):
        write_viewer(data, 4, tmp_path / "c.html")


def test_write_viewer_escapes_script_breakouts(tmp_path):
    data = small_results()
    data["source"] = "</script><script>alert(1)</script>"
    html = write_viewer(data, 0, tmp_path / "x.html").read_text()
    assert "alert(1)</script>" not in html
    assert html.count("</script>") == 2
    assert _embedded(html)["meta"]["source"] == data["source"]


# --------------------------------------------------------------------------------------------
# headless Chromium
# --------------------------------------------------------------------------------------------
def _chromium() -> str:
    for cand in ("/usr/bin/chromium", shutil.which("chromium"), shutil.which("chromium-browser")):
        if cand and Path(cand).is_file():
            return cand
    pytest.skip("chromium not installed (Debian: apt-get install chromium)")


def _run_chromium(tmp_path: Path, url: str, *args: str) -> subprocess.CompletedProcess:
    """Run headless Chromium; falls back to ``--headless=new`` when plain ``--headless`` fails."""
    exe = _chromium()
    common = [
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--window-size=900,700",
    ]
    proc = None
    for k, headless in enumerate(("--headless", "--headless=new")):
        profile = tmp_path / f"profile{k}"
        cmd = [exe, headless, *common, f"--user-data-dir={profile}", *args, url]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        shot = next((a.split("=", 1)[1] for a in args if a.startswith("--screenshot=")), None)
        if proc.returncode == 0 and (shot is None or Path(shot).is_file()) and (shot or proc.stdout):
            return proc
    pytest.fail(f"chromium failed (rc={proc.returncode}):\n{proc.stderr[-2000:]}")


def test_viewer_dom_after_scripts(tmp_path):
    data = small_results()
    page = write_viewer(data, 0, tmp_path / "ep0.html")
    dom = _run_chromium(tmp_path, page.as_uri(), "--dump-dom").stdout
    m = re.search(r'data-boxes-drawn="(\d+)"', dom)
    assert m, dom[:2000]
    assert int(m.group(1)) == len(data["episodes"][0]["placements"]) == 4
    assert 'data-step="4"' in dom
    assert "running utilization" in dom and "#4 of 4" in dom
    # ?step=N shows the first N boxes
    dom2 = _run_chromium(tmp_path, page.as_uri() + "?step=2", "--dump-dom").stdout
    assert re.search(r'data-boxes-drawn="2"', dom2), dom2[:2000]
    assert "#2 of 4" in dom2


def _selftest(tmp_path: Path, page: Path, query: str = "") -> str:
    proc = _run_chromium(
        tmp_path, page.as_uri() + "?selftest=1" + query, "--enable-logging=stderr", "--v=0", "--dump-dom"
    )
    assert "Uncaught" not in proc.stderr, proc.stderr[-2000:]
    m = re.search(r'data-selftest="([^"]*)"', proc.stdout)
    assert m and m.group(1) == "ok", (m and m.group(1), proc.stdout[:1000])
    return proc.stdout


def test_viewer_controls_selftest(tmp_path):
    """The page's own self-test clicks every control, drags, zooms and hovers, without JS errors,
    and checks its painter's order against ray casting (orthographic and perspective views)."""
    data = small_results()
    data["episodes"].append(_episode(9, data["container"], []))
    _selftest(tmp_path, write_viewer(data, 0, tmp_path / "ep0.html"))
    dom = _selftest(tmp_path, write_viewer(data, 9, tmp_path / "empty.html"))  # an empty bin renders too
    assert 'data-boxes-drawn="0"' in dom


def test_viewer_painter_order_on_a_dense_packing(tmp_path):
    dom = _selftest(tmp_path, write_viewer(dense_results(), 0, tmp_path / "dense.html"), "&samples=120")
    assert 'data-order-errors="0"' in dom


def test_viewer_screenshot_shows_boxes(tmp_path):
    from matplotlib import image

    data = grid_results(400)
    page = write_viewer(data, 0, tmp_path / "grid.html")
    shot = tmp_path / "shot.png"
    _run_chromium(tmp_path, page.as_uri() + "?step=last", f"--screenshot={shot}")
    assert shot.is_file()
    img = image.imread(shot)[..., :3]
    h, w = img.shape[:2]
    canvas = img[:, : w - 300]  # the side panel is 300 px wide
    bg = np.array([0xFB, 0xFB, 0xFD]) / 255.0
    differs = np.abs(canvas - bg).max(axis=2) > 0.08
    saturated = (canvas.max(axis=2) - canvas.min(axis=2)) > 0.15  # viridis box colours
    assert differs.mean() > 0.15, f"only {differs.mean():.1%} of the canvas differs from the background"
    assert saturated.mean() > 0.10, f"only {saturated.mean():.1%} of the canvas has box colours"
    # many distinct shades: several faces and colours, not one blob
    colours = np.unique(np.round(canvas[saturated] * 31).astype(np.int32), axis=0)
    assert len(colours) > 20, len(colours)
