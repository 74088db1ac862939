"""The pick camera's yaw estimate (``perception._min_area_yaw``) on synthetic top faces: the
pixel centres of a rectangle at a random yaw and sub-pixel offset, as the camera sees them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tibin.maniskill_task.perception import _min_area_yaw


def _max_yaw_error_deg(lx: float, ly: float, pitch: float, n: int = 300, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    worst = 0.0
    grid = np.arange(-0.04, 0.04, pitch)
    for _ in range(n):
        yaw = rng.uniform(-math.pi / 4, math.pi / 4)
        off = rng.uniform(0.0, pitch, size=2)
        X, Y = np.meshgrid(grid + off[0], grid + off[1])
        p = np.stack([X.ravel(), Y.ravel()], axis=1)
        c, s = math.cos(yaw), math.sin(yaw)
        u, v = p[:, 0] * c + p[:, 1] * s, -p[:, 0] * s + p[:, 1] * c
        est, _, _ = _min_area_yaw(p[(np.abs(u) <= lx / 2) & (np.abs(v) <= ly / 2)])
        d = (math.degrees(est - yaw) + 45.0) % 90.0 - 45.0
        worst = max(worst, abs(d))
    return worst


def test_the_pick_camera_sees_a_small_box_s_yaw_within_2_deg():
    """At 192 px (1 mm per pixel) a 17 x 27 mm top face (a 2 x 3 cell box) was measured 5.5 deg
    off and placed out of the 5 deg tolerance (paper-m1 seed 3 under stable, box 200); at the
    default resolution the estimate of such a face stays within 2 deg, at half of it not."""
    task = pytest.importorskip("tibin.maniskill_task.bin_pack_suction", exc_type=ImportError)
    depth_m = task.PICK_CAMERA_HEIGHT_M - 0.05  # the top face of a 5 cm box
    pitch = 2 * math.tan(task.PICK_CAMERA_FOV / 2) / task.PICK_CAMERA_PX * depth_m
    face = (0.017, 0.027)  # 2 x 3 cells at 1 cm, less the 3 mm clearance
    assert _max_yaw_error_deg(*face, pitch) < 2.0
    assert _max_yaw_error_deg(*face, 2 * pitch) > 2.5  # the old 192 px camera
