"""A Panda arm with a long suction tool (``panda_suction``), for packing into a 20 cm deep bin.

ManiSkill's ``panda_stick`` carries a 10 cm stick under the hand (TCP 15 cm below the hand
frame): reaching the floor of a 20 cm deep bin with it would push the hand into the walls. This
agent is the same arm with a ``TOOL_LENGTH_M`` (default 0.30 m) tube, radius ``TOOL_RADIUS_M``,
and a suction cup at its tip; the TCP link ``panda_hand_tcp`` sits at the centre of the cup's
face, ``TOOL_OFFSET_M + TOOL_LENGTH_M`` below the hand frame (``+z`` of the hand points along
the tool).

The URDF is generated at run time from the installed ``panda_stick.urdf`` (mesh paths made
absolute, the stick replaced) into a per-user cache folder (``$XDG_CACHE_HOME/tibin`` or
``~/.cache/tibin``), together with a copy of its SRDF (the self-collision exclusions); the file
name carries a hash of its text, so a changed tool never reuses a stale file.

Joint gains: stiffness ``ARM_STIFFNESS`` / damping ``ARM_DAMPING`` (1e5 / 2e3 instead of
``panda_stick``'s 1e3 / 1e2): the stock gains lag ~0.1 s behind a moving target, which swings
the tool by ~15 mm while it descends between boxes.

Suction itself is not part of the URDF: :mod:`tibin.maniskill_task.motion` creates a PhysX drive
between ``panda_hand_tcp`` and the box at run time.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import numpy as np
import sapien
from mani_skill import PACKAGE_ASSET_DIR
from mani_skill.agents.base_agent import Keyframe
from mani_skill.agents.registration import register_agent
from mani_skill.agents.robots.panda.panda_stick import PandaStick

__all__ = ["PandaSuction", "suction_urdf_path", "TOOL_LENGTH_M", "TOOL_RADIUS_M", "TOOL_OFFSET_M"]

#: Tube length below the hand's mounting face, metres: the hand must stay above a 20 cm wall
#: while the cup touches a 2 cm box on the floor (0.20 - 0.02 + ~5 cm clearance + cup).
TOOL_LENGTH_M = 0.30
#: Tube radius, metres (``panda_stick``: 0.008); the cup below it has radius ``CUP_RADIUS_M``.
TOOL_RADIUS_M = 0.005
#: Cup radius, metres: well under half the smallest box side (2 cm at 1 cm cells, less the
#: clearance), so the cup never overhangs a box and clears a wall by millimetres.
CUP_RADIUS_M = 0.006
#: Cup height, metres.
CUP_HEIGHT_M = 0.01
#: Where the tube starts below the hand frame, metres (``panda_stick``'s stick starts at 0.05).
TOOL_OFFSET_M = 0.05
#: Joint PD gains of the arm (``panda_stick``: 1e3 / 1e2 / 100). ``damping / stiffness`` is the
#: tracking lag (s): 0.02 s keeps the tool within ~0.6 mm of a straight vertical descent at the
#: task's speeds; the stock gains (0.1 s lag) swing it by ~15 mm, enough to hit a neighbour.
ARM_STIFFNESS = 1e5
ARM_DAMPING = 2e3
ARM_FORCE_LIMIT = 200

_STOCK_DIR = Path(PACKAGE_ASSET_DIR) / "robots" / "panda"


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tibin"


def _tool_xml() -> str:
    tip = TOOL_OFFSET_M + TOOL_LENGTH_M
    tube_z = TOOL_OFFSET_M + TOOL_LENGTH_M / 2
    cup_z = tip - CUP_HEIGHT_M / 2

    def cyl(z, r, length, kind, colour=None):
        mat = f'<material name="{colour[0]}"><color rgba="{colour[1]}"/></material>' if colour else ""
        return (
            f'    <{kind}>\n      <origin xyz="0 0 {z:.6f}" rpy="0 0 0"/>\n      <geometry>\n'
            f'        <cylinder radius="{r:.6f}" length="{length:.6f}"/>\n      </geometry>{mat}\n'
            f"    </{kind}>\n"
        )

    grey = ("tube", "0.7 0.7 0.7 1")
    blue = ("cup", "0.1 0.3 0.8 1")
    return (
        cyl(tube_z, TOOL_RADIUS_M, TOOL_LENGTH_M - CUP_HEIGHT_M, "visual", grey)
        + cyl(cup_z, CUP_RADIUS_M, CUP_HEIGHT_M, "visual", blue)
        + cyl(tube_z, TOOL_RADIUS_M, TOOL_LENGTH_M - CUP_HEIGHT_M, "collision")
        + cyl(cup_z, CUP_RADIUS_M, CUP_HEIGHT_M, "collision")
    )


def _suction_urdf_text() -> str:
    text = (_STOCK_DIR / "panda_stick.urdf").read_text()
    # absolute mesh paths: the generated file lives outside the ManiSkill asset folder
    text = re.sub(
        r'filename="(franka_description/[^"]+)"', lambda m: f'filename="{_STOCK_DIR / m.group(1)}"', text
    )
    # replace the stick (a visual and a collision cylinder of the hand) with the long tool
    stick = re.compile(
        r"\s*<(visual|collision)>\s*<origin xyz=\"0 0 0\.1\"[^>]*/>\s*<geometry>\s*"
        r"<cylinder[^>]*/>\s*</geometry>\s*</\1>"
    )
    text, n = stick.subn("", text)
    if n != 2:
        raise RuntimeError(f"unexpected panda_stick.urdf: found {n} stick cylinders, expected 2")
    text, n = re.subn(
        r"(<link name=\"panda_hand\">.*?)(\s*</link>)",
        lambda m: m.group(1) + "\n" + _tool_xml().rstrip("\n") + m.group(2),
        text,
        count=1,
        flags=re.S,
    )
    if n != 1:
        raise RuntimeError("unexpected panda_stick.urdf: no panda_hand link")
    tip = TOOL_OFFSET_M + TOOL_LENGTH_M
    text, n = re.subn(
        r'(<joint name="panda_hand_tcp_joint" type="fixed">\s*<origin rpy="0 0 0" xyz=")0 0 0\.15(")',
        lambda m: f"{m.group(1)}0 0 {tip:.6f}{m.group(2)}",
        text,
    )
    if n != 1:
        raise RuntimeError("unexpected panda_stick.urdf: no panda_hand_tcp_joint at 0.15 m")
    return text


def suction_urdf_path() -> str:
    """Write (once) and return the path of the suction Panda's URDF in the cache folder."""
    text = _suction_urdf_text()
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    folder = _cache_dir()
    path = folder / f"panda_suction_{digest}.urdf"
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        srdf = (_STOCK_DIR / "panda_stick.srdf").read_text()
        for target, content in ((path.with_suffix(".srdf"), srdf), (path, text)):
            tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
            tmp.write_text(content)
            os.replace(tmp, target)  # atomic: parallel processes may race here
    return str(path)


@register_agent()
class PandaSuction(PandaStick):
    """Panda arm, long suction tool (see the module docstring). ``ee_link_name`` is the cup face."""

    uid = "panda_suction"
    urdf_path = None  # set per instance by __init__ (generated file)
    arm_stiffness = ARM_STIFFNESS
    arm_damping = ARM_DAMPING
    arm_force_limit = ARM_FORCE_LIMIT
    keyframes = dict(
        rest=Keyframe(
            # tool pointing straight down, TCP about 0.45 m in front of the base, 0.35 m up
            qpos=np.array([0.0, 0.0, 0.0, -np.pi * 0.6, 0.0, np.pi * 0.6, np.pi / 4]),
            pose=sapien.Pose(),
        )
    )

    def __init__(self, *args, **kwargs):
        self.urdf_path = suction_urdf_path()
        super().__init__(*args, **kwargs)
