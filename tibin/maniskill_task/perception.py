"""Box size and pose from a downward RGB-D camera: top-face points in world frame -> cells.

Input: the pick camera's position image (camera-frame ``x, y, z`` per pixel, OpenGL convention:
``-z`` forward; ManiSkill's ``minimal`` shader stores it in integer millimetres), its actor-level
segmentation, the camera's model matrix (camera to world, OpenGL) and the segmentation id of
the box (its ``per_scene_id``: boxes are spawned after the first reset, so
``env.segmentation_id_map`` does not know them).

Method (:func:`estimate_box`)
    0. Given as an image ``(H, W, 3)``, each pixel's camera-frame ``x, y`` are recomputed from
       its ray (the pinhole through the pixel centre) and its depth: the shader stores ``x, y``
       in whole millimetres (truncated, up to 1 mm off), which limits the footprint's yaw to
       what 1 mm pixels give whatever the resolution; the ray is exact.
    1. The box's pixels are lifted to world points; the *top face* is the points within
       ``top_band_m`` (default 3 mm) of their highest median-filtered height (the box's sides are
       nearly invisible from straight above, but a perspective camera sees a sliver of them).
    2. Height = top-face mean ``z`` minus the surface the box stands on (``surface_z_m``).
    3. The footprint is the minimum-area rectangle around the top-face ``x, y`` points, searched
       over yaws in ``[-45, 45)`` degrees (0.5 degree grid, then 0.02 degree refinement): unlike
       principal axes this also works for square boxes. Point extents are those of pixel
       *centres*, so one pixel pitch at the top face's depth is added to each side length.
    4. Yaw is reported in ``[-45, 45)`` degrees with sides ``(x_side, y_side)`` along the box's
       rotated ``x`` and ``y`` axes; cells are ``max(1, round((side + clearance_m) / cell_size_m))``
       for ``x`` and ``y`` (``clearance_m``: how much narrower than its cells a box is, the task's
       clearance, so that a measurement error of either sign up to half a cell rounds right)
       and ``max(1, round(height / cell_size_m))``.

Accuracy at the default pick camera (384 x 384 px, 0.5 m above the pad, about 0.5 mm per pixel,
1 mm depth steps), measured over the 1,884 boxes of four full robot bins (docs/robot.md): side
lengths within 1 mm (mean 0.45 mm), boxes placed within 0.9 mm of their targets (mean 0.03 mm),
yaw 0.04 deg off on average; on a 2 x 3 cell top face (17 x 27 mm, the smallest of
``paper-m1``) within 0.5 deg over 60 random poses (``tests/test_maniskill_task.py`` checks a
4 x 3 face).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BoxEstimate", "PerceptionError", "estimate_box", "lift_points", "pixel_rays"]


class PerceptionError(RuntimeError):
    """The camera does not see the box well enough to measure it."""


@dataclass
class BoxEstimate:
    """A measured box: sizes in metres and cells, top-face centre (world, m), yaw (rad)."""

    size_m: np.ndarray  # (3,) x_side, y_side, height
    cells: np.ndarray  # (3,) int
    top_center_m: np.ndarray  # (3,) world
    yaw_rad: float  # in [-pi/4, pi/4)
    num_points: int

    @property
    def center_m(self) -> np.ndarray:
        c = self.top_center_m.copy()
        c[2] -= self.size_m[2] / 2
        return c


def pixel_rays(shape: tuple[int, int], pixel_pitch_per_m: float) -> np.ndarray:
    """``(H, W, 2)``: ``x / depth`` and ``y / depth`` of each pixel centre's ray in the camera frame
    (OpenGL: ``x`` right, ``y`` up, row 0 at the top, the optical axis through the image centre),
    for square pixels of ``pixel_pitch_per_m`` (pixel size per metre of depth)."""
    h, w = shape
    cols = (np.arange(w) + 0.5 - w / 2) * pixel_pitch_per_m
    rows = (h / 2 - (np.arange(h) + 0.5)) * pixel_pitch_per_m
    return np.stack(np.broadcast_arrays(cols[None, :], rows[:, None]), axis=-1)


def lift_points(position_cam: np.ndarray, cam2world_gl: np.ndarray) -> np.ndarray:
    """``(N, 3)`` camera-frame (OpenGL) points -> world points."""
    p = np.asarray(position_cam, dtype=np.float64)
    return p @ cam2world_gl[:3, :3].T + cam2world_gl[:3, 3]


def _min_area_yaw(xy: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Yaw in [-pi/4, pi/4) of the minimum-area rectangle, its extents and centre (world xy)."""
    centred = xy - xy.mean(axis=0)

    def extents(angles: np.ndarray) -> np.ndarray:
        c, s = np.cos(angles), np.sin(angles)
        u = centred[:, 0:1] * c + centred[:, 1:2] * s  # along the rotated x axis
        v = -centred[:, 0:1] * s + centred[:, 1:2] * c
        return np.stack([u.max(0) - u.min(0), v.max(0) - v.min(0)], axis=1)

    grid = np.deg2rad(np.arange(-45.0, 45.0, 0.5))
    e = extents(grid)
    best = grid[int(np.argmin(e[:, 0] * e[:, 1]))]
    fine = best + np.deg2rad(np.arange(-0.5, 0.5001, 0.02))
    e = extents(fine)
    k = int(np.argmin(e[:, 0] * e[:, 1]))
    yaw = float(fine[k])
    yaw = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
    c, s = math.cos(yaw), math.sin(yaw)
    u = centred[:, 0] * c + centred[:, 1] * s
    v = -centred[:, 0] * s + centred[:, 1] * c
    mid_u = 0.5 * (u.max() + u.min())
    mid_v = 0.5 * (v.max() + v.min())
    centre = xy.mean(axis=0) + np.array([mid_u * c - mid_v * s, mid_u * s + mid_v * c])
    return yaw, np.array([u.max() - u.min(), v.max() - v.min()]), centre


def estimate_box(
    position_cam: np.ndarray,
    segmentation: np.ndarray,
    cam2world_gl: np.ndarray,
    box_id: int,
    surface_z_m: float,
    cell_size_m: float,
    pixel_pitch_per_m: float,
    top_band_m: float = 0.003,
    min_points: int = 20,
    clearance_m: float = 0.0,
) -> BoxEstimate:
    """Measure the box ``box_id`` (module docstring). ``position_cam``: the position image
    ``(H, W, 3)`` (or already flat points ``(N, 3)``, used as they are); ``pixel_pitch_per_m``:
    pixel size per metre of depth (``2 tan(fov / 2) / pixels``)."""
    pos = np.asarray(position_cam, dtype=np.float64)
    if pos.ndim == 3:  # an image: x, y from each pixel's ray and its depth (step 0)
        depth = -pos[..., 2:3]
        pos = np.concatenate([pixel_rays(pos.shape[:2], pixel_pitch_per_m) * depth, pos[..., 2:3]], axis=-1)
    pos = pos.reshape(-1, 3)
    seg = np.asarray(segmentation).reshape(-1)
    mask = seg == int(box_id)
    if int(mask.sum()) < min_points:
        raise PerceptionError(
            f"the pick camera sees {int(mask.sum())} pixels of the box (id {box_id}); need {min_points}"
        )
    world = lift_points(pos[mask], cam2world_gl)
    z = world[:, 2]
    top_z = float(np.median(np.sort(z)[-max(min_points, len(z) // 4) :]))
    top = world[z >= top_z - top_band_m]
    if len(top) < min_points:
        raise PerceptionError(f"the box's top face has {len(top)} points; need {min_points}")
    top_mean_z = float(top[:, 2].mean())
    depth = float(np.mean(-pos[mask][:, 2]))
    pitch = pixel_pitch_per_m * depth
    yaw, ext, centre = _min_area_yaw(top[:, :2])
    size = np.array([ext[0] + pitch, ext[1] + pitch, top_mean_z - surface_z_m])
    cells = np.maximum(1, np.rint((size + [clearance_m, clearance_m, 0.0]) / cell_size_m)).astype(np.int64)
    return BoxEstimate(
        size_m=size,
        cells=cells,
        top_center_m=np.array([centre[0], centre[1], top_mean_z]),
        yaw_rad=yaw,
        num_points=int(len(top)),
    )
