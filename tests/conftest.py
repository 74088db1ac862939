"""Shared pytest fixtures: Taichi is initialised once per session, on the CPU.

``TIBIN_TEST_TAICHI_ARCH=cuda`` (or ``vulkan``) runs the same tests on that Taichi backend, the
torch tensors staying on the CPU (Taichi copies them to the device and back around each launch):
``benchmarks/gpu_check.sh`` does this on a GPU machine. CI never sets it.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

#: the Taichi backend of the test session
TEST_TAICHI_ARCH = os.environ.get("TIBIN_TEST_TAICHI_ARCH", "cpu")


@pytest.fixture(scope="session", autouse=True)
def _taichi():
    """Initialise Taichi once on ``TEST_TAICHI_ARCH`` (a no-op when something already did)."""
    from tibin.engine import init_taichi

    init_taichi(TEST_TAICHI_ARCH)


@pytest.fixture
def case_dir(tmp_path, monkeypatch):
    """A fresh working directory for a command-line case, with a fixed memory limit."""
    d = tmp_path / "case"
    d.mkdir()
    monkeypatch.chdir(d)
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(8 << 30))  # the same verdicts on any machine
    return d
