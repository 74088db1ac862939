"""Static pictures of ``tibin eval --out results.json`` files (matplotlib, Agg, no pyplot).

:func:`plot_results` writes the PNGs of a results file (read and checked by
:func:`tibin.results.load_results`, re-exported here as :func:`load_results`):

* ``utilization.png``: space utilization per test episode, mean dashed (HHPPO paper, Fig. 8c),
* ``items.png``: number of items placed per test episode, mean dashed (Fig. 8d),
* ``histograms.png``: histograms of both,
* ``best_bin.png`` / ``worst_bin.png``: the best and the worst packed bins in 3D, seen from the
  top and from the bottom (Fig. 8a / 8b).

Nothing here touches matplotlib's global backend: figures are :class:`matplotlib.figure.Figure`
objects rendered by the Agg canvas, so importing :mod:`tibin` (or this module) never imports
matplotlib at all.
"""

from __future__ import annotations

import heapq
import math
import os
from collections.abc import Sequence
from pathlib import Path

from .._io import atomic_write
from ..results import load_results, validate_results

__all__ = ["load_results", "validate_results", "plot_results", "paint_order", "PLOT_NAMES"]

#: File names (after ``prefix``) written by :func:`plot_results`, in order.
PLOT_NAMES = ("utilization.png", "items.png", "histograms.png", "best_bin.png", "worst_bin.png")

_CORNERS = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]  # corner 4x + 2y + z


# --------------------------------------------------------------------------------------------
# painter's order (the HTML viewer does the same in JavaScript)
# --------------------------------------------------------------------------------------------
def _behind_graph(lo, hi, d):
    """``behind[i, j]``: box ``i`` must be drawn before box ``j`` (orthographic view along ``-d``).

    Two disjoint axis-aligned boxes are split by an axis-aligned plane; every ray that crosses
    both crosses it once, so the box on the camera's side is in front for all of them. Only
    pairs whose screen footprints overlap get an edge. A footprint is a convex polygon whose
    edges are projected axes, so the normals of those 3 screen directions are the only
    separating axes to try (2D separating axis theorem): the overlap test is exact.
    """
    import numpy as np

    n = len(lo)
    behind = np.zeros((n, n), dtype=bool)
    decided = np.zeros((n, n), dtype=bool)
    for ax in range(3):
        if abs(d[ax]) < 1e-12:
            continue
        i_below_j = hi[:, None, ax] <= lo[None, :, ax] + 1e-9  # i lies on the low side of j
        # camera on the high side: the lower box is behind; on the low side: the upper one
        behind |= (i_below_j if d[ax] > 0 else i_below_j.T) & ~decided
        decided |= i_below_j | i_below_j.T
    np.fill_diagonal(behind, False)
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(up, d)
    right /= np.linalg.norm(right)
    screen_up = np.cross(d, right)
    corners = np.array(_CORNERS, dtype=np.float64)
    pts = lo[:, None, :] + corners[None] * (hi - lo)[:, None, :]  # (n, 8, 3)
    scr = np.stack([pts @ right, pts @ screen_up], axis=-1)  # (n, 8, 2)
    for ax in range(3):
        v = np.array([right[ax], screen_up[ax]])  # world axis ``ax`` on the screen
        if np.hypot(*v) < 1e-9:
            continue
        s = scr @ np.array([-v[1], v[0]])
        smin, smax = s.min(axis=1), s.max(axis=1)
        eps = 1e-7 * (1.0 + np.abs(s).max())
        behind &= (smin[:, None] < smax[None, :] - eps) & (smin[None, :] < smax[:, None] - eps)
    return behind


def _strong_components(succ: list[list[int]]) -> list[list[int]]:
    """Strongly connected components (iterative Tarjan)."""
    n = len(succ)
    index = [-1] * n
    low = [0] * n
    on_stack = [False] * n
    stack: list[int] = []
    comps: list[list[int]] = []
    counter = 0
    for root in range(n):
        if index[root] >= 0:
            continue
        work = [(root, 0)]
        while work:
            v, k = work.pop()
            if k == 0:
                index[v] = low[v] = counter
                counter += 1
                stack.append(v)
                on_stack[v] = True
            recurse = False
            for k2 in range(k, len(succ[v])):
                w = succ[v][k2]
                if index[w] < 0:
                    work.append((v, k2 + 1))
                    work.append((w, 0))
                    recurse = True
                    break
                if on_stack[w]:
                    low[v] = min(low[v], index[w])
            if recurse:
                continue
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack[w] = False
                    comp.append(w)
                    if w == v:
                        break
                comps.append(comp)
            if work:
                u = work[-1][0]
                low[u] = min(low[u], low[v])
    return comps


Piece = tuple[tuple[float, float, float], tuple[float, float, float]]


def paint_order(
    boxes: Sequence[tuple[Sequence[float], Sequence[float]]], toward_eye: Sequence[float]
) -> list[tuple[int, Piece | None]]:
    """Back-to-front drawing order of disjoint axis-aligned boxes, orthographic view.

    ``boxes`` are ``(position, size)`` pairs, ``toward_eye`` the direction from the scene to the
    camera. Returns ``(box, None)`` for a whole box and ``(box, (lo, hi))`` for a piece of one.
    Boxes follow a topological sort of :func:`_behind_graph` (farthest first among the free
    ones). Boxes that hide each other in a cycle (A part of B, B of C, C of A: common in dense
    packings) are cut along the planes of all their faces; the pieces then lie on one
    rectilinear grid, and grid cells are ordered exactly by the depth of their centres (along an
    axis they either share a slab or are separated, and every separating axis agrees).
    """
    import numpy as np

    n = len(boxes)
    if n == 0:
        return []
    lo = np.array([b[0] for b in boxes], dtype=np.float64)
    hi = lo + np.array([b[1] for b in boxes], dtype=np.float64)
    d = np.asarray(toward_eye, dtype=np.float64)
    d = d / np.linalg.norm(d)
    behind = _behind_graph(lo, hi, d)
    succ = [np.flatnonzero(row).tolist() for row in behind]
    comps = _strong_components(succ)
    comp_of = np.empty(n, dtype=np.int64)
    for c, members in enumerate(comps):
        comp_of[members] = c
    depth = ((lo + hi) / 2) @ d  # larger = nearer the camera
    m = len(comps)
    csucc: list[set[int]] = [set() for _ in range(m)]
    indeg = [0] * m
    for i in range(n):
        for j in succ[i]:
            a, b = comp_of[i], comp_of[j]
            if a != b and b not in csucc[a]:
                csucc[a].add(b)
                indeg[b] += 1
    key = [min(depth[i] for i in members) for members in comps]
    ready = [(key[c], c) for c in range(m) if indeg[c] == 0]
    heapq.heapify(ready)
    out: list[tuple[int, Piece | None]] = []
    sides = [1 if d[a] > 0 else -1 for a in range(3)]
    while ready:
        c = heapq.heappop(ready)[1]
        members = comps[c]
        if len(members) == 1:
            out.append((members[0], None))
        else:
            planes = [sorted({v for i in members for v in (lo[i, a], hi[i, a])}) for a in range(3)]
            pieces = []
            for i in members:
                for plo, phi in _surface_pieces(lo[i], hi[i], planes, sides):
                    centre = [(plo[a] + phi[a]) / 2 for a in range(3)]
                    pieces.append((float(np.dot(centre, d)), i, (plo, phi)))
            pieces.sort(key=lambda t: (t[0], t[1]))
            out.extend((i, piece) for _, i, piece in pieces)
        for b in csucc[c]:
            indeg[b] -= 1
            if indeg[b] == 0:
                heapq.heappush(ready, (key[b], b))
    return out


def _surface_pieces(lo, hi, planes, sides) -> list[Piece]:
    """Cells of the grid ``planes`` inside box ``[lo, hi]`` that touch a face seen by the camera."""
    cuts = [[v for v in planes[a] if lo[a] <= v <= hi[a]] for a in range(3)]
    out = []
    for x0, x1 in zip(cuts[0][:-1], cuts[0][1:]):
        for y0, y1 in zip(cuts[1][:-1], cuts[1][1:]):
            for z0, z1 in zip(cuts[2][:-1], cuts[2][1:]):
                plo, phi = (float(x0), float(y0), float(z0)), (float(x1), float(y1), float(z1))
                if any((phi[a] == hi[a]) if sides[a] > 0 else (plo[a] == lo[a]) for a in range(3)):
                    out.append((plo, phi))
    return out


# --------------------------------------------------------------------------------------------
# plotting
# --------------------------------------------------------------------------------------------
def _save(fig, path: Path, dpi: int) -> Path:
    """Render ``fig`` with the Agg canvas to ``path`` atomically (:func:`tibin._io.atomic_write`)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


#: bytes per pair of boxes that :func:`paint_order` may need: about 8 boolean (n, n) arrays and,
#: for a pair that hides one another, an entry of a Python list of successors
PAINT_BYTES_PER_PAIR = 24


def _require_paint_memory(ep: dict) -> None:
    from ..memory import require_memory

    n = len(ep["placements"])
    require_memory(
        PAINT_BYTES_PER_PAIR * n * n,
        f"the 3D figure of episode {ep['index']} ({n} boxes, painter's order of every pair)",
    )


def _title_bits(results: dict) -> str:
    bits = [str(results[k]) for k in ("policy", "source") if results.get(k)]
    if results.get("support_rule"):
        bits.append(f"support: {results['support_rule']}")
    if results.get("allow_rotation") is not None:
        bits.append("rotation allowed" if results["allow_rotation"] else "no rotation")
    c = results["container"]
    bits.append("container " + " x ".join(f"{v:g}" for v in c))
    return ", ".join(bits)


def _headline(fig, title: str, sub: str, ax=None) -> None:
    """Title of a figure; ``sub`` (run details) goes small and grey under it (or at the bottom)."""
    import textwrap

    fig.suptitle(title, fontsize=12)
    sub = "\n".join(textwrap.wrap(sub, 120))
    if ax is not None:
        ax.set_title(sub, fontsize=9, color="0.35")
    else:
        fig.supxlabel(sub, fontsize=9, color="0.35")


def _series_plot(fig, x, y, *, ylabel: str, color: str, fmt: str, unit: str, mark_extremes: bool):
    import numpy as np

    ax = fig.add_subplot(1, 1, 1)
    n = len(x)
    style = {"marker": "o", "markersize": 3.5 if n <= 60 else 2.0} if n <= 300 else {}
    order = np.argsort(x, kind="stable")
    xs, ys = np.asarray(x)[order], np.asarray(y, dtype=np.float64)[order]
    ax.plot(xs, ys, color=color, linewidth=1.0 if n <= 300 else 0.6, label="per episode", **style)
    mean = float(ys.mean())
    ax.axhline(mean, color="0.15", linestyle="--", linewidth=1.2, label=f"mean = {mean:{fmt}}{unit}")
    if mark_extremes and n > 1:
        for k, marker, color, word in (
            (int(np.argmax(ys)), "^", "#2ca02c", "best"),
            (int(np.argmin(ys)), "v", "#ff7f0e", "worst"),
        ):
            ax.plot(
                [xs[k]],
                [ys[k]],
                marker,
                color=color,
                markersize=8,
                markeredgecolor="k",
                markeredgewidth=0.6,
                label=f"{word}: episode {xs[k]} ({ys[k]:{fmt}}{unit})",
            )
    ax.set_xlabel("test index")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    span = float(ys.max() - ys.min())
    pad = max(span * 0.12, 1.0)
    lo_y = max(float(ys.min()) - pad, 0.0)
    hi_y = float(ys.max()) + pad * (3.2 if mark_extremes else 2.0)  # room for the legend
    ax.set_ylim(lo_y, hi_y)
    if n == 1:
        ax.set_xlim(xs[0] - 1, xs[0] + 1)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.legend(loc="upper right", fontsize=8.5, framealpha=0.92, ncols=2 if mark_extremes else 1)
    return ax


def _hist(ax, values, *, xlabel: str, color: str, integer: bool, fmt: str, unit: str) -> None:
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    if integer:
        lo, hi = int(v.min()), int(v.max())
        step = max(1, math.ceil((hi - lo + 1) / 40))
        bins = np.arange(lo - 0.5, hi + step + 0.5, step)
    elif v.max() - v.min() < 1e-9:
        bins = np.array([v.min() - 0.5, v.min() + 0.5])
    else:
        bins = int(min(40, max(6, round(math.sqrt(len(v)) * 1.5))))
    ax.hist(v, bins=bins, color=color, edgecolor="white", linewidth=0.6, alpha=0.9)
    mean = float(v.mean())
    ax.axvline(mean, color="0.15", linestyle="--", linewidth=1.2, label=f"mean = {mean:{fmt}}{unit}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("episodes")
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(loc="upper left", fontsize=9, framealpha=0.9)


#: viewpoints (elevation, azimuth in degrees) of the two 3D panels
VIEWS = {"from top": (28.0, -58.0), "from bottom": (-24.0, 122.0)}

_FACE_SHADE = {(2, 1): 1.0, (2, -1): 0.78, (0, 1): 0.86, (0, -1): 0.74, (1, 1): 0.8, (1, -1): 0.68}


def _toward_eye(elev: float, azim: float) -> tuple[float, float, float]:
    e, a = math.radians(elev), math.radians(azim)
    return (math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e))


def box_colors(n: int):
    """RGBA colour of each of ``n`` boxes, by placement order (viridis, deterministic)."""
    import numpy as np
    from matplotlib import colormaps

    t = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(n)
    return colormaps["viridis"](0.05 + 0.9 * t)


def _face_quad(lo, hi, axis: int, side: int):
    """The 4 corners (a cycle) of the face of box ``[lo, hi]`` on ``side`` of ``axis``."""
    b, c = [a for a in range(3) if a != axis]
    out = []
    for u, v in ((0, 0), (1, 0), (1, 1), (0, 1)):
        p = [0.0, 0.0, 0.0]
        p[axis] = hi[axis] if side > 0 else lo[axis]
        p[b] = hi[b] if u else lo[b]
        p[c] = hi[c] if v else lo[c]
        out.append(p)
    return out


def _box_polygons(boxes, eye, colors):
    """Quads, face colours, edge colours and line widths of all boxes, in painter's order.

    Whole boxes give their 3 faces turned to the camera, with dark edges. Cut boxes (see
    :func:`paint_order`) give the pieces' faces that lie on the box surface, edged in their own
    colour (hiding the seams), plus zero-area quads that draw the dark box outline where a
    piece's face borders the box's face.
    """
    sides = [1 if eye[a] > 0 else -1 for a in range(3)]
    edge = (0.08, 0.08, 0.12, 0.85)
    clear = (0.0, 0.0, 0.0, 0.0)
    quads, fcs, ecs, lws = [], [], [], []
    for i, piece in paint_order(boxes, eye):
        lo = [float(v) for v in boxes[i][0]]
        hi = [lo[a] + float(boxes[i][1][a]) for a in range(3)]
        for a in range(3):
            shade = _FACE_SHADE[(a, sides[a])]
            fc = (colors[i][0] * shade, colors[i][1] * shade, colors[i][2] * shade, 1.0)
            if piece is None:
                quads.append(_face_quad(lo, hi, a, sides[a]))
                fcs.append(fc)
                ecs.append(edge)
                lws.append(0.35)
                continue
            plo, phi = piece
            if (phi[a] != hi[a]) if sides[a] > 0 else (plo[a] != lo[a]):
                continue  # this side of the piece is inside the box
            q = _face_quad(plo, phi, a, sides[a])
            quads.append(q)
            fcs.append(fc)
            ecs.append(fc)
            lws.append(0.5)
            b, c = [x for x in range(3) if x != a]
            # q's sides: q0-q1 at c = low, q1-q2 at b = high, q2-q3 at c = high, q3-q0 at b = low
            for (k0, k1), on_edge in (
                ((0, 1), plo[c] == lo[c]),
                ((1, 2), phi[b] == hi[b]),
                ((2, 3), phi[c] == hi[c]),
                ((3, 0), plo[b] == lo[b]),
            ):
                if on_edge:
                    quads.append([q[k0], q[k1], q[k1], q[k0]])
                    fcs.append(clear)
                    ecs.append(edge)
                    lws.append(0.35)
    return quads, fcs, ecs, lws


def _keep_order(pc) -> None:
    """Make mplot3d draw the polygons of ``pc`` in the given order (it sorts them by depth)."""
    import numpy as np

    if hasattr(pc, "_zsortfunc"):
        pc._zsortfunc = lambda z, axis=-1: -np.arange(np.shape(z)[0], dtype=np.float64)


def _bin_axes(fig, pos, results: dict, ep: dict, view: str):
    """Draw one episode's bin into a 3D subplot seen from ``view``.

    Only the faces turned to the camera are drawn, as a single collection in the exact painter's
    order of :func:`paint_order` (mplot3d's own sort by mean depth is switched off; it is wrong
    for boxes of different sizes).
    """
    import numpy as np
    from matplotlib.ticker import MaxNLocator
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    L, W, H = (float(v) for v in results["container"])
    ax = fig.add_subplot(*pos, projection="3d", computed_zorder=False)
    elev, azim = VIEWS[view]
    ax.view_init(elev=elev, azim=azim)
    ax.set_proj_type("ortho")
    eye = _toward_eye(elev, azim)
    sides = [1 if eye[a] > 0 else -1 for a in range(3)]  # the face of each axis seen by the camera

    # container: back edges first (behind every box), front edges last
    corners = np.array(_CORNERS, dtype=np.float64)
    cc = corners * np.array([L, W, H])
    back, front = [], []
    for a in range(8):
        for b in range(a + 1, 8):
            diff = corners[a] != corners[b]
            if diff.sum() != 1:
                continue
            # the edge borders the two container faces given by its fixed coordinates
            fixed = [f for f in range(3) if not diff[f]]
            visible = any((1 if corners[a][f] == 1 else -1) == sides[f] for f in fixed)
            (front if visible else back).append([cc[a], cc[b]])
    ax.add_collection3d(Line3DCollection(back, colors="0.45", linewidths=0.7, zorder=1), autolim=False)

    boxes = [(p["position"], p["size"]) for p in ep["placements"]]
    quads, fcs, ecs, lws = _box_polygons(boxes, eye, box_colors(len(boxes)))
    if quads:
        pc = Poly3DCollection(quads, facecolors=fcs, edgecolors=ecs, linewidths=lws, zorder=2)
        _keep_order(pc)
        ax.add_collection3d(pc, autolim=False)
    ax.add_collection3d(Line3DCollection(front, colors="0.1", linewidths=1.0, zorder=3), autolim=False)
    ax.set_xlim(0, L)
    ax.set_ylim(0, W)
    ax.set_zlim(0, H)
    ax.set_box_aspect((L, W, H), zoom=1.0)
    for axis, lab in ((ax.xaxis, "x"), (ax.yaxis, "y"), (ax.zaxis, "z")):
        axis.set_major_locator(MaxNLocator(nbins=5, integer=True, steps=[1, 2, 5, 10]))
        axis.set_pane_color((0.95, 0.95, 0.965, 1.0))
        axis._axinfo["grid"]["linewidth"] = 0.3
        axis.set_label_text(lab)
        axis.labelpad = -2
    ax.tick_params(labelsize=7, pad=-2)
    ax.set_title(view, fontsize=10, pad=-4)
    return ax


def _bin_figure(results: dict, ep: dict, label: str):
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.0, 5.4))
    fig.subplots_adjust(left=0.0, right=0.93, bottom=0.0, top=0.86, wspace=0.0)
    for k, view in enumerate(VIEWS):
        _bin_axes(fig, (1, 2, k + 1), results, ep, view)
    n = len(ep["placements"])
    title = (
        f"{label}: episode {ep['index']}, space utilization {100 * ep['utilization']:.1f}%, "
        f"{ep['num_items']} items placed"
    )
    sub = _title_bits(results)
    if ep.get("unplaced_item") is not None:
        sub += f"; next item {ep['unplaced_item']} did not fit"
    fig.suptitle(title, fontsize=13, y=0.975)
    fig.text(0.5, 0.905, sub, ha="center", fontsize=9.5, color="0.3")
    if n:
        cax = fig.add_axes((0.94, 0.18, 0.011, 0.58))
        sm = ScalarMappable(norm=Normalize(1, max(n, 2)), cmap="viridis")
        cb = fig.colorbar(sm, cax=cax)
        cb.set_label("placement order", fontsize=9)
        cb.ax.tick_params(labelsize=8)
    return fig


def plot_results(results: dict, out_dir: str | os.PathLike, prefix: str = "") -> list[Path]:
    """Write the PNGs of :data:`PLOT_NAMES` (each prefixed with ``prefix``) into ``out_dir``.

    Returns the written paths in :data:`PLOT_NAMES` order. ``results`` is validated first (as
    ``"results"``; use :func:`load_results` for file-named errors). The best / worst bins are the
    episodes of highest / lowest utilization (the first one on ties).
    """
    from matplotlib.figure import Figure

    validate_results(results)
    out_dir = Path(out_dir)
    eps = results["episodes"]
    n = len(eps)
    best = max(range(n), key=lambda i: (eps[i]["utilization"], -i))
    worst = min(range(n), key=lambda i: (eps[i]["utilization"], i))
    for e in (best, worst):
        _require_paint_memory(eps[e])
    out_dir.mkdir(parents=True, exist_ok=True)
    idx = [ep["index"] for ep in eps]
    util = [100.0 * ep["utilization"] for ep in eps]
    items = [ep["num_items"] for ep in eps]
    sub = _title_bits(results)
    count = f"{n} test episode{'s' if n != 1 else ''}"
    paths: list[Path] = []

    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    ax = _series_plot(
        fig,
        idx,
        util,
        ylabel="space utilization (%)",
        color="#1f77b4",
        fmt=".1f",
        unit="%",
        mark_extremes=True,
    )
    _headline(fig, f"Space utilization over {count}", sub, ax)
    paths.append(_save(fig, out_dir / f"{prefix}{PLOT_NAMES[0]}", dpi=130))

    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    ax = _series_plot(
        fig, idx, items, ylabel="items placed", color="#d62728", fmt=".1f", unit="", mark_extremes=False
    )
    _headline(fig, f"Number of items placed over {count}", sub, ax)
    paths.append(_save(fig, out_dir / f"{prefix}{PLOT_NAMES[1]}", dpi=130))

    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    _hist(ax1, util, xlabel="space utilization (%)", color="#1f77b4", integer=False, fmt=".1f", unit="%")
    _hist(ax2, items, xlabel="items placed", color="#d62728", integer=True, fmt=".1f", unit="")
    _headline(fig, f"Distribution over {count}", sub)
    paths.append(_save(fig, out_dir / f"{prefix}{PLOT_NAMES[2]}", dpi=130))

    for name, e, label in (
        (PLOT_NAMES[3], best, "Best packed bin"),
        (PLOT_NAMES[4], worst, "Worst packed bin"),
    ):
        paths.append(_save(_bin_figure(results, eps[e], label), out_dir / f"{prefix}{name}", dpi=120))
    return paths
