"""A training run's directory: one run per directory, locked while it trains, nothing lost.

``<out_dir>/<exp_name>-<seed>/`` holds one run's logs and checkpoints (:data:`RUN_FILES` and
TensorBoard's event files). :func:`run_directory` holds it for the run: a fresh run over a
previous one is refused (unless it overwrites it), a lock (``.lock``, ``fcntl.flock``) keeps a
second training out, and the temporary files that killed atomic writes left behind are removed.
:func:`start_logs` clears an overwritten run's files, or on a resume the ``progress.csv`` rows
logged after the checkpoint, so that every update appears once.
"""

from __future__ import annotations

import csv
import fcntl
import os
from contextlib import contextmanager
from pathlib import Path

from ._io import atomic_write


class RunDirError(ValueError):
    """A run directory that holds a previous run or is in use by another training (one line)."""


#: the files of a run in its directory, besides TensorBoard's ``events.out.tfevents.*``
RUN_FILES = ("progress.csv", "latest.pt", "best.pt", "final.pt", "summary.json")


def old_run_files(run_dir: Path) -> list[Path]:
    """The logs and checkpoints of a previous run in ``run_dir``."""
    if not run_dir.is_dir():
        return []
    old = [p for p in run_dir.iterdir() if p.is_file() and p.name in RUN_FILES]
    return sorted(old) + sorted(p for p in run_dir.glob("events.out.tfevents.*") if p.is_file())


def refuse_old_run(run_dir: Path, resume: bool, overwrite: bool) -> None:
    """:class:`RunDirError` if ``run_dir`` holds a previous run and this is a fresh one."""
    old = old_run_files(run_dir)
    if old and not resume and not overwrite:
        names = ", ".join(p.name for p in old[:3]) + (", ..." if len(old) > 3 else "")
        raise RunDirError(
            f"{run_dir} holds a previous run ({names}): continue it with --resume "
            f"{run_dir}/latest.pt, or start afresh with --overwrite (deletes its files)"
        )


@contextmanager
def run_directory(run_dir: Path, resume: bool = False, overwrite: bool = False):
    """Hold ``run_dir`` while the run lasts: refuse a fresh run over a previous one (unless
    ``--overwrite``), lock it against a second training (``.lock``, released however the run
    ends) and remove the temporary files that killed writes of the run's files left behind."""
    refuse_old_run(run_dir, resume, overwrite)  # before creating anything
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(run_dir / ".lock", os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise RunDirError(f"{run_dir}: cannot use it as the run directory ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(fd, 32, 0).decode(errors="replace").strip()
            raise RunDirError(
                f"{run_dir} is in use by another training{f' (pid {pid})' if pid.isdigit() else ''}: "
                "wait for it to end, or give another --exp-name, --seed or --out-dir"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        refuse_old_run(run_dir, resume, overwrite)  # again under the lock: another run may have ended since
        for p in run_dir.iterdir():
            if p.name.endswith(".tmp") and p.name.startswith(tuple(f"{n}." for n in RUN_FILES)):
                p.unlink(missing_ok=True)  # no write of this run's files is in progress: stale
        yield
    finally:
        os.close(fd)  # releases the lock


def start_logs(run_dir: Path, overwrite: bool, resume_update: int | None) -> None:
    """Just before the run's first write: with ``overwrite`` delete the previous run's files;
    on a resume from update ``resume_update`` drop the ``progress.csv`` rows after it (the run
    logs them again) and any torn row, rewriting the file atomically."""
    if overwrite:
        for p in old_run_files(run_dir):
            p.unlink(missing_ok=True)
    csv_path = run_dir / "progress.csv"
    if resume_update is None or not csv_path.exists():
        return
    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        csv_path.unlink()  # not even a header: the run writes one
        return
    kept = {}
    for row in rows[1:]:
        if len(row) == len(rows[0]) and row[0].isdigit() and int(row[0]) <= resume_update:
            kept[int(row[0])] = row  # an update logged twice (by an older tibin): its last row
    new = [rows[0], *(kept[u] for u in sorted(kept))]
    if new != rows:

        def write(tmp: str) -> None:
            with open(tmp, "w", newline="") as f:
                csv.writer(f).writerows(new)

        atomic_write(csv_path, write)
