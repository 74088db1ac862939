"""Files and command lines: atomic writes, output checks, and one-line errors.

* :func:`atomic_write` / :func:`write_json_atomic`: a temporary file in the target folder, then
  a rename, so a reader never sees half a file and a failure leaves the old one.
* :func:`check_writable`: refuse an output path that cannot be written (``''``, a folder, a
  path under a file, a folder without write permission) *before* the work that fills it.
* :func:`run_cli`: run a command's body and turn bad input into one line
  ``PROG: error: ...`` and exit status 2 (``KeyboardInterrupt``: 130), never a traceback.
  :class:`OneLineParser` makes argparse's usage errors such lines too. ``tibin``,
  ``tibin audit`` and ``scripts/run_maniskill.py`` all use them.
"""

from __future__ import annotations

import argparse
import json
import os
import stat
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_write",
    "load_weights_only",
    "write_json_atomic",
    "check_writable",
    "UsageError",
    "OneLineParser",
    "CLI_ERRORS",
    "one_line",
    "error_message",
    "print_error",
    "run_cli",
]


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def atomic_write(path: str | os.PathLike, write: Callable[[str], None], *, suffix: str = ".tmp") -> Path:
    """Call ``write(tmp_path)``, then rename the temporary file onto ``path``; a failure
    leaves ``path`` as it was and no temporary file behind. ``suffix`` ends the temporary
    file's name (writers that pick the format by the suffix, like ffmpeg, need theirs)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)  # mkstemp makes the file 0600; give it the usual 0666 & ~umask
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: str | os.PathLike, data: Any, *, indent: int | None = None) -> Path:
    """Write ``data`` as JSON (``json.dump(data, f, indent=indent)``, nothing else) to ``path``
    through :func:`atomic_write`; returns ``path`` as a :class:`Path`."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=indent)

    return atomic_write(path, write)


# --------------------------------------------------------------------------------------------
# output checks
# --------------------------------------------------------------------------------------------
def _shown(path: str) -> str:
    return repr(path) if (not path or path != path.strip() or " " in path) else path


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):  # pragma: no cover - not POSIX
        return 255


def _existing_ancestor(path: Path, fail: Callable[[str], Exception]) -> tuple[Path, list[str]]:
    """The nearest existing ancestor of ``path`` (``path`` itself included) and the names
    below it that do not exist yet (outermost first)."""
    missing: list[str] = []
    p = path
    while True:
        try:
            os.stat(p)
            return p, missing[::-1]
        except (FileNotFoundError, NotADirectoryError):
            if p.parent == p:  # pragma: no cover - the root always exists
                raise fail(f"no existing folder above {p}") from None
            missing.append(p.name)
            p = p.parent
        except OSError as exc:
            raise fail(f"cannot use {p}: {exc.strerror or exc}") from None


def _probe_folder(folder: Path, fail: Callable[[str], Exception]) -> None:
    """``folder`` must be a folder this process can create files in: ``os.access`` and an
    actual probe (a temporary file created and deleted; the probe is right for root, for
    read-only mounts and for ACLs alike)."""
    try:
        st = os.stat(folder)
    except OSError as exc:
        raise fail(f"cannot use {folder}: {exc.strerror or exc}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise fail(f"{folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise fail(f"cannot write in {folder}: permission denied")
    try:
        fd, probe = tempfile.mkstemp(prefix=".tibin-write-check-", dir=folder)
    except OSError as exc:
        raise fail(f"cannot write in {folder}: {exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(probe)


def _check_names(anchor: Path, names: Iterable[str], fail: Callable[[str], Exception], extra: int) -> None:
    """Every name must fit the file system's limit, less ``extra`` bytes (for a temporary
    file beside it)."""
    limit = _name_max(anchor) - extra
    for name in names:
        n = len(os.fsencode(name))
        if n > limit:
            raise fail(
                f"name {name[:24] + '...' if len(name) > 24 else name!r} too long: {n} bytes, at most {limit}"
            )


def check_writable(
    path: str | os.PathLike,
    flag: str,
    *,
    folder: bool = False,
    files: Iterable[str] = (),
    inputs: Iterable[str | os.PathLike] = (),
) -> Path:
    """Check that ``path`` can be written, before any work; returns it as a :class:`Path`.

    ``flag`` names the option in the message (``--out``). A *file* target (``folder=False``)
    must not be ``''``, a folder, a name ending in ``/`` or an existing non-regular file (a
    device, a FIFO: :func:`atomic_write` would replace it); its nearest existing ancestor must
    be a folder this process can create files in (the missing folders in between are created
    by the writer). A *folder* target must be a folder, or not exist under such an ancestor;
    ``files`` are the names that will be written into it, checked as file targets. No file
    written may be one of ``inputs`` (the files the command reads: ``tibin view r.json --out
    r.json`` would replace the results by the page). Raises a one-line ``ValueError`` naming
    ``flag`` and the path.
    """
    text = os.fspath(path)
    if isinstance(text, bytes):  # pragma: no cover - the commands pass str
        text = os.fsdecode(text)
    shown = _shown(text)

    def fail(msg: str) -> ValueError:
        return ValueError(f"{flag} {shown}: {msg}")

    if not text.strip():
        raise ValueError(f"{flag} {shown}: empty path; give a {'folder' if folder else 'file'} name")
    if "\0" in text:
        raise fail("the path holds a NUL character")
    p = Path(text)
    inputs = [Path(i) for i in inputs if os.fspath(i)]
    if folder:
        probed = {_check_folder(p, fail)}
        for name in files:
            _check_file(p / name, fail, probed, f"{p / name} ")
            _check_not_input(p / name, inputs, fail, f"{p / name} ")
        return p
    if text.endswith(("/", os.sep)):
        raise fail("ends with a '/', which names a folder; give a file name")
    _check_file(p, fail, set(), "")
    _check_not_input(p, inputs, fail, "")
    return p


def _check_not_input(p: Path, inputs: list[Path], fail: Callable[[str], Exception], label: str) -> None:
    for i in inputs:
        try:
            same = os.path.samefile(p, i)
        except (OSError, ValueError):  # one of them does not exist: not the same file
            same = False
        if same:
            raise fail(f"{label}is the input file {i}; give another name")


def _check_folder(p: Path, fail: Callable[[str], Exception]) -> Path:
    """Check a folder target; returns the folder that was probed."""
    anchor, missing = _existing_ancestor(p, fail)
    if not missing and not anchor.is_dir():
        raise fail("exists and is not a folder")
    _check_names(anchor, missing, fail, 0)
    _probe_folder(anchor, fail)
    return anchor


def _check_file(p: Path, fail: Callable[[str], Exception], probed: set[Path], label: str) -> None:
    """``p`` can be replaced by :func:`atomic_write`; ``label`` names it in messages (``''`` when
    it is the path the option gave)."""
    try:
        st = os.stat(p)
    except (FileNotFoundError, NotADirectoryError):
        st = None
    except OSError as exc:
        raise fail(f"cannot use {p}: {exc.strerror or exc}") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise fail(f"{label}is a folder; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise fail(f"{label}exists and is not a regular file")
        anchor, missing = p.parent, []
    else:
        anchor, missing = _existing_ancestor(p.parent, fail)
    # the writer's temporary file is NAME.<8 random characters><suffix> beside the target
    _check_names(anchor, missing, fail, 0)
    _check_names(anchor, [p.name], fail, 20)
    if anchor not in probed:
        _probe_folder(anchor, fail)
        probed.add(anchor)


# --------------------------------------------------------------------------------------------
# one-line errors for the commands
# --------------------------------------------------------------------------------------------
class UsageError(ValueError):
    """A bad command line (argparse's message, one line)."""


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors raise :class:`UsageError` (printed as one line by
    :func:`run_cli`) instead of printing the usage and exiting. Sub-parsers inherit it."""

    def error(self, message: str):
        raise UsageError(f"{message} (see `{self.prog} --help`)")


#: exceptions :func:`run_cli` turns into ``PROG: error: ...`` and exit status 2: every
#: ``ValueError`` (``ItemError``, ``SpecError``, ``CheckpointError``, ``MemoryBoundError``,
#: :class:`UsageError`, ...), every ``OSError`` (missing, unreadable, unwritable files, full
#: disks), ``MemoryError``, ``ImportError`` (an optional dependency missing) and ``IndexError``
#: (a sequence index out of range). Anything else is a bug and keeps its traceback.
CLI_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, MemoryError, ImportError, IndexError)


def load_weights_only(
    path: str | os.PathLike,
    fail: Callable[[str], Exception],
    what: str,
    contents: str,
    safe_globals: Iterable[Any] = (),
) -> Any:
    """``torch.load(path, weights_only=True)``: a file is data, never code (plus the classes of
    ``safe_globals``). A pickle of anything else raises ``fail(f"{what} holds objects other than
    {contents}: refused ...")``, any other failure to read it ``fail(f"{what} is not readable:
    ...")`` with the exception's type and first line: one line either way."""
    import pickle

    import torch

    try:
        with torch.serialization.safe_globals(list(safe_globals)):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "GLOBAL" in str(exc):  # the pickle names a class or function outside the allowed data
            refused = "refused (loading it could run code from the file)"
            raise fail(f"{what} holds objects other than {contents}: {refused}") from None
        raise fail(f"{what} is not readable: not a torch file, or damaged") from None  # nothing ran either
    except Exception as exc:  # noqa: BLE001 - any failure of a pickle means a bad file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        detail = f"{type(exc).__name__}: {first}" if first else type(exc).__name__
        raise fail(f"{what} is not readable: {detail}") from None


def one_line(text: Any) -> str:
    """``text`` with every run of whitespace (newlines too) made one space."""
    return " ".join(str(text).split())


def error_message(exc: BaseException) -> str:
    """A one-line description of ``exc`` for ``PROG: error: ...``."""
    if isinstance(exc, OSError) and exc.strerror:
        where = [os.fsdecode(f) for f in (exc.filename, exc.filename2) if f is not None]
        msg = f"{' -> '.join(where)}: {exc.strerror}" if where else exc.strerror
    elif isinstance(exc, MemoryError):
        msg = f"out of memory{': ' + str(exc) if str(exc) else ''}"
    else:
        msg = str(exc)
        if isinstance(exc, KeyError | IndexError) and not msg:
            msg = type(exc).__name__
    msg = one_line(msg)
    return msg or type(exc).__name__


def print_error(prog: str, message: Any) -> None:
    """Print ``PROG: error: MESSAGE`` (one line) to stderr."""
    print(f"{prog}: error: {one_line(message) or 'failed'}", file=sys.stderr, flush=True)


def run_cli(prog: str, func: Callable[[], int | None]) -> int:
    """Run a command's body ``func()`` and return its exit status.

    :data:`CLI_ERRORS` print one line ``PROG: error: ...`` on stderr and give status 2,
    ``KeyboardInterrupt`` prints ``PROG: interrupted`` and gives 130, and ``SystemExit``
    (``--help``) gives its code; nothing prints a traceback.
    """
    try:
        code = func()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        return 130
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            return int(exc.code or 0)
        print_error(prog, exc.code)
        return 2
    except CLI_ERRORS as exc:
        print_error(prog, error_message(exc))
        return 2
    return 0 if code is None else int(code)
