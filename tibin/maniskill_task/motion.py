"""Straight Cartesian moves of the suction tool on ``pd_ee_pose``, reachability checks, suction.

Frames and units: world metres, ``z`` up; the robot base is the world origin (the controller's
root frame), so world poses are controller poses. The tool always points straight down; its
*yaw* (radians) is the rotation about world ``z`` of the TCP frame from the keyframe's
orientation (the TCP frame's ``x`` axis at yaw 0 is world ``x``).

:class:`CartesianMotion`
    Interpolates the TCP from the last commanded pose to a target along a straight line (and the
    yaw linearly) at ``speed_m_s`` / ``yaw_speed_rad_s``, one ``pd_ee_pose`` action per control
    step, then holds the target until the TCP is within ``settle_tol_m`` (at most
    ``max_settle_steps`` steps). On the CPU the controller's IK (Pinocchio, 100 iterations) returns
    no solution for an unreachable pose and the controller then *holds position silently*: every
    control step here checks for that and raises :class:`UnreachableError` instead.
    :meth:`CartesianMotion.check_reachable` chains the IK through a list of waypoints (each
    solution seeds the next, as the motion would; along the line where one jump misses) before
    any motion starts.

:class:`Suction`
    ``attach(box)`` succeeds only when the TCP (the cup's face) is within ``attach_tol_m``
    (default 1 cm) of the box's top face and above it; it then creates a PhysX drive between the
    TCP link and the box at their current relative pose, with the three linear axes locked
    (limits ``[0, 0]``) and a stiff slerp drive on the rotation (a free rotational joint lets the
    box swing and yaw). ``release()`` removes the drive.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import sapien
import torch
from mani_skill.utils.geometry.rotation_conversions import matrix_to_euler_angles
from mani_skill.utils.structs.pose import Pose

__all__ = [
    "UnreachableError",
    "SuctionError",
    "MotionConfig",
    "CartesianMotion",
    "Suction",
    "tool_down_quat",
    "pick_place_waypoints",
    "place_yaws",
    "reachable_waypoints",
]

#: a named TCP waypoint: (label, (x, y, z) metres, yaw radians)
Waypoint = tuple[str, tuple[float, float, float], float]

#: the steps along a straight line in which :meth:`CartesianMotion.check_reachable` follows a
#: move whose one IK jump missed (m, rad)
REACH_STEP_M = 0.04
REACH_STEP_RAD = 0.2


class UnreachableError(ValueError):
    """A waypoint of a motion is out of the arm's reach (no IK solution)."""


class SuctionError(RuntimeError):
    """The cup was not on the box's top face when suction was asked for."""


@dataclass
class MotionConfig:
    """Speeds and tolerances of :class:`CartesianMotion` (defaults: fast but within millimetres)."""

    speed_m_s: float = 0.6
    #: speed of the last part of the descent into the bin, from ``final_margin_m`` above the
    #: highest stack next to the target down to the release pose. At ``speed_m_s`` a box lowered
    #: past a 14 cm tower (paper-m1 seed 0, box 31, with the ``full`` and ``drl2021`` rules) knocks
    #: it over through a 3 mm gap; 0.15 m/s does not (``docs/robot.md``, the task's Motion notes).
    final_speed_m_s: float = 0.15
    #: height of the held box's bottom above the highest neighbouring stack where the slow final
    #: descent starts (m)
    final_margin_m: float = 0.01
    yaw_speed_rad_s: float = 3.0
    settle_tol_m: float = 3e-4
    max_settle_steps: int = 12
    #: rotation drive of the suction joint (N m / rad, N m s / rad)
    suction_stiffness: float = 1e4
    suction_damping: float = 1e2
    attach_tol_m: float = 0.01
    #: the arm's pull toward its home joints in the null space of the tool pose, per control step
    #: (:func:`add_null_space_bias`); None: 0 (ManiSkill's IK as it is) unless boxes arrive on a
    #: conveyor, ``tibin.maniskill_task.conveyor.NULL_SPACE_GAIN`` there
    null_space_gain: float | None = None


def _pose_text(p, yaw: float) -> str:
    return f"tool pose ({', '.join(f'{float(v):.3f}' for v in p)}) m, yaw {math.degrees(yaw):.0f} deg"


def tool_down_rotation(yaw: float) -> np.ndarray:
    """3x3 rotation of the TCP frame: ``Rz(yaw) @ Rx(pi)`` (tool axis ``+z`` pointing down)."""
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rx = np.diag([1.0, -1.0, -1.0])
    return rz @ rx


def tool_down_quat(yaw: float) -> np.ndarray:
    """``(w, x, y, z)`` quaternion of :func:`tool_down_rotation` (``Rx(pi)`` then yaw)."""
    h = 0.5 * yaw
    # Rz(yaw) * Rx(pi) = (cos h, 0, 0, sin h) * (0, 1, 0, 0)
    return np.array([0.0, math.cos(h), math.sin(h), 0.0])


def quat_z(yaw: float) -> list[float]:
    """``(w, x, y, z)`` of the turn by ``yaw`` (rad) about world ``z``."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def yaw_of(q) -> float:
    """Yaw (about world z) of a unit quaternion ``(w, x, y, z)``: angle of its rotated x axis."""
    w, x, y, z = (float(v) for v in q)
    # first column of the rotation matrix
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + w * z)
    return math.atan2(r10, r00)


class CartesianMotion:
    """Straight-line TCP moves for an env whose agent runs ``pd_ee_pose`` (see the module doc).

    ``step(action)`` runs one control step (the env's ``_step_action``); ``on_step()`` is called
    after each (frame capture); both are given by the env.
    """

    def __init__(self, env, config: MotionConfig | None = None, on_step: Callable[[], None] | None = None):
        self.env = env
        self.config = config or MotionConfig()
        self.on_step = on_step
        self.cmd_p: np.ndarray | None = None
        self.cmd_yaw: float = 0.0
        self.control_steps = 0

    # ------------------------------------------------------------------ helpers
    @property
    def controller(self):
        ctrl = self.env.agent.controller
        if hasattr(ctrl, "controllers"):
            ctrl = ctrl.controllers["arm"]
        return ctrl

    @property
    def tcp(self):
        return self.env.agent.tcp

    def tcp_p(self) -> np.ndarray:
        return self.tcp.pose.p[0].cpu().numpy().astype(np.float64)

    def tcp_yaw(self) -> float:
        return yaw_of(self.tcp.pose.q[0].cpu().numpy())

    def action(self, p: Sequence[float], yaw: float) -> torch.Tensor:
        """The ``pd_ee_pose`` action ``(1, 6)``: position and XYZ Euler angles in the root frame."""
        rot = torch.as_tensor(tool_down_rotation(yaw), dtype=torch.float32)[None]
        euler = matrix_to_euler_angles(rot, "XYZ")[0]
        return torch.cat([torch.as_tensor(np.asarray(p, dtype=np.float32)), euler])[None]

    def sync(self) -> None:
        """Take the current TCP pose as the last commanded one (after a reset)."""
        self.cmd_p = self.tcp_p()
        self.cmd_yaw = self.tcp_yaw()

    @property
    def kinematics(self):
        """The arm's IK (the same Pinocchio solver as ``pd_ee_pose``, whatever the control mode)."""
        if getattr(self, "_kinematics", None) is None:
            from mani_skill.agents.controllers.utils.kinematics import Kinematics

            agent = self.env.agent
            names = set(agent.arm_joint_names)
            idx = [i for i, j in enumerate(agent.robot.active_joints) if j.name in names]
            self._kinematics = Kinematics(
                agent.urdf_path, agent.ee_link_name, agent.robot, torch.tensor(idx, dtype=torch.int)
            )
            self._arm_idx = torch.tensor(idx, dtype=torch.long)
        return self._kinematics

    def ik(self, p: Sequence[float], yaw: float, q0: torch.Tensor) -> torch.Tensor | None:
        """Arm joint positions ``(1, 7)`` putting the TCP at ``p`` with ``yaw``; None if unreachable."""
        pose = Pose.create_from_pq(
            torch.as_tensor(np.asarray(p, dtype=np.float32))[None],
            torch.as_tensor(tool_down_quat(yaw), dtype=torch.float32)[None],
        )
        return self.kinematics.compute_ik(pose, q0)

    def _arm_qpos(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The robot's joint positions ``(1, n)`` now and the indices of the arm's joints."""
        self.kinematics  # noqa: B018  (sets _arm_idx)
        return self.env.agent.robot.get_qpos().clone(), self._arm_idx

    def check_reachable(self, waypoints: Sequence[tuple[str, Sequence[float], float]]) -> None:
        """Chain the IK through ``(label, p, yaw)`` waypoints from the TCP's pose now (each
        solution seeds the next); UnreachableError at the first miss. Where one IK jump to a
        waypoint finds no solution, the straight line to it is followed in steps of at most
        :data:`REACH_STEP_M` and :data:`REACH_STEP_RAD`, as the move itself goes (one IK per
        control step): a single jump from a distant configuration can miss a pose the arm
        reaches along the line (``paper-m1`` seed 1, box 364, under ``pretrained:paper-m1-stable``)."""
        q, idx = self._arm_qpos()
        prev_p, prev_yaw = self.tcp_p(), self.tcp_yaw()
        for label, p, yaw in waypoints:
            p = np.asarray(p, dtype=np.float64)
            sol = self.ik(p, yaw, q)
            if sol is None:
                dist = float(np.linalg.norm(p - prev_p))
                n = max(2, math.ceil(dist / REACH_STEP_M), math.ceil(abs(yaw - prev_yaw) / REACH_STEP_RAD))
                step_q = q
                for i in range(1, n + 1):
                    t = i / n
                    sol = self.ik(prev_p + (p - prev_p) * t, prev_yaw + (yaw - prev_yaw) * t, step_q)
                    if sol is None:
                        break
                    step_q = step_q.clone()
                    step_q[:, idx] = sol.to(step_q.dtype)
            if sol is None:
                raise UnreachableError(
                    f"{label}: {_pose_text(p, yaw)} is out of the arm's reach (no IK solution)"
                )
            q = q.clone()
            q[:, idx] = sol.to(q.dtype)
            prev_p, prev_yaw = p, float(yaw)

    # ------------------------------------------------------------------ moves
    def _control_step(self, p, yaw, label: str) -> None:
        ctrl = self.controller
        self.env._step_action(self.action(p, yaw))
        self.control_steps += 1
        # CPU IK failure: the controller keeps its start qpos as the target, silently
        if ctrl._target_qpos is ctrl._start_qpos:
            raise UnreachableError(
                f"{label}: {_pose_text(p, yaw)} is out of the arm's reach (IK failed during the move)"
            )
        if self.on_step is not None:
            self.on_step()

    def move_to(
        self,
        p: Sequence[float],
        yaw: float | None = None,
        label: str = "move",
        settle: bool = True,
        speed_m_s: float | None = None,
    ):
        """Straight line from the last commanded pose to ``p`` (yaw interpolated linearly), at
        ``speed_m_s`` (default ``config.speed_m_s``): the control steps of :meth:`targets`."""
        for q, y in self.targets(p, yaw, settle, speed_m_s):
            self._control_step(q, y, label)

    def targets(
        self,
        p: Sequence[float],
        yaw: float | None = None,
        settle: bool = True,
        speed_m_s: float | None = None,
        frame: Callable[[bool], np.ndarray] | None = None,
    ) -> Iterator[tuple[np.ndarray, float]]:
        """The commanded ``(p, yaw)`` of each control step of a :meth:`move_to` (smoothstep
        along the line; with ``settle``, up to ``config.max_settle_steps`` more at ``p`` until
        the TCP is within ``config.settle_tol_m``: read between steps, so the caller steps the
        env before asking for the next one). The last commanded pose is updated as they go.

        ``frame``: the move (``p`` and the last commanded pose) is given in a frame that
        translates, a conveyor belt's: ``frame(ahead)`` is its origin in the world (m, ``(3,)``),
        where the commanded pose should see it (``ahead=True``: at the end of the coming control
        step and the drive's lag) or now (``False``: the settle check). The yielded poses are in
        the world."""
        if self.cmd_p is None:
            self.sync()

        def world(q, ahead=True):
            return q if frame is None else q + frame(ahead)

        p = np.asarray(p, dtype=np.float64)
        yaw = self.cmd_yaw if yaw is None else float(yaw)
        dt = self.env.control_timestep
        dist = float(np.linalg.norm(p - self.cmd_p))
        dyaw = yaw - self.cmd_yaw
        n = max(
            1,
            math.ceil(dist / ((speed_m_s or self.config.speed_m_s) * dt)),
            math.ceil(abs(dyaw) / (self.config.yaw_speed_rad_s * dt)),
        )
        start, yaw0 = self.cmd_p.copy(), self.cmd_yaw
        for i in range(1, n + 1):
            s = i / n
            s = s * s * (3 - 2 * s)  # smoothstep: zero velocity at both ends
            yield world(start + s * (p - start)), yaw0 + s * dyaw
        self.cmd_p, self.cmd_yaw = p, yaw
        if settle:
            for _ in range(self.config.max_settle_steps):
                if np.linalg.norm(self.tcp_p() - world(p, ahead=False)) <= self.config.settle_tol_m:
                    break
                yield world(p), yaw

    def hold(self, steps: int, label: str = "hold") -> None:
        """Hold the last commanded pose for ``steps`` control steps."""
        if self.cmd_p is None:
            self.sync()
        for _ in range(steps):
            self._control_step(self.cmd_p, self.cmd_yaw, label)


def add_null_space_bias(kinematics, rest_qpos: Callable[[], torch.Tensor | None], gain: float) -> None:
    """Give ``kinematics`` (ManiSkill's ``Kinematics`` of a ``pd_ee_pose`` controller, CPU) a
    redundancy resolution: the Panda has 7 joints for the tool's 6-dof pose, and ManiSkill's IK
    starts from the current joints, so the one joint motion that leaves the tool where it is
    (the elbow swinging about the shoulder-wrist line) is never corrected and drifts with the
    path. After each IK solution ``q`` the arm is moved by ``gain`` of the way to ``rest_qpos()``
    within the Jacobian's null space, ``q + gain (I - J^+ J)(q_rest - q)``, and the IK is solved
    again from there (the null-space step changes the tool pose to second order), as a Franka
    controller's null-space stiffness does. Nothing changes where ``rest_qpos()`` is None or a
    step fails."""
    solve = kinematics.compute_ik
    model, link = kinematics.pmodel, kinematics.end_link_idx

    def compute_ik(pose, q0, *args, **kwargs):
        out = solve(pose, q0, *args, **kwargs)
        rest = rest_qpos()
        if out is None or rest is None or kinematics.use_gpu_ik or kwargs.get("is_delta_pose"):
            return out
        q = out[0].detach().cpu().numpy().astype(np.float64)
        model.compute_full_jacobian(q)
        jac = np.asarray(model.get_link_jacobian(link, local=False), dtype=np.float64)  # (6, 7)
        null = np.eye(q.size) - np.linalg.pinv(jac) @ jac
        q1 = q + gain * null @ (np.asarray(rest, dtype=np.float64).reshape(-1) - q)
        again = solve(pose, torch.as_tensor(q1, dtype=q0.dtype)[None], *args, **kwargs)
        return out if again is None else again

    kinematics.compute_ik = compute_ik


class Suction:
    """A suction cup on the agent's TCP link: a PhysX drive to the held box (module doc)."""

    def __init__(self, env, config: MotionConfig | None = None):
        self.env = env
        self.config = config or MotionConfig()
        self.drive = None
        self.box = None
        #: the TCP frame in the held box's frame (``sapien.Pose``), None when nothing is held
        self.tcp_in_box = None

    @property
    def holding(self) -> bool:
        return self.drive is not None

    def gap_to_top(self, box, half_size) -> tuple[float, bool]:
        """TCP height above ``box``'s top face (m, in the box frame) and whether the TCP is over it."""
        tcp = self.env.agent.tcp.pose.sp
        local = box.pose.sp.inv() * tcp
        x, y, z = (float(v) for v in local.p)
        over = abs(x) <= half_size[0] and abs(y) <= half_size[1]
        return z - float(half_size[2]), over

    def attach(self, box, half_size) -> None:
        """Hold ``box`` (an Actor, ``half_size`` its half extents, m) if the cup is on its top."""
        if self.drive is not None:
            raise SuctionError("suction is already holding a box")
        gap, over = self.gap_to_top(box, half_size)
        if not over or not (-self.config.attach_tol_m <= gap <= self.config.attach_tol_m):
            raise SuctionError(
                f"the cup is not on the box top (height above it {1e3 * gap:.1f} mm, over it: {over}); "
                f"suction needs the cup within {1e3 * self.config.attach_tol_m:.0f} mm of the top face"
            )
        tcp_link = self.env.agent.tcp._objs[0]
        self.hold(box, box.pose.sp.inv() * tcp_link.entity_pose)  # the TCP frame in the box frame

    def hold(self, box, tcp_in_box) -> None:
        """The suction drive to ``box`` with the TCP at ``tcp_in_box`` (a ``sapien.Pose`` in the
        box frame), unchecked: :meth:`attach` after its check, or a restored state."""
        tcp_link = self.env.agent.tcp._objs[0]
        box_entity = box._objs[0]
        rel = tcp_in_box
        scene = self.env.scene.sub_scenes[0]
        drive = scene.create_drive(tcp_link.entity, sapien.Pose(), box_entity, rel)
        for set_limit in (drive.set_limit_x, drive.set_limit_y, drive.set_limit_z):
            set_limit(0.0, 0.0)
        drive.set_drive_property_slerp(self.config.suction_stiffness, self.config.suction_damping)
        drive.set_drive_target(sapien.Pose())
        self.drive, self.box, self.tcp_in_box = drive, box, rel
        box_body = box._bodies[0]
        box_body.wake_up()

    def release(self) -> None:
        """Drop the held box (no-op when none is held)."""
        if self.drive is None:
            return
        entity = self.drive.entity
        if entity is not None:
            entity.remove_component(self.drive)
        self.drive, self.box, self.tcp_in_box = None, None, None


# ---------------------------------------------------------------------------- waypoint planning
def pick_place_waypoints(
    top_m: Sequence[float],
    pick_yaw: float,
    target_xy_m: Sequence[float],
    place_yaw: float,
    travel_z: float,
    slow_z: float,
    place_z: float,
    approach_m: float,
) -> list[Waypoint]:
    """The eight TCP waypoints of one pick and place, in order: above the box (``approach_m``
    over its top face, at least ``travel_z``), on its top face, lift to ``travel_z``, above the
    target, down to ``slow_z`` (where the slow final descent starts), the release pose
    ``place_z``, slowly back up to ``slow_z`` (the tool still between the neighbours), and back
    up to ``travel_z``."""
    tx, ty, tz = (float(v) for v in top_m)
    gx, gy = (float(v) for v in target_xy_m)
    return [
        ("above the box", (tx, ty, max(travel_z, tz + approach_m)), pick_yaw),
        ("on the box", (tx, ty, tz), pick_yaw),
        ("lift", (tx, ty, travel_z), pick_yaw),
        ("above the target", (gx, gy, travel_z), place_yaw),
        ("into the bin", (gx, gy, slow_z), place_yaw),
        ("release", (gx, gy, place_z), place_yaw),
        ("out of the gap", (gx, gy, slow_z), place_yaw),
        ("retreat", (gx, gy, travel_z), place_yaw),
    ]


def place_yaws(orientation: int, pick_yaw: float) -> list[float]:
    """The tool yaws that place a box in ``orientation`` (0: as seen, 1: turned 90 deg), the one
    nearer ``pick_yaw`` first: a box looks the same turned by 180 deg, so when the arm cannot
    reach the target one way round it turns the box the other way."""
    if orientation == 0:
        return [0.0, math.pi if pick_yaw >= 0 else -math.pi]
    return [math.pi / 2, -math.pi / 2] if pick_yaw >= 0 else [-math.pi / 2, math.pi / 2]


def reachable_waypoints(
    motion: CartesianMotion, label: str, yaws: Sequence[float], make: Callable[[float], list[Waypoint]]
) -> list[Waypoint]:
    """``make(yaw)`` for the first of ``yaws`` whose waypoints the arm reaches
    (:meth:`CartesianMotion.check_reachable`); :class:`UnreachableError` naming ``label`` when
    none does."""
    first_err = None
    for yaw in yaws:
        waypoints = make(yaw)
        try:
            motion.check_reachable(waypoints)
            return waypoints
        except UnreachableError as err:
            first_err = first_err or err
    raise UnreachableError(f"{label}: {first_err} (either way round)") from None
