"""The task state of ``BinPackSuction-v1`` beyond the simulator's: what ``get_state_dict()`` adds.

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
            fill = math.nan if dtype.is_floating_point else 0
            t = torch.full((num_boxes, *shape), fill, dtype=dtype)
            for k, row in enumerate(rows):
                if row.get(name) is not None:
                    t[k] = _as_tensor(row[name], dtype).reshape(shape)
            out["box"][name] = t.reshape(1, -1)
    return out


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
