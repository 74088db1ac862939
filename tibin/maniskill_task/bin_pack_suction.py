"""BinPackSuction-v1: a suction Panda packs boxes that arrive one by one into an open container.

**Task Description:**
Online 3D bin packing executed by a robot. Boxes appear one at a time on a pick pad next to an
open container (default 40 x 30 x 20 cm inner size, 1 cm cells), or arrive on a moving belt
(realism ``conveyor``). A fixed RGB-D camera above
the pad measures each box (size and pose from depth + segmentation,
:mod:`tibin.maniskill_task.perception`); the measured size in cells goes to tibin's packing
engine (:class:`tibin.engine.PackingEngine`), a policy chooses the placement, an
``(x, y, orientation)`` target (:meth:`BinPackSuctionEnv.policy_action` turns any tibin policy's
choice, HHPPO actions included, into one), and the arm executes it: above the box, descend,
attach (suction: a PhysX drive, only with the cup within
1 cm of the top face), lift to a safe height, move above the target (turning the box 90 degrees
about ``z`` for orientation 1), descend (fast until the box's bottom is 1 cm above the highest
stack within a cell of its footprint, or above the wall top next to a wall, then at
``MotionConfig.final_speed_m_s``, 0.15 m/s: a box lowered fast past a tall tower knocks it
over), release 2 mm above its support, rise as slowly back to where the fast descent ended,
retreat.
``support_rule`` (default :data:`tibin.setting.ROBOT_SUPPORT_RULE`; the paper's ``partial`` topples
with robot clearances) is the engine's support rule; ``clearance_m`` how much
narrower than its cells each box is. Motions are
straight Cartesian lines on ``pd_ee_pose`` with an IK reachability check
(:mod:`tibin.maniskill_task.motion`).

With ``high_level=True`` (default) one ``env.step(action)`` is one whole box, always driven on
``pd_ee_pose``. With ``high_level=False`` one step is one control step of the chosen controller
(``control_mode``, any of the agent's, default ``pd_joint_delta_pos``) like any ManiSkill task,
with suction as the action's last value: ``planner`` (a tibin policy or its name, default
``grid-flat``) plans each box when it arrives, its target pose is in the observation, and a
box released off the pad that has come to rest (``REST_STEPS`` control steps) is placed: committed
to the engine as planned, judged against its target (``info["box_committed"]``,
``info["placed_as_planned"]``), and the next box spawned.
:class:`~tibin.maniskill_task.scripted.ScriptedPickPlace` drives it with the high-level script.

**Randomizations:**
- each box's position on the pick pad: uniform in a ``pick_xy_range_m`` (default +-2 cm) square
  around the pad centre;
- each box's yaw: uniform in [-45, 45) degrees;
- box colours (pictures only). Box sizes come from the item sequence (a preset such as
  ``paper-m1``, an item file, or an explicit list), sequence ``options["sequence"]`` (default 0).

**Success Conditions:**
- the episode is over (the next box fits nowhere in the bin, the sequence or ``num_boxes`` is
  exhausted, or the policy closed the bin with :meth:`BinPackSuctionEnv.close_bin`), and
- every placed box is within ``xy_tol_m`` (5 mm) of its planned centre in ``x, y``, within
  ``z_tol_m`` (5 mm) in ``z``, within ``yaw_tol_deg`` (5 degrees) of its planned yaw and tilted
  less than ``tilt_tol_deg`` (5 degrees): nothing toppled, nothing was misplaced.
``fail`` is set as soon as a placed box is out of tolerance or a pick failed.

**Observation** (``obs_mode="state_dict"``; ``state`` flattens it; ``rgbd`` adds sensor data):
- ``agent``: ``qpos (1, 7)``, ``qvel (1, 7)`` (ManiSkill's; the 7 arm joints, no gripper);
- ``extra``: ``tcp_pose (1, 7)``, ``heightmap (1, L, W)`` (cells), ``voxels (1, L, W, H)``
  (1 where the engine's grid is occupied), ``box_size_cells (1, 3)`` (the measured box waiting
  on the pad, 0 if none), ``box_pose (1, 7)`` (measured top-face centre and yaw as a quaternion),
  ``holding (1,)``, ``action_mask (1, L, W, 2)`` bool (``info["action_mask"]``; with ``state``
  flattened to ``2 L W`` values of 0 / 1 in ``(x, y, orientation)`` order);
- with ``rgbd``: ``sensor_data/pick_camera`` and ``sensor_data/bin_camera`` RGB and depth
  (``image_px`` square, default 128; the pick camera renders at ``pick_camera_px``).

**Action** (``high_level=True``): ``action_space = MultiDiscrete([L, W, 2])``, the placement of
the box on the pad: ``(x, y, orientation)``, the footprint's lowest cell corner and
orientation 0 = ``(l, w, h)`` or 1 = ``(w, l, h)`` (turned 90 degrees about ``z``); the box
rests at the highest cell under its footprint (``engine.place_at``). :meth:`step` takes an
element of the space as a NumPy array, a torch tensor or a list of 3 integers (shape ``(3,)``,
or ``(1, 3)`` batched; whole numbers given as floats too, as ManiSkill's replay tool reads them
back from a trajectory file); anything else (an int, fractions, another shape, values outside the
space) is one ``ValueError`` line and changes nothing. Every element of the space is accepted (until
the episode is over: then ``step`` is a ``RuntimeError`` until ``reset()``):
- *feasible* placements are ``info["action_mask"][0, x, y, orientation]`` (``(1, L, W, 2)``
  bool, also in the observation): inside the container, under its top and supported by the
  container's support rule (the engine's ``footprint_heights``, the rule of ``place_at``; the
  current box's measured cells). Orientation 1 is all False when the container does not allow
  rotation; a square box's orientation 1 is the same footprint and as feasible as orientation 0
  (the engine accepts both). All False when no box waits (the episode is over).
- an *infeasible* placement is replaced by the engine's fallback, the best grid candidate by
  priority sorting (the ``grid-priority`` heuristic's choice over the engine's grid actions,
  :data:`tibin.setting.DEFAULT_GRID_ACTIONS` bottom-left footprints: what
  :class:`tibin.env.BinPackVectorEnv` does in grid mode), with the paper's Eq. 7 penalty
  :data:`tibin.types.PENALTY_OTHER_POINT` (10): ``info["invalid_action"]`` is True and
  ``info["penalty"]`` 10. With ``strict=True`` it is a ``ValueError`` that changes nothing.
Closing the bin early (a policy that finds no placement it likes) is :meth:`close_bin`, not an
action (``step(None)`` still closes it, deprecated). ``high_level=False``: the agent's
controller action and suction, a ``Box`` (default ``pd_joint_delta_pos``: ``(8,)``, 7
joint-position deltas in [-1, 1]; ``pd_ee_pose``: ``(7,)``, position + XYZ Euler angles), the
last value in [-1, 1] suction (> 0 on: it holds the box on the pad when the cup is within 1 cm of
its top face, nothing otherwise; <= 0 off: it releases); ``None`` steps the simulation without
an action. The observation's ``extra`` adds ``target_pose (1, 7)``: the planned centre (m, with
the measured height) and yaw (quaternion) of the box on the pad, zeros when none.

**Reward** (``reward_mode``, high-level; ``compute_*_reward(obs, action, info)`` return exactly
what :meth:`step` returns, from ``info``):
- ``dense`` (default): the step's change in executed utilization in percentage points of the bin
  volume, minus the penalty: ``100 * info["executed_utilization_change"] - info["penalty"]``
  (a box placed as planned earns its share of the bin, boxes knocked out of tolerance take
  theirs back, an infeasible action costs 10); the episode's return is
  ``100 * executed_utilization`` at the end minus 10 per infeasible action;
- ``normalized_dense``: ``dense / 100``, the same in fractions of the bin volume (the penalty
  0.1): a step's reward is at most 1 (a box as large as the bin), an episode's return is its
  final executed utilization (in [0, 1]) minus 0.1 per infeasible action;
- ``sparse``: 1.0 at the step where the episode ends with ``success``, else 0;
- ``none``: 0.
With ``high_level=False`` ``dense`` is staged, as ManiSkill's tasks do, six stages each worth at
most 1: reach (``1 - tanh(5 d)``, d the cup's distance to the box top), attached, carry
(``1 - tanh(5 d)``, d the box's distance to its target centre), at the target (within the
success tolerances), released there, at rest there (``1 - tanh(10 v)``); a step that places a box
earns the full 6 if it is placed as planned, 0 if not. ``normalized_dense`` is ``dense / 6`` in
[0, 1]; ``sparse`` as above.

**Info** (batched tensors, ``(1,)`` unless noted): ``success``, ``fail``, ``done``,
``num_placed``, ``num_as_planned``, ``planned_utilization``, ``executed_utilization`` (planned
cell volume of the boxes within tolerance / bin volume), ``executed_utilization_change`` (its
change since the previous step or reset), ``action_mask (1, L, W, 2)`` (the box now on the pad),
``invalid_action`` and ``penalty`` (of the last step), ``failure_code`` (why the first box out
of tolerance is: 0 none, else 1 + its index in ``realism.FAILURES``), ``box_committed``
(low-level mode: a box was placed in this step), and for the last box:
``box_true_size_m (1, 3)``, ``box_measured_size_m (1, 3)``, ``box_measured_cells (1, 3)``,
``box_true_cells (1, 3)``, ``placement_error_xy_m``, ``placement_error_z_m``,
``placement_error_yaw_deg``, ``placement_tilt_deg``, ``placed_as_planned``. Per-box records
(dicts; ``requested`` is the action given, ``invalid_action`` whether the fallback replaced it)
are in ``env.unwrapped.records``.

Frames: world metres, ``z`` up, robot base at the origin. Container cell ``(i, j, k)`` occupies
``container_origin_m + [i, j, k] * cell_size_m`` to ``+ cell_size_m``; ``container_origin_m`` is
the inner floor corner (default ``(0.22, -0.23, 0.01)``). Boxes are ``clearance_m`` (default a
0.3 cells) narrower than their cells in ``x`` and ``y`` so that neighbours never touch while
one is lowered between them, and the walls stand ``clearance_m / 2`` outside the cell grid (the
same gap to a wall as to a neighbour); heights are exact.

**Realism** (``realism``: a :class:`~tibin.maniskill_task.realism.Realism`, a switch name, names
joined by ``+`` or ``"all"``; off by default): depth noise and dropouts, segmentation from depth,
boxes off the grid, mass / centre-of-mass / friction ranges, a suction force limit, pick and place
pose noise, boxes arriving on a moving conveyor (:mod:`tibin.maniskill_task.realism`). A box not as
planned gets a reason (:meth:`~BinPackSuctionEnv.failure_of`; ``info["failure_code"]``, the end
reason). On the conveyor (:mod:`tibin.maniskill_task.conveyor`) the pad is a belt
(``env.conveyor``); a box arrives moving with it, is measured on the move and picked on the move
(the pick's poses follow the belt's travel since the picture); ``box_pose`` in the observation is
where the box is now (:meth:`~BinPackSuctionEnv.tracked_top_m`).

**Boxes, states, trajectories** (as ManiSkill's own tasks): every box an episode can use is built
in ``_load_scene``, ``box_0`` ... ``box_{N-1}`` for the first ``N`` items of the episode's
sequence (:attr:`~BinPackSuctionEnv.pool_size`: as many as the bin can take by volume, and the
one after them; at most ``num_boxes``), each parked (kinematic, invisible, 1 m under the
ground) until it is put on the pad; :meth:`~BinPackSuctionEnv.reset` reconfigures the scene
when ``options["sequence"]`` names another sequence. So the state dict always names the same
actors, ``segmentation_id_map`` (ManiSkill's: per-scene id -> actor or link) holds every box,
and ``get_state_dict()`` / ``set_state_dict()`` (and the flat ``get_state()`` / ``set_state()``)
restore a bin mid-episode: the simulator's part (robot, boxes, controller) and, under ``"task"``,
the engine, the plan, the measurements, the records, suction and the episode's end
(:mod:`tibin.maniskill_task.task_state`). Continued from a restored state, an episode makes the
same plan; its poses agree to float noise (PhysX's contact caches are in no state). ManiSkill's
``RecordEpisode`` records trajectories that its replay tool replays, by actions or by states, to
the same final poses (``python -m tibin.maniskill_task.replay --traj-path T.h5``: the tool,
with this task registered); :class:`tibin.maniskill_task.record.RecordEpisode` adds the motion
of each high-level step to the video. One scene on the CPU simulator: ``num_envs > 1`` and GPU
backends are refused in one line (each scene needs its engine step, measurement and motion
plan in Python between simulator steps).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import sapien
import torch
from gymnasium import spaces
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.ground import build_ground
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import DefaultMaterialsConfig, SceneConfig, SimConfig

from ..types import PENALTY_OTHER_POINT
from .agents import PandaSuction  # noqa: F401  (registers the agent)
from .low_level import LOW_LEVEL_STAGES, REST_STEPS, LowLevelMode
from .motion import (
    CartesianMotion,
    MotionConfig,
    Suction,
    SuctionError,
    UnreachableError,
    add_null_space_bias,
    pick_place_waypoints,
    place_yaws,
    quat_z,
    reachable_waypoints,
    yaw_of,
)
from .perception import PerceptionError, estimate_box
from .task_state import TaskStateMixin

__all__ = [
    "BinPackSuctionEnv",
    "UnreachableError",
    "SuctionError",
    "PerceptionError",
    "LOW_LEVEL_STAGES",
    "REST_STEPS",
]

#: Wall and floor thickness of the container, metres (the audit's default, 1 cell at 1 cm cells).
WALL_M = 0.01
#: Box density, kg/m^3 (cardboard-like; the audit's default).
DENSITY_KG_M3 = 200.0
#: Friction of every contact (the audit's default), restitution 0.
FRICTION = 0.6
#: Pick pad: centre (world xy, m), half side (m) and top height (m).
PAD_XY_M = (0.30, 0.36)
PAD_HALF_M = 0.10
PAD_TOP_M = 0.02
#: Pick camera height above the pad top (m) and field of view (rad): +-0.1 m seen at the pad.
PICK_CAMERA_HEIGHT_M = 0.5
PICK_CAMERA_FOV = 2 * math.atan(0.10 / 0.5)
#: Pick camera resolution (square), pixels: 384 is about 0.5 mm per pixel at the pad. At 192 (1 mm
#: per pixel), with x, y as the shader stores them (whole millimetres), the yaw of a small box's
#: top face was off by up to 5.5 deg (``paper-m1`` seed 3 under ``stable``, box 200, 17 x 27 mm:
#: placed out of the 5 deg tolerance). Measured on that face, 60 random poses on the pad (largest
#: yaw error): 192 px 3.5 deg as stored, 1.3 from pixel rays (perception step 0); 384 px 2.6 as
#: stored, **0.46 from pixel rays**. Perception takes about 0.06 s per box (0.02 at 192 px).
PICK_CAMERA_PX = 384
#: Clearance between the held box's bottom and the wall tops / stacks while travelling (m).
TRAVEL_CLEARANCE_M = 0.03
#: Height of the cup above the box top before descending onto it (m).
APPROACH_M = 0.04
#: The box is released this far above its support (m): it drops onto it.
RELEASE_GAP_M = 0.002
#: Control steps with the box held still before release and after attach.
HOLD_STEPS = 2
#: PhysX contact offset of every shape, in cells. The audit uses 0.2 cells for boxes at rest; a
#: box moving down past a wall edge or a neighbour at 0.6 m/s with two 2 mm offsets gets a
#: speculative contact on the edge that shoves it sideways, so here it is 0.05 cells per shape
#: (1 mm for a pair at 1 cm cells, below the 3 mm clearance).
CONTACT_OFFSET_CELLS = 0.05
#: PhysX TGS position iterations per step (ManiSkill's default: 15) and physics steps per
#: second (ManiSkill's default: 100). At 15 iterations and 100 Hz a box resting on another is not
#: converged: awake, it creeps in yaw (``paper-m1`` seed 2 with ``full`` support, box 68: 0.6 deg
#: at placement, 5.15 after box 136, out of tolerance; nothing touched it but the box below); 40
#: iterations held the ``full`` bins of seeds 0-2 but not the denser ``stable`` bins: boxes on two
#: supporters crept past tolerance (seed 1, box 361: 5.38 deg at box 444; seed 2, box 273 at box
#: 308). 40 iterations at 200 Hz still let a box slide 2 mm over 18 placements (seed 1, box 430,
#: then pushing box 442 out); in the audit's creep case (``ep-priority`` episode 12, box 319:
#: 5.7 deg) 80 iterations leave 0.04 deg, 1/480 s steps 0.19, 40 iterations 5.7. 80 iterations at
#: 200 Hz: the ``stable`` bins of seeds 0-3 execute as planned (docs/robot.md); no box's yaw error
#: grows by more than 0.8 deg after its release. Velocity iterations stay at 1 (4 made the creep
#: worse).
SOLVER_POSITION_ITERATIONS = 80
SIM_FREQ_HZ = 200
#: Sim seconds after a spawn before the camera measures the box.
SPAWN_SETTLE_S = 0.05
#: Where the pool's boxes wait for their turn (world m): kinematic, invisible, 1 m under the
#: ground (kinematic bodies do not collide with static ones such as the ground), on a grid of
#: this pitch behind the robot so that no two overlap.
PARK_ORIGIN_M = (-3.0, -3.0, -1.0)
PARK_PITCH_M = 0.2
PARK_ROW = 40


def _rot_angle_deg(q) -> float:
    w = min(1.0, abs(float(q[0])))
    return math.degrees(2 * math.acos(w))


def _check_backend(kwargs: dict) -> None:
    """One scene on the CPU simulator only: ``ValueError`` for ``num_envs > 1`` or a GPU backend."""
    num_envs = kwargs.get("num_envs", 1)
    backend = str(kwargs.get("sim_backend", "auto"))
    gpu = backend.split(":")[0] in ("gpu", "cuda", "physx_cuda") or (backend == "auto" and num_envs != 1)
    if num_envs != 1 or gpu:
        raise ValueError(
            f"BinPackSuction-v1 runs one scene on the CPU simulator (num_envs=1, sim_backend='cpu'), "
            f"got num_envs={num_envs!r}, sim_backend={backend!r}: each scene needs its own packing "
            "engine step, camera measurement and motion plan in Python between simulator steps, "
            "so batched GPU scenes would wait on them one by one; run several processes instead"
        )


def _parse_items(items, container_dims, support_rule, allow_rotation, stable_margin_ticks=None):
    """(spec, source or array, name) from a preset name, an item file or an (n, 3) list: the
    container of the preset (``paper-m1``'s for a file or a list without ``container_dims``),
    planned with :data:`tibin.setting.ROBOT_SUPPORT_RULE` unless ``support_rule`` is given."""
    from tibin.items import is_preset, validate_items
    from tibin.setting import DEFAULT_PRESET, ROBOT_SUPPORT_RULE, resolve_setting, resolve_spec

    if isinstance(items, str):
        s = resolve_setting(
            items if is_preset(items) else (DEFAULT_PRESET if container_dims is None else None),
            None if is_preset(items) else items,
            container_dims,
            support_rule,
            allow_rotation,
            default_support_rule=ROBOT_SUPPORT_RULE,
            stable_margin_ticks=stable_margin_ticks,
        )
        return s.spec, s.source, items
    preset = DEFAULT_PRESET if container_dims is None else None
    spec, _ = resolve_spec(
        preset,
        container_dims,
        support_rule,
        allow_rotation,
        default_support_rule=ROBOT_SUPPORT_RULE,
        stable_margin_ticks=stable_margin_ticks,
    )
    return spec, validate_items(items, spec, "items"), "items"


@register_env("BinPackSuction-v1", max_episode_steps=100_000)
class BinPackSuctionEnv(LowLevelMode, TaskStateMixin, BaseEnv):
    __doc__ = __doc__
    PAD_HALF_M = PAD_HALF_M

    SUPPORTED_ROBOTS = ["panda_suction"]
    SUPPORTED_REWARD_MODES = ("dense", "normalized_dense", "sparse", "none")

    def __init__(
        self,
        *args,
        robot_uids: str = "panda_suction",
        items: Any = "paper-m1",
        container_dims=None,
        support_rule: str | None = None,
        allow_rotation: bool | None = None,
        stable_margin_ticks: int | None = None,
        cell_size_m: float = 0.01,
        container_origin_m=(0.22, -0.23, WALL_M),
        clearance_m: float | None = None,
        num_boxes: int | None = None,
        high_level: bool = True,
        perception: str = "camera",
        pick_camera_px: int = PICK_CAMERA_PX,
        image_px: int = 128,
        pick_xy_range_m: float = 0.02,
        xy_tol_m: float = 0.005,
        z_tol_m: float = 0.005,
        yaw_tol_deg: float = 5.0,
        tilt_tol_deg: float = 5.0,
        motion: MotionConfig | None = None,
        pick_max_side_m: float = 0.12,
        strict: bool = False,
        planner: Any = "grid-flat",
        realism: Any = None,
        **kwargs,
    ):
        if not (isinstance(cell_size_m, int | float) and math.isfinite(cell_size_m) and cell_size_m > 0):
            raise ValueError(f"cell_size_m must be a positive number, got {cell_size_m!r}")
        if perception not in ("camera", "ground_truth"):
            raise ValueError(f"perception must be 'camera' or 'ground_truth', got {perception!r}")
        _check_backend(kwargs)
        from .realism import parse_realism

        #: the realism switches (:mod:`tibin.maniskill_task.realism`; all off by default)
        self.realism = parse_realism(realism)
        if num_boxes is not None and (isinstance(num_boxes, bool) or int(num_boxes) < 1):
            raise ValueError(f"num_boxes must be >= 1, got {num_boxes!r}")
        self.container_spec, self._source, self.source_name = _parse_items(
            items, container_dims, support_rule, allow_rotation, stable_margin_ticks
        )
        self.cell_size_m = float(cell_size_m)
        self.container_origin_m = np.asarray(container_origin_m, dtype=np.float64).reshape(3)
        self.clearance_m = 0.3 * self.cell_size_m if clearance_m is None else float(clearance_m)
        if not 0 <= self.clearance_m < self.cell_size_m:
            raise ValueError(f"clearance_m must be in [0, cell_size_m), got {clearance_m!r}")
        self.num_boxes = None if num_boxes is None else int(num_boxes)
        self.high_level = bool(high_level)
        self.perception = perception
        self.pick_camera_px = int(pick_camera_px)
        self.image_px = int(image_px)
        self.pick_xy_range_m = float(pick_xy_range_m)
        self.pick_max_side_m = float(pick_max_side_m)
        self.xy_tol_m, self.z_tol_m = float(xy_tol_m), float(z_tol_m)
        self.yaw_tol_deg, self.tilt_tol_deg = float(yaw_tol_deg), float(tilt_tol_deg)
        self.motion_config = motion or MotionConfig()
        if isinstance(self._source, np.ndarray):
            self._check_pickable(self._source)
        if self.high_level and kwargs.get("control_mode", "pd_ee_pose") != "pd_ee_pose":
            raise ValueError(
                "high_level=True drives the arm with pd_ee_pose; pass high_level=False for other modes"
            )
        if self.high_level:
            kwargs["control_mode"] = "pd_ee_pose"
        else:  # the placement of each box, planned when it arrives (a tibin policy or its name)
            from tibin.policies import make_policy

            self._planner = make_policy(planner) if isinstance(planner, str) else planner
        #: the belt boxes arrive on (realism ``conveyor_speed_m_s``; None: they wait on the pad)
        self.conveyor = None
        self._dropped: set[int] = set()  # boxes suction dropped (realism suction_max_n)
        self._judged: dict[int, tuple] = {}  # placed box -> (the pose it was judged at, within tolerance)
        self._held_v = None  # the held box's velocity at the last control step (m/s)
        self._pool_size_m = np.zeros((0, 3))  # (pool_size, 3) the boxes' true sizes (m)
        self._low: dict | None = None  # low-level mode: the current box's plan and record
        self._rest_steps = 0  # low-level mode: control steps the released box has been at rest
        self._step_committed: bool | None = None  # low-level: a box was placed this step (as planned?)

        from tibin.engine import PackingEngine

        self.engine = PackingEngine(self.container_spec, 1)
        self._mask = torch.ones(1, dtype=torch.bool)
        #: True: an infeasible high-level action is a ValueError; False: the fallback and a penalty
        self.strict = bool(strict)
        L, W, _ = self.container_spec.container_dims
        self._action_mask = np.zeros((L, W, 2), dtype=bool)  # feasible placements of the box on the pad
        self._step_invalid = False  # the last step's action was infeasible (the fallback was placed)
        self._step_penalty = 0.0
        self._step_gain = 0.0  # the last step's change in executed utilization (fraction)
        self._last_executed = 0.0  # executed utilization at the last step (or reset)
        self.boxes: list = []  # the pool's actors spawned so far this episode (spawn order)
        self._pool: list = []  # every box actor of the episode's sequence, built in _load_scene
        self._pool_cells = np.zeros((0, 3), dtype=np.int64)  # (pool_size, 3) their true cells
        self._pool_key = None  # (sequence index, pool size) the pool was built for
        self._measured: list[dict] = []  # the camera's estimate of each spawned box
        self.records: list[dict] = []
        self.frames: list[np.ndarray] = []
        self.storyboard: list[tuple[str, np.ndarray]] = []
        self.capture_frames = False  # every `frame_every` control steps during high-level moves
        self.capture_storyboard = False  # one frame per pick and per place
        self.frame_every = 2
        self.render_seconds = 0.0  # wall time spent on frames / storyboard pictures
        self.perception_seconds = 0.0
        self._current = None  # the box on the pad: dict
        self._done = False
        self._failed = False
        self._broken = None
        self.end_reason = ""
        self.failed_at: int | None = None  # index of the box whose placement saw the first failure
        self.failed_boxes: list[int] = []
        super().__init__(*args, robot_uids=robot_uids, **kwargs)
        if self.high_level:
            self.single_action_space = spaces.MultiDiscrete([L, W, 2])
        else:  # the controller's action and suction (> 0: on) as the last dimension
            ctrl = self.single_action_space
            low = np.append(np.asarray(ctrl.low, dtype=np.float32), -1.0).astype(np.float32)
            high = np.append(np.asarray(ctrl.high, dtype=np.float32), 1.0).astype(np.float32)
            self.single_action_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = self.single_action_space  # like ManiSkill's with num_envs == 1

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(
            sim_freq=SIM_FREQ_HZ,
            control_freq=20,
            scene_config=SceneConfig(
                contact_offset=CONTACT_OFFSET_CELLS * self.cell_size_m,
                solver_position_iterations=SOLVER_POSITION_ITERATIONS,
            ),
            default_materials_config=DefaultMaterialsConfig(
                static_friction=FRICTION, dynamic_friction=FRICTION, restitution=0.0
            ),
        )

    @property
    def _pad_center(self) -> np.ndarray:
        """Where boxes arrive (world m, the pad's top): the pad's centre, under the pick camera;
        on a conveyor upstream of it (:func:`~tibin.maniskill_task.conveyor.arrival_xy_m`)."""
        xy = np.asarray(PAD_XY_M, dtype=np.float64)
        if self.realism.conveyor_speed_m_s > 0:
            from .conveyor import arrival_xy_m

            xy = arrival_xy_m(xy, self.realism.conveyor_speed_m_s)
        return np.array([xy[0], xy[1], PAD_TOP_M])

    @property
    def _container_center(self) -> np.ndarray:
        L, W, H = (v * self.cell_size_m for v in self.container_spec.container_dims)
        return self.container_origin_m + np.array([L / 2, W / 2, H / 2])

    @property
    def _default_sensor_configs(self):
        pad = self._pad_center
        pick_pose = sapien_utils.look_at(
            eye=[pad[0], pad[1], pad[2] + PICK_CAMERA_HEIGHT_M], target=[pad[0] + 1e-4, pad[1], pad[2]]
        )
        c = self._container_center
        bin_pose = sapien_utils.look_at(eye=[c[0] + 0.45, c[1] - 0.45, c[2] + 0.55], target=c.tolist())
        return [
            CameraConfig(
                "pick_camera", pick_pose, self.pick_camera_px, self.pick_camera_px, PICK_CAMERA_FOV, 0.05, 2.0
            ),
            CameraConfig("bin_camera", bin_pose, self.image_px, self.image_px, 0.9, 0.05, 3.0),
        ]

    @property
    def _default_human_render_camera_configs(self):
        c = self._container_center
        pad = self._pad_center
        target = [(c[0] + pad[0]) / 2, (c[1] + pad[1]) / 2, 0.05]
        pose = sapien_utils.look_at(eye=[target[0] + 0.6, target[1] - 0.45, 0.95], target=target)
        return CameraConfig("render_camera", pose, 512, 384, 0.75, 0.05, 10.0)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[0.0, 0.0, 0.0]))

    def _static_box(self, half, centre, name, colour):
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=[float(v) for v in half])
        b.add_box_visual(
            half_size=[float(v) for v in half], material=sapien.render.RenderMaterial(base_color=colour)
        )
        b.initial_pose = sapien.Pose(p=[float(v) for v in centre])
        return b.build_static(name=name)

    def _load_scene(self, options: dict):
        build_ground(self.scene)
        cell = self.cell_size_m
        L, W, H = (v * cell for v in self.container_spec.container_dims)
        # the walls stand clearance_m / 2 outside the cell grid: a box against a wall has the same
        # gap to it as to a neighbour box (each box is clearance_m narrower than its cells)
        half_gap = self.clearance_m / 2
        o = self.container_origin_m - [half_gap, half_gap, 0.0]
        L, W = L + 2 * half_gap, W + 2 * half_gap
        t = WALL_M
        wall = [0.55, 0.42, 0.3, 1.0]
        self._static_box([L / 2 + t, W / 2 + t, t / 2], o + [L / 2, W / 2, -t / 2], "bin_floor", wall)
        for sx in (-1.0, 1.0):
            self._static_box(
                [t / 2, W / 2 + t, H / 2],
                o + [L / 2 + sx * (L / 2 + t / 2), W / 2, H / 2],
                f"bin_wall_x{int(sx):+d}",
                wall,
            )
        for sy in (-1.0, 1.0):
            self._static_box(
                [L / 2, t / 2, H / 2],
                o + [L / 2, W / 2 + sy * (W / 2 + t / 2), H / 2],
                f"bin_wall_y{int(sy):+d}",
                wall,
            )
        pad = self._pad_center
        if self.realism.conveyor_speed_m_s > 0:  # the belt is the pad: boxes arrive moving
            from .conveyor import Conveyor

            self.conveyor = Conveyor(self.realism.conveyor_speed_m_s, pad, PAD_HALF_M, PAD_TOP_M)
            self.conveyor.build(self.scene, [0.25, 0.25, 0.27, 1.0])
        else:
            self._static_box(
                [PAD_HALF_M, PAD_HALF_M, PAD_TOP_M / 2],
                [pad[0], pad[1], PAD_TOP_M / 2],
                "pick_pad",
                [0.8, 0.8, 0.75, 1.0],
            )
        self.motion = CartesianMotion(self, self.motion_config, on_step=self._on_control_step)
        gain = self.motion_config.null_space_gain
        if gain is None and self.conveyor is not None:
            from .conveyor import NULL_SPACE_GAIN as gain
        if gain and self.agent.control_mode == "pd_ee_pose":
            add_null_space_bias(self.motion.controller.kinematics, lambda: self._home_qpos, float(gain))
        self.suction = Suction(self, self.motion_config)
        self._home_qpos = None
        self._build_pool(options)
        self._check_layout()

    # ------------------------------------------------------------------ the box pool
    def _episode_sequence(self, options) -> tuple[int, np.ndarray]:
        """``(sequence index, item sequence (n, 3))`` of an episode reset with ``options``."""
        seq = int(options.get("sequence", 0)) if options else 0
        if isinstance(self._source, np.ndarray):
            return 0, self._source
        return seq, np.asarray(self._source.sequence(seq))

    def _pool_length(self, sequence: np.ndarray) -> int:
        """How many boxes of ``sequence`` an episode can put on the pad: the placed boxes are a
        prefix of the sequence (an episode ends at the first box that fits nowhere) whose volume
        is at most the bin's, so the longest prefix that fits by volume and the box after it;
        at most ``num_boxes``."""
        volume = np.cumsum(np.prod(sequence.astype(np.int64), axis=1))
        n = min(len(sequence), int(np.searchsorted(volume, self.container_spec.volume, side="right")) + 1)
        return n if self.num_boxes is None else min(n, self.num_boxes)

    def _pool_of(self, options) -> tuple[int, np.ndarray, np.ndarray]:
        """``(sequence index, item sequence, the pool's cells (N, 3))`` of an episode reset with
        ``options``: what :meth:`_build_pool` builds and :meth:`reset` compares with."""
        seq, sequence = self._episode_sequence(options)
        cells = np.asarray(sequence[: self._pool_length(sequence)], dtype=np.int64).reshape(-1, 3)
        return seq, sequence, cells

    def _box_size_m(self, cells) -> np.ndarray:
        """True size (m) of a box of ``cells``: ``clearance_m`` narrower than its cells in x, y."""
        c, cell = np.asarray(cells, dtype=np.float64), self.cell_size_m
        return np.array([c[0] * cell - self.clearance_m, c[1] * cell - self.clearance_m, c[2] * cell])

    def _box_properties(self, seq: int, k: int, cells) -> tuple[np.ndarray, float, np.ndarray, float]:
        """Box ``k``'s true size (m), density (kg/m^3), centre-of-mass offset (m, box frame) and
        friction: the ideal ones, or with :attr:`realism` drawn from the box's own RNG
        (:func:`~tibin.maniskill_task.realism.box_rng`; always eight draws in one order, so a
        switch does not change another's draws)."""
        from .realism import box_rng

        r = self.realism
        size = self._box_size_m(cells)
        if not r.any:
            return size, DENSITY_KG_M3, np.zeros(3), FRICTION
        rng = box_rng(seq, k)
        short, scale = rng.uniform(0.0, 1.0, 3), rng.uniform(0.0, 1.0)
        com, fric = rng.uniform(-1.0, 1.0, 3), rng.uniform(0.0, 1.0)
        size = size - short * r.size_offgrid_m
        density = DENSITY_KG_M3 * (r.mass_scale[0] + scale * (r.mass_scale[1] - r.mass_scale[0]))
        friction = FRICTION if r.friction is None else r.friction[0] + fric * (r.friction[1] - r.friction[0])
        return size, float(density), com * r.com_offset * size / 2, float(friction)

    @staticmethod
    def _park_pose(k: int) -> sapien.Pose:
        x0, y0, z0 = PARK_ORIGIN_M
        return sapien.Pose(p=[x0 - PARK_PITCH_M * (k % PARK_ROW), y0 - PARK_PITCH_M * (k // PARK_ROW), z0])

    @staticmethod
    def _render_body(actor):
        return actor._objs[0].find_component_by_type(sapien.render.RenderBodyComponent)

    def _build_pool(self, options) -> None:
        """Every box the episode can use, built once per item sequence (ManiSkill's way: every
        actor in ``_load_scene``; :meth:`reset` reconfigures when the sequence changes), each
        ``box_K`` parked (:meth:`_park`) until its turn: the state dict always names the same
        actors, and ``segmentation_id_map`` holds them all."""
        seq, sequence, cells = self._pool_of(options)
        self._check_pickable(cells)
        self._pool = []
        sizes = []
        for k, c in enumerate(cells):
            size, density, com, friction = self._box_properties(seq, k, c)
            sizes.append(size)
            half = (size / 2).tolist()
            mat = sapien.physx.PhysxMaterial(friction, friction, 0.0)
            b = self.scene.create_actor_builder()
            b.add_box_collision(half_size=half, material=mat, density=density)
            b.add_box_visual(
                half_size=half, material=sapien.render.RenderMaterial(base_color=[0.6, 0.6, 0.6, 1])
            )
            b.initial_pose = self._park_pose(k)
            actor = b.build(name=f"box_{k}")
            for shape in actor._bodies[0].collision_shapes:
                shape.set_contact_offset(CONTACT_OFFSET_CELLS * self.cell_size_m)
                shape.set_rest_offset(0.0)
            if np.any(com):
                actor._bodies[0].cmass_local_pose = sapien.Pose(p=com.tolist())
            self._park(actor, k)
            self._pool.append(actor)
        self._pool_cells = cells
        self._pool_size_m = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
        self._sequence = sequence
        self._pool_key = (seq, len(sequence), cells.tobytes())
        self.boxes, self.records, self._measured, self._current = [], [], [], None
        self._next_item = 0

    def _park(self, actor, k: int) -> None:
        """Box ``k`` out of the way: kinematic (no gravity, no contacts with the static ground),
        invisible, at its own spot 1 m under the ground."""
        body = actor._bodies[0]
        if not body.kinematic:
            body.set_linear_velocity([0.0, 0.0, 0.0])
            body.set_angular_velocity([0.0, 0.0, 0.0])
            body.kinematic = True
        actor.set_pose(self._park_pose(k))
        self._render_body(actor).visibility = 0.0

    def _unpark(self, actor, pose: sapien.Pose, colour) -> None:
        """A parked box, dynamic and visible again, at rest at ``pose``."""
        rb = self._render_body(actor)
        rb.visibility = 1.0
        for shape in rb.render_shapes:
            shape.material.base_color = [float(v) for v in colour]
        body = actor._bodies[0]
        body.kinematic = False
        actor.set_pose(pose)
        body.set_linear_velocity([0.0, 0.0, 0.0])
        body.set_angular_velocity([0.0, 0.0, 0.0])
        body.wake_up()

    @property
    def pool_size(self) -> int:
        """Boxes built for this episode's item sequence (:meth:`_pool_length`)."""
        return len(self._pool)

    def reset(self, seed=None, options=None):
        """ManiSkill's reset, reconfiguring (a new pool of boxes) when ``options["sequence"]``
        names another item sequence than the one the pool was built for."""
        options = dict(options or {})
        if self._pool_key is not None and not options.get("reconfigure", False):
            seq, sequence, cells = self._pool_of(options)
            if (seq, len(sequence), cells.tobytes()) != self._pool_key:
                options["reconfigure"] = True
        return super().reset(seed=seed, options=options)

    # ------------------------------------------------------------------ geometry helpers
    @property
    def wall_top_z(self) -> float:
        return float(self.container_origin_m[2] + self.container_spec.z_len * self.cell_size_m)

    def _max_item_height_m(self) -> float:
        if isinstance(self._source, np.ndarray):
            hmax = int(self._source[:, 2].max())
        else:
            sides_z = getattr(self._source, "sides_z", None)
            hmax = max(sides_z) if sides_z else self.container_spec.z_len
            hmax = min(hmax, self.container_spec.z_len)
        return hmax * self.cell_size_m

    def _travel_z(self, box_h: float) -> float:
        return max(self.wall_top_z, PAD_TOP_M) + box_h + TRAVEL_CLEARANCE_M

    def _home_tcp(self) -> np.ndarray:
        c = self._container_center
        return np.array([c[0], c[1], self._travel_z(self._max_item_height_m())])

    def _check_pickable(self, items: np.ndarray) -> None:
        side = np.max(items[:, :2]) * self.cell_size_m
        if side > self.pick_max_side_m:
            raise ValueError(
                f"a box side of {side:.3f} m does not fit the pick area "
                f"(largest side {self.pick_max_side_m:.3f} m): "
                "use smaller items or a smaller cell_size_m"
            )

    def _check_layout(self) -> None:
        """Every container corner at the floor and at travel height, the pad and home reachable."""
        cell = self.cell_size_m
        L, W, _ = (v * cell for v in self.container_spec.container_dims)
        o = self.container_origin_m
        hmin = cell
        tz = self._travel_z(self._max_item_height_m())
        m = 0.5 * cell  # the TCP stays at least half a cell inside
        pts = []
        for x in (o[0] + m, o[0] + L - m):
            for y in (o[1] + m, o[1] + W - m):
                pts += [
                    (f"container corner ({x:.2f}, {y:.2f}) at travel height", (x, y, tz), 0.0),
                    (f"container corner ({x:.2f}, {y:.2f}) on the floor", (x, y, o[2] + hmin), 0.0),
                    (f"container corner ({x:.2f}, {y:.2f}) turned", (x, y, o[2] + hmin), math.pi / 2),
                ]
        pad = self._pad_center
        far = self.pick_xy_range_m
        if self.conveyor is not None:  # picked anywhere up to the belt's end
            from .conveyor import BELT_TRAVEL_M

            far += BELT_TRAVEL_M
        for dx in (-self.pick_xy_range_m, far):
            pts.append(
                (f"pick pad ({pad[0] + dx:.2f}, {pad[1]:.2f})", (pad[0] + dx, pad[1], pad[2] + cell), 0.0)
            )
        home = self._home_tcp()
        rest = torch.as_tensor(self.agent.keyframes["rest"].qpos, dtype=torch.float32)[None]
        self.agent.robot.set_qpos(rest)
        try:
            self.motion.check_reachable([("home", tuple(home), 0.0)])
            for w in pts:
                self.motion.check_reachable([("home", tuple(home), 0.0), w])
        except UnreachableError as err:
            raise UnreachableError(f"layout out of reach, move container_origin_m: {err}") from None

    # ------------------------------------------------------------------ episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self.suction.release()
        for k, actor in enumerate(self._pool):
            self._park(actor, k)
        self.boxes, self.records, self._measured = [], [], []
        self.frames, self.storyboard = [], []
        self.render_seconds = self.perception_seconds = 0.0
        self._current = None
        self._action_mask[:] = False
        self._step_invalid, self._step_penalty, self._step_gain = False, 0.0, 0.0
        self._last_executed = 0.0
        self._low, self._rest_steps, self._step_committed = None, 0, None
        self._dropped, self._held_v = set(), None
        self._judged = {}
        self._done = self._failed = False
        self._broken = None
        self.end_reason = ""
        self.failed_at, self.failed_boxes = None, []
        self._rng = np.random.default_rng(int(self._episode_seed[0]))
        self._rng_seed = int(self._episode_seed[0])
        self._next_item = 0
        self.engine.reset()
        robot = self.agent.robot
        if self._home_qpos is None:
            q0 = torch.as_tensor(self.agent.keyframes["rest"].qpos, dtype=torch.float32)[None]
            robot.set_qpos(q0)
            sol = self.motion.ik(self._home_tcp(), 0.0, q0)
            if sol is None:
                raise UnreachableError("home pose out of reach")
            self._home_qpos = sol.to(torch.float32).reshape(1, -1)
        robot.set_qpos(self._home_qpos)
        robot.set_qvel(torch.zeros_like(self._home_qpos))
        robot.set_joint_drive_targets(self._home_qpos, robot.active_joints)  # or the arm sags
        self.motion.cmd_p = self._home_tcp()
        self.motion.cmd_yaw = 0.0
        self.spawn_next_box()

    def _finish(self, reason: str) -> None:
        self._done = True
        self.end_reason = reason
        self._current = None
        self._action_mask[:] = False

    def _feasible_placements(self) -> np.ndarray:
        """``(L, W, 2)`` bool: where the engine's current item may be placed with ``place_at``
        (the engine's footprint heights: inside, under the top, supported by the rule)."""
        eng = self.engine
        z = eng.footprint_heights()  # (1, 2, L, W), -1 where infeasible
        return (z[0] >= 0).permute(1, 2, 0).cpu().numpy().copy()

    def spawn_next_box(self) -> dict | None:
        """Spawn the next item on the pick pad, measure it and show it to the engine.

        Ends the episode (``info["done"]``) when there is no next item or it fits nowhere.
        """
        if self.num_boxes is not None and self._next_item >= self.num_boxes:
            self._finish(f"{self.num_boxes} boxes done")
            return None
        if self._next_item >= len(self._sequence):
            self._finish("item sequence exhausted")
            return None
        k = self._next_item
        if k >= len(self._pool):
            self._finish(
                f"the box pool ({len(self._pool)} boxes, as many as the bin's volume can take) is used "
                "up: boxes were measured smaller than they are"
            )
            return None
        self._next_item += 1
        cells = self._pool_cells[k].copy()
        size = self._pool_size_m[k].copy()
        xy, yaw, colour = self._pad_draws()
        actor = self._pool[k]
        if self.conveyor is not None:
            self.conveyor.restart()
        self._unpark(
            actor, sapien.Pose(p=[xy[0], xy[1], PAD_TOP_M + size[2] / 2 + 1e-4], q=quat_z(yaw)), colour
        )
        if self.conveyor is not None:  # it arrives moving with the belt
            actor._bodies[0].set_linear_velocity(self.conveyor.velocity_m_s().tolist())
        self.boxes.append(actor)
        for _ in range(max(1, round(SPAWN_SETTLE_S * self.sim_freq))):
            self._before_simulation_step()
            self.scene.step()
        est = self._measure(actor, size, cells, k)
        est["belt_m"] = 0.0 if self.conveyor is None else self.conveyor.travel_m()  # at the picture
        self._measured.append({**est, "colour": colour})
        self._current = self._current_box(k)
        items = torch.as_tensor(np.asarray(est["cells"], dtype=np.int32)[None])
        if not self.container_spec.fits_empty(est["cells"]):
            self._finish(f"measured box {est['cells'].tolist()} cells is larger than the container")
            return self._current
        self.engine.show(items, self._mask)
        self._action_mask = self._feasible_placements()
        if not self._action_mask.any():
            self._finish(f"box {est['cells'].tolist()} fits nowhere")
        elif not self.high_level:
            self._plan_low_level()
        return self._current

    def _current_box(self, k: int) -> dict:
        """Box ``k`` on the pad: its actor, its true cells and size, and what the camera measured
        of it (``self._measured[k]``; a spawn and a restored state)."""
        return {
            "index": k,
            "actor": self._pool[k],
            "true_cells": self._pool_cells[k].copy(),
            "true_size_m": self._pool_size_m[k].copy(),
            **self._measured[k],
        }

    def _before_simulation_step(self):
        if self.conveyor is not None:
            self.conveyor.advance(1.0 / self.sim_freq)

    def tracked_top_m(self, cur: dict | None = None) -> np.ndarray:
        """The measured top-face centre of the box on the pad (``cur``, default the current one)
        where it is now: on a conveyor, moved by the belt's travel since the picture."""
        cur = self._current if cur is None else cur
        top = np.asarray(cur["top_center_m"], dtype=np.float64)
        return top if self.conveyor is None else top + self.conveyor.offset_m(cur["belt_m"])

    def _belt_frame(self, cur: dict):
        """The conveyor belt's frame for the pick's moves (:meth:`CartesianMotion.targets`):
        its offset since box ``cur``'s picture, ahead by a control step and
        :data:`~tibin.maniskill_task.conveyor.TRACKING_LEAD_S`; None without a conveyor."""
        if self.conveyor is None:
            return None
        from .conveyor import TRACKING_LEAD_S

        belt, since, dt = self.conveyor, float(cur["belt_m"]), self.control_timestep

        def frame(ahead: bool) -> np.ndarray:
            return belt.offset_m(since, dt + TRACKING_LEAD_S if ahead else 0.0)

        return frame

    def _pad_draws(self) -> tuple[np.ndarray, float, list[float]]:
        """The next box's random pose on the pad (xy, yaw) and colour, from the episode's RNG
        (six draws per box, in this order: the state restores the RNG by replaying them)."""
        r = self.pick_xy_range_m
        xy = self._pad_center[:2] + self._rng.uniform(-r, r, size=2)
        yaw = float(self._rng.uniform(-math.pi / 4, math.pi / 4))
        colour = [*self._rng.uniform(0.25, 0.95, size=3).tolist(), 1.0]
        return xy, yaw, colour

    def _measure(self, actor, size, cells, index: int = 0) -> dict:
        """Perception (or the ground truth with ``perception="ground_truth"``), of box ``index``."""
        t0 = time.perf_counter()
        if self.perception == "ground_truth":
            p = actor.pose.p[0].numpy().astype(np.float64)
            yaw = yaw_of(actor.pose.q[0].numpy())
            out = {
                "measured_size_m": size.copy(),
                "cells": cells.copy(),
                "top_center_m": p + [0, 0, size[2] / 2],
                "yaw": yaw,
                "num_points": 0,
            }
        else:
            cam = self._sensors["pick_camera"]
            self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
            rc = cam.camera._render_cameras[0]
            rc.take_picture()
            data = rc.get_picture("PositionSegmentation")
            pos = data[..., :3].astype(np.float64) / 1000.0  # integer millimetres
            seg = data[..., 3]
            model = np.asarray(rc.get_model_matrix(), dtype=np.float64)
            box_id = int(actor._objs[0].per_scene_id)
            r = self.realism
            if r.depth_noise_m or r.depth_dropout or r.segmentation_from_depth:
                pos, seg = self._realistic_picture(pos, seg, model, box_id, index)
            est = estimate_box(
                pos,
                seg,
                model,
                box_id,
                PAD_TOP_M,
                self.cell_size_m,
                2 * math.tan(PICK_CAMERA_FOV / 2) / self.pick_camera_px,
                clearance_m=self.clearance_m,
            )
            out = {
                "measured_size_m": est.size_m,
                "cells": est.cells,
                "top_center_m": est.top_center_m,
                "yaw": est.yaw_rad,
                "num_points": est.num_points,
            }
        self.perception_seconds += time.perf_counter() - t0
        return out

    def _realistic_picture(self, pos, seg, model, box_id: int, index: int):
        """The pick camera's picture with the realism switches: depth noise, dropouts (no depth,
        no segment) and, with ``segmentation_from_depth``, the box's pixels found as those on
        the pad more than ``SEGMENTATION_MIN_HEIGHT_M`` above it (the actor ids unused)."""
        from .perception import lift_points, pixel_rays
        from .realism import SEGMENTATION_MIN_HEIGHT_M, noise_rng

        r = self.realism
        rng = noise_rng(self._rng_seed, index, 0)
        hit = pos[..., 2] < 0  # OpenGL: -z forward; 0 where the ray hits nothing
        noise = rng.normal(0.0, r.depth_noise_m, hit.shape) if r.depth_noise_m else 0.0
        dropped = rng.uniform(size=hit.shape) < r.depth_dropout
        pos = pos.copy()
        pos[..., 2] = np.where(hit & ~dropped, pos[..., 2] + noise, 0.0)
        seg = np.where(dropped, 0, seg)
        if r.segmentation_from_depth:
            pitch = 2 * math.tan(PICK_CAMERA_FOV / 2) / self.pick_camera_px
            depth = -pos[..., 2:3]
            cam = np.concatenate([pixel_rays(pos.shape[:2], pitch) * depth, pos[..., 2:3]], axis=-1)
            world = lift_points(cam.reshape(-1, 3), model).reshape(cam.shape)
            pad = self._pad_center
            on_pad = np.all(np.abs(world[..., :2] - pad[:2]) <= PAD_HALF_M, axis=-1)
            above = world[..., 2] > pad[2] + SEGMENTATION_MIN_HEIGHT_M
            seg = np.where(hit & ~dropped & on_pad & above, box_id, 0)
        return pos, seg

    # ------------------------------------------------------------------ pictures
    def _picture(self) -> np.ndarray:
        t0 = time.perf_counter()
        img = self.render_rgb_array()
        img = img[0].cpu().numpy() if hasattr(img, "cpu") else np.asarray(img)[0]
        self.render_seconds += time.perf_counter() - t0
        return img.astype(np.uint8)

    def _check_suction_load(self) -> None:
        """Realism ``suction_max_n``: a held box whose weight plus the force to accelerate it
        exceeds the cup's limit drops (its record's failure: ``dropped``)."""
        limit = self.realism.suction_max_n
        if limit is None or not self.suction.holding:
            self._held_v = None
            return
        box = self.suction.box
        v = box.linear_velocity[0].numpy().astype(np.float64)
        a = np.zeros(3) if self._held_v is None else (v - self._held_v) / self.control_timestep
        self._held_v = v
        force = float(box._bodies[0].mass) * float(np.linalg.norm(a + [0.0, 0.0, 9.81]))
        if force > limit:
            self.suction.release()
            self._held_v = None
            self._dropped.add(self._pool.index(box))

    def _on_control_step(self) -> None:
        self._check_suction_load()
        if self.capture_frames and self.motion.control_steps % self.frame_every == 0:
            self.frames.append(self._picture())

    # ------------------------------------------------------------------ suction (low level too)
    def attach(self) -> None:
        """Suction on: hold the box on the pad (SuctionError unless the cup is on its top face)."""
        if self._current is None:
            raise SuctionError("no box on the pick pad")
        self.suction.attach(self._current["actor"], self._current["true_size_m"] / 2)

    def release(self) -> None:
        """Suction off."""
        self.suction.release()

    # ------------------------------------------------------------------ planning
    def policy_action(self, policy):
        """What ``policy`` (a :class:`tibin.decision.Policy`: a heuristic or a trained agent)
        does with the box on the pad, as an action for :meth:`step`: an ``(x, y, orientation)``
        array of the action space (``(3,)`` int64), or None when the policy closes the bin (its
        item fits nowhere for it: call :meth:`close_bin`) or no box waits.

        A decision by target is returned as it is; an HHPPO action (0..5) is resolved to the
        placement ``engine.place`` would make (``engine.resolve``: its Eq. 7 fallback included,
        the engine unchanged), so that the robot packs what
        :func:`tibin.evaluate.evaluate` packs with the same policy."""
        if self._done or self._current is None:
            return None
        d = policy.act(self.engine, self._mask)
        if bool(d.closed[0]):
            return None
        if d.actions is not None:
            return self._hhppo_target(int(d.actions[0]))
        return np.asarray(d.targets[0].cpu().numpy(), dtype=np.int64).reshape(3)

    def _hhppo_target(self, action: int) -> np.ndarray:
        """``(x, y, orientation)`` where ``engine.place`` would put the current box for HHPPO
        ``action`` (``engine.resolve``: its fallback included, nothing placed)."""
        r = self.engine.resolve(torch.tensor([action], dtype=torch.int32))[0].cpu().numpy()
        return np.array([r[0], r[1], r[2]], dtype=np.int64)

    def _parse_action(self, action) -> np.ndarray:
        """The ``(x, y, orientation)`` of a high-level action, ``(3,)`` int64: an element of
        :attr:`single_action_space` (``contains``; also batched ``(1, 3)``, or a torch tensor).
        Anything else is one ``ValueError`` line; nothing is converted that the space refuses."""
        space = self.single_action_space
        name = f"MultiDiscrete({space.nvec.tolist()})"
        if isinstance(action, bool | int | np.integer) or (
            isinstance(action, np.ndarray | torch.Tensor) and action.ndim == 0
        ):
            raise ValueError(
                f"a single number is not an action ({action!r}): give (x, y, orientation) in "
                f"{name}; HHPPO actions (0..5) are no step() actions any more, "
                "env.unwrapped.policy_action(policy) turns a policy's choice into a placement"
            )
        if isinstance(action, torch.Tensor):
            a = action.detach().cpu().numpy()
        else:
            try:
                a = np.asarray(action)
            except (TypeError, ValueError):  # ragged lists and the like
                a = np.asarray(None)
        if a.shape not in ((3,), (1, 3)):
            raise ValueError(
                f"an action is (x, y, orientation) in {name}, shape (3,) or (1, 3); got {action!r}"
            )
        a = a.reshape(3)
        if a.dtype.kind == "f" and np.isfinite(a).all() and (a == np.round(a)).all():
            a = a.astype(np.int64)  # whole numbers as floats: ManiSkill's h5 trajectories store float32
        if a.dtype == object or not np.can_cast(a.dtype, space.dtype):
            raise ValueError(f"an action is 3 integers (x, y, orientation) in {name}; got {action!r}")
        if not space.contains(a):
            raise ValueError(f"action {a.tolist()} is outside the action space {name}")
        return a.astype(np.int64)

    def _fallback_target(self) -> np.ndarray:
        """The best grid candidate by priority sorting (``grid-priority``'s choice among the
        engine's :data:`~tibin.setting.DEFAULT_GRID_ACTIONS` bottom-left footprints), what
        :class:`tibin.env.BinPackVectorEnv` places in grid mode for an invalid action."""
        from tibin.setting import DEFAULT_GRID_ACTIONS

        eng = self.engine
        eng.enable_grid(DEFAULT_GRID_ACTIONS, "bottom-left")
        if int(eng.show_grid(self._mask)[0]) == 0:  # the box fits somewhere: it cannot happen
            raise RuntimeError(f"no grid candidate for box {self._current['cells'].tolist()}")
        targets, _ = eng.grid_targets()
        return targets[0].cpu().numpy().astype(np.int64)

    def _plan(self, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """Commit ``target`` (a checked action), or the fallback where it is infeasible, to the
        engine: ``(placement row (PL_* fields), invalid)``. With
        :attr:`strict` an infeasible target is a ``ValueError`` that changes nothing."""
        from tibin import kernels

        x, y, o = (int(v) for v in target)
        invalid = not bool(self._action_mask[x, y, o])
        if invalid:
            if self.strict:
                raise ValueError(
                    f"box {self._current['cells'].tolist()} cannot be placed at (x, y, orientation) "
                    f"{[x, y, o]}: outside the container, unsupported under the "
                    f"{self.container_spec.support_rule!r} rule or too high "
                    "(info['action_mask'] is False there; strict=True refuses it)"
                )
            target = self._fallback_target()
        self.engine.place_at(torch.as_tensor(target.astype(np.int32)[None]), self._mask)
        r = self.engine.placed[0].cpu().numpy()
        fields = (
            kernels.PL_ORI,
            kernels.PL_X,
            kernels.PL_Y,
            kernels.PL_Z,
            kernels.PL_A,
            kernels.PL_B,
            kernels.PL_C,
        )
        return np.array([r[k] for k in fields]), invalid

    # ------------------------------------------------------------------ high-level step
    def _check_running(self) -> None:
        if self._broken:
            raise RuntimeError(f"the episode was aborted ({self._broken}); call reset()")
        if self._done:
            raise RuntimeError(f"the episode is over ({self.end_reason}); call reset()")

    def step(self, action):
        if not self.high_level:
            self._step_committed = None
            return super().step(action)
        self._check_running()
        if action is None:
            warnings.warn(
                "env.step(None) to close the bin is deprecated (None is not in the action space): "
                "call env.unwrapped.close_bin()",
                DeprecationWarning,
                stacklevel=2,
            )
            return self.close_bin()
        target = self._parse_action(action)  # ValueError here leaves everything as it was
        plan, invalid = self._plan(target)  # and here (strict)
        self._step_invalid = invalid
        self._step_penalty = float(PENALTY_OTHER_POINT) if invalid else 0.0
        try:
            rec = self._pick_and_place(plan)
        except UnreachableError as err:
            self._broken = f"unreachable: {err}"
            raise
        rec["requested"] = target.tolist()
        rec["invalid_action"] = invalid
        if not self._failed:
            self.spawn_next_box()
        return self._end_step(action)

    def close_bin(self):
        """End the episode now (``end_reason`` "closed by the policy"): a policy that finds no
        placement for the box on the pad (``policy_action`` returned None). Returns what
        :meth:`step` returns; ``success`` is judged on the boxes placed so far."""
        if not self.high_level:
            raise RuntimeError("close_bin() is a high-level action (high_level=True)")
        self._check_running()
        self._step_invalid, self._step_penalty = False, 0.0
        self._finish("closed by the policy")
        return self._end_step(None)

    def _end_step(self, action):
        """The rest of a high-level step: info, observation, reward (``get_reward``, as
        ManiSkill's ``step``), termination. The change in executed utilization is counted from
        the last step (or reset), so that the dense rewards of an episode sum to its final
        executed utilization (minus the penalties)."""
        self._elapsed_steps += 1
        now = self._executed_utilization()
        self._step_gain, self._last_executed = now - self._last_executed, now
        info = self.get_info()
        self._note_failure(info)
        obs = self.get_obs(info, unflattened=True)
        reward = self.get_reward(obs=obs, action=action, info=info)
        obs = self._flatten_raw_obs(obs)
        terminated = info["success"] | info["fail"]
        self._last_obs = obs
        return obs, reward, terminated, torch.zeros(1, dtype=torch.bool), info

    def _note_failure(self, info: dict) -> None:
        """At the first step that left a box out of tolerance: name the boxes, why
        (:meth:`failure_of`) and the placement during which it happened (it overrides "N boxes
        done" / "sequence exhausted"; a pick failure keeps its own reason)."""
        if not bool(info["fail"][0]) or self.failed_at is not None or not self.records:
            return
        self.failed_at = int(self.records[-1]["index"])
        why = {r["index"]: self.failure_of(r) for r in self.records}
        bad = [i for i, w in why.items() if w is not None]
        self.failed_boxes = bad
        if not (self._failed and self.end_reason):
            named = ", ".join(f"{i} ({why[i]})" for i in bad)
            self.end_reason = f"box(es) {named} out of tolerance while box {self.failed_at} was placed"

    def failure_of(self, rec: dict, err: dict | None = None) -> str | None:
        """Why a placed box is not as planned now, one of
        :data:`~tibin.maniskill_task.realism.FAILURES`, or None when it is: ``dropped`` (suction
        overloaded), ``not picked``, ``mis-measured`` (the camera's cells are not the box's),
        ``toppled`` (tilted past ``tilt_tol_deg``), ``moved after release`` (within tolerance
        when released, not now), else ``misplaced`` (out of tolerance when released).
        ``unreachable`` ends the episode with an :class:`UnreachableError` instead."""
        if rec.get("failure"):
            return rec["failure"]
        if not rec["picked"]:
            return "not picked"
        err = err or self._box_error(rec)
        if err["ok"]:
            return None
        true, meas = rec["true_cells"], rec["measured_cells"]
        if sorted(true[:2]) != sorted(meas[:2]) or true[2] != meas[2]:
            return "mis-measured"
        if err["tilt_deg"] >= self.tilt_tol_deg:
            return "toppled"
        return "moved after release" if rec.get("ok") else "misplaced"

    def _slow_descent_z(self, x: int, y: int, a: int, b: int, box_h_m: float) -> float:
        """TCP height (m) where the slow final descent of a box of height ``box_h_m`` onto the
        footprint ``[x, x + a) x [y, y + b)`` (cells) starts: its bottom ``final_margin_m`` above
        the highest stack within a cell of the footprint (the engine's heights), and above the
        wall top when the footprint touches a wall. A wall is a neighbour too: a box lowered
        fast past its top edge, 1.5 mm from it, can snag on it; the arm is thrown 1-3 cm off
        and the box released off target (``paper-m1`` seed 2 under ``stable``: box 33 in a
        corner at 400 Hz physics, box 24 at 80 solver iterations)."""
        cell = self.cell_size_m
        L, W, _ = self.container_spec.container_dims
        xs, ys = slice(max(0, x - 1), min(L, x + a + 1)), slice(max(0, y - 1), min(W, y + b + 1))
        hs = self.engine.state.heights[0, xs, ys]
        near_top = float(self.container_origin_m[2]) + float(hs.max()) * cell
        if x == 0 or y == 0 or x + a == L or y + b == W:
            near_top = max(near_top, self.wall_top_z)
        return near_top + box_h_m + self.motion_config.final_margin_m

    def _waypoints(self, plan) -> tuple[list, np.ndarray]:
        """The eight TCP waypoints of the current box's pick and place for ``plan`` (a placement
        row: orientation, x, y, z, a, b, c), turned the other way round where the arm cannot
        reach one way (:func:`reachable_waypoints`), and the target's centre xy (m)."""
        cur = self._current
        ori, x, y, z, a, b, c = (int(v) for v in plan)
        cell = self.cell_size_m
        o = self.container_origin_m
        h = float(cur["measured_size_m"][2])
        top = np.asarray(cur["top_center_m"], dtype=np.float64)
        pick_yaw = float(cur["yaw"])
        target_xy = o[:2] + np.array([(x + a / 2) * cell, (y + b / 2) * cell])
        goal_xy = target_xy
        r = self.realism
        if r.pick_noise_m or r.pick_noise_deg or r.place_noise_m:  # the arm's own errors
            from .realism import noise_rng

            pick, place = (noise_rng(self._rng_seed, cur["index"], what) for what in (1, 2))
            top = top + np.array([*pick.normal(0.0, r.pick_noise_m, 2), 0.0])
            pick_yaw += math.radians(float(pick.normal(0.0, r.pick_noise_deg)))
            goal_xy = target_xy + place.normal(0.0, r.place_noise_m, 2)
        place_z = o[2] + z * cell + h + RELEASE_GAP_M
        travel = self._travel_z(h)
        slow_z = min(travel, max(place_z, self._slow_descent_z(x, y, a, b, h)))
        label = f"box {cur['index']} at cells ({x}, {y}, {z}) orientation {ori}"
        waypoints = reachable_waypoints(
            self.motion,
            label,
            place_yaws(ori, pick_yaw),
            lambda place_yaw: pick_place_waypoints(
                top, pick_yaw, goal_xy, place_yaw, travel, slow_z, place_z, APPROACH_M
            ),
        )
        return waypoints, target_xy

    def pick_place_script(self, waypoints: list) -> Iterator[tuple]:
        """The control of one pick and place along its eight :meth:`_waypoints`: yields
        ``("step", p, yaw, label)`` for each control step (the commanded TCP pose) and
        ``("attach",)`` / ``("release",)`` where suction switches. High-level steps execute it;
        :class:`tibin.maniskill_task.scripted.ScriptedPickPlace` turns it into low-level
        actions. The settling moves read the TCP between steps: step the env before the next.

        The descent's last part and the way back out of the gap run at
        ``MotionConfig.final_speed_m_s``: the 30 cm tool swings when it leaves at full speed, and
        its tube knocked a neighbour 8 mm aside (paper-m1 seed 3, stable, box 170 while box 182
        was placed beside it)."""
        m = self.motion
        final = self.motion_config.final_speed_m_s
        belt = self._belt_frame(self._current)  # on a conveyor the pick tracks the belt

        last = {}  # the last commanded pose (world)

        def move(i, settle=True, speed=None, frame=None):
            name, p, yw = waypoints[i]
            for q, y in m.targets(p, yw, settle=settle, speed_m_s=speed, frame=frame):
                last["p"] = q
                yield ("step", q, y, name)

        def hold(label, frame=None):
            for _ in range(HOLD_STEPS):
                last["p"] = m.cmd_p if frame is None else m.cmd_p + frame(True)
                yield ("step", last["p"], m.cmd_yaw, label)

        if belt is not None:  # the last commanded pose in the belt's frame
            m.cmd_p = m.cmd_p - belt(False)
        yield from move(0, settle=False, frame=belt)  # above the box
        yield from move(1, frame=belt)  # on the box
        yield ("attach",)
        yield from hold("attach", frame=belt)
        yield from move(2, settle=False, frame=belt)  # lift
        if belt is not None:  # back in the world: where the last command put the tool
            m.cmd_p = np.array(last["p"], dtype=np.float64)
        for i in (3, 4):  # above the target, into the bin
            yield from move(i, settle=waypoints[i][0] != "into the bin")
        yield from move(5, speed=final)  # release pose
        yield from hold("before release")
        yield ("release",)
        yield from move(6, settle=False, speed=final)  # out of the gap
        yield from move(7, settle=False)  # retreat

    def _record_head(self, k: int) -> dict:
        """What the placement record of box ``k`` says of the box itself: its index, its true
        cells and size, and what the camera measured (a new record and a restored one)."""
        m = self._measured[k]
        return {
            "index": k,
            "true_cells": self._pool_cells[k].tolist(),
            "true_size_m": self._pool_size_m[k].tolist(),
            "measured_cells": m["cells"].tolist(),
            "measured_size_m": [float(v) for v in m["measured_size_m"]],
        }

    def _new_record(self, plan) -> dict:
        """The record of the current box's placement ``plan``, before the arm moves."""
        ori, x, y, z, a, b, c = (int(v) for v in plan)
        return {
            **self._record_head(self._current["index"]),
            "orientation": ori,
            "position": [x, y, z],
            "size": [a, b, c],
            "picked": False,
            "as_planned": False,
        }

    def _close_record(self, rec: dict, target_xy, steps0: int, t0: float, render0: float) -> dict:
        """The record's planned centre, errors and costs, appended to :attr:`records`; the pad is
        empty until the next spawn."""
        cur = self._current
        cell, o, z = self.cell_size_m, self.container_origin_m, rec["position"][2]
        rec["actor"] = cur["actor"]
        rec["planned_center_m"] = [
            float(target_xy[0]),
            float(target_xy[1]),
            float(o[2] + z * cell + cur["true_size_m"][2] / 2),
        ]
        rec.update(self._box_error(rec))
        if rec["index"] in self._dropped:
            rec["failure"] = "dropped"
            rec["ok"] = False
        rec["as_planned"] = bool(rec["picked"] and rec["ok"])
        rec["control_steps"] = self.motion.control_steps - steps0
        rec["wall_s"] = time.perf_counter() - t0 - (self.render_seconds - render0)
        self.records.append(rec)
        self._current = None
        self._action_mask[:] = False
        return rec

    def _pick_and_place(self, plan: np.ndarray) -> dict:
        t0 = time.perf_counter()
        steps0 = self.motion.control_steps
        render0 = self.render_seconds
        cur = self._current
        waypoints, target_xy = self._waypoints(plan)
        rec = self._new_record(plan)
        actor = cur["actor"]
        try:
            for event in self.pick_place_script(waypoints):
                if event[0] == "step":
                    self.motion._control_step(event[1], event[2], event[3])
                elif event[0] == "attach":
                    self.attach()
                    rec["picked"] = True
                    rel = actor.pose.sp.inv() * self.agent.tcp.pose.sp  # the cup in the box frame
                    rec["grip_offset_m"] = [float(v) for v in rel.p[:2]]
                    rec["grip_yaw_deg"] = math.degrees(yaw_of(rel.q))  # cup yaw in the box frame (~0)
                    if self.capture_storyboard:
                        self.storyboard.append((f"pick {cur['index']}", self._picture()))
                else:
                    self.release()
                    if self.capture_storyboard:
                        self.storyboard.append((f"place {cur['index']}", self._picture()))
        except SuctionError as err:
            self.release()
            rec["error"] = str(err)
            self._failed = True
            self.end_reason = f"box {cur['index']}: {err}"
        except UnreachableError:
            self.release()
            raise
        return self._close_record(rec, target_xy, steps0, t0, render0)

    # ------------------------------------------------------------------ evaluation
    @staticmethod
    def _box_pose(actor) -> tuple[np.ndarray, np.ndarray]:
        """A box's world position and ``(w, x, y, z)`` quaternion, float64: its entity's pose,
        the one ManiSkill's ``actor.pose`` wraps in batched tensors (read directly, 1 us instead
        of 35)."""
        sp = actor._objs[0].pose
        return np.asarray(sp.p, dtype=np.float64), np.asarray(sp.q, dtype=np.float64)

    def _box_error(self, rec: dict) -> dict:
        p, q = self._box_pose(rec["actor"])
        planned = np.asarray(rec["planned_center_m"])
        err_xy = float(np.linalg.norm(p[:2] - planned[:2]))
        err_z = float(abs(p[2] - planned[2]))
        w, qx, qy, qz = q
        r22 = 1 - 2 * (qx * qx + qy * qy)
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, r22))))
        alpha = math.degrees(yaw_of(q))  # direction of the box's own x axis (its true l side)
        l_cells, w_cells = rec["true_cells"][0], rec["true_cells"][1]
        a, b = rec["size"][0], rec["size"][1]
        if l_cells == w_cells:
            want, period = 0.0, 90.0
        elif (l_cells, w_cells) == (a, b):
            want, period = 0.0, 180.0
        elif (l_cells, w_cells) == (b, a):
            want, period = 90.0, 180.0
        else:  # mis-measured: compare with the nearer axis
            want, period = 0.0, 90.0
        d = (alpha - want) % period
        err_yaw = float(min(d, period - d))
        size_ok = sorted([l_cells, w_cells]) == sorted([a, b]) and rec["true_cells"][2] == rec["size"][2]
        ok = (
            err_xy < self.xy_tol_m
            and err_z < self.z_tol_m
            and err_yaw < self.yaw_tol_deg
            and tilt < self.tilt_tol_deg
            and size_ok
        )
        return {
            "error_xy_m": err_xy,
            "error_z_m": err_z,
            "error_yaw_deg": err_yaw,
            "tilt_deg": tilt,
            "ok": bool(ok),
        }

    def _box_ok(self, rec: dict) -> bool:
        """A placed box is within tolerance now (picked, not dropped, its pose right).

        The verdict of a box whose pose is bit for bit the one it was last judged at is kept
        (:attr:`_judged`; a box at rest, asleep in PhysX, keeps its pose): ``evaluate()`` runs at
        every control step in low-level mode, where a bin of 80 boxes spent 5.7 ms judging them
        all against 1.2-2.2 ms of physics."""
        if not rec["picked"] or rec.get("failure"):
            return False
        p, q = self._box_pose(rec["actor"])
        key = (*p.tolist(), *q.tolist())
        seen = self._judged.get(rec["index"])
        if seen is not None and seen[0] == key:
            return seen[1]
        ok = bool(self._box_error(rec)["ok"])
        self._judged[rec["index"]] = (key, ok)
        return ok

    def _executed_utilization(self) -> float:
        vol = sum(int(np.prod(r["size"])) for r in self.records if self._box_ok(r))
        return vol / self.container_spec.volume

    def evaluate(self) -> dict:
        oks = [self._box_ok(r) for r in self.records]
        n_ok = int(sum(oks))
        vol_ok = sum(int(np.prod(r["size"])) for r, ok in zip(self.records, oks) if ok)
        all_ok = all(oks)
        fail = self._failed or not all_ok or bool(self._broken)
        last = self.records[-1] if self.records else None
        cur = self._current

        def t(v, dtype=torch.float32):
            return torch.as_tensor(np.asarray(v), dtype=dtype)[None]

        def box_field(key, default):
            if last is not None:
                return last[key]
            return default

        out = {
            "success": t(self._done and all_ok and not fail, torch.bool),
            "fail": t(fail, torch.bool),
            "done": t(self._done, torch.bool),
            "num_placed": t(len(self.records), torch.int32),
            "num_as_planned": t(n_ok, torch.int32),
            "planned_utilization": t(float(self.engine.utilization[0])),
            "executed_utilization": t(vol_ok / self.container_spec.volume),
            "box_true_size_m": t(box_field("true_size_m", [0.0] * 3)),
            "box_true_cells": t(box_field("true_cells", [0] * 3), torch.int32),
            "box_measured_size_m": t(box_field("measured_size_m", [0.0] * 3)),
            "box_measured_cells": t(box_field("measured_cells", [0] * 3), torch.int32),
            "placement_error_xy_m": t(box_field("error_xy_m", 0.0)),
            "placement_error_z_m": t(box_field("error_z_m", 0.0)),
            "placement_error_yaw_deg": t(box_field("error_yaw_deg", 0.0)),
            "placement_tilt_deg": t(box_field("tilt_deg", 0.0)),
            "placed_as_planned": t(last is not None and oks[-1], torch.bool),
            "next_box_measured_cells": t(cur["cells"] if cur is not None else [0, 0, 0], torch.int32),
            "next_box_true_cells": t(cur["true_cells"] if cur is not None else [0, 0, 0], torch.int32),
            "action_mask": torch.as_tensor(self._action_mask.copy())[None],
            "invalid_action": t(self._step_invalid, torch.bool),
            "penalty": t(self._step_penalty),
            "executed_utilization_change": t(self._step_gain),
            # low-level mode: a box was placed in this step (and placed_as_planned says how)
            "box_committed": t(self._step_committed is not None, torch.bool),
            # why the first box out of tolerance is: 0 none, else 1 + its index in realism.FAILURES
            "failure_code": t(self._failure_code(oks), torch.int32),
        }
        return out

    def _failure_code(self, oks: list[bool]) -> int:
        from .realism import FAILURES

        if self._broken:
            return 1 + FAILURES.index("unreachable")
        for r, ok in zip(self.records, oks):
            if not ok:
                return 1 + FAILURES.index(self.failure_of(r))
        return 0

    def _get_obs_extra(self, info: dict):
        s = self.engine.state
        from tibin.types import OCCUPIED

        cur = self._current
        if cur is not None:
            cells = torch.as_tensor(np.asarray(cur["cells"], dtype=np.float32))[None]
            top = self.tracked_top_m(cur).astype(np.float32)
            pose = torch.as_tensor(np.concatenate([top, np.asarray(quat_z(cur["yaw"]), dtype=np.float32)]))[
                None
            ]
        else:
            cells = torch.zeros(1, 3)
            pose = torch.zeros(1, 7)
        heightmap = s.heights[:1].to(torch.float32)
        voxels = (s.grid[:1] == OCCUPIED).to(torch.float32)
        action_mask = torch.as_tensor(self._action_mask.copy())[None]  # (1, L, W, 2) bool
        if self.obs_mode == "state":  # one flat vector: ManiSkill concatenates (1, D) pieces
            heightmap, voxels = heightmap.reshape(1, -1), voxels.reshape(1, -1)
            action_mask = action_mask.reshape(1, -1).to(torch.float32)
        extra = {}
        if not self.high_level:  # the planned pose of the box on the pad: centre (m), yaw quaternion
            target = self._low["target_pose"] if self._low is not None else np.zeros(7, dtype=np.float32)
            extra["target_pose"] = torch.as_tensor(target, dtype=torch.float32)[None]
        return dict(
            **extra,
            tcp_pose=self.agent.tcp.pose.raw_pose,
            heightmap=heightmap,
            voxels=voxels,
            box_size_cells=cells,
            box_pose=pose,
            holding=torch.tensor([float(self.suction.holding)]),
            action_mask=action_mask,
        )

    # ------------------------------------------------------------------ rewards (module docstring)
    def compute_dense_reward(self, obs, action, info):
        """Percentage points of the bin volume: ``100 * executed_utilization_change - penalty``
        (high-level); with ``high_level=False`` the staged reward of :meth:`_low_level_reward`."""
        if not self.high_level:
            return torch.tensor([self._low_level_reward()], dtype=torch.float32)
        gain = info["executed_utilization_change"].to(torch.float32)
        return 100.0 * gain - info["penalty"].to(torch.float32)

    def compute_normalized_dense_reward(self, obs, action, info):
        """``dense / 100``: fractions of the bin volume (at most 1 per step and per episode);
        low-level: ``dense / LOW_LEVEL_STAGES``, in [0, 1]."""
        scale = 100.0 if self.high_level else LOW_LEVEL_STAGES
        return self.compute_dense_reward(obs, action, info) / scale

    def compute_sparse_reward(self, obs, action, info):
        """1.0 where the episode ended with ``success``, else 0 (no -1 for ``fail``)."""
        return info["success"].to(torch.float32)
