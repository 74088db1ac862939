"""The conveyor of ``BinPackSuction-v1`` (realism ``conveyor_speed_m_s``): boxes arrive moving.

With the switch on, the pick pad is a belt: a kinematic plate, as high as the pad, that runs
along world ``+x`` at ``conveyor_speed_m_s`` under the pick camera, which stands upstream of the
pad's centre by the belt's travel in :data:`PICK_DELAY_S` (:func:`arrival_xy_m`): a box is seen
there and picked about where the pad would hold it. Each box is put on the belt
already moving with it; the camera measures it once, on the move (the picture is one instant:
no motion blur), and the arm picks it *on the move*, as industrial conveyor tracking does: the
belt's travel since the picture (its encoder, :meth:`Conveyor.travel_m`) is added to every
commanded pose of the pick (above the box, onto it, the attach, the lift), ahead by a control
step and :data:`TRACKING_LEAD_S`, the lag of the arm's position drive. The belt stops
when it has run :data:`BELT_TRAVEL_M` (the end of the belt) and restarts, empty, for the next box.

From the box's side a kinematic plate that moves with it is an endless belt: the surface under
it moves at the belt's speed, friction carries it, nothing else touches it. The plate is put
back upstream (teleported, empty) when the next box arrives.

Its state is the plate's pose (the simulator's part of the env's state) and, per measured box,
the belt's travel at the picture (``belt_m`` of the task part).
"""

from __future__ import annotations

import numpy as np
import sapien

__all__ = [
    "Conveyor",
    "BELT_TRAVEL_M",
    "BELT_HALF_LENGTH_M",
    "TRACKING_LEAD_S",
    "PICK_DELAY_S",
    "arrival_xy_m",
]

#: How far the belt runs for one box before it stops (m): the box's way from the camera to the
#: end of the pick window. At 0.1 m/s the box is picked about 0.2 m downstream (the arm's move
#: from the bin to the belt and the descent take about 2 s).
BELT_TRAVEL_M = 0.3
#: Half the belt plate's length (m): a belt 0.8 m long, its upstream end 0.1 m before the camera's
#: centre when a box arrives.
BELT_HALF_LENGTH_M = 0.4
#: How far ahead of the coming control step the pick's commanded poses are put (s): the lag of
#: the arm's ``pd_ee_pose`` drive behind a target moving at constant speed. Measured on
#: ``paper-m1`` sequence 0 under ``stable``, 12 boxes on a 0.1 m/s belt (the cup's offset from the
#: box's top centre when suction attaches): lead 0, 0.35-0.5 mm behind, and the third box is
#: missed; lead 0.005 s, at most 0.09 mm; lead 0.05 s, 3.4-4.5 mm ahead, and the second box is
#: placed 12.8 mm off and topples.
TRACKING_LEAD_S = 0.005
#: How long after its picture a box is picked, about (s): at 0.1 m/s the cup attached 0.185-0.2 m
#: downstream of the picture (``paper-m1`` sequence 0, 12 boxes). The camera (where boxes arrive)
#: stands this far upstream of the pick pad's centre at the belt's speed, so that boxes are
#: picked where they are without a belt, at the arm's usual pick pose (docs/robot.md: with the
#: camera over the pad's centre, and the picks 0.2 m further on, a box toppled in 1 of 3 seeds).
PICK_DELAY_S = 1.9
#: The arm's null-space pull toward its home joints on a conveyor, per control step
#: (:func:`tibin.maniskill_task.motion.add_null_space_bias`). The pick that follows the belt is a
#: new path each time, and without it the arm's redundant joint drifts box by box: ``paper-m1``
#: sequence 1, the base joint 1.95 rad from home within 7 boxes, 0.39 rad with it (without a belt
#: it stays within -0.44..0.35 rad; docs/robot.md).
NULL_SPACE_GAIN = 0.05
#: The belt's direction of travel (world).
DIRECTION = np.array([1.0, 0.0, 0.0])


def arrival_xy_m(pad_xy_m, speed_m_s: float) -> np.ndarray:
    """Where boxes arrive on a belt of ``speed_m_s`` (world xy, m): under the camera,
    :data:`PICK_DELAY_S` of belt travel upstream of the pick pad's centre ``pad_xy_m``."""
    return np.asarray(pad_xy_m, dtype=np.float64)[:2] - DIRECTION[:2] * float(speed_m_s) * PICK_DELAY_S


class Conveyor:
    """The belt (module doc): ``build`` it in ``_load_scene``, ``restart`` it when a box
    arrives, ``advance`` it before every physics step."""

    def __init__(self, speed_m_s: float, pad_center_m, pad_half_m: float, top_m: float):
        self.speed_m_s = float(speed_m_s)
        self.pad_center_m = np.asarray(pad_center_m, dtype=np.float64).reshape(3)
        self.pad_half_m = float(pad_half_m)
        self.top_m = float(top_m)
        self.actor = None

    @property
    def start_x_m(self) -> float:
        """The plate's centre x when a box arrives: its upstream end ``pad_half_m`` before the
        camera's centre."""
        return float(self.pad_center_m[0] - self.pad_half_m + BELT_HALF_LENGTH_M)

    def build(self, scene, colour) -> None:
        b = scene.create_actor_builder()
        half = [BELT_HALF_LENGTH_M, self.pad_half_m, self.top_m / 2]
        b.add_box_collision(half_size=half)
        b.add_box_visual(half_size=half, material=sapien.render.RenderMaterial(base_color=colour))
        b.initial_pose = self._pose(0.0)
        self.actor = b.build_kinematic(name="conveyor_belt")

    def _pose(self, travel_m: float) -> sapien.Pose:
        return sapien.Pose(p=[self.start_x_m + travel_m, float(self.pad_center_m[1]), self.top_m / 2])

    def travel_m(self) -> float:
        """How far the belt has run since it restarted (m; its encoder)."""
        return float(self.actor.pose.p[0, 0]) - self.start_x_m

    @property
    def running(self) -> bool:
        return self.travel_m() < BELT_TRAVEL_M - 1e-9

    def velocity_m_s(self) -> np.ndarray:
        """The belt surface's velocity now (world, m/s)."""
        return DIRECTION * (self.speed_m_s if self.running else 0.0)

    def restart(self) -> None:
        """The plate back upstream, empty (teleported), running."""
        body = self.actor._bodies[0]
        body.kinematic_target = self._pose(0.0)
        self.actor.set_pose(self._pose(0.0))

    def advance(self, dt_s: float) -> None:
        """Move the plate by one physics step ``dt_s`` (a kinematic target: PhysX gives the
        plate the velocity, so friction carries what rests on it); stopped at the belt's end."""
        if self.actor is None or not self.running:
            return
        travel = min(BELT_TRAVEL_M, self.travel_m() + self.speed_m_s * dt_s)
        self.actor._bodies[0].kinematic_target = self._pose(travel)

    def offset_m(self, since_m: float, lead_s: float = 0.0) -> np.ndarray:
        """World offset (m) of the belt's surface since it had run ``since_m``, ``lead_s``
        seconds ahead (while it runs; never past its end)."""
        travel = self.travel_m()
        if self.running:
            travel = min(BELT_TRAVEL_M, travel + self.speed_m_s * lead_s)
        return DIRECTION * (travel - since_m)
