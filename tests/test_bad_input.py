"""Bad input to the commands: one line ``PROG: error: ...``, exit status 2, nothing written.

Every case of :data:`CASES` runs ``tibin`` in-process (``tibin.cli.main``) in a folder of its
own; the folder's files (names, sizes, modification times) must be the same afterwards, stdout
must not show that any work started, and stderr must hold exactly one line. A few cases run
as real processes (the ``tibin`` entry point and ``python -m tibin.cli``) to show that no
traceback reaches the terminal. The last tests check the shared pieces directly:
:func:`tibin._io.run_cli` and :func:`tibin._io.check_writable`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _runner_script import load_runner

from tibin.cli import main

ROOT = Path(__file__).resolve().parents[1]
SPEC_ARGS = ["--container", "10", "10", "10"]
QUICK = ["--episodes", "2", "--bins", "2", "--quiet"]


# --------------------------------------------------------------------------------------------
# fixtures written into each case's folder
# --------------------------------------------------------------------------------------------
def _results(container=(10, 10, 10), position=(0, 0, 0), **episode) -> dict:
    ep = {
        "index": 0,
        "utilization": 0.008,
        "num_items": 1,
        "placements": [{"item": [2, 2, 2], "orientation": 0, "position": list(position), "size": [2, 2, 2]}],
        "unplaced_item": None,
    }
    ep.update(episode)
    return {"container": list(container), "policy": "p", "source": "s", "episodes": [ep]}


def _file(d: Path, name: str, text: str | dict) -> str:
    path = d / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text if isinstance(text, str) else json.dumps(text))
    return str(path)


def _good(d: Path) -> str:
    return _file(d, "good.json", _results())


def _items(d: Path, text: str, name: str = "items.jsonl") -> list[str]:
    return ["eval", "--items", _file(d, name, text), *SPEC_ARGS, "--quiet"]


def _somefile(d: Path) -> str:
    return _file(d, "somefile.json", "{}")


def _a_dir(d: Path, name: str = "adir") -> str:
    (d / name).mkdir(parents=True, exist_ok=True)
    return str(d / name)


def _fifo(d: Path) -> str:
    os.mkfifo(d / "fifo")
    return str(d / "fifo")


def _plots_dir_with_a_folder_in_the_way(d: Path) -> str:
    (d / "plots" / "items.png").mkdir(parents=True)
    return str(d / "plots")


#: name -> (argv builder given the case's folder, text the error line must hold)
CASES = {
    # unknown names, bad numbers, bad command lines
    "unknown preset": (lambda d: ["eval", "--preset", "nope"], "unknown preset 'nope'"),
    "unknown policy": (lambda d: ["eval", "--preset", "pct", "--policy", "best-ever"], "best-ever"),
    "missing checkpoint": (
        lambda d: ["eval", "--preset", "pct", "--policy", f"checkpoint:{d / 'nowhere.pt'}"],
        "nowhere.pt",
    ),
    "bad support rule": (lambda d: ["eval", "--preset", "pct", "--support", "glue"], "glue"),
    "container of 0": (lambda d: ["eval", "--preset", "pct", "--container", "0", "10", "10"], "container"),
    "container too big": (lambda d: ["eval", "--preset", "pct", "--container", "2000", "9", "9"], "2000"),
    "episodes 0": (lambda d: ["eval", "--preset", "pct", "--episodes", "0"], "--episodes must be >= 1"),
    "bins 0": (lambda d: ["eval", "--preset", "pct", "--bins", "0"], "--bins must be >= 1"),
    "episodes not a number": (lambda d: ["eval", "--episodes", "many"], "invalid int value: 'many'"),
    "unknown option": (lambda d: ["eval", "--frobnicate"], "unrecognized arguments: --frobnicate"),
    "no command": (lambda d: [], "required: command"),
    "first without items": (lambda d: ["eval", "--preset", "pct", "--first", "3"], "--first / --last"),
    "huge episodes": (lambda d: ["eval", "--preset", "paper-m1", "--episodes", "1000000000"], "--episodes"),
    "huge episodes compared": (
        lambda d: ["eval", "--preset", "pct", "--episodes", "300000000", "--compare", "random"],
        "for both policies",
    ),
    # item files
    "items without container": (
        lambda d: ["eval", "--items", _file(d, "i.jsonl", "[[1, 1, 1]]\n")],
        "--items needs --container",
    ),
    "items missing": (lambda d: ["eval", "--items", str(d / "none.jsonl"), *SPEC_ARGS], "no such file"),
    "items a folder": (lambda d: ["eval", "--items", _a_dir(d, "f.jsonl"), *SPEC_ARGS], "not a regular file"),
    "items bad size": (lambda d: _items(d, "[[1, 2, 3]]\n[[0, 1, 1]]\n"), "items.jsonl line 2, item 0"),
    "items bad JSON": (lambda d: _items(d, "[[1, 2, 3]]\n[[1, 2\n"), "line 2: malformed JSON"),
    "items blank line": (lambda d: _items(d, "[[1, 2, 3]]\n\n[[1, 2, 3]]\n"), "line 2: blank line"),
    "items too big": (lambda d: _items(d, "[[1, 1, 1]]\n[[1, 11, 1]]\n"), "line 2, item 0: item [1, 11, 1]"),
    "items bool": (lambda d: _items(d, "[[1, 2, true]]\n"), "line 1, item 0"),
    "items huge integer": (lambda d: _items(d, f"[[1, 1, {'9' * 5000}]]\n"), "line 1: malformed JSON"),
    "items nested too deeply": (lambda d: _items(d, "[" * 100000 + "]" * 100000 + "\n"), "nested too deeply"),
    "items not UTF-8": (
        lambda d: ["eval", "--items", str(_bytes(d, "b.jsonl", b"[[1,1,1]]\n\xff\n")), *SPEC_ARGS],
        "not a UTF-8 text file (byte 10)",
    ),
    "items csv bad row": (lambda d: _items(d, "l,w,h\n1,2,3\n1,x,3\n", "i.csv"), "i.csv line 3, item 1: 'x'"),
    "items last past the end": (
        lambda d: [*_items(d, "[[1, 1, 1]]\n"), "--last", "4"],
        "last=4 is past the end",
    ),
    "items unknown format": (lambda d: _items(d, "1,1,1\n", "i.txt"), "unknown item file format"),
    # output destinations of tibin eval (checked before the evaluation)
    "eval --out empty": (lambda d: ["eval", "--preset", "pct", *QUICK, "--out", ""], "--out '': empty path"),
    "eval --out a folder": (lambda d: ["eval", "--preset", "pct", *QUICK, "--out", _a_dir(d)], "is a folder"),
    "eval --out under a file": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--out", _somefile(d) + "/x.json"],
        "somefile.json is a file, not a folder",
    ),
    "eval --out two below a file": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--out", _somefile(d) + "/a/b/x.json"],
        "somefile.json is a file, not a folder",
    ),
    "eval --out ends with a slash": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--out", str(d / "new") + "/"],
        "names a folder",
    ),
    # a FIFO, not /dev/null: the old writer, run as root, replaced /dev/null by a regular file
    "eval --out a FIFO": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--out", _fifo(d)],
        "not a regular file",
    ),
    "eval --out name too long": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--out", str(d / ("r" * 250 + ".json"))],
        "too long",
    ),
    "eval --plot a file": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--plot", _somefile(d)],
        "exists and is not a folder",
    ),
    "eval --plot empty": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--plot", ""],
        "--plot '': empty path",
    ),
    "eval --plot under a file": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--plot", _somefile(d) + "/plots"],
        "is a file, not a folder",
    ),
    "eval --plot with a folder in the way": (
        lambda d: ["eval", "--preset", "pct", *QUICK, "--plot", _plots_dir_with_a_folder_in_the_way(d)],
        "items.png is a folder",
    ),
    # results files given to tibin view / plot / audit
    "view container 1e308": (
        lambda d: ["view", _file(d, "r.json", _results((1e308, 10, 10)))],
        "container[0]: must be at most 1024 cells, got 1e+308",
    ),
    "view container 10.5": (
        lambda d: ["view", _file(d, "r.json", _results((10.5, 10, 10)))],
        "container[0]: must be a whole number of cells, got 10.5",
    ),
    "view container 0": (lambda d: ["view", _file(d, "r.json", _results((0, 10, 10)))], "must be > 0"),
    "view container negative": (
        lambda d: ["view", _file(d, "r.json", _results((10, -1, 10)))],
        "must be > 0",
    ),
    "view container bool": (
        lambda d: ["view", _file(d, "r.json", _results((True, 10, 10)))],
        "container: expected a list of 3 numbers",
    ),
    "view container string": (
        lambda d: ["view", _file(d, "r.json", _results(("10", 10, 10)))],
        "container: expected a list of 3 numbers",
    ),
    "view container NaN": (
        lambda d: ["view", _file(d, "r.json", _results((float("nan"), 10, 10)))],
        "container: expected a list of 3 numbers",
    ),
    "view container huge integer": (
        lambda d: ["view", _file(d, "r.json", _results((10**30, 10, 10)))],
        "container[0]: must be at most 1024 cells",
    ),
    "view position outside": (
        lambda d: ["view", _file(d, "r.json", _results(position=(1e300, 0, 0)))],
        "placements[0]: box at position [1e+300, 0, 0] with size [2, 2, 2] lies outside",
    ),
    "view position huge integer": (
        lambda d: ["view", _file(d, "r.json", _results(position=(0, 10**40, 0)))],
        "lies outside the container",
    ),
    "view position fraction": (
        lambda d: ["view", _file(d, "r.json", _results(position=(0.5, 0, 0)))],
        "position[0]: must be a whole number of cells, got 0.5",
    ),
    "view utilization NaN": (
        lambda d: ["view", _file(d, "r.json", _results(utilization=float("nan")))],
        "utilization: must be a number",
    ),
    "view index bool": (
        lambda d: ["view", _file(d, "r.json", _results(index=True))],
        "index: must be an integer",
    ),
    "view num_items wrong": (
        lambda d: ["view", _file(d, "r.json", _results(num_items=3))],
        "num_items: 3 is not the number of placements (1)",
    ),
    "view not JSON": (lambda d: ["view", _file(d, "r.json", "{nope")], "not valid JSON"),
    "view nested too deeply": (
        lambda d: ["view", _file(d, "r.json", "[" * 100000 + "]" * 100000)],
        "nested too deeply",
    ),
    "view a folder": (lambda d: ["view", _a_dir(d)], "is a folder, not a results file"),
    "view missing file": (lambda d: ["view", str(d / "none.json")], "none.json: cannot read file"),
    "view unknown episode": (lambda d: ["view", _good(d), "--episode", "42"], "no episode with index 42"),
    "view --out empty": (lambda d: ["view", _good(d), "--out", ""], "--out '': empty path"),
    "view --out a folder": (lambda d: ["view", _good(d), "--out", _a_dir(d)], "is a folder"),
    "view --out under a file": (
        lambda d: ["view", _good(d), "--out", _somefile(d) + "/v.html"],
        "is a file, not a folder",
    ),
    "view --out the results file": (lambda d: ["view", _good(d), "--out", _good(d)], "is the input file"),
    "eval --out the items file": (
        lambda d: [*_items(d, "[[1, 1, 1]]\n"), "--out", str(d / "items.jsonl")],
        "is the input file",
    ),
    "plot --prefix writing over the results": (
        lambda d: ["plot", _file(d, "r/items.png", _results()), "--out", str(d / "r")],
        "is the input file",
    ),
    "audit --out the results file": (lambda d: ["audit", _good(d), "--out", _good(d)], "is the input file"),
    "view default out blocked": (
        lambda d: ["view", _good(d), "--episode", "0"] if _a_dir(d, "good-episode0.html") else [],
        "the default --out",
    ),
    "plot container 10.5": (
        lambda d: ["plot", _file(d, "r.json", _results((10.5, 10, 10))), "--out", str(d / "p")],
        "container[0]: must be a whole number of cells",
    ),
    "plot --out a file": (lambda d: ["plot", _good(d), "--out", _somefile(d)], "exists and is not a folder"),
    "plot --out empty": (lambda d: ["plot", _good(d), "--out", ""], "--out '': empty path"),
    "plot --out with a folder in the way": (
        lambda d: ["plot", _good(d), "--out", _plots_dir_with_a_folder_in_the_way(d)],
        "items.png is a folder",
    ),
    "audit container 10.5": (
        lambda d: ["audit", _file(d, "r.json", _results((10.5, 10, 10)))],
        "container[0]: must be a whole number of cells",
    ),
    "audit --out empty": (lambda d: ["audit", _good(d), "--out", ""], "--out '': empty path"),
    "audit --out a folder": (lambda d: ["audit", _good(d), "--out", _a_dir(d)], "is a folder"),
    "audit --out under a file": (
        lambda d: ["audit", _good(d), "--out", _somefile(d) + "/a.json"],
        "is a file, not a folder",
    ),
    "audit unknown option": (lambda d: ["audit", _good(d), "--frobnicate"], "unrecognized arguments"),
}


def _bytes(d: Path, name: str, data: bytes) -> Path:
    (d / name).write_bytes(data)
    return d / name


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every file and folder under ``root``: files with their size and modification time."""
    out: dict[str, tuple] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames:
            out[os.path.relpath(os.path.join(dirpath, name), root)] = ("folder",)
        for name in filenames:
            st = os.lstat(os.path.join(dirpath, name))
            out[os.path.relpath(os.path.join(dirpath, name), root)] = (st.st_size, st.st_mtime_ns)
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_status_2_and_writes_nothing(case, case_dir, capsys):
    build, expected = CASES[case]
    argv = build(case_dir)
    before = _snapshot(case_dir)
    capsys.readouterr()
    rc = main(argv)
    cap = capsys.readouterr()
    prog = "tibin audit" if argv[:1] == ["audit"] else "tibin"
    lines = cap.err.splitlines()
    assert rc == 2, (case, rc, cap.err)
    assert len(lines) == 1, (case, cap.err)
    assert lines[0].startswith(f"{prog}: error: "), (case, lines[0])
    assert expected in lines[0], (case, expected, lines[0])
    assert "Traceback" not in cap.err + cap.out
    assert "tibin eval:" not in cap.out and "wrote" not in cap.out, (case, cap.out)  # no work started
    assert _snapshot(case_dir) == before, case


def test_bad_input_that_used_to_fail_late_fails_at_once(case_dir, capsys):
    """``--out`` under a file used to run the whole evaluation, then fail; ``--episodes 1e9``
    to build a list of a billion indices. Both are refused before any engine starts."""
    import time

    t0 = time.perf_counter()
    assert main(["eval", "--preset", "paper-m1", "--episodes", "1000000000", "--quiet"]) == 2
    assert time.perf_counter() - t0 < 30
    err = capsys.readouterr().err
    assert "--episodes 1000000000" in err and "needs" in err and "TiB" in err


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON", "TIBIN_MEMORY_LIMIT_BYTES": str(8 << 30)}
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env, timeout=300)


def _entry_point() -> list[str]:
    exe = Path(sys.executable).with_name("tibin")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "tibin.cli"]


@pytest.mark.parametrize(
    "case",
    ["eval --out under a file", "view container 1e308", "items bad size", "huge episodes", "no command"],
)
def test_real_processes_print_no_traceback(case, case_dir):
    build, expected = CASES[case]
    argv = build(case_dir)
    before = _snapshot(case_dir)
    for cmd in (_entry_point(), [sys.executable, "-m", "tibin.cli"]):
        proc = _run([*cmd, *argv], case_dir)
        assert proc.returncode == 2, (cmd, proc.stdout, proc.stderr)
        lines = proc.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("tibin: error: ") and expected in lines[0], proc.stderr
        assert "Traceback" not in proc.stderr + proc.stdout
    assert _snapshot(case_dir) == before


def test_a_good_eval_after_the_checks_still_writes_its_files(case_dir, capsys):
    out, plots = case_dir / "sub" / "r.json", case_dir / "figs"
    assert main(["eval", "--preset", "pct", *QUICK, "--out", str(out), "--plot", str(plots)]) == 0
    assert json.loads(out.read_text())["episodes"][1]["index"] == 1
    assert len(list(plots.glob("*.png"))) == 5
    assert sorted(p.name for p in case_dir.rglob("*")) == sorted(
        [
            "sub",
            "r.json",
            "figs",
            "utilization.png",
            "items.png",
            "histograms.png",
            "best_bin.png",
            "worst_bin.png",
        ]
    )  # no probe or temporary file left behind


# --------------------------------------------------------------------------------------------
# scripts/run_maniskill.py: its --out folder is checked before ManiSkill starts
# --------------------------------------------------------------------------------------------
_runner = load_runner


@pytest.mark.parametrize(
    "make, expected",
    [
        (lambda d: _somefile(d), "exists and is not a folder"),
        (lambda d: "", "--out '': empty path"),
        (lambda d: _somefile(d) + "/run", "is a file, not a folder"),
        (lambda d: _a_dir(d, "run/results.json") and str(d / "run"), "results.json is a folder"),
        (lambda d: _a_dir(d, "run/episode.mp4") and str(d / "run"), "episode.mp4 is a folder"),
    ],
)
def test_run_maniskill_out_is_checked_first(make, expected, case_dir, capsys):
    out = make(case_dir)
    before = _snapshot(case_dir)
    rc = _runner().main(["--boxes", "1", "--out", out])
    cap = capsys.readouterr()
    lines = cap.err.splitlines()
    assert rc == 2 and len(lines) == 1, cap.err
    assert lines[0].startswith("run_maniskill: error: ") and expected in lines[0], lines[0]
    assert _snapshot(case_dir) == before


# --------------------------------------------------------------------------------------------
# the shared pieces
# --------------------------------------------------------------------------------------------
class _Boom(ValueError):
    pass


@pytest.mark.parametrize(
    "exc, expected",
    [
        (_Boom("bad\nthing"), "bad thing"),
        (FileNotFoundError(2, "No such file or directory", "x.json"), "x.json: No such file or directory"),
        (PermissionError(13, "Permission denied", "/root/x"), "/root/x: Permission denied"),
        (IsADirectoryError(21, "Is a directory", "d"), "d: Is a directory"),
        (NotADirectoryError(20, "Not a directory", "f/x"), "f/x: Not a directory"),
        (MemoryError(), "out of memory"),
        (ImportError("no module named sapien"), "no module named sapien"),
    ],
)
def test_run_cli_turns_errors_into_one_line(exc, expected, capsys):
    from tibin._io import run_cli

    def body():
        raise exc

    assert run_cli("prog", body) == 2
    err = capsys.readouterr().err
    assert err == f"prog: error: {expected}\n"


def test_run_cli_interrupt_exit_and_bugs(capsys):
    from tibin._io import run_cli

    def interrupted():
        raise KeyboardInterrupt

    assert run_cli("prog", interrupted) == 130
    assert capsys.readouterr().err == "prog: interrupted\n"
    assert run_cli("prog", lambda: 3) == 3
    assert run_cli("prog", lambda: None) == 0
    assert run_cli("prog", lambda: sys.exit(0)) == 0
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        run_cli("prog", lambda: 1 / 0)


def test_check_writable_accepts_good_paths_and_leaves_nothing(tmp_path):
    from tibin._io import check_writable

    assert check_writable(tmp_path / "r.json", "--out") == tmp_path / "r.json"
    assert (
        check_writable(tmp_path / "new" / "deeper" / "r.json", "--out")
        == tmp_path / "new" / "deeper" / "r.json"
    )
    (tmp_path / "old.json").write_text("{}")
    check_writable(tmp_path / "old.json", "--out")  # replaced atomically: fine
    check_writable(tmp_path / "plots", "--plot", folder=True, files=["a.png"])
    check_writable(tmp_path, "--plot", folder=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json"]


def test_check_writable_uses_access_and_a_real_probe(tmp_path, monkeypatch):
    """Root may write into a chmod-0 folder, so the check asks ``os.access`` *and* creates a
    file; each of the two refusing is enough."""
    import tempfile

    import tibin._io as io
    from tibin._io import check_writable

    monkeypatch.setattr(io.os, "access", lambda path, mode: False)
    with pytest.raises(ValueError, match=r"^--out .*r\.json: cannot write in .*: permission denied$"):
        check_writable(tmp_path / "r.json", "--out")
    monkeypatch.undo()

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(ValueError, match=r"cannot write in .*: Permission denied$"):
        check_writable(tmp_path / "sub" / "r.json", "--out")
    with pytest.raises(ValueError, match=r"cannot write in"):
        check_writable(tmp_path / "plots", "--plot", folder=True)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a chmod-0 folder")
def test_check_writable_refuses_a_read_only_folder_for_a_user(tmp_path):
    from tibin._io import check_writable

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(ValueError, match="cannot write in"):
            check_writable(ro / "r.json", "--out")
    finally:
        ro.chmod(0o700)


@pytest.mark.skipif(__import__("tibin.engine").engine._cuda_driver_present(), reason="a CUDA driver is here")
def test_taichi_cuda_without_a_driver_is_one_line_in_a_real_process(case_dir):
    """Taichi itself would warn on stderr and fall back to the CPU, then tibin raised a
    RuntimeError traceback: the driver is looked for before Taichi starts."""
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON"}
    cmd = [sys.executable, "-m", "tibin.cli", "eval", "--taichi-arch", "cuda", *QUICK]
    proc = subprocess.run(cmd, cwd=case_dir, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "tibin: error: taichi arch cuda: no CUDA driver (libcuda) on this machine; use --taichi-arch cpu"
    ]
