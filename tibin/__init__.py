"""tibin: online 3D bin packing on many parallel bins (Taichi), heuristics and HHPPO.

``import tibin`` is light: torch, taichi and the simulator are imported by the submodules that
need them (:mod:`tibin.engine`, :mod:`tibin.env`, :mod:`tibin.maniskill_task`).
"""

__version__ = "0.1.0"

from .types import (
    EMPTY_SUPPORTED,
    EMPTY_UNSUPPORTED,
    NUM_ACTIONS,
    OCCUPIED,
    SUPPORT_RULES,
    ContainerSpec,
    SpecError,
)

__all__ = [
    "EMPTY_SUPPORTED",
    "EMPTY_UNSUPPORTED",
    "NUM_ACTIONS",
    "OCCUPIED",
    "SUPPORT_RULES",
    "ContainerSpec",
    "SpecError",
    "__version__",
]
