"""What the benchmark scripts share: importing this module (beside them) sets
``TI_SKIP_VERSION_CHECK`` and puts the checkout on ``sys.path`` (they run from a checkout
without installing), and :func:`machine_info` gives the facts about the machine a benchmark ran
on, which they write into their JSON results next to the numbers."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SHARED = REPO_ROOT.parent / "shared"  # CI puts shared/ beside the repository
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


def machine_info(taichi_arch: str = "cpu", device: str = "cpu") -> dict[str, Any]:
    """CPU model and cores, library versions, thread counts, the Taichi arch and torch device."""
    import gymnasium
    import taichi as ti

    cpu_model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    try:
        ti_threads = int(ti.lang.impl.current_cfg().cpu_max_num_threads)
    except Exception:  # not initialised or the attribute moved
        ti_threads = None
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": cpu_model or platform.processor(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": affinity,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "taichi": ".".join(str(v) for v in ti.__version__),
        "taichi_arch": taichi_arch,
        "taichi_cpu_threads": ti_threads,
        "gymnasium": gymnasium.__version__,
        "device": device,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def add_outputs(ap, out: Path, markdown: Path | None = None) -> None:
    """``--out`` (the JSON results, default ``out``) and, given ``markdown``, ``--markdown`` (the
    tables): both written atomically at the end, and checked by :func:`check_outputs` before."""
    ap.add_argument("--out", type=Path, default=out, help="JSON results, written atomically (%(default)s)")
    if markdown is not None:
        ap.add_argument("--markdown", type=Path, default=markdown, help="the tables (%(default)s)")


def check_outputs(args, ap=None) -> None:
    """Check, before any work, that ``args.out`` (and ``args.markdown``, where the script has
    it) can be written (:func:`tibin._io.check_writable`), so that a bad path does not lose a
    long run's results at its end. A one-line ``ValueError``, or with ``ap`` the parser's error
    (exit 2)."""
    from tibin._io import check_writable

    try:
        for flag in ("--out", "--markdown"):
            name = flag[2:]
            if getattr(args, name, None) is not None:
                setattr(args, name, check_writable(getattr(args, name), flag))
    except ValueError as exc:
        if ap is None:
            raise
        ap.error(str(exc))


def args_record(args) -> dict[str, Any]:
    """The parsed arguments as the JSON results record them (paths as strings)."""
    return {k: os.fspath(v) if isinstance(v, Path) else v for k, v in vars(args).items()}


def grid_agent(ap, args):
    """``(setting, policy)``: the setting of ``args.preset`` / ``args.support`` / ``args.seed``
    and the grid-action agent ``args.policy`` made for it; the parser's one-line error (exit 2)
    for a policy that is not such an agent or was trained for another setting. The searches
    over an agent's candidates (``clairvoyant_beam.py``, ``rollout_improvement.py``) start so."""
    from tibin.policies import make_policy
    from tibin.setting import resolve_setting

    try:
        setting = resolve_setting(preset=args.preset, support_rule=args.support, seed=args.seed)
        policy = make_policy(args.policy, setting.spec)
        if getattr(policy, "grid_options", None) is None:
            raise ValueError(f"{args.policy} is not a grid-action agent")
    except ValueError as exc:
        ap.error(str(exc))
    return setting, policy


def run_record(start_load, command: str) -> dict[str, Any]:
    """The head of a results file: :func:`machine_info`, the load averages when the run started
    (``start_load``, from :func:`load_average`) and now, and the command that made it."""
    return {
        "machine": machine_info(),
        "load_average_start": start_load,
        "load_average_end": load_average(),
        "command": command,
    }
