"""The package's structure: no import circles, one setting resolver, the layers of docs/architecture.md.

Imports are read from the source (``ast``), module-level and inside functions alike: a lazy
import inside a function closes a circle as surely as one at the top (the heuristics once
imported the agent lazily, and the agent imported the heuristics).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "tibin"


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PKG.rglob("*.py")}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The tibin modules that ``name`` imports anywhere in its source."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # `import tibin.env` names tibin.env; `x.y.z` its module
                t = t.rpartition(".")[0]
            if t and t != name and t.startswith("tibin"):
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    graph = {m: _imports(m, p, known) for m, p in mods.items()}
    # a package's __init__ importing its own submodules is how packages re-export; the edge
    # from a submodule back to the package's __init__ is the one that would close a circle
    return {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    found, state, stack = [], {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                found.append(stack[stack.index(t) :] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return found


def test_the_import_graph_reads_lazy_imports_too():
    graph = _graph()
    assert "tibin.policy.agent" in graph["tibin.policies"]  # inside make_policy
    assert "tibin.kernels" in graph["tibin.engine"]  # inside PackingEngine.__init__
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]


def test_no_import_circles():
    assert _cycles(_graph()) == []


def test_the_heuristics_and_the_agent_do_not_know_each_other():
    graph = _graph()
    assert not any(t.startswith("tibin.policy") for t in graph["tibin.heuristics"])
    assert "tibin.heuristics" not in graph["tibin.policy.agent"]
    assert "tibin.heuristics" not in graph["tibin.policy.model"]
    assert "tibin.env" not in graph["tibin.policy.agent"]  # features come from tibin.features
    assert "tibin.viewer" not in graph["tibin.audit"]  # results files: tibin.results
    assert "tibin.reference" not in graph["tibin.env"]


def test_the_setting_is_resolved_in_one_place():
    """Every entry point builds its ContainerSpec through tibin.setting (items' presets build
    their own spec; the engine's and the types' tests construct specs directly)."""
    graph = _graph()
    for entry in ("tibin.env", "tibin.cli", "tibin.maniskill_task.bin_pack_suction"):
        assert "tibin.setting" in graph[entry], entry
    for path in [
        *PKG.rglob("*.py"),
        ROOT / "scripts" / "run_maniskill.py",
        ROOT / "scripts" / "train_taichi.py",
    ]:
        name = _module_name(path) if path.is_relative_to(PKG) else path.name
        if name in ("tibin.setting", "tibin.types") or name.startswith("tibin.items"):
            continue
        assert "ContainerSpec(" not in path.read_text(), f"{name} builds a ContainerSpec itself"
