"""The storyboard of a ``BinPackSuction-v1`` episode: one PNG of the bin after an even sample of the
boxes, then the final bin from above and from the side.

:class:`Storyboard` adds two cameras of its own to the running CPU scene (the env's file is not
touched): an orthographic one straight above the container whose picture covers exactly the
container's cell grid (``container_origin_m`` to ``+ container_dims * cell_size_m``, world +x to
the right and +y up; its near plane is just above the wall top, so the arm above the bin is cut
away), and an oblique close-up from the +x side (the robot behind the bin), 55 deg down
(:data:`OBLIQUE_ELEVATION_DEG`), framing the container and the space above it where the tool
retreats after each placement, the hand above the far wall. Call :meth:`Storyboard.capture`
after each ``env.step(action)`` (one panel: the oblique close-up, the placed box's planned
top-face centre ringed in magenta, titled with the box, its target cell and orientation, its
placement error at release; red when the box is not as planned), :meth:`Storyboard.finish` at
the end (the last pictures: the final bin from above, with the boxes out of tolerance outlined
in red, and from the oblique camera) and :meth:`Storyboard.write` (the box panels in a grid,
four a row, then a row with the two final panels).

Which boxes: all of them when the episode has at most ``boxes`` (N) boxes; otherwise an even
sample of N, the first and the last included (:func:`even_sample`). The episode's length is not
known in advance, so the pictures are thinned as they come (:class:`StrideSample`): box ``i`` is
pictured only when ``i`` is a multiple of the current stride, and when more than
``SAMPLE_OVERSAMPLING * N`` pictures are kept the stride doubles and the pictures off it are
dropped. At the end the kept pictures nearest to the even sample are shown, each at most half a
stride, under a quarter of the sample's spacing, from its even place. At most
``SAMPLE_OVERSAMPLING * N + 1`` pictures are held; at N = 12, 74 are taken in a 100-box episode,
153 in a 1000-box one. The last box's picture is taken by :meth:`~Storyboard.finish` when its
step was not pictured (nothing has moved since that step: checked by the arm's control-step
count; if the arm moved, say during an unreachable placement, the last pictured box ends the
sample).

The PNG's text chunk :data:`PNG_KEY` holds its layout as JSON (panel titles, columns, panel size
in pixels). Pictures are rendered on the CPU (about 0.03 s each); :attr:`Storyboard.seconds` is
the time spent.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "DEFAULT_BOXES",
    "Storyboard",
    "StrideSample",
    "box_title",
    "columns",
    "compose",
    "even_sample",
    "mark",
    "oblique_camera",
    "project_px",
    "top_camera",
]

#: boxes shown by default: three rows of four panels
DEFAULT_BOXES = 12
#: pictures kept per box shown: 4 keeps each shown box within a quarter of the sample's spacing
#: of its even place, at 4 * N pictures in memory (about 17 MB at N = 12)
SAMPLE_OVERSAMPLING = 4
#: one panel's picture, pixels: a 40 x 30 cell bin from above at 10 px per cell
PANEL_W_PX, PANEL_H_PX = 400, 300
#: the title strip above each picture, pixels: two lines of TITLE_FONT_PX text
TITLE_H_PX = 40
TITLE_FONT_PX = 15
#: panels per row
COLUMNS = 4
#: the top-down camera stands this far above the wall top, metres (orthographic: any height gives
#: the same picture; it only has to be above everything that is cut away)
TOP_CAMERA_ABOVE_M = 1.0
#: the top-down camera's near plane is this far above the wall top, metres: boxes never stand
#: higher than the wall top (the engine's height limit); the tool above the bin is cut away
TOP_NEAR_ABOVE_WALL_M = 0.002
#: where the oblique camera looks from: its azimuth from world +x towards +y and its elevation,
#: degrees. From the +x side the robot (at the origin, -x of the bin) stands behind the bin: after
#: a placement its hand is above the far wall in the picture, not in front of the stacks (seen
#: from +y, the arm reaching for the far end of the bin hid half of it); the walls at x = 0 and
#: y = 0, where the heuristics start packing, are far walls. The elevation trades the floor the
#: near wall hides (0.2 m / tan(55 deg) = 14 cm of the bin's 40 cm) against the far stacks the
#: hand hides (at 60 deg it covered the far corner while placing a box at the near wall)
OBLIQUE_AZIMUTH_DEG, OBLIQUE_ELEVATION_DEG = 20.0, 55.0
#: the oblique camera's vertical field of view, radians (a close-up: little perspective warp)
OBLIQUE_FOVY_RAD = 0.6
#: space above the wall top framed by the oblique camera, metres: the tool retreats to a box
#: height plus 3 cm above the wall top after each placement, its hand 35 cm higher; 0.15 m
#: shows the tool and the hand's lower part above the far wall
OBLIQUE_ABOVE_WALL_M = 0.15
#: refinements of the oblique camera's sideways shift that centres the container in its picture
#: (each one moves the camera by the picture's off-centre: 4 leave well under a pixel)
OBLIQUE_CENTRING_STEPS = 4
#: margin around what the oblique camera frames, as a fraction of the field of view
OBLIQUE_MARGIN = 0.04
#: title colours (RGB): as planned, not as planned
TITLE_OK = ((235, 235, 235), (20, 20, 20))
TITLE_BAD = ((200, 30, 30), (255, 255, 255))
#: the ring around the placed box's planned top-face centre on its panel: RGB, radius and width,
#: pixels (magenta: no box colour, the floor or the ground; 7 px: around a 2-cell box top)
MARK_RGB, MARK_RADIUS_PX, MARK_WIDTH_PX = (255, 0, 255), 7, 2
#: outline of an out-of-tolerance box's planned footprint on the final top-down panel: RGB, and
#: pixels wide (2: seen at 10 px per cell without hiding the box)
BAD_OUTLINE = (230, 20, 20)
BAD_OUTLINE_PX = 2
#: the PNG text chunk that holds the storyboard's layout (JSON)
PNG_KEY = "tibin-storyboard"

#: one panel: its title's lines, whether the title is red, its picture ((h, w, 3) uint8)
Panel = tuple[list[str], bool, np.ndarray]


# ---------------------------------------------------------------------------- which boxes
def even_sample(n: int, k: int) -> list[int]:
    """``k`` of the indices ``0 .. n - 1`` spread evenly, the first and the last included
    (``round(i * (n - 1) / (k - 1))``, halves rounded up); all ``n`` when ``k >= n``, the last
    alone when ``k == 1``. Distinct and increasing."""
    if n < 0 or k < 1:
        raise ValueError(f"even_sample needs n >= 0 and k >= 1, got n={n}, k={k}")
    if k >= n:
        return list(range(n))
    if k == 1:
        return [n - 1]
    return [int(math.floor(i * (n - 1) / (k - 1) + 0.5)) for i in range(k)]


class StrideSample:
    """Items of a stream of unknown length, thinned to an even sample of ``k`` of them.

    Item ``i`` (0, 1, 2, ... in stream order) is wanted when ``i`` is a multiple of
    :attr:`stride` (:meth:`wants`); when more than ``oversampling * k`` items are kept the
    stride doubles and the kept items off it are dropped. :meth:`select` then picks, for each
    index of ``even_sample(n, k)``, the nearest kept one (the stream's last item is kept with
    ``force=True`` so that the sample ends with it)."""

    def __init__(self, k: int, oversampling: int = SAMPLE_OVERSAMPLING):
        if k < 1 or oversampling < 1:
            raise ValueError(f"StrideSample needs k >= 1 and oversampling >= 1, got {k}, {oversampling}")
        self.k = int(k)
        self.capacity = int(oversampling) * self.k
        self.stride = 1
        self.kept: dict[int, object] = {}

    def wants(self, i: int) -> bool:
        """Whether item ``i`` is to be kept (then :meth:`add` it)."""
        return i % self.stride == 0

    def add(self, i: int, item, force: bool = False) -> None:
        """Keep item ``i`` (wanted, or any with ``force``: the stream's last item, kept without
        thinning); thin out when over capacity."""
        if not (force or self.wants(i)):
            raise ValueError(f"item {i} is off the stride {self.stride}")
        self.kept[i] = item
        if force:  # the stream's last item: nothing comes after it, no thinning
            return
        while len(self.kept) > self.capacity:
            self.stride *= 2
            self.kept = {j: v for j, v in self.kept.items() if j % self.stride == 0}

    def select(self, n: int) -> list[int]:
        """The kept indices shown for a stream of ``n`` items: the nearest kept one to each index
        of ``even_sample(n, k)`` (each kept index at most once), increasing."""
        cands = sorted(j for j in self.kept if j < n)
        chosen: list[int] = []
        for t in even_sample(n, self.k):
            free = [j for j in cands if j not in chosen]
            if not free:
                break
            chosen.append(min(free, key=lambda j: (abs(j - t), j)))
        return sorted(chosen)


# ---------------------------------------------------------------------------- titles and the PNG
def box_title(rec: dict) -> tuple[list[str], bool]:
    """A box panel's title from its record (``env.unwrapped.records[i]``): two lines (the box,
    its target cell and orientation; its placement error at release) and whether it is shown
    as not as planned."""
    x, y, z = (int(v) for v in rec["position"])
    bad = not rec.get("as_planned", False)
    first = f"box {rec['index']} -> cell ({x}, {y}, {z}) o{rec['orientation']}"
    if rec.get("invalid_action"):
        first += " (fallback)"
    if not rec.get("picked", True):
        return [first + "  NOT PICKED", str(rec.get("error", "the pick failed"))[:60]], True
    second = f"xy {1e3 * rec['error_xy_m']:.2f} mm, yaw {rec['error_yaw_deg']:.2f} deg"
    if bad:
        first += "  NOT AS PLANNED"
        second += f", tilt {rec.get('tilt_deg', float('nan')):.1f} deg"
    return [first, second], bad


def _font():
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=TITLE_FONT_PX)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def columns(n_boxes: int, n_finals: int = 2) -> int:
    """Panels per row of a storyboard of ``n_boxes`` box panels and ``n_finals`` final ones."""
    return min(COLUMNS, max(n_boxes, n_finals, 1))


def compose(panels: Sequence[Panel], finals: Sequence[Panel]):
    """The storyboard as a PIL image: ``panels`` in rows of :func:`columns`, then ``finals`` on
    a row of their own. Each cell is ``PANEL_W_PX x (TITLE_H_PX + PANEL_H_PX)`` pixels, its title
    on top; a smaller picture is centred in it, a larger one shrunk to fit."""
    from PIL import Image, ImageDraw

    cols = columns(len(panels), len(finals))
    rows = math.ceil(len(panels) / cols) + math.ceil(len(finals) / cols)
    cell_h = TITLE_H_PX + PANEL_H_PX
    sheet = Image.new("RGB", (cols * PANEL_W_PX, max(rows, 1) * cell_h), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    font = _font()
    cells = [(k // cols, k % cols) for k in range(len(panels))]
    first_final_row = math.ceil(len(panels) / cols)
    cells += [(first_final_row + k // cols, k % cols) for k in range(len(finals))]
    for (row, col), (lines, bad, img) in zip(cells, [*panels, *finals]):
        x0, y0 = col * PANEL_W_PX, row * cell_h
        bg, fg = TITLE_BAD if bad else TITLE_OK
        draw.rectangle([x0, y0, x0 + PANEL_W_PX - 1, y0 + TITLE_H_PX - 1], fill=bg)
        for j, line in enumerate(lines[:2]):
            draw.text((x0 + 4, y0 + 2 + j * (TITLE_H_PX // 2)), line, fill=fg, font=font)
        pic = Image.fromarray(np.ascontiguousarray(img[..., :3]).astype(np.uint8))
        if pic.width > PANEL_W_PX or pic.height > PANEL_H_PX:
            pic.thumbnail((PANEL_W_PX, PANEL_H_PX))
        at = (x0 + (PANEL_W_PX - pic.width) // 2, y0 + TITLE_H_PX + (PANEL_H_PX - pic.height) // 2)
        sheet.paste(pic, at)
    return sheet


# ---------------------------------------------------------------------------- cameras
def _pose_matrix(position, forward, up) -> np.ndarray:
    """A SAPIEN camera pose (4 x 4: its x axis forward, y left, z up) at ``position``."""
    f = np.asarray(forward, dtype=np.float64)
    f = f / np.linalg.norm(f)
    u = np.asarray(up, dtype=np.float64)
    left = np.cross(u, f)
    left /= np.linalg.norm(left)
    m = np.eye(4)
    m[:3, :3] = np.stack([f, left, np.cross(f, left)], axis=1)
    m[:3, 3] = position
    return m


def top_camera(origin_m, dims_cells, cell_m: float) -> dict:
    """The top-down camera over the container: ``pose`` (4 x 4), picture ``size_px`` (w, h), at
    the container's aspect, at most ``PANEL_W_PX x PANEL_H_PX``) and orthographic ``ortho``
    (near, far, left, right, bottom, top; metres). Its picture covers exactly the cell grid:
    world +x to the right, +y up; cell ``(i, j)`` is pixels ``i * px_per_cell`` .. in x and
    ``(W - j - 1) * px_per_cell`` .. in y, ``px_per_cell = size_px[0] / L``."""
    o = np.asarray(origin_m, dtype=np.float64)
    L, W, H = (int(v) for v in dims_cells)
    lx, ly, wall_top = L * cell_m, W * cell_m, o[2] + H * cell_m
    scale = min(PANEL_W_PX / L, PANEL_H_PX / W)
    size = (max(1, round(L * scale)), max(1, round(W * scale)))
    pose = _pose_matrix([o[0] + lx / 2, o[1] + ly / 2, wall_top + TOP_CAMERA_ABOVE_M], (0, 0, -1), (0, 1, 0))
    near = TOP_CAMERA_ABOVE_M - TOP_NEAR_ABOVE_WALL_M
    far = TOP_CAMERA_ABOVE_M + H * cell_m + 0.01  # a centimetre below the floor's top face
    return {"pose": pose, "size_px": size, "ortho": (near, far, -lx / 2, lx / 2, -ly / 2, ly / 2)}


def oblique_camera(origin_m, dims_cells, cell_m: float) -> dict:
    """The oblique close-up: ``pose`` (4 x 4), ``size_px`` (:data:`PANEL_W_PX` x
    :data:`PANEL_H_PX`), ``fovy_rad``, ``near_m``, ``far_m``. It looks at the container from
    :data:`OBLIQUE_AZIMUTH_DEG` / :data:`OBLIQUE_ELEVATION_DEG`, from just far enough that the
    container and :data:`OBLIQUE_ABOVE_WALL_M` above its walls fit the picture (with
    :data:`OBLIQUE_MARGIN`), centred."""
    o = np.asarray(origin_m, dtype=np.float64)
    ext = np.array([v * cell_m for v in dims_cells], dtype=np.float64)
    ext[2] += OBLIQUE_ABOVE_WALL_M
    corners = o + np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) * ext
    target = o + ext / 2
    az, el = math.radians(OBLIQUE_AZIMUTH_DEG), math.radians(OBLIQUE_ELEVATION_DEG)
    towards_camera = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    m = _pose_matrix(target, -towards_camera, (0, 0, 1))
    fwd, left, up = m[:3, 0], m[:3, 1], m[:3, 2]
    tan_y = math.tan(OBLIQUE_FOVY_RAD / 2) * (1 - OBLIQUE_MARGIN)
    tan_x = tan_y * PANEL_W_PX / PANEL_H_PX
    q = corners - target
    shift = np.zeros(2)  # of the camera along left and up, metres: centres the framed box
    for _ in range(OBLIQUE_CENTRING_STEPS):
        # a corner q (from the target) is at depth q.fwd + d from a camera d behind the target
        # and shifted by `shift`: it is in the picture when |q.left - shift[0]| <= tan_x * depth
        # and |q.up - shift[1]| <= tan_y * depth
        h, v = q @ left - shift[0], q @ up - shift[1]
        d = float(np.max(np.maximum(np.abs(h) / tan_x, np.abs(v) / tan_y) - q @ fwd))
        depth = q @ fwd + d
        # moving the camera by s sideways moves a point at depth z by -s / z in the picture
        u, w = h / depth, v / depth
        shift += d * np.array([u.max() + u.min(), w.max() + w.min()]) / 2
    m[:3, 3] = target - d * fwd + shift[0] * left + shift[1] * up
    return {
        "pose": m,
        "size_px": (PANEL_W_PX, PANEL_H_PX),
        "fovy_rad": OBLIQUE_FOVY_RAD,
        "near_m": 0.05,
        "far_m": d + float(np.linalg.norm(ext)) + 1.0,
    }


def project_px(cam: dict, points_m) -> np.ndarray:
    """Picture coordinates (column, row; pixels, from the top-left corner) of world points
    ``(n, 3)`` in the camera ``cam`` of :func:`top_camera` or :func:`oblique_camera`."""
    m = cam["pose"]
    rel = (np.asarray(points_m, dtype=np.float64).reshape(-1, 3) - m[:3, 3]) @ m[:3, :3]  # fwd, left, up
    w, h = cam["size_px"]
    if "ortho" in cam:
        _, _, left, right, bottom, top = cam["ortho"]
        return np.stack([(-rel[:, 1] - left) / (right - left) * w, (top - rel[:, 2]) / (top - bottom) * h], 1)
    f = h / 2 / math.tan(cam["fovy_rad"] / 2)  # square pixels
    return np.stack([w / 2 - f * rel[:, 1] / rel[:, 0], h / 2 - f * rel[:, 2] / rel[:, 0]], 1)


def mark(img: np.ndarray, at_px) -> np.ndarray:
    """A copy of ``img`` with a :data:`MARK_RGB` ring around pixel ``at_px`` (column, row)."""
    from PIL import Image, ImageDraw

    pic = Image.fromarray(np.ascontiguousarray(img[..., :3]))
    x, y, r = float(at_px[0]), float(at_px[1]), MARK_RADIUS_PX
    ImageDraw.Draw(pic).ellipse([x - r, y - r, x + r, y + r], outline=MARK_RGB, width=MARK_WIDTH_PX)
    return np.asarray(pic)


# ---------------------------------------------------------------------------- the storyboard
class Storyboard:
    """The storyboard of one episode of ``env`` (a ``BinPackSuction-v1`` env on the CPU
    backend, after its ``reset``): ``capture()`` after each step, ``finish()`` and
    ``write(path)`` at the end, ``close()`` to take its cameras out of the scene (see the module
    docstring). One episode: after the next ``reset`` make a new one (and close this one)."""

    def __init__(self, env, boxes: int = DEFAULT_BOXES, oversampling: int = SAMPLE_OVERSAMPLING):
        import sapien

        if int(boxes) < 1:
            raise ValueError(f"a storyboard shows at least 1 box, got {boxes}")
        self.env = env.unwrapped
        if getattr(self.env.scene, "gpu_sim_enabled", False):
            raise ValueError("the storyboard renders the CPU scene: make the env with sim_backend='cpu'")
        self.sample = StrideSample(int(boxes), oversampling)
        self.seconds = 0.0  # wall time spent on pictures
        self._last: tuple[int, dict, int] | None = None  # (record position, record, control steps)
        self.boxes: list[Panel] = []  # the panels shown and the sheet: made by finish()
        self.finals: list[Panel] = []
        self.sheet = None
        self._scene = self.env.scene.sub_scenes[0]
        u = self.env
        dims = u.container_spec.container_dims
        #: the cameras' settings (:func:`top_camera`, :func:`oblique_camera`) and components
        self.specs = {
            "top": top_camera(u.container_origin_m, dims, u.cell_size_m),
            "oblique": oblique_camera(u.container_origin_m, dims, u.cell_size_m),
        }
        self.cameras: dict = {}
        self.top_px_per_cell = self.specs["top"]["size_px"][0] / dims[0]
        self._entities = []
        for name, spec in self.specs.items():
            cam = sapien.render.RenderCameraComponent(*spec["size_px"])
            ent = sapien.Entity()
            ent.set_name(f"tibin_storyboard_{name}")
            ent.add_component(cam)
            ent.set_pose(sapien.Pose(spec["pose"].astype(np.float32)))
            self._scene.add_entity(ent)  # the camera's parameters take only once it is in a scene
            if "ortho" in spec:
                cam.set_orthographic_parameters(*spec["ortho"])
            else:
                cam.set_fovy(spec["fovy_rad"], compute_x=True)
                cam.near, cam.far = spec["near_m"], spec["far_m"]
            self._entities.append(ent)
            self.cameras[name] = cam

    def _picture(self, cam) -> np.ndarray:
        t0 = time.perf_counter()
        self._scene.update_render()
        cam.take_picture()
        img = np.asarray(cam.get_picture("Color"))[..., :3]
        if img.dtype != np.uint8:
            img = (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
        self.seconds += time.perf_counter() - t0
        return img

    def capture(self) -> bool:
        """After ``env.step(action)``: picture the bin for the box just placed
        (``records[-1]``) if the sample wants it; True when a picture was taken. Call it once
        per placed box (a step that placed nothing, such as ``close_bin()``, is ignored)."""
        recs = self.env.records
        if not recs or (self._last is not None and self._last[0] == len(recs) - 1):
            return False
        i, rec = len(recs) - 1, recs[-1]
        self._last = (i, rec, self.env.motion.control_steps)
        if not self.sample.wants(i):
            return False
        self.sample.add(i, self._box_panel(rec))
        return True

    def _box_panel(self, rec: dict) -> Panel:
        """The oblique picture now, titled for ``rec``, its box's planned top-face centre ringed."""
        lines, bad = box_title(rec)
        img = self._picture(self.cameras["oblique"])
        if "planned_center_m" in rec:
            top = np.asarray(rec["planned_center_m"], dtype=np.float64) + [0, 0, rec["true_size_m"][2] / 2]
            img = mark(img, project_px(self.specs["oblique"], top)[0])
        return lines, bad, img

    def _final_panels(self, out_of_tolerance: Iterable[int] | None) -> list[Panel]:
        """The two final panels: the bin from above (the planned footprints of the boxes
        ``out_of_tolerance``, box indices, outlined in red) and from the oblique camera."""
        recs = self.env.records
        bad = sorted({int(b) for b in out_of_tolerance or ()})
        top = self._picture(self.cameras["top"]).copy()
        W = self.env.container_spec.container_dims[1]
        s = self.top_px_per_cell
        by_index = {int(r["index"]): r for r in recs}
        for b in bad:
            r = by_index.get(b)
            if r is None:
                continue
            (x, y, _), (a, w, _) = r["position"], r["size"]
            x0, x1 = round(x * s), min(top.shape[1], round((x + a) * s)) - 1
            y0, y1 = round((W - y - w) * s), min(top.shape[0], round((W - y) * s)) - 1
            for t in range(BAD_OUTLINE_PX):
                top[y0 + t, x0 : x1 + 1] = top[y1 - t, x0 : x1 + 1] = BAD_OUTLINE
                top[y0 : y1 + 1, x0 + t] = top[y0 : y1 + 1, x1 - t] = BAD_OUTLINE
        head = f"final bin from above: {len(recs)} boxes"
        if bad:
            second = f"out of tolerance at the end: {bad}"
        elif out_of_tolerance is not None:
            second = "all within tolerance at the end"
        else:  # not told: what the records say
            second = f"{sum(1 for r in recs if r.get('as_planned'))} as planned at release"
        side = self._picture(self.cameras["oblique"])
        return [([head, second], bool(bad), top), (["final bin, oblique", ""], bool(bad), side)]

    def _box_panels(self) -> list[Panel]:
        """The box panels shown, in episode order; pictures the last box now if its step was
        not pictured and nothing has moved since (see the module docstring)."""
        n = len(self.env.records)
        if self._last is not None:
            i, rec, steps = self._last
            if i == n - 1 and i not in self.sample.kept and steps == self.env.motion.control_steps:
                self.sample.add(i, self._box_panel(rec), force=True)
        return [self.sample.kept[i] for i in self.sample.select(n)]

    def finish(self, out_of_tolerance: Iterable[int] | None = None) -> None:
        """At the end of the episode: take the last pictures (the last box if it was not
        pictured, the two final panels) and lay the storyboard out. ``out_of_tolerance``: the
        indices of the boxes out of tolerance at the end (the final panels' titles red, their
        planned footprints outlined on the top-down one); None: not known (the final title
        counts the records' boxes as planned at release). :meth:`write` calls it when it was
        not called."""
        self.boxes = self._box_panels()
        self.finals = self._final_panels(out_of_tolerance)
        self.sheet = compose(self.boxes, self.finals)

    def write(self, path: str | Path) -> Path:
        """Write the storyboard PNG to ``path`` (atomically: a temporary file in the same
        folder, then renamed) with its layout in the text chunk :data:`PNG_KEY`. Returns
        ``path``."""
        from PIL.PngImagePlugin import PngInfo

        from tibin._io import atomic_write

        if self.sheet is None:
            self.finish()
        layout = {
            "columns": columns(len(self.boxes), len(self.finals)),
            "panel_px": [PANEL_W_PX, TITLE_H_PX + PANEL_H_PX],
            "title_px": TITLE_H_PX,
            "boxes": [lines for lines, _, _ in self.boxes],
            "finals": [lines for lines, _, _ in self.finals],
            "stride": self.sample.stride,
        }
        meta = PngInfo()
        meta.add_text(PNG_KEY, json.dumps(layout))
        return atomic_write(path, lambda tmp: self.sheet.save(tmp, format="PNG", pnginfo=meta))

    def close(self) -> None:
        """Take the storyboard's cameras out of the scene."""
        for ent in self._entities:
            if ent.scene is not None:
                self._scene.remove_entity(ent)
        self._entities = []
