"""``scripts/run_maniskill.py`` (the robot runner) loaded as a module, its main not run."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_runner():
    """A fresh module of the runner (each test gets its own: the runner keeps no state)."""
    spec = importlib.util.spec_from_file_location("run_maniskill", ROOT / "scripts" / "run_maniskill.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
