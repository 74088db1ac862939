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
"""

from __future__ import annotations

import html as _html
import json
import os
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
    page = _TEMPLATE.replace("__TITLE__", _html.escape(title))
    return page.replace("__DATA__", _script_json(data))


def write_viewer(results: dict, episode_index: int, out_path: str | os.PathLike) -> Path:
    """Write the viewer of episode ``episode_index`` (its ``index`` field) to ``out_path``.

    Unknown index: ``ValueError`` listing the available indices. The write is atomic
    (:func:`tibin._io.atomic_write`). Returns ``out_path`` as a :class:`Path`.
    """
    text = render_viewer(results, episode_index)
    return atomic_write(out_path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


_TEMPLATE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>__TITLE__</title>
<style>
  :root { --bg: #fbfbfd; --panel: #f1f2f6; --ink: #1d2330; --muted: #5c6475; --line: #d5d8e0;
          --accent: #e8483b; }
  * { box-sizing: border-box; }
  html, body { margin: 0; height: 100%; background: var(--bg); color: var(--ink);
               font: 13px/1.4 system-ui, -apple-system, "Segoe UI", "Liberation Sans", sans-serif; }
  #app { display: flex; height: 100vh; width: 100vw; }
  #view { position: relative; flex: 1 1 auto; min-width: 200px; }
  #scene { position: absolute; inset: 0; width: 100%; height: 100%; display: block; cursor: grab;
           touch-action: none; }
  #scene.dragging { cursor: grabbing; }
  #hint { position: absolute; left: 10px; bottom: 8px; color: var(--muted); font-size: 11px;
          pointer-events: none; }
  #tip { position: absolute; display: none; pointer-events: none; background: rgba(29,35,48,.92);
         color: #fff; padding: 5px 8px; border-radius: 4px; font-size: 12px; white-space: pre;
         font-family: ui-monospace, "DejaVu Sans Mono", monospace; }
  #panel { flex: 0 0 300px; background: var(--panel); border-left: 1px solid var(--line);
           padding: 12px 14px; overflow-y: auto; display: flex; flex-direction: column; gap: 10px; }
  h1 { font-size: 16px; margin: 0; }
  .muted { color: var(--muted); }
  .kv { display: grid; grid-template-columns: auto 1fr; gap: 1px 10px; }
  .kv div:nth-child(odd) { color: var(--muted); }
  .mono { font-family: ui-monospace, "DejaVu Sans Mono", monospace; font-size: 12px; }
  .controls { display: flex; gap: 4px; }
  button { font: inherit; padding: 3px 8px; border: 1px solid var(--line); background: #fff;
           border-radius: 4px; cursor: pointer; }
  button:hover { background: #e9ebf1; }
  #play { flex: 1; }
  input[type=range] { width: 100%; }
  .box { background: #fff; border: 1px solid var(--line); border-radius: 6px; padding: 8px 10px; }
  .bar { height: 8px; background: #e3e5eb; border-radius: 4px; overflow: hidden; margin-top: 4px; }
  .bar > div { height: 100%; background: #2a788e; width: 0; }
  #legend { height: 10px; border-radius: 3px; }
  .legend-row { display: flex; justify-content: space-between; font-size: 11px; color: var(--muted); }
  #table-wrap { flex: 1 1 auto; min-height: 120px; overflow-y: auto; background: #fff;
                border: 1px solid var(--line); border-radius: 6px; }
  table { border-collapse: collapse; width: 100%; }
  th, td { padding: 1px 6px; text-align: right; white-space: nowrap; }
  th { position: sticky; top: 0; background: #e9ebf1; font-weight: 600; }
  tr.cur td { background: #ffe3df; }
  tr.future td { color: #a3a8b4; }
  tbody tr { cursor: pointer; }
  label { user-select: none; }
</style>
</head>
<body>
<div id="app">
  <div id="view">
    <canvas id="scene" data-boxes-drawn="0" data-step="0"></canvas>
    <div id="hint">drag: rotate &middot; shift/right-drag: pan &middot; wheel: zoom &middot;
      double-click: reset &middot; &larr;/&rarr;: step &middot; space: play</div>
    <div id="tip"></div>
  </div>
  <aside id="panel">
    <div>
      <h1 id="title"></h1>
      <div id="subtitle" class="muted"></div>
    </div>
    <div class="box kv" id="meta"></div>
    <div class="box">
      <div class="controls">
        <button id="first" title="no boxes (Home)">|&#x25C0;</button>
        <button id="prev" title="previous (&larr;)">&#x25C0;</button>
        <button id="play" title="play / pause (space)">play</button>
        <button id="next" title="next (&rarr;)">&#x25B6;</button>
        <button id="last" title="all boxes (End)">&#x25B6;|</button>
      </div>
      <input type="range" id="step" min="0" max="0" value="0" aria-label="number of boxes shown">
      <div class="legend-row"><span id="steplabel"></span>
        <span>speed <input type="range" id="speed" min="1" max="60" value="8" style="width:80px"
        aria-label="boxes per second"></span></div>
    </div>
    <div class="box">
      <div id="info" class="kv mono"></div>
      <div style="margin-top:6px">running utilization <b id="util"></b></div>
      <div class="bar"><div id="utilbar"></div></div>
    </div>
    <div class="box">
      <div class="legend-row"><label>colour by
        <select id="colorby"><option value="order">placement order</option>
        <option value="type">item type</option><option value="height">height (z)</option></select>
        </label></div>
      <canvas id="legend" width="270" height="10" style="width:100%"></canvas>
      <div class="legend-row" id="legendlabels"></div>
      <label><input type="checkbox" id="persp"> perspective projection</label>
    </div>
    <div id="table-wrap"><table>
      <thead><tr><th>#</th><th>position</th><th>size</th><th>o</th><th>util</th></tr></thead>
      <tbody id="rows"></tbody></table></div>
  </aside>
</div>
<script type="application/json" id="tibin-data">__DATA__</script>
<script>
(function () {
  "use strict";
  var DATA = JSON.parse(document.getElementById("tibin-data").textContent);
  var C = DATA.container.map(Number);
  var EP = DATA.episode;
  var PL = EP.placements;
  var N = PL.length;
  var VOL = C[0] * C[1] * C[2];
  var DIAG = Math.hypot(C[0], C[1], C[2]);
  var $ = function (id) { return document.getElementById(id); };
  var canvas = $("scene"), ctx = canvas.getContext("2d");

  var boxes = PL.map(function (p, i) {
    var lo = p.position.map(Number), sz = p.size.map(Number);
    return { i: i, lo: lo, sz: sz, hi: [lo[0] + sz[0], lo[1] + sz[1], lo[2] + sz[2]],
             vol: sz[0] * sz[1] * sz[2] };
  });
  var cum = [0];
  boxes.forEach(function (b, i) { cum.push(cum[i] + b.vol); });

  // ---------------------------------------------------------------- colours
  var VIRIDIS = [[68,1,84],[72,36,117],[65,68,135],[53,95,141],[42,120,142],[33,145,140],
                 [34,168,132],[68,191,112],[122,209,81],[189,223,38],[253,231,37]];
  function viridis(t) {
    t = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1);
    var k = Math.min(VIRIDIS.length - 2, Math.floor(t)), f = t - k, a = VIRIDIS[k], b = VIRIDIS[k + 1];
    return [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f];
  }
  function hsl(h, s, l) {
    var q = l < 0.5 ? l * (1 + s) : l + s - l * s, p = 2 * l - q;
    function ch(t) {
      t = (t % 1 + 1) % 1;
      if (t < 1 / 6) return p + (q - p) * 6 * t;
      if (t < 1 / 2) return q;
      if (t < 2 / 3) return p + (q - p) * (2 / 3 - t) * 6;
      return p;
    }
    return [ch(h + 1 / 3) * 255, ch(h) * 255, ch(h - 1 / 3) * 255];
  }
  var typeKeys = [];
  boxes.forEach(function (b) {
    var it = PL[b.i].item.map(Number);
    b.type = [Math.min(it[0], it[1]), Math.max(it[0], it[1]), it[2]].join("x");
    if (typeKeys.indexOf(b.type) < 0) typeKeys.push(b.type);
  });
  typeKeys.sort(function (a, b) {
    var pa = a.split("x").map(Number), pb = b.split("x").map(Number);
    return pa[0] * pa[1] * pa[2] - pb[0] * pb[1] * pb[2] || (a < b ? -1 : 1);
  });
  function typeColor(key) {
    var j = typeKeys.indexOf(key);
    return hsl((j * 0.6180339887) % 1, 0.62, 0.56);
  }
  function boxColor(b) {
    if (state.mode === "type") return typeColor(b.type);
    if (state.mode === "height") return viridis(0.05 + 0.9 * (b.lo[2] + b.sz[2] / 2) / C[2]);
    return viridis(N > 1 ? 0.05 + 0.9 * b.i / (N - 1) : 0.05);
  }
  var SHADE = { "2,1": 1.0, "2,-1": 0.78, "0,1": 0.86, "0,-1": 0.74, "1,1": 0.8, "1,-1": 0.68 };
  function rgb(c, f) {
    return "rgb(" + Math.round(c[0] * f) + "," + Math.round(c[1] * f) + "," + Math.round(c[2] * f) + ")";
  }

  // ---------------------------------------------------------------- state
  var DEFAULT = { yaw: -58, pitch: 28, zoom: 1, panX: 0, panY: 0 };
  var state = { yaw: DEFAULT.yaw, pitch: DEFAULT.pitch, zoom: 1, panX: 0, panY: 0, persp: false,
                k: N, mode: "order", timer: null, hover: -1 };
  var q = new URLSearchParams(window.location.search);
  function num(name, fallback) {
    var v = parseFloat(q.get(name));
    return isFinite(v) ? v : fallback;
  }
  var stepArg = q.get("step");
  if (stepArg !== null && stepArg !== "last" && stepArg !== "") {
    var s = parseInt(stepArg, 10);
    if (isFinite(s)) state.k = Math.max(0, Math.min(N, s));
  }
  state.yaw = num("yaw", state.yaw);
  state.pitch = Math.max(-89, Math.min(89, num("pitch", state.pitch)));
  state.zoom = Math.max(0.1, num("zoom", 1));
  state.persp = q.get("persp") === "1";
  if (["order", "type", "height"].indexOf(q.get("color")) >= 0) state.mode = q.get("color");

  // ---------------------------------------------------------------- projection
  var fit = { w: -1, h: -1, s: 1 };
  function fitScale(w, h) {
    // scale at which the container, seen from the default view, fits with room for the labels
    if (fit.w === w && fit.h === h) return fit.s;
    var y = DEFAULT.yaw * Math.PI / 180, p = DEFAULT.pitch * Math.PI / 180;
    var e = [Math.cos(p) * Math.cos(y), Math.cos(p) * Math.sin(y), Math.sin(p)];
    var rn = Math.hypot(e[0], e[1]), r = [-e[1] / rn, e[0] / rn, 0];
    var u = [-e[2] * r[1], e[2] * r[0], e[0] * r[1] - e[1] * r[0]];
    var x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (var m = 0; m < 8; m++) {
      var v = [(m & 1) ? C[0] : 0, (m & 2) ? C[1] : 0, (m & 4) ? C[2] : 0];
      var sx = v[0] * r[0] + v[1] * r[1], sy = v[0] * u[0] + v[1] * u[1] + v[2] * u[2];
      x0 = Math.min(x0, sx); x1 = Math.max(x1, sx); y0 = Math.min(y0, sy); y1 = Math.max(y1, sy);
    }
    fit = { w: w, h: h, s: Math.max(1e-3, Math.min((w - 110) / (x1 - x0), (h - 110) / (y1 - y0))) };
    return fit.s;
  }
  function camera(w, h) {
    var y = state.yaw * Math.PI / 180, p = state.pitch * Math.PI / 180;
    var e = [Math.cos(p) * Math.cos(y), Math.cos(p) * Math.sin(y), Math.sin(p)];
    var r = [-e[1], e[0], 0], rn = Math.hypot(r[0], r[1]);   // up x e, up = +z
    r = [r[0] / rn, r[1] / rn, 0];
    var u = [e[1] * r[2] - e[2] * r[1], e[2] * r[0] - e[0] * r[2], e[0] * r[1] - e[1] * r[0]];
    var c = [C[0] / 2, C[1] / 2, C[2] / 2], D = DIAG * 2.4;
    return { e: e, r: r, u: u, c: c, D: D, eye: [c[0] + e[0] * D, c[1] + e[1] * D, c[2] + e[2] * D],
             s: state.zoom * fitScale(w, h), cx: w / 2 + state.panX,
             cy: h / 2 + state.panY };
  }
  function project(cam, x, y, z) {
    var dx = x - cam.c[0], dy = y - cam.c[1], dz = z - cam.c[2];
    var sx = dx * cam.r[0] + dy * cam.r[1] + dz * cam.r[2];
    var sy = dx * cam.u[0] + dy * cam.u[1] + dz * cam.u[2];
    var f = cam.s;
    if (state.persp) f *= cam.D / (cam.D - (dx * cam.e[0] + dy * cam.e[1] + dz * cam.e[2]));
    return [cam.cx + sx * f, cam.cy - sy * f];
  }
  // is the face of axis a on side sd (+1: high, -1: low) at coordinate v turned to the camera?
  function faces(cam, a, sd, v) {
    if (state.persp) return sd * (cam.eye[a] - v) > 1e-9;
    return sd * cam.e[a] > 1e-9;
  }
  // -1: box a is behind box b, 1: b behind a, 0: no constraint
  function relation(cam, a, b) {
    for (var ax = 0; ax < 3; ax++) {
      var low = null, plane = 0;
      if (a.hi[ax] <= b.lo[ax] + 1e-9) { low = a; plane = (a.hi[ax] + b.lo[ax]) / 2; }
      else if (b.hi[ax] <= a.lo[ax] + 1e-9) { low = b; plane = (b.hi[ax] + a.lo[ax]) / 2; }
      if (low === null) continue;
      var high;
      if (state.persp) high = cam.eye[ax] > plane;
      else { if (Math.abs(cam.e[ax]) < 1e-9) continue; high = cam.e[ax] > 0; }
      // camera on the high side: the low box is behind
      var lowBehind = high;
      return (low === a) === lowBehind ? -1 : 1;
    }
    return 0;
  }
  function corners(cam, b) {
    var out = new Array(8);
    for (var m = 0; m < 8; m++) {
      out[m] = project(cam, (m & 1) ? b.hi[0] : b.lo[0], (m & 2) ? b.hi[1] : b.lo[1],
                       (m & 4) ? b.hi[2] : b.lo[2]);
    }
    return out;
  }
  // corner cycles of each face: FACE[a][side] lists bit masks
  var FACE = [[[0, 2, 6, 4], [1, 3, 7, 5]], [[0, 1, 5, 4], [2, 3, 7, 6]], [[0, 1, 3, 2], [4, 5, 7, 6]]];

  function hull(pts) {   // convex hull (monotone chain) of 2D points
    var p = pts.slice().sort(function (a, b) { return a[0] - b[0] || a[1] - b[1]; });
    var cross = function (o, a, b) { return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]); };
    var lower = [], upper = [], i;
    for (i = 0; i < p.length; i++) {
      while (lower.length >= 2 && cross(lower[lower.length - 2], lower[lower.length - 1], p[i]) <= 0) {
        lower.pop();
      }
      lower.push(p[i]);
    }
    for (i = p.length - 1; i >= 0; i--) {
      while (upper.length >= 2 && cross(upper[upper.length - 2], upper[upper.length - 1], p[i]) <= 0) {
        upper.pop();
      }
      upper.push(p[i]);
    }
    lower.pop(); upper.pop();
    return lower.concat(upper);
  }
  // do two convex polygons overlap in more than a boundary? (separating axis theorem)
  function overlaps(h1, h2) {
    var polys = [h1, h2];
    for (var k = 0; k < 2; k++) {
      var h = polys[k];
      for (var m = 0; m < h.length; m++) {
        var a = h[m], b = h[(m + 1) % h.length], nx = a[1] - b[1], ny = b[0] - a[0];
        var len = Math.hypot(nx, ny);
        if (len < 1e-12) continue;
        nx /= len; ny /= len;
        var min1 = Infinity, max1 = -Infinity, min2 = Infinity, max2 = -Infinity, t, q;
        for (q = 0; q < h1.length; q++) {
          t = h1[q][0] * nx + h1[q][1] * ny; if (t < min1) min1 = t; if (t > max1) max1 = t;
        }
        for (q = 0; q < h2.length; q++) {
          t = h2[q][0] * nx + h2[q][1] * ny; if (t < min2) min2 = t; if (t > max2) max2 = t;
        }
        if (max1 <= min2 + 1e-6 || max2 <= min1 + 1e-6) return false;
      }
    }
    return true;
  }
  // succ[i]: boxes that must be drawn after box i (they hide part of it)
  function behindGraph(cam, list) {
    var n = list.length, i, j, succ = new Array(n);
    var x0 = new Float64Array(n), x1 = new Float64Array(n);
    var y0 = new Float64Array(n), y1 = new Float64Array(n);
    for (i = 0; i < n; i++) {
      var pc = list[i].pc;
      succ[i] = [];
      x0[i] = y0[i] = Infinity; x1[i] = y1[i] = -Infinity;
      for (var m = 0; m < 8; m++) {
        x0[i] = Math.min(x0[i], pc[m][0]); x1[i] = Math.max(x1[i], pc[m][0]);
        y0[i] = Math.min(y0[i], pc[m][1]); y1[i] = Math.max(y1[i], pc[m][1]);
      }
      list[i].hull = null;
    }
    var eps = 1e-6;
    for (i = 0; i < n; i++) {
      for (j = i + 1; j < n; j++) {
        if (x0[i] >= x1[j] - eps || x0[j] >= x1[i] - eps) continue;
        if (y0[i] >= y1[j] - eps || y0[j] >= y1[i] - eps) continue;
        var rel = relation(cam, list[i], list[j]);
        if (rel === 0) continue;
        if (!list[i].hull) list[i].hull = hull(list[i].pc);
        if (!list[j].hull) list[j].hull = hull(list[j].pc);
        if (!overlaps(list[i].hull, list[j].hull)) continue;
        if (rel < 0) succ[i].push(j); else succ[j].push(i);
      }
    }
    return succ;
  }
  function depthKey(cam, b) {   // smaller = farther from the camera
    var mx = (b.lo[0] + b.hi[0]) / 2, my = (b.lo[1] + b.hi[1]) / 2, mz = (b.lo[2] + b.hi[2]) / 2;
    if (state.persp) return -Math.hypot(mx - cam.eye[0], my - cam.eye[1], mz - cam.eye[2]);
    return (mx - cam.c[0]) * cam.e[0] + (my - cam.c[1]) * cam.e[1] + (mz - cam.c[2]) * cam.e[2];
  }
  function Heap(key) { this.a = []; this.key = key; }
  Heap.prototype.push = function (v) {
    var a = this.a, key = this.key, c = a.length;
    a.push(v);
    while (c > 0) {
      var p = (c - 1) >> 1;
      if (key[a[p]] <= key[a[c]]) break;
      var t = a[p]; a[p] = a[c]; a[c] = t; c = p;
    }
  };
  Heap.prototype.pop = function () {
    var a = this.a, key = this.key, top = a[0], last = a.pop();
    if (a.length) {
      a[0] = last;
      var c = 0;
      for (;;) {
        var l = 2 * c + 1, r = l + 1, m = c;
        if (l < a.length && key[a[l]] < key[a[m]]) m = l;
        if (r < a.length && key[a[r]] < key[a[m]]) m = r;
        if (m === c) break;
        var t = a[m]; a[m] = a[c]; a[c] = t; c = m;
      }
    }
    return top;
  };
  function components(succ) {   // strongly connected components (iterative Tarjan)
    var n = succ.length, index = new Int32Array(n).fill(-1), low = new Int32Array(n);
    var onStack = new Uint8Array(n), stack = [], comps = [], counter = 0;
    for (var root = 0; root < n; root++) {
      if (index[root] >= 0) continue;
      var work = [[root, 0]];
      while (work.length) {
        var top = work.pop(), v = top[0], k = top[1];
        if (k === 0) { index[v] = low[v] = counter++; stack.push(v); onStack[v] = 1; }
        var recurse = false;
        for (var k2 = k; k2 < succ[v].length; k2++) {
          var w = succ[v][k2];
          if (index[w] < 0) { work.push([v, k2 + 1]); work.push([w, 0]); recurse = true; break; }
          if (onStack[w]) low[v] = Math.min(low[v], index[w]);
        }
        if (recurse) continue;
        if (low[v] === index[v]) {
          var comp = [], x;
          do { x = stack.pop(); onStack[x] = 0; comp.push(x); } while (x !== v);
          comps.push(comp);
        }
        if (work.length) { var u = work[work.length - 1][0]; low[u] = Math.min(low[u], low[v]); }
      }
    }
    return comps;
  }
  // topological order of list (farthest free box first); a cycle is broken at its farthest box
  function topoOrder(cam, list) {
    var n = list.length, succ = behindGraph(cam, list), indeg = new Int32Array(n), i, j;
    var key = new Float64Array(n);
    for (i = 0; i < n; i++) {
      key[i] = depthKey(cam, list[i]);
      for (j = 0; j < succ[i].length; j++) indeg[succ[i][j]]++;
    }
    var heap = new Heap(key), done = new Uint8Array(n), out = [];
    for (i = 0; i < n; i++) if (indeg[i] === 0) heap.push(i);
    while (out.length < n) {
      var v;
      if (heap.a.length) v = heap.pop();
      else { v = -1; for (i = 0; i < n; i++) if (!done[i] && (v < 0 || key[i] < key[v])) v = i; }
      if (done[v]) continue;
      done[v] = 1;
      out.push(list[v]);
      for (j = 0; j < succ[v].length; j++) if (--indeg[succ[v][j]] === 0) heap.push(succ[v][j]);
    }
    return out;
  }
  // pieces of box b on the grid of planes that touch one of its faces turned to the camera
  function surfacePieces(cam, b, planes) {
    var on = [], a, out = [], cuts = [];
    for (a = 0; a < 3; a++) {
      on.push([faces(cam, a, -1, b.lo[a]), faces(cam, a, 1, b.hi[a])]);
      cuts.push(planes[a].filter(function (v) { return v >= b.lo[a] && v <= b.hi[a]; }));
    }
    for (var i = 0; i + 1 < cuts[0].length; i++) {
      for (var j = 0; j + 1 < cuts[1].length; j++) {
        for (var k = 0; k + 1 < cuts[2].length; k++) {
          var lo = [cuts[0][i], cuts[1][j], cuts[2][k]];
          var hi = [cuts[0][i + 1], cuts[1][j + 1], cuts[2][k + 1]];
          var hit = false;
          for (a = 0; a < 3 && !hit; a++) {
            hit = (on[a][0] && lo[a] === b.lo[a]) || (on[a][1] && hi[a] === b.hi[a]);
          }
          if (hit) out.push({ i: b.i, owner: b, lo: lo, hi: hi });
        }
      }
    }
    return out;
  }
  // Painter's order: a topological sort of "hides part of" between boxes. Boxes that hide each
  // other in a cycle (common in dense packings) are cut along the planes of all their faces:
  // cells of one rectilinear grid are ordered exactly by the depth of their centres.
  function paintOrder(cam, list) {
    var n = list.length, succ = behindGraph(cam, list), comps = components(succ);
    var m = comps.length, compOf = new Int32Array(n), c, i, j;
    for (c = 0; c < m; c++) for (j = 0; j < comps[c].length; j++) compOf[comps[c][j]] = c;
    var ckey = new Float64Array(m).fill(Infinity), csucc = new Array(m), indeg = new Int32Array(m);
    for (c = 0; c < m; c++) csucc[c] = [];
    for (i = 0; i < n; i++) {
      var k = depthKey(cam, list[i]);
      if (k < ckey[compOf[i]]) ckey[compOf[i]] = k;
      for (j = 0; j < succ[i].length; j++) {
        var a = compOf[i], b = compOf[succ[i][j]];
        if (a !== b) { csucc[a].push(b); indeg[b]++; }
      }
    }
    var heap = new Heap(ckey), out = [];
    for (c = 0; c < m; c++) if (indeg[c] === 0) heap.push(c);
    while (heap.a.length) {
      c = heap.pop();
      var members = comps[c].map(function (q) { return list[q]; });
      if (members.length === 1) out.push(members[0]);
      else {
        var planes = [0, 1, 2].map(function (ax) {
          var vals = [];
          members.forEach(function (bx) { vals.push(bx.lo[ax], bx.hi[ax]); });
          vals.sort(function (p, q) { return p - q; });
          return vals.filter(function (v, q) { return q === 0 || v !== vals[q - 1]; });
        });
        var cells = [];
        members.forEach(function (bx) { cells = cells.concat(surfacePieces(cam, bx, planes)); });
        cells.forEach(function (cl) { cl.pc = corners(cam, cl); });
        if (state.persp) out = out.concat(topoOrder(cam, cells));
        else {
          var ck = cells.map(function (cl) { return depthKey(cam, cl); });
          var idx = cells.map(function (_, q) { return q; });
          idx.sort(function (p, q) { return ck[p] - ck[q] || p - q; });
          idx.forEach(function (q) { out.push(cells[q]); });
        }
      }
      for (j = 0; j < csucc[c].length; j++) if (--indeg[csucc[c][j]] === 0) heap.push(csucc[c][j]);
    }
    return out;
  }

  // ---------------------------------------------------------------- drawing
  var drawn = [];   // [box index, polygon] of the faces drawn, in paint order (for picking)
  function poly(pts) {
    ctx.beginPath();
    ctx.moveTo(pts[0][0], pts[0][1]);
    for (var m = 1; m < pts.length; m++) ctx.lineTo(pts[m][0], pts[m][1]);
    ctx.closePath();
  }
  function niceStep(span) {
    var raw = span / 5, p = Math.pow(10, Math.floor(Math.log10(raw))), f = raw / p;
    return (f < 1.5 ? 1 : f < 3.5 ? 2 : f < 7.5 ? 5 : 10) * p;
  }
  function draw() {
    var t0 = performance.now();
    var dpr = window.devicePixelRatio || 1;
    var cw = canvas.clientWidth || 600, ch = canvas.clientHeight || 500;
    if (canvas.width !== Math.round(cw * dpr) || canvas.height !== Math.round(ch * dpr)) {
      canvas.width = Math.round(cw * dpr); canvas.height = Math.round(ch * dpr);
    }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = "#fbfbfd";
    ctx.fillRect(0, 0, cw, ch);
    ctx.lineJoin = "round";
    var cam = camera(cw, ch);
    var cont = { lo: [0, 0, 0], hi: C, sz: C };
    var cc = corners(cam, cont);

    // container faces turned to the camera; an edge is in front when one of its faces is
    var front = [];
    for (var a = 0; a < 3; a++) {
      front.push([faces(cam, a, -1, 0), faces(cam, a, 1, C[a])]);
    }
    var back = [], fore = [];
    for (var m = 0; m < 8; m++) {
      for (var bit = 0; bit < 3; bit++) {
        if (m & (1 << bit)) continue;
        var m2 = m | (1 << bit), vis = false;
        for (var f = 0; f < 3; f++) {
          if (f === bit) continue;
          if (front[f][(m >> f) & 1]) vis = true;
        }
        (vis ? fore : back).push([cc[m], cc[m2]]);
      }
    }
    // floor, when seen from above
    if (faces(cam, 2, 1, 0)) {
      poly([cc[0], cc[1], cc[3], cc[2]]);
      ctx.fillStyle = "rgba(40,50,80,0.05)";
      ctx.fill();
      var st = niceStep(Math.max(C[0], C[1])) / (Math.max(C[0], C[1]) > 20 ? 2 : 1);
      if (Math.max(C[0], C[1]) <= 20) st = 1;
      ctx.strokeStyle = "rgba(40,50,80,0.10)";
      ctx.lineWidth = 1;
      ctx.beginPath();
      for (var gx = st; gx < C[0] - 1e-9; gx += st) {
        var g0 = project(cam, gx, 0, 0), g1 = project(cam, gx, C[1], 0);
        ctx.moveTo(g0[0], g0[1]); ctx.lineTo(g1[0], g1[1]);
      }
      for (var gy = st; gy < C[1] - 1e-9; gy += st) {
        var h0 = project(cam, 0, gy, 0), h1 = project(cam, C[0], gy, 0);
        ctx.moveTo(h0[0], h0[1]); ctx.lineTo(h1[0], h1[1]);
      }
      ctx.stroke();
    }
    ctx.strokeStyle = "rgba(60,66,80,0.55)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    back.forEach(function (e) { ctx.moveTo(e[0][0], e[0][1]); ctx.lineTo(e[1][0], e[1][1]); });
    ctx.stroke();

    // boxes 1..k in painter's order
    var list = boxes.slice(0, state.k);
    list.forEach(function (b) { b.pc = corners(cam, b); });
    var order = paintOrder(cam, list);
    drawn = [];
    var cur = state.k - 1, count = 0, seen = new Uint8Array(N);
    var edgeStyle = function (i) {
      if (i === cur) return ["#e8483b", 2.2];
      if (i === state.hover) return ["#ffffff", 2.2];
      return ["rgba(18,20,30,0.8)", 0.8];
    };
    order.forEach(function (p) {
      if (!seen[p.i]) { seen[p.i] = 1; count++; }
      var owner = p.owner || p, col = boxColor(owner), es = edgeStyle(p.i);
      for (var a = 0; a < 3; a++) {
        for (var sd = 0; sd < 2; sd++) {
          var side = sd ? 1 : -1, plane = sd ? owner.hi[a] : owner.lo[a];
          if (!faces(cam, a, side, plane)) continue;
          if (p.owner && (sd ? p.hi[a] : p.lo[a]) !== plane) continue;   // cell not on that face
          var pts = FACE[a][sd].map(function (mm) { return p.pc[mm]; });
          var fill = rgb(col, SHADE[a + "," + side]);
          poly(pts);
          ctx.fillStyle = fill;
          ctx.fill();
          if (!p.owner) {
            ctx.strokeStyle = es[0]; ctx.lineWidth = es[1];
            ctx.stroke();
          } else {
            // a unit square: hide the seams with its own colour, then the box outline parts
            ctx.strokeStyle = fill; ctx.lineWidth = 0.8;
            ctx.stroke();
            var bb = (a + 1) % 3, cc2 = (a + 2) % 3, b0 = Math.min(bb, cc2), c0 = Math.max(bb, cc2);
            var onEdge = [p.lo[c0] === owner.lo[c0], p.hi[b0] === owner.hi[b0], p.hi[c0] === owner.hi[c0],
                          p.lo[b0] === owner.lo[b0]];
            ctx.strokeStyle = es[0]; ctx.lineWidth = es[1];
            ctx.beginPath();
            for (var q = 0; q < 4; q++) {
              if (!onEdge[q]) continue;
              ctx.moveTo(pts[q][0], pts[q][1]); ctx.lineTo(pts[(q + 1) % 4][0], pts[(q + 1) % 4][1]);
            }
            ctx.stroke();
          }
          drawn.push([p.i, pts]);
        }
      }
    });

    ctx.strokeStyle = "rgba(25,28,38,0.9)";
    ctx.lineWidth = 1.3;
    ctx.beginPath();
    fore.forEach(function (e) { ctx.moveTo(e[0][0], e[0][1]); ctx.lineTo(e[1][0], e[1][1]); });
    ctx.stroke();
    drawAxes(cam, cc, front);

    canvas.setAttribute("data-boxes-drawn", String(count));
    canvas.setAttribute("data-step", String(state.k));
    updatePanel();
    canvas.setAttribute("data-draw-ms", (performance.now() - t0).toFixed(1));
  }
  function drawAxes(cam, cc, front) {
    // tick labels along one outline edge per axis: the lowest one for x and y, the leftmost for z
    var o = project(cam, C[0] / 2, C[1] / 2, C[2] / 2), names = ["x", "y", "z"];
    ctx.fillStyle = "#5c6475";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    for (var a = 0; a < 3; a++) {
      var best = null, bestScore = -Infinity;
      for (var m = 0; m < 8; m++) {
        if (m & (1 << a)) continue;
        var nf = 0;
        for (var f = 0; f < 3; f++) if (f !== a && front[f][(m >> f) & 1]) nf++;
        if (nf !== 1) continue;   // not on the outline
        var p0 = cc[m], p1 = cc[m | (1 << a)], mid = [(p0[0] + p1[0]) / 2, (p0[1] + p1[1]) / 2];
        var score = a === 2 ? -mid[0] : mid[1];
        if (score > bestScore) { bestScore = score; best = m; }
      }
      if (best === null) continue;
      var base = [(best & 1) ? C[0] : 0, (best & 2) ? C[1] : 0, (best & 4) ? C[2] : 0];
      var st = niceStep(C[a]);
      var at = function (t) { var v = base.slice(); v[a] = t; return project(cam, v[0], v[1], v[2]); };
      var pm = at(C[a] / 2), dx = pm[0] - o[0], dy = pm[1] - o[1], dn = Math.hypot(dx, dy) || 1;
      ctx.font = "11px system-ui, sans-serif";
      for (var t = 0; t <= C[a] + 1e-9; t += st) {
        var p = at(t);
        ctx.fillText(String(Math.round(t * 100) / 100), p[0] + dx / dn * 13, p[1] + dy / dn * 13);
      }
      ctx.font = "bold 12px system-ui, sans-serif";
      ctx.fillText(names[a], pm[0] + dx / dn * 30, pm[1] + dy / dn * 30);
    }
  }

  // ---------------------------------------------------------------- panel
  function fmt(v) { return "[" + v.join(", ") + "]"; }
  function pct(x) { return (100 * x).toFixed(1) + "%"; }
  var rowsBuilt = false;
  function buildStatic() {
    $("title").textContent = "Episode " + EP.index;
    var M = DATA.meta || {};
    $("subtitle").textContent = [M.policy, M.source].filter(Boolean).join(" \u00b7 ");
    var kv = [["container", C.join(" \u00d7 ")], ["utilization", pct(EP.utilization)],
              ["items placed", String(EP.num_items)], ["placements", String(N)]];
    if (M.support_rule) kv.push(["support rule", String(M.support_rule)]);
    if (M.allow_rotation !== null && M.allow_rotation !== undefined)
      kv.push(["rotation", M.allow_rotation ? "allowed" : "not allowed"]);
    kv.push(["did not fit", EP.unplaced_item ? fmt(EP.unplaced_item) : "\u2013"]);
    var meta = $("meta");
    kv.forEach(function (r) {
      var k = document.createElement("div"), v = document.createElement("div");
      k.textContent = r[0]; v.textContent = r[1];
      meta.appendChild(k); meta.appendChild(v);
    });
    var slider = $("step");
    slider.max = String(N);
    var tb = $("rows"), frag = document.createDocumentFragment();
    PL.forEach(function (p, i) {
      var tr = document.createElement("tr");
      [String(i + 1), p.position.join(","), p.size.join("\u00d7"), String(p.orientation),
       pct(cum[i + 1] / VOL)].forEach(function (t) {
        var td = document.createElement("td"); td.textContent = t; tr.appendChild(td);
      });
      tr.addEventListener("click", function () { stop(); setK(i + 1); });
      frag.appendChild(tr);
    });
    tb.appendChild(frag);
    rowsBuilt = true;
  }
  var lastCur = -2;
  function updatePanel() {
    var k = state.k;
    $("step").value = String(k);
    $("steplabel").textContent = k === 0 ? "no boxes" : "boxes 1\u2013" + k + " of " + N;
    var info = $("info");
    info.textContent = "";
    var rows;
    if (k === 0) rows = [["placement", "\u2013 (empty bin)"]];
    else {
      var p = PL[k - 1];
      rows = [["placement", "#" + k + " of " + N], ["item", fmt(p.item)],
              ["orientation", p.orientation + (p.orientation ? " (turned 90\u00b0)" : " (as given)")],
              ["position", fmt(p.position)], ["size", fmt(p.size)],
              ["top at z", String(p.position[2] + p.size[2])], ["volume", String(boxes[k - 1].vol)]];
    }
    rows.forEach(function (r) {
      var a = document.createElement("div"), b = document.createElement("div");
      a.textContent = r[0]; b.textContent = r[1];
      info.appendChild(a); info.appendChild(b);
    });
    var u = cum[k] / VOL;
    $("util").textContent = pct(u);
    $("utilbar").style.width = (100 * Math.min(1, u)) + "%";
    $("play").textContent = state.timer ? "pause" : "play";
    if (rowsBuilt) {
      var trs = $("rows").children;
      for (var i = 0; i < trs.length; i++) {
        trs[i].className = i === k - 1 ? "cur" : (i >= k ? "future" : "");
      }
      if (k - 1 !== lastCur && k > 0 && trs[k - 1]) {
        var wrap = $("table-wrap"), tr = trs[k - 1];
        if (tr.offsetTop < wrap.scrollTop + 20 || tr.offsetTop > wrap.scrollTop + wrap.clientHeight - 20)
          wrap.scrollTop = tr.offsetTop - wrap.clientHeight / 2;
      }
      lastCur = k - 1;
    }
  }
  function drawLegend() {
    var lg = $("legend"), c2 = lg.getContext("2d"), w = lg.width, labels = $("legendlabels");
    labels.textContent = "";
    var texts;
    if (state.mode === "type") {
      var nT = Math.max(1, typeKeys.length);
      for (var j = 0; j < nT; j++) {
        c2.fillStyle = typeKeys.length ? rgb(typeColor(typeKeys[j]), 1) : "#ccc";
        c2.fillRect(Math.floor(j * w / nT), 0, Math.ceil(w / nT) + 1, lg.height);
      }
      texts = [typeKeys.length + " item types, smallest", "largest"];
    } else {
      for (var x = 0; x < w; x++) {
        c2.fillStyle = rgb(viridis(0.05 + 0.9 * x / (w - 1)), 1);
        c2.fillRect(x, 0, 1, lg.height);
      }
      texts = state.mode === "order" ? ["first placed", "last placed"] : ["z = 0", "z = " + C[2]];
    }
    texts.forEach(function (t) {
      var s = document.createElement("span"); s.textContent = t; labels.appendChild(s);
    });
  }

  // ---------------------------------------------------------------- interaction
  function setK(k) { state.k = Math.max(0, Math.min(N, k)); draw(); }
  function stop() { if (state.timer) { clearInterval(state.timer); state.timer = null; updatePanel(); } }
  function play() {
    if (state.timer) { stop(); return; }
    if (state.k >= N) state.k = 0;
    var tick = function () {
      if (state.k >= N) { stop(); return; }
      setK(state.k + 1);
    };
    state.timer = setInterval(tick, 1000 / Number($("speed").value));
    tick();
  }
  $("first").onclick = function () { stop(); setK(0); };
  $("prev").onclick = function () { stop(); setK(state.k - 1); };
  $("next").onclick = function () { stop(); setK(state.k + 1); };
  $("last").onclick = function () { stop(); setK(N); };
  $("play").onclick = play;
  $("step").oninput = function () { stop(); setK(parseInt(this.value, 10)); };
  $("speed").oninput = function () { if (state.timer) { stop(); play(); } };
  $("persp").checked = state.persp;
  $("persp").onchange = function () { state.persp = this.checked; draw(); };
  $("colorby").value = state.mode;
  $("colorby").onchange = function () { state.mode = this.value; drawLegend(); draw(); };
  document.addEventListener("keydown", function (ev) {
    var tg = ev.target || {};
    if ((tg.tagName === "INPUT" && tg.type !== "range") || tg.tagName === "SELECT") return;
    if (ev.key === "ArrowRight") { stop(); setK(state.k + 1); ev.preventDefault(); }
    else if (ev.key === "ArrowLeft") { stop(); setK(state.k - 1); ev.preventDefault(); }
    else if (ev.key === "Home") { stop(); setK(0); ev.preventDefault(); }
    else if (ev.key === "End") { stop(); setK(N); ev.preventDefault(); }
    else if (ev.key === " ") { play(); ev.preventDefault(); }
  });
  var drag = null;
  canvas.addEventListener("contextmenu", function (ev) { ev.preventDefault(); });
  canvas.addEventListener("pointerdown", function (ev) {
    drag = { x: ev.clientX, y: ev.clientY, pan: ev.shiftKey || ev.button === 2 || ev.button === 1 };
    try { canvas.setPointerCapture(ev.pointerId); } catch (e) { /* synthetic events */ }
    canvas.classList.add("dragging");
    $("tip").style.display = "none";
  });
  canvas.addEventListener("pointermove", function (ev) {
    if (drag) {
      var dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
      drag.x = ev.clientX; drag.y = ev.clientY;
      if (drag.pan) { state.panX += dx; state.panY += dy; }
      else {
        state.yaw -= dx * 0.4;
        state.pitch = Math.max(-89, Math.min(89, state.pitch + dy * 0.4));
      }
      draw();
      return;
    }
    hover(ev);
  });
  function endDrag() { drag = null; canvas.classList.remove("dragging"); }
  canvas.addEventListener("pointerup", endDrag);
  canvas.addEventListener("pointercancel", endDrag);
  canvas.addEventListener("pointerleave", function () {
    $("tip").style.display = "none";
    if (state.hover >= 0) { state.hover = -1; draw(); }
  });
  canvas.addEventListener("wheel", function (ev) {
    ev.preventDefault();
    state.zoom = Math.max(0.1, Math.min(20, state.zoom * Math.exp(-ev.deltaY * 0.0015)));
    draw();
  }, { passive: false });
  canvas.addEventListener("dblclick", function () {
    state.yaw = DEFAULT.yaw; state.pitch = DEFAULT.pitch; state.zoom = 1; state.panX = 0; state.panY = 0;
    draw();
  });
  function inside(pt, pts) {
    var s = 0;
    for (var m = 0; m < pts.length; m++) {
      var a = pts[m], b = pts[(m + 1) % pts.length];
      var c = (b[0] - a[0]) * (pt[1] - a[1]) - (b[1] - a[1]) * (pt[0] - a[0]);
      if (c !== 0) { if (s === 0) s = c > 0 ? 1 : -1; else if ((c > 0 ? 1 : -1) !== s) return false; }
    }
    return true;
  }
  // 1: pt inside the convex polygon, 0: outside, -1: within 0.01 px of its outline
  function where(pt, pts) {
    var s = 0, near = false;
    for (var m = 0; m < pts.length; m++) {
      var a = pts[m], b = pts[(m + 1) % pts.length], len = Math.hypot(b[0] - a[0], b[1] - a[1]);
      if (len < 1e-9) continue;
      var c = ((b[0] - a[0]) * (pt[1] - a[1]) - (b[1] - a[1]) * (pt[0] - a[0])) / len;
      if (Math.abs(c) < 0.01) { near = true; continue; }
      if (s === 0) s = c > 0 ? 1 : -1;
      else if ((c > 0 ? 1 : -1) !== s) return 0;
    }
    return near ? -1 : 1;
  }
  function hover(ev) {
    var rect = canvas.getBoundingClientRect(), pt = [ev.clientX - rect.left, ev.clientY - rect.top];
    var hit = -1;
    for (var d = drawn.length - 1; d >= 0; d--) if (inside(pt, drawn[d][1])) { hit = drawn[d][0]; break; }
    var tip = $("tip");
    if (hit < 0) tip.style.display = "none";
    else {
      var p = PL[hit];
      tip.textContent = "#" + (hit + 1) + "  item " + fmt(p.item) + "  o=" + p.orientation +
        "\nposition " + fmt(p.position) + "\nsize     " + fmt(p.size);
      tip.style.display = "block";
      tip.style.left = Math.min(pt[0] + 14, rect.width - 240) + "px";
      tip.style.top = (pt[1] + 14) + "px";
    }
    if (hit !== state.hover) { state.hover = hit; draw(); }
  }
  window.addEventListener("resize", draw);

  // sample pixels (g x g) where the painter's result differs from ray casting: [bad, hits]
  function orderErrors(g) {
    var cw = canvas.clientWidth, ch = canvas.clientHeight, cam = camera(cw, ch), hits = 0, bad = 0;
    var list = boxes.slice(0, state.k), firstMiss = "";
    for (var gy = 0.5; gy < g; gy++) {
      for (var gx = 0.5; gx < g; gx++) {
        var sx = gx * cw / g, sy = gy * ch / g, X = (sx - cam.cx) / cam.s, Y = -(sy - cam.cy) / cam.s;
        var P = [0, 1, 2].map(function (a) { return cam.c[a] + cam.r[a] * X + cam.u[a] * Y; });
        var o, dir;
        if (state.persp) { o = cam.eye; dir = [P[0] - o[0], P[1] - o[1], P[2] - o[2]]; }
        else { dir = [-cam.e[0], -cam.e[1], -cam.e[2]]; o = [P[0] + cam.e[0] * 4 * DIAG,
          P[1] + cam.e[1] * 4 * DIAG, P[2] + cam.e[2] * 4 * DIAG]; }
        var best = -1, bestT = Infinity;
        list.forEach(function (b) {
          var t0 = -Infinity, t1 = Infinity;
          for (var a = 0; a < 3; a++) {
            if (Math.abs(dir[a]) < 1e-12) {
              if (o[a] < b.lo[a] || o[a] > b.hi[a]) return;
              continue;
            }
            var ta = (b.lo[a] - o[a]) / dir[a], tb = (b.hi[a] - o[a]) / dir[a];
            t0 = Math.max(t0, Math.min(ta, tb)); t1 = Math.min(t1, Math.max(ta, tb));
          }
          if (t1 > t0 + 1e-6 && t0 < bestT) { bestT = t0; best = b.i; }
        });
        if (best < 0) continue;
        var got = -1, unsure = false;
        for (var d = drawn.length - 1; d >= 0; d--) {
          var w = where([sx, sy], drawn[d][1]);
          if (w === 0) continue;
          if (w < 0) unsure = true; else got = drawn[d][0];
          break;
        }
        if (unsure) continue;   // the sample lies on an edge: either side is right
        hits++;
        if (got !== best) { bad++; if (!firstMiss) firstMiss = " (first: box #" + (got + 1) +
          " drawn over #" + (best + 1) + " at " + sx.toFixed(1) + ", " + sy.toFixed(1) + ")"; }
      }
    }
    return [bad, hits, firstMiss];
  }

  // ?selftest=1: drive every control once and report on the canvas (data-selftest)
  function selfTest() {
    var drawnNow = function () { return Number(canvas.getAttribute("data-boxes-drawn")); };
    var check = function (ok, what) { if (!ok) throw new Error(what); };
    var fire = function (el, type) { el.dispatchEvent(new Event(type, { bubbles: true })); };
    $("first").click(); check(drawnNow() === 0 && state.k === 0, "first");
    $("next").click(); check(drawnNow() === Math.min(1, N), "next");
    $("last").click(); check(drawnNow() === N, "last");
    $("prev").click(); check(state.k === Math.max(0, N - 1), "prev");
    $("step").value = String(Math.min(N, 2)); fire($("step"), "input");
    check(drawnNow() === Math.min(N, 2), "slider");
    document.dispatchEvent(new KeyboardEvent("keydown", { key: "End", bubbles: true }));
    check(state.k === N, "End key");
    document.dispatchEvent(new KeyboardEvent("keydown", { key: "ArrowLeft", bubbles: true }));
    check(state.k === Math.max(0, N - 1), "ArrowLeft key");
    var yaw = state.yaw, pitch = state.pitch, zoom = state.zoom;
    var pe = function (type, x, y) {
      canvas.dispatchEvent(new PointerEvent(type, { clientX: x, clientY: y, pointerId: 1, bubbles: true,
                                                    button: 0, buttons: 1 }));
    };
    pe("pointerdown", 100, 100); pe("pointermove", 160, 130); pe("pointerup", 160, 130);
    check(state.yaw !== yaw && state.pitch !== pitch, "drag rotates");
    canvas.dispatchEvent(new WheelEvent("wheel", { deltaY: -200, bubbles: true, cancelable: true }));
    check(state.zoom > zoom, "wheel zooms");
    $("persp").click(); check(state.persp, "perspective on");
    $("persp").click(); check(!state.persp, "perspective off");
    ["type", "height", "order"].forEach(function (m) {
      $("colorby").value = m; fire($("colorby"), "change"); check(state.mode === m, "colour " + m);
    });
    $("last").click();
    $("play").click();
    if (N > 0) {
      check(state.timer !== null && state.k === 1, "play restarts");
      $("play").click();
    }
    check(state.timer === null, "pause");
    canvas.dispatchEvent(new MouseEvent("dblclick", { bubbles: true }));
    check(state.yaw === DEFAULT.yaw && state.zoom === 1, "double-click resets");
    var rect = canvas.getBoundingClientRect(), hits = 0;
    setK(N);
    for (var gx = 0.3; gx <= 0.7; gx += 0.1) {
      pe("pointermove", rect.left + gx * rect.width, rect.top + 0.55 * rect.height);
      if (state.hover >= 0) hits++;
    }
    check(N === 0 || hits > 0, "hover picks a box");
    canvas.dispatchEvent(new PointerEvent("pointerleave", { bubbles: true }));
    var worst = 0;
    [[false, -58, 28], [false, 122, -24], [true, 30, 40], [true, 200, -30]].forEach(function (v) {
      state.persp = v[0]; state.yaw = v[1]; state.pitch = v[2];
      draw();
      var err = orderErrors(Math.max(8, Math.min(400, num("samples", 64))));
      worst = Math.max(worst, err[0]);
      canvas.setAttribute("data-order-errors", String(worst));
      check(err[0] === 0, "painter's order differs from ray casting at " + err[0] + " of " + err[1] +
            " sample pixels (view " + v.join(", ") + ")" + err[2]);
    });
    state.persp = $("persp").checked; state.yaw = DEFAULT.yaw; state.pitch = DEFAULT.pitch;
    setK(initialK);
  }

  buildStatic();
  drawLegend();
  var initialK = state.k;
  draw();
  if (q.get("selftest") === "1") {
    try { selfTest(); canvas.setAttribute("data-selftest", "ok"); }
    catch (err) { canvas.setAttribute("data-selftest", "failed: " + err.message); }
  }
})();
</script>
</body>
</html>
"""
