"""One self-contained interactive HTML page per episode of a ``tibin eval --out`` results file.

The page needs no network and no WebGL: the episode is inlined as JSON and drawn by a small
``<canvas>`` 2D renderer (orthographic or perspective projection, back-face culling, and a
painter's order that is exact for disjoint boxes on the cell grid, as in
:func:`tibin.viewer.plots.paint_order`: a topological sort of "hides part of", with the boxes
that hide each other in a cycle cut into unit cells).

Controls: drag to rotate, shift-drag (or right-drag) to pan, wheel to zoom, double-click to reset;
a slider, first / prev / play / next / last buttons and the arrow keys step through the
placements (boxes ``1..k`` are shown); hovering a box shows its placement. The query string may
set ``step`` (``last``, the default, or a number of boxes), ``yaw`` and ``pitch`` (degrees),
``zoom``, ``persp=1`` and ``color`` (``order``, ``type`` or ``height``). After each draw the
canvas carries ``data-boxes-drawn`` (the number of boxes drawn), ``data-step`` and
``data-draw-ms``; ``selftest=1`` drives every control once, checks the painter's order against
ray casting at ``samples`` x ``samples`` pixels (default 64) in 4 views, and sets
``data-selftest`` to ``ok`` or to the failure (``data-order-errors``: the most misses in a view).

The page itself (HTML, CSS and the renderer's JavaScript) is the package data file
``tibin/viewer/page.html``; :func:`render_viewer` fills in its two placeholders, ``__TITLE__``
(the escaped title) and ``__DATA__`` (the episode as JSON).
"""

from __future__ import annotations

import functools
import html as _html
import json
import os
from importlib import resources
from pathlib import Path

from .._io import atomic_write
from ..results import validate_results

__all__ = ["write_viewer", "render_viewer"]


def _ranges(values: list[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    vals = sorted(set(values))
    out: list[str] = []
    i = 0
    while i < len(vals):
        j = i
        while j + 1 < len(vals) and vals[j + 1] == vals[j] + 1:
            j += 1
        out.append(str(vals[i]) if i == j else f"{vals[i]}-{vals[j]}")
        i = j + 1
    return ", ".join(out)


def _script_json(obj) -> str:
    """JSON that is safe inside ``<script type="application/json">``."""
    text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    return text.replace("&", "\\u0026").replace("<", "\\u003c").replace(">", "\\u003e")


@functools.cache
def _template() -> str:
    """The page, ``page.html`` of this package (read once)."""
    return resources.files(__package__).joinpath("page.html").read_text(encoding="utf-8")


def render_viewer(results: dict, episode_index: int) -> str:
    """The HTML text of the viewer for the episode whose ``index`` is ``episode_index``."""
    validate_results(results)
    by_index = {ep["index"]: ep for ep in results["episodes"]}
    if episode_index not in by_index:
        raise ValueError(
            f"no episode with index {episode_index!r}; available indices: {_ranges(list(by_index))}"
        )
    ep = by_index[episode_index]
    meta = {k: results.get(k) for k in ("support_rule", "allow_rotation", "policy", "source")}
    data = {
        "container": list(results["container"]),
        "meta": meta,
        "episode": {
            "index": ep["index"],
            "utilization": ep["utilization"],
            "num_items": ep["num_items"],
            "unplaced_item": ep.get("unplaced_item"),
            "placements": [
                {k: p[k] for k in ("item", "orientation", "position", "size")} for p in ep["placements"]
            ],
        },
    }
    title = f"tibin: episode {ep['index']} ({100 * ep['utilization']:.1f}% utilization)"
    page = _template().replace("__TITLE__", _html.escape(title))
    return page.replace("__DATA__", _script_json(data))


def write_viewer(results: dict, episode_index: int, out_path: str | os.PathLike) -> Path:
    """Write the viewer of episode ``episode_index`` (its ``index`` field) to ``out_path``.

    Unknown index: ``ValueError`` listing the available indices. The write is atomic
    (:func:`tibin._io.atomic_write`). Returns ``out_path`` as a :class:`Path`.
    """
    text = render_viewer(results, episode_index)
    return atomic_write(out_path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
