"""Shared pytest fixtures: Taichi is initialised once per session, on the CPU."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu():
    """Initialise Taichi on the CPU once (a no-op when something already initialised it)."""
    from tibin.engine import init_taichi

    init_taichi("cpu")
