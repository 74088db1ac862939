"""The task state of ``BinPackSuction-v1`` beyond the simulator's: what ``get_state_dict()`` adds.

:func:`pack` / :func:`unpack` are the format; :class:`TaskStateMixin` holds the env's
``get_state_dict`` / ``set_state_dict`` / ``set_state`` that use it.

ManiSkill's state dict holds the poses and velocities of the robot and of every box of the pool
(``actors/box_K``). A bin mid-episode is more than that: the packing engine's tensors, which box
is on the pad and what the camera measured of it, the plan and the record of every placed box,
whether suction holds a box, the commanded tool pose and the episode's end. This module turns
those into a flat ``dict[str, torch.Tensor]`` (each ``(1, ...)``: ManiSkill's batch of one
scene) and back, so that ``env.set_state_dict(env.get_state_dict())`` restores a bin exactly,
``RecordEpisode`` stores it with every step and ManiSkill's replay tool can set it.

Every leaf is a ``(1, D)`` tensor (ManiSkill flattens the state dict into one ``(1, S)`` vector
with ``torch.hstack``; the leaves keep their dtypes, so the flat vector is float64 and exact).
Keys (``N`` = the pool's boxes, :attr:`BinPackSuctionEnv.pool_size`):

- ``engine/<name>``: :meth:`tibin.engine.PackingEngine.state_dict` flattened (the ``BinState``
  fields by name, the current item and its candidates, the last placement);
- ``progress (1, 15)`` float64: :data:`PROGRESS` in that order; ``cmd_p (1, 3)``,
  ``held_rel_pose (1, 7)``, ``low_plan (1, 9)`` float64: :data:`VECTORS` (NaN when unset);
- ``end_reason``, ``broken`` ``(1, 256)`` uint8: :data:`TEXTS`;
- ``box/<field> (1, N * size)``: per box, :data:`MEASURED` (the camera's estimate when the box
  was put on the pad, for the boxes spawned so far) and :data:`RECORD` (its placement record,
  for the boxes placed so far); unused rows are 0 (NaN for floats).

(``engine`` and ``box`` are nested dicts: ``h5py`` would read a ``/`` in a key as a group.)
"""

from __future__ import annotations

import math

import numpy as np
import torch

#: scalar progress of the episode, the columns of ``progress``
PROGRESS = (
    "next_item",  # boxes spawned so far (index of the next box of the pool)
    "num_records",  # boxes placed so far (records)
    "current",  # index of the box on the pad, -1 if none
    "done",
    "failed",  # a pick failed
    "held",  # index of the box suction holds, -1 if none
    "last_executed",  # executed utilization at the last step (fraction)
    "cmd_yaw",  # the commanded tool yaw (rad)
    "control_steps",  # control steps run by the motion so far
    "rng_seed_hi",  # seed of the episode's RNG (the pad poses: replayed draws restore it),
    "rng_seed_lo",  # in two 16-bit halves (exact in the float32 of ManiSkill's flat state)
    "step_invalid",  # the last step's action was infeasible
    "step_penalty",  # and its penalty
    "step_gain",  # the last step's change in executed utilization (fraction)
    "failed_at",  # the box whose placement saw the first failure, -1 if none
)
#: more progress: the commanded tool position (m), the TCP pose in the held box's frame (suction:
#: p, q), and in low-level mode the current box's plan and record so far (target x, y,
#: orientation, picked, grip offset x, y (m), grip yaw (deg), control steps at its spawn, control
#: steps at rest)
VECTORS = {"cmd_p": 3, "held_rel_pose": 7, "low_plan": 9}
#: texts, each ``(1, 256)`` uint8 (UTF-8, zero padded): why the episode ended; why it was aborted
TEXTS = ("end_reason", "broken")
#: per-box fields of the measurement when a box is put on the pad: name -> (shape, dtype)
MEASURED = {
    "colour": ((4,), torch.float64),
    "dropped": ((), torch.bool),  # suction dropped it (realism suction_max_n)
    "cells": ((3,), torch.int32),
    "measured_size_m": ((3,), torch.float64),
    "top_center_m": ((3,), torch.float64),
    "yaw": ((), torch.float64),
    "num_points": ((), torch.int32),
    "belt_m": ((), torch.float64),  # the conveyor's travel at the picture (0 without one)
}
#: per-box fields of a placement record (``env.records[k]``) kept in the state
RECORD = {
    "orientation": ((), torch.int32),
    "position": ((3,), torch.int32),
    "size": ((3,), torch.int32),
    "requested": ((3,), torch.int32),
    "picked": ((), torch.bool),
    "invalid_action": ((), torch.bool),
    "as_planned": ((), torch.bool),
    "ok": ((), torch.bool),
    "planned_center_m": ((3,), torch.float64),
    "grip_offset_m": ((2,), torch.float64),
    "grip_yaw_deg": ((), torch.float64),
    "error_xy_m": ((), torch.float64),
    "error_z_m": ((), torch.float64),
    "error_yaw_deg": ((), torch.float64),
    "tilt_deg": ((), torch.float64),
    "control_steps": ((), torch.int32),
    "wall_s": ((), torch.float64),
    "failure_code": ((), torch.int32),  # a failure known when it happened: 1 + realism.FAILURES index
}
END_REASON_BYTES = 256


def _flat(t: torch.Tensor) -> torch.Tensor:
    return t.detach().cpu().reshape(1, -1).clone()


def _as_tensor(v, dtype: torch.dtype | None = None) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(v)) if not isinstance(v, torch.Tensor) else v
    return t if dtype is None else t.to(dtype)


def text_to_tensor(text: str) -> torch.Tensor:
    """``(1, 256)`` uint8: ``text`` in UTF-8, cut at 256 bytes, zero padded."""
    raw = text.encode("utf-8")[:END_REASON_BYTES]
    out = torch.zeros((1, END_REASON_BYTES), dtype=torch.uint8)
    out[0, : len(raw)] = torch.tensor(list(raw), dtype=torch.uint8)
    return out


def tensor_to_text(t) -> str:
    raw = bytes(int(v) for v in _as_tensor(t).reshape(-1).tolist())
    return raw.rstrip(b"\0").decode("utf-8", errors="replace")


def pack(
    engine_state: dict,
    progress: dict,
    texts: dict,
    measured: list[dict],
    records: list[dict],
    num_boxes: int,
) -> dict:
    """The task state (module docstring): ``engine_state`` an engine's ``state_dict()``,
    ``progress`` the :data:`PROGRESS` and :data:`VECTORS` values, ``texts`` the
    :data:`TEXTS`, ``measured[k]`` the
    measurement of box ``k`` (the spawned boxes, in order), ``records[k]`` its placement record
    (the placed boxes)."""
    out: dict = {"engine": {k: _flat(v) for k, v in engine_state.items()}}
    out["progress"] = torch.tensor([[float(progress[k]) for k in PROGRESS]], dtype=torch.float64)
    for k, n in VECTORS.items():
        v = progress.get(k)
        vec = np.full(n, math.nan) if v is None else np.asarray(v, dtype=np.float64).reshape(n)
        out[k] = torch.tensor(vec, dtype=torch.float64)[None]
    for k in TEXTS:
        out[k] = text_to_tensor(texts[k])
    out["box"] = {}
    for fields, rows in ((MEASURED, measured), (RECORD, records)):
        for name, (shape, dtype) in fields.items():
            np_dtype = _NUMPY[dtype]
            fill = np.full(shape, math.nan if dtype.is_floating_point else 0, dtype=np_dtype)
            col = np.empty((num_boxes, *shape), dtype=np_dtype)
            col[len(rows) :] = fill
            if rows:  # one NumPy conversion per field (a state is taken at every recorded step)
                col[: len(rows)] = [fill if row.get(name) is None else np.asarray(row[name]) for row in rows]
            out["box"][name] = torch.from_numpy(col.reshape(1, -1))
    return out


_NUMPY = {torch.int32: np.int32, torch.float64: np.float64, torch.bool: np.bool_}


def unpack(
    state: dict, engine_template: dict, num_boxes: int
) -> tuple[dict, dict, dict, list[dict], list[dict]]:
    """The inverse of :func:`pack`: ``(engine_state, progress, texts, measured, records)``
    (``engine_state`` shaped as ``engine_template``, an engine's ``state_dict()``; ``measured``
    of the ``next_item`` spawned boxes, ``records`` of the ``num_records`` placed ones, numbers
    as Python / NumPy values). Leaves may be tensors or arrays, ``(1, D)`` or ``(D,)`` (as the
    replay tool reads them from an h5 file). ``ValueError`` when a key is missing or a size does
    not fit this env (another item sequence: another pool)."""
    if not isinstance(state, dict):
        raise ValueError(f"a BinPackSuction-v1 task state is a dict, got {type(state).__name__}")
    box, eng = state.get("box", {}), state.get("engine", {})
    missing = [k for k in ("progress", *TEXTS, *VECTORS, "box", "engine") if k not in state]
    missing += [f"box/{k}" for k in (*MEASURED, *RECORD) if k not in box]
    missing += [f"engine/{k}" for k in engine_template if k not in eng]
    if missing:
        raise ValueError(f"not a BinPackSuction-v1 task state of this env: missing {missing}")
    n_state = _as_tensor(box["cells"]).numel() // 3
    if n_state != num_boxes:
        raise ValueError(
            f"the state is of a pool of {n_state} boxes, this env's pool has {num_boxes}: reset "
            "to the state's item sequence first (reset(options={'sequence': ...}))"
        )
    engine_state = {}
    for k, like in engine_template.items():
        v = _as_tensor(eng[k])
        if v.numel() != like.numel():
            raise ValueError(
                f"task state engine/{k}: {v.numel()} values, this env's engine has {like.numel()}"
            )
        engine_state[k] = v.to(like.dtype).reshape(like.shape)
    row = _as_tensor(state["progress"], torch.float64).reshape(-1).tolist()
    progress: dict = {k: row[i] for i, k in enumerate(PROGRESS)}
    ints = ("next_item", "num_records", "current", "held", "control_steps", "rng_seed_hi", "rng_seed_lo")
    for k in (*ints, "failed_at"):
        progress[k] = int(progress[k])
    for k in ("done", "failed", "step_invalid"):
        progress[k] = bool(progress[k])
    n, r = progress["next_item"], progress["num_records"]
    if not (0 <= r <= n <= num_boxes and -1 <= progress["current"] < n and -1 <= progress["held"] < n):
        raise ValueError(
            f"task state progress out of range: {r} placed, {n} spawned, box {progress['current']} on "
            f"the pad, box {progress['held']} held, of a pool of {num_boxes}"
        )
    for k in VECTORS:
        v = _as_tensor(state[k], torch.float64).reshape(-1).numpy()
        progress[k] = None if np.isnan(v).all() else v.copy()

    def rows(fields: dict, count: int) -> list[dict]:
        cols = {
            name: _as_tensor(box[name], dtype).reshape(num_boxes, *shape)
            for name, (shape, dtype) in fields.items()
        }
        out = []
        for k in range(count):
            r = {}
            for name, (shape, dtype) in fields.items():
                v = cols[name][k]
                if shape != ():
                    r[name] = v.numpy().copy()
                elif dtype == torch.bool:
                    r[name] = bool(v)
                else:
                    r[name] = float(v) if dtype.is_floating_point else int(v)
            out.append(r)
        return out

    return (
        engine_state,
        progress,
        {k: tensor_to_text(state[k]) for k in TEXTS},
        rows(MEASURED, progress["next_item"]),
        rows(RECORD, progress["num_records"]),
    )


class TaskStateMixin:
    """``get_state_dict`` / ``set_state_dict`` / ``set_state`` of ``BinPackSuctionEnv`` with the
    task's part (a mixin: it reads and restores the env's engine, pool, records and suction)."""

    def get_state_dict(self):
        """ManiSkill's state dict (the robot, every box of the pool, the controller) and, under
        ``"task"``, the rest of a bin mid-episode (this module)."""
        state = super().get_state_dict()
        state["task"] = self._task_state()
        return state

    def _task_state(self) -> dict:
        held, rel = -1, None
        if self.suction.holding:
            held = self._pool.index(self.suction.box)
            t = self.suction.tcp_in_box
            rel = np.concatenate([np.asarray(t.p, dtype=np.float64), np.asarray(t.q, dtype=np.float64)])
        progress = {
            "next_item": self._next_item,
            "num_records": len(self.records),
            "current": -1 if self._current is None else self._current["index"],
            "done": self._done,
            "failed": self._failed,
            "held": held,
            "last_executed": self._last_executed,
            "cmd_yaw": self.motion.cmd_yaw,
            "control_steps": self.motion.control_steps,
            # in two 16-bit halves: ManiSkill's flat state (get_state) is float32
            "rng_seed_hi": self._rng_seed >> 16,
            "rng_seed_lo": self._rng_seed & 0xFFFF,
            "step_invalid": self._step_invalid,
            "step_penalty": self._step_penalty,
            "step_gain": self._step_gain,
            "failed_at": -1 if self.failed_at is None else self.failed_at,
            "cmd_p": self.motion.cmd_p,
            "held_rel_pose": rel,
            "low_plan": self._low_plan_vector(),
        }
        texts = {"end_reason": self.end_reason, "broken": self._broken or ""}
        # without the grid candidates: policies enable them on the engine, and query them afresh
        from .realism import FAILURES

        measured = [{**m, "dropped": k in self._dropped} for k, m in enumerate(self._measured)]
        records = [
            {**r, "failure_code": 1 + FAILURES.index(r["failure"]) if r.get("failure") else 0}
            for r in self.records
        ]
        return pack(self.engine.state_dict(grid=False), progress, texts, measured, records, len(self._pool))

    def set_state_dict(self, state: dict, env_idx=None):
        """Restore a :meth:`get_state_dict` of this env's item sequence (the same pool of boxes):
        the simulator's part by ManiSkill, the bin, plan, records and suction from ``"task"``.
        ``ValueError`` (nothing changed) for a state without a task part or of another pool."""
        if not isinstance(state, dict) or "task" not in state:
            raise ValueError(
                "a BinPackSuction-v1 state has a 'task' part (the bin, the plan and the records): "
                "give what env.get_state_dict() returned"
            )
        engine_state, progress, texts, measured, records = unpack(
            state["task"], self.engine.state_dict(grid=False), len(self._pool)
        )
        self.suction.release()
        for actor in self._pool:  # ManiSkill sets the velocities of dynamic bodies only
            actor._bodies[0].kinematic = False
        super().set_state_dict({k: v for k, v in state.items() if k != "task"}, env_idx)
        n = progress["next_item"]
        for k, actor in enumerate(self._pool):
            if k >= n:
                self._park(actor, k)
            else:
                rb = self._render_body(actor)
                rb.visibility = 1.0
                for shape in rb.render_shapes:
                    shape.material.base_color = [float(v) for v in measured[k]["colour"]]
        self.engine.load_state_dict(engine_state)
        self._next_item = n
        self.boxes = self._pool[:n]
        self._measured = [{**m, "cells": m["cells"].astype(np.int64)} for m in measured]
        self._dropped = {k for k, m in enumerate(measured) if m["dropped"]}
        self._judged = {}
        self._held_v = None
        self.records = [self._restored_record(k, r) for k, r in enumerate(records)]
        cur = progress["current"]
        self._current = self._current_box(cur) if cur >= 0 else None
        self._done, self._failed = progress["done"], progress["failed"]
        self.end_reason, self._broken = texts["end_reason"], texts["broken"] or None
        self._last_executed = progress["last_executed"]
        self._step_invalid, self._step_penalty = progress["step_invalid"], progress["step_penalty"]
        self._step_gain = progress["step_gain"]
        self.failed_at = None if progress["failed_at"] < 0 else progress["failed_at"]
        self.failed_boxes = (
            [] if self.failed_at is None else [r["index"] for r in self.records if not self._box_ok(r)]
        )
        self.motion.cmd_p, self.motion.cmd_yaw = progress["cmd_p"], progress["cmd_yaw"]
        self.motion.control_steps = progress["control_steps"]
        self._rng_seed = (progress["rng_seed_hi"] << 16) | progress["rng_seed_lo"]
        self._rng = np.random.default_rng(self._rng_seed)
        for _ in range(n):  # the pad poses drawn so far
            self._pad_draws()
        if progress["held"] >= 0:
            rel = progress["held_rel_pose"]
            import sapien

            self.suction.hold(self._pool[progress["held"]], sapien.Pose(p=rel[:3], q=rel[3:]))
        if self._current is not None and not self._done:
            self._action_mask = self._feasible_placements()
        else:
            self._action_mask[:] = False
        self._low, self._rest_steps, self._step_committed = None, 0, None
        v = progress["low_plan"]
        if v is not None and self._current is not None and not self.high_level:
            picked = bool(v[3])
            self._plan_low_level(
                {
                    "target": v[:3].astype(np.int64),
                    "picked": picked,
                    "grip_offset_m": [float(v[4]), float(v[5])] if picked else None,
                    "grip_yaw_deg": float(v[6]) if picked else None,
                    "steps0": int(v[7]),
                    "rest_steps": int(v[8]),
                }
            )

    def _low_plan_vector(self) -> np.ndarray | None:
        """Low-level mode: the current box's plan and its record so far, as
        :data:`VECTORS` ``low_plan`` (None when there is none)."""
        low = self._low
        if low is None:
            return None
        rec = low["rec"]
        grip = rec.get("grip_offset_m", [math.nan, math.nan])
        return np.array(
            [
                *low["target"],
                float(rec["picked"]),
                *grip,
                rec.get("grip_yaw_deg", math.nan),
                low["steps0"],
                self._rest_steps,
            ],
            dtype=np.float64,
        )

    def _restored_record(self, k: int, r: dict) -> dict:
        """The placement record of box ``k`` from a task state (:data:`RECORD`)."""
        rec = self._record_head(k)
        for name in (
            "orientation",
            "picked",
            "as_planned",
            "ok",
            "invalid_action",
            "control_steps",
            "wall_s",
        ):
            rec[name] = r[name]
        for name in ("position", "size", "requested"):
            rec[name] = [int(v) for v in r[name]]
        for name in ("error_xy_m", "error_z_m", "error_yaw_deg", "tilt_deg"):
            rec[name] = r[name]
        rec["planned_center_m"] = [float(v) for v in r["planned_center_m"]]
        if rec["picked"]:
            rec["grip_offset_m"] = [float(v) for v in r["grip_offset_m"]]
            rec["grip_yaw_deg"] = r["grip_yaw_deg"]
        if r["failure_code"]:
            from .realism import FAILURES

            rec["failure"] = FAILURES[r["failure_code"] - 1]
        rec["actor"] = self._pool[k]
        return rec

    def set_state(self, state, env_idx=None):
        """A flat :meth:`get_state` vector back into :meth:`set_state_dict`: cut as the current
        state dict is laid out (ManiSkill's own ``set_state`` reads only the actors and the
        articulations, and would drop the controller and the task parts)."""
        from mani_skill.utils import common

        template = self.get_state_dict()
        flat = torch.as_tensor(state)
        if flat.ndim == 1:
            flat = flat[None]
        expected = int(common.flatten_state_dict(template, use_torch=True).shape[1])
        if flat.ndim != 2 or flat.shape[0] != 1 or flat.shape[1] != expected:
            raise ValueError(f"a flat state of this env is (1, {expected}), got {tuple(flat.shape)}")
        pos = 0

        def cut(t):
            nonlocal pos
            if isinstance(t, dict):
                return {k: cut(v) for k, v in t.items()}
            d = int(t.reshape(t.shape[0], -1).shape[1]) if t.ndim > 1 else 1
            piece = flat[:, pos : pos + d].to(t.dtype).reshape(t.shape)
            pos += d
            return piece

        self.set_state_dict(cut(template), env_idx)
