"""The kernels give the CPU's results on Taichi's other backends.

``tests/_backend_script.py`` runs one fixed workload (every kernel, masks that leave bins out)
once per backend, each in its own process (Taichi starts once per process), and the printed
digests must be equal. ``vulkan`` runs on Mesa's lavapipe, the software Vulkan driver that
``make bootstrap`` installs for SAPIEN (so it runs in CI); ``cuda`` only where torch sees a GPU
(``benchmarks/gpu_check.sh`` runs this file there).

Without ``kernels.layout._keep``, Taichi's Vulkan backend loses the entries that a kernel does
not write of an array it only writes (it copies to the device only the arrays a kernel reads):
the vulkan run then fails or differs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parent / "_backend_script.py"
ROOT = SCRIPT.parents[1]
#: where Vulkan loaders look for drivers (ICD manifests)
ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")


def _has_vulkan_driver() -> bool:
    return any(Path(d).is_dir() and any(Path(d).glob("*.json")) for d in ICD_DIRS)


def _required_here(arch: str) -> bool:
    """CI installs lavapipe (unless TIBIN_SKIP_ROBOT), so there a missing driver is a failure."""
    return arch == "vulkan" and os.environ.get("CI") == "true" and os.environ.get("TIBIN_SKIP_ROBOT") != "1"


def _run(arch: str) -> dict:
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), arch], capture_output=True, text=True, timeout=600, env=env, cwd=ROOT
    )
    assert proc.returncode == 0, f"{arch}: exit {proc.returncode}\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def cpu_result() -> dict:
    return _run("cpu")


@pytest.mark.parametrize("arch", ["vulkan", "cuda"])
def test_backend_matches_the_cpu(arch, cpu_result):
    if arch == "vulkan" and not _has_vulkan_driver() and not _required_here(arch):
        pytest.skip("no Vulkan driver (make bootstrap installs Mesa's lavapipe)")
    if arch == "cuda" and not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    assert set(cpu_result) == {"ep", "grid", "dblf", "grid-flat"}
    assert len(cpu_result["dblf"]) == 6 and all(0 < u <= 1 for u in cpu_result["dblf"])
    assert _run(arch) == cpu_result
