"""Taichi kernels (no ``ti.init``, no fields): see :mod:`tibin.kernels.packing`."""

from .packing import *  # noqa: F403
from .packing import __all__  # noqa: F401
