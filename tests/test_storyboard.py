"""The robot episode's storyboard (tibin.maniskill_task.storyboard): which boxes, titles, layout,
cameras, and the runner's storyboard.png.

The sampling, titles, layout and camera geometry are pure and run everywhere (Pillow comes with
matplotlib); the tests that render need SAPIEN and ManiSkill (``pip install 'tibin[robot]'``)
and are skipped without them: one 4-box episode with fixed actions (about 15 s on the CPU) and
one 4-box run of ``scripts/run_maniskill.py``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _runner_script import load_runner
from PIL import Image

from tibin.maniskill_task import storyboard as sb

ROOT = Path(__file__).resolve().parents[1]
#: the default container, origin and cell of BinPackSuction-v1
DIMS, ORIGIN_M, CELL_M = (40, 30, 20), (0.22, -0.23, 0.01), 0.01


_runner = load_runner


def _record(index=3, as_planned=True, picked=True, **kw):
    rec = {
        "index": index,
        "position": [10, 4, 2],
        "orientation": 1,
        "error_xy_m": 0.00042,
        "error_yaw_deg": 0.81,
        "tilt_deg": 7.5,
        "as_planned": as_planned,
        "picked": picked,
    }
    return {**rec, **kw}


# ---------------------------------------------------------------------------- pure
def test_even_sample_spreads_k_of_n_with_the_first_and_the_last():
    assert sb.even_sample(0, 3) == [] and sb.even_sample(5, 12) == [0, 1, 2, 3, 4]
    assert sb.even_sample(10, 4) == [0, 3, 6, 9] and sb.even_sample(7, 1) == [6]
    for n in range(2, 60):
        for k in range(2, n):
            s = sb.even_sample(n, k)
            assert len(s) == k and s[0] == 0 and s[-1] == n - 1 and s == sorted(set(s)), (n, k)
            gaps = np.diff(s)
            assert gaps.max() - gaps.min() <= 1, (n, k, s)  # as even as whole indices allow
    with pytest.raises(ValueError):
        sb.even_sample(5, 0)


def test_stride_sample_keeps_an_even_sample_of_a_stream_of_unknown_length():
    """Each shown index is within half a stride (under a quarter of the sample's spacing) of
    its even place, the first and the last always shown, all of them while they fit; few
    pictures are taken and few held."""
    k = 5
    for n in range(1, 700, 7):
        s = sb.StrideSample(k)
        taken = 0
        for i in range(n):
            if s.wants(i):
                s.add(i, f"picture {i}")
                taken += 1
            assert len(s.kept) <= s.capacity
        if n - 1 not in s.kept:  # the last box: pictured at the end (Storyboard.finish)
            s.add(n - 1, "last", force=True)
        shown = s.select(n)
        even = sb.even_sample(n, k)
        assert len(shown) == len(even) == min(n, k) and shown == sorted(set(shown)), n
        assert shown[0] == 0 and shown[-1] == n - 1
        assert max(abs(a - b) for a, b in zip(shown, even)) <= s.stride / 2, (n, shown, even)
        if n > k:
            assert max(abs(a - b) for a, b in zip(shown, even)) < (n - 1) / (k - 1) / 4
        if n <= s.capacity:
            assert s.stride == 1 and taken == n
        assert taken <= s.capacity * (1 + math.log2(max(1, n / s.capacity)))
    with pytest.raises(ValueError, match="off the stride"):
        s.add(1, "x")  # the stride is > 1 by now


def test_a_box_title_has_the_target_cell_and_the_errors_and_is_red_when_not_as_planned():
    lines, bad = sb.box_title(_record())
    assert lines == ["box 3 -> cell (10, 4, 2) o1", "xy 0.42 mm, yaw 0.81 deg"] and not bad
    lines, bad = sb.box_title(_record(as_planned=False, invalid_action=True))
    assert bad and "NOT AS PLANNED" in lines[0] and "(fallback)" in lines[0] and "tilt 7.5 deg" in lines[1]
    lines, bad = sb.box_title(_record(as_planned=False, picked=False, error="cup not on the box top"))
    assert bad and "NOT PICKED" in lines[0] and lines[1] == "cup not on the box top"


def test_compose_lays_the_panels_out_in_rows_then_the_final_row():
    pic = np.full((sb.PANEL_H_PX, sb.PANEL_W_PX, 3), 90, dtype=np.uint8)
    small = np.full((100, 200, 3), 90, dtype=np.uint8)  # centred in its cell
    panels = [(["box 0", "ok"], False, pic)] * 4 + [(["box 9", "bad"], True, small)]
    sheet = sb.compose(panels, [(["above", ""], False, pic), (["oblique", ""], False, pic)])
    cell_h = sb.TITLE_H_PX + sb.PANEL_H_PX
    assert sheet.size == (4 * sb.PANEL_W_PX, 3 * cell_h)  # two rows of boxes, one of finals
    a = np.asarray(sheet)
    assert tuple(a[2, sb.PANEL_W_PX - 3]) == sb.TITLE_OK[0]  # an as-planned title
    assert tuple(a[cell_h + 2, sb.PANEL_W_PX - 3]) == sb.TITLE_BAD[0]  # row 2, column 1: red
    assert tuple(a[cell_h + sb.TITLE_H_PX + cell_h // 2 - 20, sb.PANEL_W_PX // 2]) == (90, 90, 90)
    assert tuple(a[cell_h + sb.TITLE_H_PX + 5, 5]) == (255, 255, 255)  # around the small picture
    assert sb.compose([], [(["a", ""], False, pic)] * 2).size == (2 * sb.PANEL_W_PX, cell_h)


def _project(cam: dict, points_m: np.ndarray) -> np.ndarray:
    """Pixel (column, row) of world points in a camera of top_camera / oblique_camera."""
    m = cam["pose"]
    rel = (points_m - m[:3, 3]) @ m[:3, :3]  # forward, left, up
    w, h = cam["size_px"]
    if "ortho" in cam:
        _, _, left, right, bottom, top = cam["ortho"]
        return np.stack([(-rel[:, 1] - left) / (right - left) * w, (top - rel[:, 2]) / (top - bottom) * h], 1)
    f = h / 2 / math.tan(cam["fovy_rad"] / 2)
    return np.stack([w / 2 - f * rel[:, 1] / rel[:, 0], h / 2 - f * rel[:, 2] / rel[:, 0]], 1)


def _corners(origin_m, ext_m) -> np.ndarray:
    unit = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.asarray(origin_m) + unit * ext_m


def test_the_top_camera_covers_exactly_the_container_and_the_oblique_one_frames_it():
    top = sb.top_camera(ORIGIN_M, DIMS, CELL_M)
    assert top["size_px"] == (400, 300) and np.allclose(top["pose"][:3, 0], [0, 0, -1])
    ext = np.array(DIMS) * CELL_M
    px = _project(top, _corners(ORIGIN_M, ext))  # every corner, floor and wall top
    assert np.allclose(np.sort(np.unique(px[:, 0].round(6))), [0, 400]), px
    assert np.allclose(np.sort(np.unique(px[:, 1].round(6))), [0, 300]), px
    o = np.asarray(ORIGIN_M)
    cell = _project(top, np.array([o + [(3 + 0.5) * CELL_M, (5 + 0.5) * CELL_M, 0.0]]))[0]
    assert np.allclose(cell, [35, 300 - 55])  # cell (3, 5): x to the right, y up, 10 px a cell
    near, far = top["ortho"][:2]
    wall_top = o[2] + ext[2]
    z_cam = top["pose"][2, 3]
    assert z_cam - near == pytest.approx(wall_top + sb.TOP_NEAR_ABOVE_WALL_M)  # the arm is cut away
    assert z_cam - far < o[2]  # the floor is seen
    assert sb.top_camera(ORIGIN_M, (60, 20, 20), CELL_M)["size_px"] == (400, 133)  # the bin's aspect
    side = sb.oblique_camera(ORIGIN_M, DIMS, CELL_M)
    ext[2] += sb.OBLIQUE_ABOVE_WALL_M
    px = _project(side, _corners(ORIGIN_M, ext))
    w, h = side["size_px"]
    assert px[:, 0].min() > 0 and px[:, 0].max() < w and px[:, 1].min() > 0 and px[:, 1].max() < h
    assert px[:, 1].min() < 0.05 * h and px[:, 1].max() > 0.95 * h  # a close-up: it fills the height
    assert abs(px[:, 0].min() + px[:, 0].max() - w) < 1 and abs(px[:, 1].min() + px[:, 1].max() - h) < 1
    pts = _corners(ORIGIN_M, ext)
    assert np.allclose(sb.project_px(side, pts), px) and np.allclose(
        sb.project_px(top, pts), _project(top, pts)
    )


def test_mark_rings_a_pixel():
    img = np.zeros((60, 80, 3), dtype=np.uint8)
    out = sb.mark(img, (40, 30))
    ring = np.all(out == sb.MARK_RGB, axis=2)
    ys, xs = np.nonzero(ring)
    assert img.sum() == 0 and ring.sum() > 20 and tuple(out[30, 40]) == (0, 0, 0)  # a copy; hollow
    assert abs(xs.mean() - 40) < 0.6 and abs(ys.mean() - 30) < 0.6
    assert np.hypot(xs - 40, ys - 30).max() <= sb.MARK_RADIUS_PX + 1


@pytest.mark.parametrize("value", ["0", "-3"])
def test_the_runner_refuses_a_bad_storyboard_boxes(value, tmp_path, capsys):
    rc = _runner().main(["--storyboard-boxes", value, "--out", str(tmp_path / "run")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0] == f"run_maniskill: error: --storyboard-boxes must be >= 1, got {value}"


# ---------------------------------------------------------------------------- rendered
@pytest.fixture(scope="module")
def sim():
    """gymnasium with BinPackSuction-v1 registered, or a skip without SAPIEN / ManiSkill."""
    pytest.importorskip("sapien")
    pytest.importorskip("mani_skill")
    import gymnasium as gym

    import tibin.maniskill_task  # noqa: F401

    return gym


#: four boxes on the floor of the 40 x 30 bin at fixed cells (orientation 0): (size, action)
PLACED = [([4, 4, 4], [0, 0, 0]), ([6, 5, 3], [10, 0, 0]), ([3, 3, 5], [20, 10, 0]), ([5, 4, 2], [30, 20, 0])]


def _layout(path: Path) -> dict:
    with Image.open(path) as im:
        return json.loads(im.text[sb.PNG_KEY])


def test_a_storyboard_of_a_four_box_episode(sim, tmp_path):
    """Two boxes shown of four (one kept picture per box shown: the stride doubles at the third
    box and the last one is pictured by finish()); the top-down panel shows every box on its
    cells and outlines the box knocked out of place in red; close() takes the cameras away."""
    env = sim.make(
        "BinPackSuction-v1",
        items=[s for s, _ in PLACED],
        num_boxes=len(PLACED),
        obs_mode="state_dict",
        sim_backend="cpu",
        render_backend="cpu",
    )
    try:
        u = env.unwrapped
        env.reset(seed=0)
        board = sb.Storyboard(env, boxes=2, oversampling=1)
        n_entities = len(u.scene.sub_scenes[0].entities)
        # the pictures are where project_px says (SAPIEN's own camera matrices, OpenGL axes)
        p = np.array([0.3, -0.1, 0.05])
        for name, cam in board.cameras.items():
            spec = board.specs[name]
            q = np.linalg.inv(np.asarray(cam.get_model_matrix(), dtype=np.float64)) @ [*p, 1.0]
            if name == "top":  # orthographic: no division by depth
                _, _, left, right, bottom, top = spec["ortho"]
                w, h = spec["size_px"]
                got = [(q[0] - left) / (right - left) * w, (top - q[1]) / (top - bottom) * h]
            else:
                k = np.asarray(cam.get_intrinsic_matrix(), dtype=np.float64)
                got = [k[0, 0] * q[0] / -q[2] + k[0, 2], k[1, 1] * -q[1] / -q[2] + k[1, 2]]
            assert np.allclose(got, sb.project_px(spec, p)[0], atol=0.5), (name, got)
        taken = []
        for _, action in PLACED:
            env.step(action)
            taken.append(board.capture())
            assert not board.capture()  # once per box
        assert [r["position"][:2] for r in u.records] == [a[:2] for _, a in PLACED]
        assert taken == [True, True, True, False] and board.sample.stride == 2
        first = u.records[0]["actor"]
        pose = first.pose.sp
        pose.set_p(pose.p + [0.0, 0.02, 0.0])  # box 0 is 2 cm off its planned place now
        first.set_pose(pose)
        board.finish(out_of_tolerance=[0])
        out = board.write(tmp_path / "sub" / "storyboard.png")
        board.close()
        records, oblique = list(u.records), board.specs["oblique"]
        assert len(u.scene.sub_scenes[0].entities) == n_entities - 2
    finally:
        env.close()
    assert out.is_file() and not list(out.parent.glob("*.tmp"))
    layout = _layout(out)
    cell_h = sb.TITLE_H_PX + sb.PANEL_H_PX
    with Image.open(out) as im:
        assert im.size == (2 * sb.PANEL_W_PX, 2 * cell_h)  # two box panels, two final ones
        a = np.asarray(im.convert("RGB")).astype(int)
    assert [t[0] for t in layout["boxes"]] == ["box 0 -> cell (0, 0, 0) o0", "box 3 -> cell (30, 20, 0) o0"]
    for col, rec in ((0, records[0]), (1, records[3])):  # each placed box ringed on its panel
        c, r = sb.project_px(oblique, np.add(rec["planned_center_m"], [0, 0, rec["true_size_m"][2] / 2]))[0]
        x0, y0 = round(c) + col * sb.PANEL_W_PX, round(r) + sb.TITLE_H_PX
        near = a[y0 - 9 : y0 + 10, x0 - 9 : x0 + 10]
        assert np.all(near == sb.MARK_RGB, axis=2).sum() > 20, (col, c, r)
    assert layout["finals"][0] == ["final bin from above: 4 boxes", "out of tolerance at the end: [0]"]
    top = a[cell_h + sb.TITLE_H_PX :, : sb.PANEL_W_PX]  # the final bin from above, 10 px a cell
    assert tuple(a[cell_h + 2, 2]) == sb.TITLE_BAD[0]

    def cells(x0, x1, y0, y1):  # pixels of cells [x0, x1) x [y0, y1), 1 px inside
        return top[300 - 10 * y1 + 1 : 300 - 10 * y0 - 1, 10 * x0 + 1 : 10 * x1 - 1].reshape(-1, 3)

    floor = cells(15, 19, 20, 28)  # nothing there
    assert floor.std(0).max() < 3 and floor[0, 0] > floor[0, 2] + 20  # the bin's brown floor, even
    floor_rgb = floor.mean(0)
    for k, (size, (x, y, _)) in enumerate(PLACED[1:], start=1):
        inside = cells(x, x + size[0], y, y + size[1])  # the 3 mm clearance is 1.5 px each side
        differs = np.abs(inside - floor_rgb).max(1) > 12
        assert differs.mean() > 0.9, (k, inside.mean(0), floor_rgb)
    # box 0 moved 2 cm in +y: its old cells (0..4) x (0..2) are floor, its planned footprint red
    assert (np.abs(cells(0, 4, 0, 2) - floor_rgb).max(1) < 12).mean() > 0.8
    assert tuple(top[299, 20]) == tuple(top[260, 20]) == tuple(top[280, 0]) == sb.BAD_OUTLINE


def test_the_runner_writes_an_even_sample_and_the_final_panels(sim, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--boxes", "4", "--storyboard-boxes", "3", "--no-video", "--quiet", "--out", str(out)]
    rc = _runner().main(argv)
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert cap.out.strip().splitlines()[-1].endswith("results.json, storyboard.png")
    data = json.loads((out / "results.json").read_text())
    assert data["summary"]["picture_s"] > 0
    layout = _layout(out / "storyboard.png")
    with Image.open(out / "storyboard.png") as im:
        assert im.size == (3 * sb.PANEL_W_PX, 2 * (sb.TITLE_H_PX + sb.PANEL_H_PX))
    want = []
    for b in (data["boxes"][i] for i in sb.even_sample(4, 3)):  # boxes 0, 2 and 3
        x, y, z = b["position"]
        want.append(
            [
                f"box {b['index']} -> cell ({x}, {y}, {z}) o{b['orientation']}",
                f"xy {1e3 * b['error_xy_m']:.2f} mm, yaw {b['error_yaw_deg']:.2f} deg",
            ]
        )
    assert layout["boxes"] == want
    assert layout["finals"] == [
        ["final bin from above: 4 boxes", "all within tolerance at the end"],
        ["final bin, oblique", ""],
    ]
    assert not list(out.glob("*.tmp"))
