"""Memory bounds: refuse, with one line, what cannot be allocated, before allocating it.

A run's big arrays (bins x grid cells, extreme-point slots, grid actions, rollout buffers,
results) are known from its arguments, so their size is estimated first and compared with the
memory this process may still use (:func:`available_bytes`). ``require_memory`` raises
:class:`MemoryBoundError` (a ``ValueError``: the commands print it as one line and exit 2).
"""

from __future__ import annotations

import os

#: never use more than this share of the memory available when the check runs (the rest is for
#: torch/Taichi workspaces, Python objects and the other processes of the machine)
AVAILABLE_SHARE = 0.8


class MemoryBoundError(ValueError):
    """An allocation that cannot fit in memory (one clear line with the size it needs)."""


def _cgroup_limit_bytes() -> int | None:
    """The memory limit of this process's cgroup (v2 or v1), ``None`` when unlimited."""
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = open(path).read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 1 << 60:
            return int(text)
    return None


def available_bytes() -> int:
    """Memory this process may still allocate: ``MemAvailable`` of ``/proc/meminfo`` (or the
    physical pages free), capped by the cgroup limit; ``TIBIN_MEMORY_LIMIT_BYTES`` overrides
    both (used by the tests)."""
    override = os.environ.get("TIBIN_MEMORY_LIMIT_BYTES")
    if override:
        return int(override)
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
            return 1 << 62
    limit = _cgroup_limit_bytes()
    return min(avail, limit) if limit is not None else avail


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def require_memory(nbytes: int, what: str) -> None:
    """Raise :class:`MemoryBoundError` unless ``nbytes`` fit in :data:`AVAILABLE_SHARE` of
    :func:`available_bytes`; ``what`` names the allocation and the options that size it."""
    limit = int(AVAILABLE_SHARE * available_bytes())
    if nbytes > limit:
        raise MemoryBoundError(
            f"{what} needs {format_bytes(nbytes)} of memory, but only {format_bytes(limit)} is "
            "available; use fewer bins or a smaller setting"
        )
