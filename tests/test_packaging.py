"""Packaging and repo-plumbing checks: cheap import, dependency pins, entry points, CI wiring."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "taichi", "mani_skill", "sapien")


@pytest.fixture(scope="module")
def pyproject() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def _requirement(reqs: list[str], name: str) -> Requirement:
    found = [Requirement(r) for r in reqs if Requirement(r).name.lower() == name]
    assert len(found) == 1, f"expected exactly one {name!r} requirement in {reqs}"
    return found[0]


# (a) ------------------------------------------------------------------------------------------
def test_import_tibin_is_light():
    """`import tibin` must not drag in torch, taichi, mani_skill or sapien."""
    code = (
        "import json, sys\n"
        "import tibin\n"
        f"heavy = {HEAVY!r}\n"
        "loaded = sorted({m.split('.')[0] for m in sys.modules} & set(heavy))\n"
        "print(json.dumps(loaded))\n"
    )
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, f"`import tibin` failed:\n{proc.stderr}"
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert loaded == [], f"`import tibin` imported heavy modules: {loaded}"


# (b) ------------------------------------------------------------------------------------------
def test_torch_range_admits_pinned_cpu_build(pyproject):
    torch = _requirement(pyproject["project"]["dependencies"], "torch")
    assert torch.specifier.contains("2.13.0"), torch
    assert not torch.specifier.contains("3.0"), torch
    assert not torch.specifier.contains("2.0.0"), torch


def test_bootstrap_pins_a_torch_the_project_admits(pyproject):
    text = (ROOT / "scripts" / "bootstrap.sh").read_text()
    m = re.search(r'^TORCH_PIN="torch==([0-9][0-9.]*)"', text, re.M)
    assert m, 'scripts/bootstrap.sh must set TORCH_PIN="torch==X.Y.Z"'
    pin = Version(m.group(1))
    assert pin == Version("2.13.0")
    torch = _requirement(pyproject["project"]["dependencies"], "torch")
    assert torch.specifier.contains(pin)


def test_robot_extra_declared(pyproject):
    extras = pyproject["project"]["optional-dependencies"]
    assert {"dev", "robot"} <= set(extras)
    names = {Requirement(r).name.lower() for r in extras["robot"]}
    assert {"mani-skill", "sapien"} <= names
    dev = {Requirement(r).name.lower() for r in extras["dev"]}
    assert {"pytest", "pytest-xdist", "ruff"} <= dev


# (c) ------------------------------------------------------------------------------------------
def _commands(path: Path) -> list[str]:
    lines = (s.strip() for s in path.read_text().splitlines())
    return [s for s in lines if s and not s.startswith("#")]


def test_ci_runs_make_test():
    ci = ROOT / ".ci" / "run"
    cmds = _commands(ci)
    assert "set -euo pipefail" in cmds
    assert any(re.fullmatch(r"(exec )?make test( </dev/null)?", c) for c in cmds), cmds


def test_readme_has_the_two_commands():
    readme = (ROOT / "README.md").read_text()
    for cmd in ("make demo", "make test"):
        assert re.search(rf"^\s*(\$ )?{cmd}\s*$", readme, re.M), f"README lacks a `{cmd}` line"
    assert "TIBIN_SKIP_ROBOT" in readme


def test_makefile_targets_and_env():
    mk = (ROOT / "Makefile").read_text()
    for target in ("demo", "test", "lint", "format", "bench", "clean"):
        assert re.search(rf"^{target}:", mk, re.M), f"Makefile lacks target {target}"
    assert re.search(r"^export TI_SKIP_VERSION_CHECK\s*:?=\s*ON", mk, re.M)


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_make_test_recipe_runs_ruff_and_xdist_pytest():
    proc = subprocess.run(
        ["make", "-n", "--no-print-directory", "test"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "scripts/bootstrap.sh" in out
    assert "ruff check ." in out and "ruff format --check ." in out
    assert re.search(r"pytest -n 2\b.* tests/", out), out


def test_bootstrap_derives_backports_source_from_machine_file(tmp_path):
    text = (ROOT / "scripts" / "bootstrap.sh").read_text()
    assert "deb.debian.org" not in text, "never hard-code a mirror host"
    src = tmp_path / "debian.sources"
    src.write_text(
        "Types: deb\n"
        "# a comment\n"
        "URIs: http://mirror.invalid/debian\n"
        "Suites: bookworm bookworm-updates\n"
        "Components: main\n"
        "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg\n"
        "\n"
        "Types: deb\n"
        "URIs: http://mirror.invalid/debian-security\n"
        "Suites: bookworm-security\n"
        "Components: main\n"
    )
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "bootstrap.sh"), "--backports-stanza", str(src)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [
        "Types: deb",
        "URIs: http://mirror.invalid/debian",
        "Suites: bookworm-backports",
        "Components: main",
        "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg",
    ]


# (d) ------------------------------------------------------------------------------------------
def test_console_script_declared(pyproject):
    assert pyproject["project"]["scripts"].get("tibin") == "tibin.cli:main"


def test_console_script_installed_matches():
    from importlib import metadata

    try:
        dist = metadata.distribution("tibin")
    except metadata.PackageNotFoundError:
        pytest.skip("tibin is not installed in this interpreter (run scripts/bootstrap.sh)")
    eps = [ep for ep in dist.entry_points if ep.group == "console_scripts" and ep.name == "tibin"]
    assert [ep.value for ep in eps] == ["tibin.cli:main"]


def test_pretrained_checkpoints_ship_as_package_data(pyproject):
    assert "pretrained/*.pt" in pyproject["tool"]["setuptools"]["package-data"]["tibin.policy"]


def test_the_viewer_page_ships_as_package_data(pyproject):
    from tibin.viewer import html

    assert "page.html" in pyproject["tool"]["setuptools"]["package-data"]["tibin.viewer"]
    assert "<html" in html._template().lower()
