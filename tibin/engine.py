"""The packing engine: owns the batched state tensors and calls the Taichi kernels.

One :class:`PackingEngine` holds ``num_bins`` bins of one :class:`~tibin.types.ContainerSpec`.
A step is two calls::

    engine.show(items)          # (B, 3) current items -> candidates, actions, any_feasible
    engine.place(actions)       # (B,) HHPPO actions (0..5) for the bins in `mask`

All state lives in torch tensors on ``device`` (see :class:`~tibin.types.BinState` for shapes);
the kernels read and write them in place, so a policy can read ``engine.state`` without copies.
The semantics are those of :mod:`tibin.reference`, which the tests check bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import os

import numpy as np
import torch

from .memory import AVAILABLE_SHARE, MemoryBoundError, format_bytes, require_memory
from .types import GRID_SELECTIONS, NUM_ACTIONS, BinState, ContainerSpec

TAICHI_ARCHS = ("cpu", "cuda", "vulkan")


class BackendError(ValueError):
    """A Taichi backend that cannot start on this machine (one clear line)."""


def _cuda_driver_present() -> bool:
    """Whether the CUDA driver library loads (Taichi's CUDA backend needs it)."""
    import ctypes

    for name in ("libcuda.so.1", "libcuda.so"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def init_taichi(arch: str = "cpu", **kwargs) -> None:
    """Initialise Taichi on ``arch`` (``cpu``, ``cuda`` or ``vulkan``) unless already initialised.

    Library code never calls ``ti.init`` on import; the engine calls this once, with the arch
    its caller chose. If the caller initialised Taichi itself, that runtime is used as is.
    ``ti.gpu`` is deliberately not offered: it silently picks Vulkan on a software driver.
    """
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    import taichi as ti

    if ti.lang.impl.get_runtime().prog is not None:
        return
    if arch not in TAICHI_ARCHS:
        raise BackendError(f"unknown taichi arch {arch!r}; choose one of {', '.join(TAICHI_ARCHS)}")
    if arch == "cuda" and not _cuda_driver_present():  # else Taichi warns, then falls back to CPU
        raise BackendError(
            "taichi arch cuda: no CUDA driver (libcuda) on this machine; use --taichi-arch cpu"
        )
    ti_arch = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}[arch]
    kwargs.setdefault("offline_cache", True)
    kwargs.setdefault("log_level", ti.WARN)
    ti.init(arch=ti_arch, **kwargs)
    got = ti.lang.impl.current_cfg().arch
    if arch != "cpu" and got != ti_arch:
        raise BackendError(f"taichi could not start on {arch} (got {got}); use --taichi-arch cpu")


def check_device(device: str, taichi_arch: str) -> torch.device:
    """The torch device ``device`` names (``cpu``, ``cuda`` or ``cuda:N``) for a run on Taichi
    arch ``taichi_arch``: a ``ValueError`` line naming the flag (``--device``,
    ``--taichi-arch``) for another name, or for CUDA where this machine has none (or fewer
    GPUs than ``N + 1``). Scripts call it before any work."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu, cuda or cuda:N, got {device!r}")
    for flag, wants in (
        (f"--device {device}", dev.type == "cuda"),
        ("--taichi-arch cuda", taichi_arch == "cuda"),
    ):
        if wants and not torch.cuda.is_available():
            raise ValueError(f"{flag}: no CUDA device is available (torch.cuda.is_available() is False)")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        n = torch.cuda.device_count()
        raise ValueError(f"--device {device}: this machine has {n} CUDA device{'s' * (n != 1)}")
    return dev


MAX_KERNEL_ELEMENTS = 2**31 - 1
"""Most elements of a tensor the kernels read: Taichi 1.7 indexes external arrays with 32-bit
integers ("Ndarray index might be out of int32 boundary but int64 indexing is not supported
yet"), so a bigger tensor would be read and written at wrapped-around offsets."""


def int_arg(value, name: str, minimum: int | None = None) -> int:
    """``value`` as an ``int`` if it is an integer (``int``, a NumPy integer or a 0-d integer
    tensor) of at least ``minimum``; else one-line ``ValueError``. Bools, floats (even 2.0) and
    strings are refused: ``int()`` would silently turn ``True`` into 1 and 2.7 into 2."""
    if not _is_bool(value):
        try:
            v = operator.index(value)
        except TypeError:
            v = None
        if v is not None and (minimum is None or v >= minimum):
            return int(v)
    bound = "" if minimum is None else f" >= {minimum}"
    raise ValueError(f"{name} must be an integer{bound}, got {value!r}")


def _is_bool(value) -> bool:
    return isinstance(value, (bool, np.bool_)) or (torch.is_tensor(value) and value.dtype == torch.bool)


_TORCH_INTS = (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8)


def index_tensor(values, name: str, shape: tuple, low: int, high: int, device, mask=None) -> torch.Tensor:
    """``values`` as a contiguous int32 tensor on ``device``, after checking, on the values as
    given (before any cast, so that nothing wraps around or is truncated):

    * an integer dtype: torch / NumPy integer arrays, Python ints (lists of them) and NumPy
      integer scalars; bools, floats (even integral ones), complex, strings, objects, ``None``
      and lists that mix in anything else are refused;
    * exactly ``shape`` (no reshape: ``(2, 2)`` is not 4 actions, a scalar is not ``(1,)``);
    * ``low <= v < high`` where ``mask`` (``(B,)`` bool, along the first axis) is true,
      everywhere when ``mask`` is ``None`` (``low <= 0 < high``).

    Errors are one-line ``ValueError`` s naming ``name``. The usual case (an integer tensor on
    ``device``) costs one ``aminmax`` and one cast."""
    scalar = shape == ()
    noun = "an integer" if scalar else "integers"
    what = f"{name} must be {noun} in {low}..{high - 1}"
    if torch.is_tensor(values):
        t = values
        if t.dtype not in _TORCH_INTS:
            if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
                raise ValueError(f"{what}, got a {t.dtype} tensor (use an integer dtype)")
            t = torch.from_numpy(_numpy_ints(t.detach().cpu().numpy(), what))  # uint16/32/64
    else:
        t = torch.from_numpy(_numpy_ints(values, what))
    if tuple(t.shape) != tuple(shape):
        want = "be a single integer (shape ())" if scalar else f"have shape {tuple(shape)}"
        raise ValueError(f"{name} must {want}, got shape {tuple(t.shape)}")
    t = t.to(device)
    if t.numel():
        if mask is None:
            checked = t
        else:
            keep = mask.to(device=t.device, dtype=torch.bool).reshape((-1,) + (1,) * (t.ndim - 1))
            checked = torch.where(keep, t, 0)  # 0 is in range for every caller (low <= 0 < high)
        lo, hi = torch.aminmax(checked)
        lo, hi = int(lo), int(hi)
        if lo < low or hi >= high:
            flat = checked.flatten().to(torch.int64)  # lossless for the integer dtypes above
            i = int(torch.nonzero((flat < low) | (flat >= high))[0])
            where = ""
            if not scalar:
                at = tuple(int(v) for v in np.unravel_index(i, shape))
                where = f" at index {at[0] if len(at) == 1 else at}"
            raise ValueError(f"{what}, got {int(flat[i])}{where}")
    return t.to(torch.int32).contiguous()


def _numpy_ints(values, what: str) -> np.ndarray:
    """``values`` (anything but a tensor) as an int64 NumPy array, refusing non-integers."""
    if values is None:
        raise ValueError(f"{what}, got None")
    if isinstance(values, (np.ndarray, np.generic)):
        arr = np.asarray(values)
        if arr.dtype.kind not in "iu":
            got = f"{values!r}" if isinstance(values, np.generic) else f"an array of dtype {arr.dtype}"
            raise ValueError(f"{what}, got {got} (use an integer dtype)")
        if arr.dtype == np.uint64 and arr.size and int(arr.max()) > np.iinfo(np.int64).max:
            raise ValueError(f"{what}, got {int(arr.max())}")
        return arr.astype(np.int64, copy=False)
    if _is_bool(values) or not isinstance(values, (int, list, tuple)):
        raise ValueError(f"{what}, got {values!r}")
    # Python ints or (nested) lists of them: checked one by one (no hot path passes lists)
    try:
        arr = np.asarray(values, dtype=object)
    except ValueError:
        raise ValueError(f"{what}, got a ragged list") from None
    for v in arr.flat:
        if _is_bool(v) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{what}, got {v!r} in {_short(values)}")
        if not -(2**63) <= int(v) < 2**63:
            raise ValueError(f"{what}, got {int(v)}")
    return arr.astype(np.int64)


def _short(values) -> str:
    text = repr(values)
    return text if len(text) <= 80 else text[:77] + "..."


def describe_sizes(
    spec: ContainerSpec, num_bins: int, grid_actions: int = 0, what: str = "the packing engine"
) -> str:
    """``what`` with the sizes that set its memory, for :class:`~tibin.memory.MemoryBoundError`."""
    L, W, H = spec.container_dims
    grid = f", grid_actions {grid_actions} (--grid-actions)" if grid_actions else ""
    return (
        f"{what} of {num_bins} bins (--bins / num_envs) of {L} x {W} x {H} cells (--container), "
        f"max_eps {spec.max_eps} (--max-eps){grid}"
    )


def require_device_memory(nbytes: int, what: str, device) -> None:
    """:func:`tibin.memory.require_memory` for tensors on ``device``: host memory for the CPU
    (and whenever ``TIBIN_MEMORY_LIMIT_BYTES`` is set), the free memory of a CUDA device
    (plus what torch's cache holds there) otherwise."""
    device = torch.device(device)
    if device.type != "cuda" or os.environ.get("TIBIN_MEMORY_LIMIT_BYTES"):
        require_memory(nbytes, what)
        return
    try:
        free, _ = torch.cuda.mem_get_info(device)
        free += torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
    except Exception:  # no CUDA here: the allocation itself will say so
        return
    limit = int(AVAILABLE_SHARE * free)
    if nbytes > limit:
        raise MemoryBoundError(
            f"{what} needs {format_bytes(nbytes)} of {device} memory, but only {format_bytes(limit)} "
            "is available there; use fewer bins or a smaller setting"
        )


def _check_grid_selection(grid_selection: str) -> None:
    if grid_selection not in GRID_SELECTIONS:
        raise ValueError(
            f"grid_selection must be one of {', '.join(GRID_SELECTIONS)}, got {grid_selection!r}"
        )


class PackingEngine:
    """``num_bins`` bins packed in parallel by the Taichi kernels.

    Attributes (besides :attr:`state`, a :class:`~tibin.types.BinState`):
        items           # (B, 3) int32: the current item of each bin
        cand            # (B, E, 2, 5) int32: per EP and orientation (feasible, z, waste, key, score)
        action_slot     # (B, 6) int32: EP slot each HHPPO action refers to, -1 if none
        action_feasible # (B, 6) int32: 1 where the action's candidate is feasible
        action_rank     # (B, 6) int32: feasible candidates ranked strictly better (key, score)
        any_feasible    # (B,) int32: 1 where the current item fits somewhere
        num_feasible    # (B,) int32: feasible (EP, orientation) candidates of the current item
        shown           # (B,) int32: 1 once the bin has been shown an item since its reset
        placed          # (B, 12) int32: the last placement record, fields ``kernels.PL_*``

    Grid actions (``grid_actions=K > 0``; filled by :meth:`show_grid`):
        grid_pos        # (B, K, 3) int32: (x, y, orientation) of each grid candidate, -1 past count
        grid_cand       # (B, K, 5) int32: (feasible, z, waste, key, score), as ``cand``
        grid_rank       # (B, K) int32: candidates ranked strictly better by (key, -score, k)
        grid_count      # (B,) int32: grid candidates kept (0: the item fits nowhere on the grid)
        grid_total      # (B,) int32: grid candidates selected before the cut at K
    """

    def __init__(
        self,
        spec: ContainerSpec,
        num_bins: int,
        device: str | torch.device = "cpu",
        taichi_arch: str = "cpu",
        grid_actions: int = 0,
        grid_selection: str = "bottom-left",
    ):
        B = int_arg(num_bins, "num_bins", 1)
        grid_actions = int_arg(grid_actions, "grid_actions", 0)
        _check_grid_selection(grid_selection)
        device = torch.device(device)
        # refuse what cannot be allocated (or indexed by the kernels) before allocating anything
        self.require_memory(spec, B, grid_actions, device)
        init_taichi(taichi_arch)
        from . import kernels

        self._k = kernels
        self.spec = spec
        self.num_bins = B
        self.device = device
        L, W, H = spec.container_dims
        E = spec.max_eps
        i32 = dict(dtype=torch.int32, device=self.device)
        self.state = BinState(
            grid=torch.zeros((B, L, W, H), dtype=torch.int8, device=self.device),
            heights=torch.zeros((B, L, W), **i32),
            score=torch.zeros((B, L, W, H), **i32),
            colsum=torch.zeros((B, L, W, H + 1), **i32),
            ep_pos=torch.zeros((B, E, 3), **i32),
            ep_valid=torch.zeros((B, E), **i32),
            ep_birth=torch.zeros((B, E), **i32),
            min_h=torch.zeros((B, L + 1, W + 1), **i32),
            last_slots=torch.zeros((B, 2), **i32),
            last_pos=torch.zeros((B, 3), **i32),
            stats=torch.zeros((B, kernels.NUM_STATS), **i32),
            top_id=torch.zeros((B, L, W), **i32),
            top_safe=torch.zeros((B, L, W, 4), **i32),
        )
        self.items = torch.zeros((B, 3), **i32)
        self.cand = torch.zeros((B, E, 2, kernels.NUM_CAND_FIELDS), **i32)
        self.action_slot = torch.full((B, NUM_ACTIONS), -1, **i32)
        self.action_feasible = torch.zeros((B, NUM_ACTIONS), **i32)
        self.action_rank = torch.zeros((B, NUM_ACTIONS), **i32)
        self.any_feasible = torch.zeros((B,), **i32)
        self.num_feasible = torch.zeros((B,), **i32)
        self.shown = torch.zeros((B,), **i32)
        self.placed = torch.zeros((B, kernels.NUM_PL_FIELDS), **i32)
        self._all = torch.ones((B,), dtype=torch.uint8, device=self.device)
        self._arange = torch.arange(B, dtype=torch.int32, device=self.device)
        self._num_bad = torch.zeros((1,), **i32)
        self._zmap = None  # (B, 2, L, W) footprint heights, made by the first grid query
        self._room_best = torch.empty((1, 1, 1, 1), **i32)  # footprint_measures' room scratch, kept
        self.grid_actions = 0
        self.grid_selection = grid_selection
        if grid_actions:
            self.enable_grid(grid_actions, grid_selection)
        self.reset()

    # ------------------------------------------------------------------ memory
    @staticmethod
    def tensor_sizes(spec: ContainerSpec, num_bins: int, grid_actions: int = 0) -> dict[str, tuple]:
        """Name -> ``(shape, bytes per element)`` of every tensor an engine of ``num_bins`` bins
        of ``spec`` with ``grid_actions`` grid actions allocates (the footprint heights of the
        grid queries included), for :meth:`estimate_bytes`; nothing is allocated."""
        from .kernels import NUM_CAND_FIELDS, NUM_PL_FIELDS, NUM_STATS

        B, E, K = int(num_bins), int(spec.max_eps), int(grid_actions)
        L, W, H = spec.container_dims
        sizes = {
            "grid": ((B, L, W, H), 1),
            "heights": ((B, L, W), 4),
            "score": ((B, L, W, H), 4),
            "colsum": ((B, L, W, H + 1), 4),
            "ep_pos": ((B, E, 3), 4),
            "ep_valid": ((B, E), 4),
            "ep_birth": ((B, E), 4),
            "min_h": ((B, L + 1, W + 1), 4),
            "last_slots": ((B, 2), 4),
            "last_pos": ((B, 3), 4),
            "stats": ((B, NUM_STATS), 4),
            "top_id": ((B, L, W), 4),
            "top_safe": ((B, L, W, 4), 4),
            "items": ((B, 3), 4),
            "cand": ((B, E, 2, NUM_CAND_FIELDS), 4),
            "actions": ((B, 3 * NUM_ACTIONS), 4),  # action_slot, action_feasible, action_rank
            "per_bin": ((B, 5), 4),  # any_feasible, num_feasible, shown, _arange, _all (uint8)
            "placed": ((B, NUM_PL_FIELDS), 4),
            "footprint_heights": ((B, 2, L, W), 4),  # made by the first grid query
        }
        if K:
            sizes["grid_pos"] = ((B, K, 3), 4)
            sizes["grid_cand"] = ((B, K, NUM_CAND_FIELDS), 4)
            sizes["grid_rank"] = ((B, K), 4)
            sizes["grid_count_total"] = ((B, 2), 4)
        return sizes

    @classmethod
    def estimate_bytes(cls, spec: ContainerSpec, num_bins: int, grid_actions: int = 0) -> int:
        """Bytes the tensors of an engine of ``num_bins`` bins of ``spec`` (and ``grid_actions``
        grid actions) take, computed before allocating them: per bin about 13 bytes per cell
        (grid int8, score and colsum int32), about 36 per column (heights, the stable rule's
        top_id and top_safe, ...), 56 per extreme-point slot and 36 per grid action."""
        sizes = cls.tensor_sizes(spec, num_bins, grid_actions)
        return sum(math.prod(shape) * size for shape, size in sizes.values())

    @classmethod
    def require_memory(
        cls,
        spec: ContainerSpec,
        num_bins: int,
        grid_actions: int = 0,
        device="cpu",
        extra_bytes: int = 0,
        what: str | None = None,
    ) -> None:
        """Raise one-line ``ValueError`` s, before anything is allocated, when an engine of these
        sizes could not be indexed by the kernels (:data:`MAX_KERNEL_ELEMENTS`) or does not fit
        the memory of ``device`` (with ``extra_bytes`` more there, e.g. the env's buffers):
        :class:`~tibin.memory.MemoryBoundError` names the sizes (bins, container, max_eps,
        grid_actions; ``what`` when given)."""
        what = describe_sizes(spec, num_bins, grid_actions) if what is None else what
        for name, (shape, _) in cls.tensor_sizes(spec, num_bins, grid_actions).items():
            n = math.prod(shape)
            if n > MAX_KERNEL_ELEMENTS:
                raise MemoryBoundError(
                    f"{what}: its {name} tensor {shape} has {n} elements, more than the "
                    f"{MAX_KERNEL_ELEMENTS} the Taichi kernels can index; use fewer bins or a smaller setting"
                )
        require_device_memory(cls.estimate_bytes(spec, num_bins, grid_actions) + extra_bytes, what, device)

    # ------------------------------------------------------------------ helpers
    def _mask(self, mask) -> torch.Tensor:
        if mask is None:
            return self._all
        mask = torch.as_tensor(mask, device=self.device)
        if mask.shape != (self.num_bins,):
            raise ValueError(f"mask must have shape ({self.num_bins},), got {tuple(mask.shape)}")
        return mask.to(torch.uint8).contiguous()

    def _commit_arrays(self) -> tuple[torch.Tensor, ...]:
        """The state arrays a placement writes, in the order of the placing kernels' arguments
        (``place_items`` and ``place_at`` share ``_commit``; ``reset_bins`` takes them too)."""
        s = self.state
        return (
            s.grid,
            s.heights,
            s.score,
            s.colsum,
            s.ep_pos,
            s.ep_valid,
            s.ep_birth,
            s.last_slots,
            s.last_pos,
            s.stats,
            s.top_id,
            s.top_safe,
        )

    # ------------------------------------------------------------------ snapshots
    #: the per-bin tensors besides :attr:`state` that a snapshot holds (the grid-action ones too
    #: when grid actions are enabled: :data:`_GRID_TENSORS`)
    _STEP_TENSORS = (
        "items",
        "cand",
        "action_slot",
        "action_feasible",
        "action_rank",
        "any_feasible",
        "num_feasible",
        "shown",
        "placed",
    )
    _GRID_TENSORS = ("grid_pos", "grid_cand", "grid_rank", "grid_count", "grid_total")

    def _snapshot_tensors(self, grid: bool = True) -> dict[str, torch.Tensor]:
        out = {f.name: getattr(self.state, f.name) for f in dataclasses.fields(self.state)}
        names = self._STEP_TENSORS + (self._GRID_TENSORS if self.grid_actions and grid else ())
        out.update({name: getattr(self, name) for name in names})
        return out

    def state_dict(self, grid: bool = True, bins: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """A copy of every bin's whole state: the :class:`~tibin.types.BinState` tensors (by
        field name), the current items and their evaluated candidates and actions (the
        attributes above), the last placement and, with grid actions (unless ``grid=False``:
        a state of the same keys whether grid actions were ever enabled or not), the grid
        candidates. :meth:`load_state_dict` puts it back, after which the engine continues bit
        for bit as the one it was taken from (with ``grid=False``, after the next
        :meth:`show_grid`). ``bins`` (int64 indices, repeats allowed) copies only those bins,
        in that order: the state of an engine of ``len(bins)`` bins (a search that keeps some
        bins of many copies them without copying the rest)."""
        tensors = self._snapshot_tensors(grid)
        if bins is None:
            return {k: v.clone() for k, v in tensors.items()}
        return {k: v[bins] for k, v in tensors.items()}  # indexing copies

    def load_state_dict(self, state: dict, bins: torch.Tensor | None = None) -> None:
        """Restore a :meth:`state_dict` of an engine of the same spec and number of bins
        (copied into this engine's tensors, which stay the ones the kernels use). A state
        without the grid candidates leaves this engine's grid actions unshown (as after
        :meth:`enable_grid`: call :meth:`show_grid`). ``bins`` (``(num_bins,)`` int64 indices
        into the state's bins, repeats allowed) gives bin ``b`` the state's bin ``bins[b]``:
        a state of any number of bins then fits, and it is gathered straight into this engine's
        tensors (a search that expands each kept bin into many copies builds no copy of the
        state). ``ValueError`` (nothing changed) on a missing or unknown key, a shape or dtype
        that is not this engine's, or ``bins`` of another length or outside the state."""
        if not isinstance(state, dict):
            raise ValueError(f"an engine state is a dict of tensors, got {type(state).__name__}")
        with_grid = bool(self.grid_actions) and any(k in state for k in self._GRID_TENSORS)
        mine = self._snapshot_tensors(with_grid)
        missing, unknown = sorted(set(mine) - set(state)), sorted(set(state) - set(mine))
        if missing or unknown:
            raise ValueError(
                f"engine state does not fit this engine: missing {missing or 'nothing'}, "
                f"unknown {unknown or 'nothing'} (another grid-action setting?)"
            )
        values = {}
        for name, dst in mine.items():
            src = torch.as_tensor(state[name])
            shape = tuple(src.shape) if bins is None else (int(dst.shape[0]), *src.shape[1:])
            if shape != tuple(dst.shape) or src.dtype != dst.dtype:
                raise ValueError(
                    f"engine state {name!r}: {tuple(src.shape)} {src.dtype}, this engine's is "
                    f"{tuple(dst.shape)} {dst.dtype}" + ("" if bins is None else " (past the bin axis)")
                )
            values[name] = src
        if bins is not None:
            size = {int(v.shape[0]) for v in values.values()}
            if len(size) != 1:
                raise ValueError(f"engine state: its tensors hold different numbers of bins {sorted(size)}")
            bins = index_tensor(bins, "bins", (self.num_bins,), 0, size.pop(), self.device)
            bins = bins.long()
        for name, dst in mine.items():
            if bins is None:
                dst.copy_(values[name])
            else:
                torch.index_select(values[name].to(dst.device), 0, bins, out=dst)
        if self.grid_actions and not with_grid:
            self.grid_pos.fill_(-1)
            for name in ("grid_cand", "grid_rank", "grid_count", "grid_total"):
                getattr(self, name).zero_()
        self._zmap = None  # footprint heights are recomputed from the state on the next query

    # ------------------------------------------------------------------ API
    def reset(self, mask=None) -> None:
        """Empty the bins where ``mask`` is true (all when ``None``); others are untouched."""
        if mask is None:
            idx = self._arange
        else:
            idx = torch.nonzero(self._mask(mask)).flatten().to(torch.int32)
            if idx.numel() == 0:
                return
        self._k.reset_bins(idx, *self._commit_arrays(), self.state.min_h)
        # a reset bin has no current item until the next show(): place() must refuse it
        self.any_feasible[idx.long()] = 0
        self.num_feasible[idx.long()] = 0
        self.shown[idx.long()] = 0
        self.action_feasible[idx.long()] = 0
        if self.grid_actions:
            self.grid_count[idx.long()] = 0

    def show(self, items, mask=None, candidates: bool = True) -> torch.Tensor:
        """Show each bin its current item; evaluates every candidate and the 6 actions.

        ``items`` is ``(B, 3)`` integer sizes. Returns :attr:`any_feasible` (``(B,)``): 0 where
        the item fits nowhere, which closes that bin. ``candidates=False`` only records the
        items (for :meth:`show_grid` and :meth:`place_at`): the EP candidates and the 6 actions
        are not evaluated and :attr:`any_feasible` is 0, so :meth:`place` refuses these bins.
        """
        m = self._mask(mask)
        items = torch.as_tensor(items, device=self.device)
        if items.shape != (self.num_bins, 3):
            raise ValueError(f"items must have shape ({self.num_bins}, 3), got {tuple(items.shape)}")
        if m is self._all:
            self.items.copy_(items)
        else:
            sel = m.bool()
            self.items[sel] = items[sel].to(torch.int32)
        s = self.state
        spec = self.spec
        self._k.see_items(m, self.items, s.min_h, int(spec.allow_rotation))
        if m is self._all:
            self.shown.fill_(1)
        else:
            self.shown[m.bool()] = 1
        if not candidates:
            if m is self._all:
                self.any_feasible.zero_()
            else:
                self.any_feasible[m.bool()] = 0
            return self.any_feasible
        self._k.evaluate_candidates(
            m,
            self.items,
            s.heights,
            s.top_id,
            s.top_safe,
            s.colsum,
            s.ep_pos,
            s.ep_valid,
            s.min_h,
            self.cand,
            spec.support_rule_id,
            int(spec.allow_rotation),
            spec.z_len,
            spec.stable_margin_ticks,
        )
        self._k.select_actions(
            m,
            self.cand,
            s.last_slots,
            s.stats,
            self.action_slot,
            self.action_feasible,
            self.action_rank,
            self.any_feasible,
            self.num_feasible,
        )
        return self.any_feasible

    def enable_grid(self, grid_actions: int, grid_selection: str = "bottom-left") -> None:
        """Allocate the grid-action tensors for ``grid_actions`` candidates per bin selected by
        ``grid_selection`` (:data:`~tibin.types.GRID_SELECTIONS`); a no-op if already so."""
        K = int_arg(grid_actions, "grid_actions", 1)
        _check_grid_selection(grid_selection)
        if K == self.grid_actions:
            self.grid_selection = grid_selection
            return
        B = self.num_bins
        # the grid tensors replace those of another K: bound them alone, before allocating
        self._require_grid_memory(K)
        self.grid_selection = grid_selection
        i32 = dict(dtype=torch.int32, device=self.device)
        self.grid_actions = K
        self.grid_pos = torch.full((B, K, 3), -1, **i32)
        self.grid_cand = torch.zeros((B, K, self._k.NUM_CAND_FIELDS), **i32)
        self.grid_rank = torch.zeros((B, K), **i32)
        self.grid_count = torch.zeros((B,), **i32)
        self.grid_total = torch.zeros((B,), **i32)

    def _require_grid_memory(self, K: int) -> None:
        sizes = {
            k: v for k, v in self.tensor_sizes(self.spec, self.num_bins, K).items() if k.startswith("grid_")
        }
        what = describe_sizes(self.spec, self.num_bins, K, what="the grid actions")
        for name, (shape, _) in sizes.items():
            if math.prod(shape) > MAX_KERNEL_ELEMENTS:
                raise MemoryBoundError(
                    f"{what}: its {name} tensor {shape} has more elements than the "
                    f"{MAX_KERNEL_ELEMENTS} the Taichi kernels can index; use fewer grid actions"
                )
        require_device_memory(sum(math.prod(s) * n for s, n in sizes.values()), what, self.device)

    def show_grid(self, mask=None) -> torch.Tensor:
        """Evaluate the grid actions of the current items (after :meth:`show`, which records
        them): fills :attr:`grid_pos`, :attr:`grid_cand`, :attr:`grid_rank`, :attr:`grid_count`
        and :attr:`grid_total` (semantics: :meth:`tibin.reference.ReferenceBin.grid_candidates`).
        Returns :attr:`grid_count`."""
        if not self.grid_actions:
            raise ValueError(
                "this engine has no grid actions (PackingEngine(..., grid_actions=K) or enable_grid)"
            )
        m = self._mask(mask)
        self._k.grid_candidates(
            m,
            self.items,
            self.state.heights,
            self.state.colsum,
            self.state.min_h,
            self._footprint_heights(m),
            self.grid_pos,
            self.grid_cand,
            self.grid_rank,
            self.grid_count,
            self.grid_total,
            GRID_SELECTIONS.index(self.grid_selection),
        )
        return self.grid_count

    def grid_targets(self, actions: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(targets, chosen)`` of grid actions after :meth:`show_grid`: ``targets`` ``(B, 3)``
        int32 ``(x, y, orientation)`` for :meth:`place_at` and ``chosen`` ``(B,)`` int64, the
        candidate index taken. ``actions`` ``(B,)`` picks candidates; an action past a bin's
        :attr:`grid_count` (an invalid one), or every bin when ``actions`` is None, falls back
        to rank 0, the priority sorting's choice (the ``grid-priority`` heuristic)."""
        best = self.grid_rank.argmin(dim=1)
        chosen = best if actions is None else torch.where(actions < self.grid_count, actions.long(), best)
        rows = torch.arange(self.num_bins, device=self.device)
        return self.grid_pos[rows, chosen].contiguous(), chosen

    def footprint_heights(self, mask=None) -> torch.Tensor:
        """``(B, 2, L, W)`` int32: the height at which the current item (after :meth:`show`)
        would rest with its lower corner on cell ``(x, y)`` in orientation 0 or 1, ``-1`` where
        that placement is infeasible under the spec's support rule (what :meth:`place_at`
        accepts; the robot task's action mask). Only the masked bins are computed. The tensor is
        an internal buffer that the next call overwrites: copy it to keep it."""
        return self._footprint_heights(self._mask(mask))

    def _footprint_heights(self, m: torch.Tensor) -> torch.Tensor:
        """``(B, 2, L, W)`` resting height of each feasible footprint of the current items
        (``-1`` where infeasible), for the masked bins (``kernels.footprint_heights``)."""
        if self._zmap is None:
            L, W, _ = self.spec.container_dims
            self._zmap = torch.zeros((self.num_bins, 2, L, W), dtype=torch.int32, device=self.device)
        spec = self.spec
        self._k.footprint_heights(
            m,
            self.items,
            self.state.heights,
            self.state.top_id,
            self.state.top_safe,
            self._zmap,
            spec.support_rule_id,
            int(spec.allow_rotation),
            spec.z_len,
            spec.stable_margin_ticks,
        )
        return self._zmap

    def place(self, actions, mask=None) -> torch.Tensor:
        """Place each masked bin's current item by its HHPPO action (0..5), with the fallback.

        Every masked bin must have ``any_feasible == 1`` (see :meth:`show`). Returns
        :attr:`placed` (``(B, 12)``, fields ``tibin.kernels.PL_*``).
        """
        m = self._mask(mask)
        # checked on the values as given (before the int32 cast), in the masked bins
        some = None if m is self._all else m
        actions = index_tensor(actions, "actions", (self.num_bins,), 0, NUM_ACTIONS, self.device, some)
        if bool((m.bool() & (self.any_feasible == 0)).any()):
            raise ValueError("place() on a bin whose current item fits nowhere (the bin is closed)")
        self._k.place_items(
            m,
            self.items,
            actions,
            self.action_slot,
            self.action_feasible,
            self.cand,
            *self._commit_arrays(),
            self.placed,
            self.spec.stable_margin_ticks,
        )
        return self.placed

    def resolve(self, actions, mask=None) -> torch.Tensor:
        """``(B, 5)`` int32 ``(x, y, orientation, z, penalty)``: where :meth:`place` would put
        each masked bin's current item for its HHPPO action (0..5), the fallback and its Eq. 7
        penalty included, without placing it (rows of other bins are -1). Checked as
        :meth:`place` checks its arguments."""
        m = self._mask(mask)
        some = None if m is self._all else m
        actions = index_tensor(actions, "actions", (self.num_bins,), 0, NUM_ACTIONS, self.device, some)
        if bool((m.bool() & (self.any_feasible == 0)).any()):
            raise ValueError("resolve() on a bin whose current item fits nowhere (the bin is closed)")
        out = torch.full((self.num_bins, 5), -1, dtype=torch.int32, device=self.device)
        s = self.state
        args = (self.action_slot, self.action_feasible, self.cand, s.ep_pos, s.last_pos)
        self._k.resolve_actions(m, actions, *args, out)
        return out

    def place_at(self, target, mask=None) -> torch.Tensor:
        """Place each masked bin's current item at ``target[b] = (x, y, orientation)``.

        Any footprint position may be used, not only extreme points (heuristics such as
        deepest-bottom-left over the grid). The item rests at the footprint's maximum height and
        must satisfy the support rule: if any masked target is infeasible, ``ValueError`` is
        raised and no bin is changed. Returns :attr:`placed` (kind -1, penalty 0).
        """
        m = self._mask(mask)
        if torch.is_tensor(target) and target.dtype == torch.int32:  # the usual case: nothing can wrap
            target = target.to(self.device).contiguous()
            if target.shape != (self.num_bins, 3):
                raise ValueError(f"target must have shape ({self.num_bins}, 3), got {tuple(target.shape)}")
        else:  # any integer dtype: its values must fit int32 (the kernel checks the container)
            some = None if m is self._all else m
            target = index_tensor(target, "target", (self.num_bins, 3), -(2**31), 2**31, self.device, some)
        if bool((m.bool() & (self.shown == 0)).any()):
            raise ValueError("place_at() on a bin that was reset and shown no item since")
        spec = self.spec
        self._k.place_at(
            m,
            self.items,
            target,
            *self._commit_arrays(),
            self.placed,
            self._num_bad,
            spec.support_rule_id,
            int(spec.allow_rotation),
            spec.stable_margin_ticks,
        )
        if int(self._num_bad[0]):
            b = int(torch.nonzero(m.bool() & (self.placed[:, self._k.PL_SLOT] == -2))[0])
            raise ValueError(
                f"bin {b}: item {self.items[b].tolist()} cannot be placed at (x, y, orientation) "
                f"{target[b].tolist()}: outside the container, unsupported or too high"
            )
        return self.placed

    def best_grid_positions(self, mask=None) -> torch.Tensor:
        """``(B, 3)`` deepest-bottom-left target ``(x, y, orientation)`` over every footprint
        position for the current items (lowest z, then x, then y); ``-1`` rows where none."""
        m = self._mask(mask)
        target = torch.full((self.num_bins, 3), -1, dtype=torch.int32, device=self.device)
        self._k.best_grid_positions(m, self._footprint_heights(m), target)
        return target

    def footprint_measures(self, foot, which: int, bins=None) -> torch.Tensor:
        """float32 ``(n, K, kernels.NUM_MS_FIELDS)`` (fields ``kernels.MS_*``): the measures
        ``which`` (a sum of ``kernels.MEASURE_*`` bits) of the candidate placements ``foot``
        (int ``(n, K, kernels.NUM_FP_FIELDS)`` footprint records, fields ``kernels.FP_*``) in bin
        ``bins[r]`` for row ``r`` (``bins``: ``(n,)`` indices; all bins in order when ``None``),
        in one kernel launch (``kernels.footprint_measures``); 0 where ``FP_VALID`` is 0 and for
        the measures not asked for. :meth:`surface_change`, :meth:`safe_area` and
        :meth:`room_share` give one measure each."""
        from .reference import room_sides

        k = self._k
        if not 1 <= which <= k.MEASURE_SURFACE | k.MEASURE_SAFE | k.MEASURE_ROOM:
            raise ValueError(f"which must be a sum of kernels.MEASURE_* bits, got {which}")
        foot = torch.as_tensor(foot, device=self.device).to(torch.int32).contiguous()
        rows = self._arange if bins is None else torch.as_tensor(bins, device=self.device)
        rows = rows.to(torch.int32).contiguous()
        if foot.ndim != 3 or foot.shape[0] != rows.shape[0] or foot.shape[2] != k.NUM_FP_FIELDS:
            raise ValueError(
                f"foot must have shape ({rows.shape[0]}, K, {k.NUM_FP_FIELDS}), got {tuple(foot.shape)}"
            )
        n, K = foot.shape[:2]
        sa, sb, sc = room_sides(self.spec.container_dims)
        turn = self.spec.allow_rotation
        if which & k.MEASURE_ROOM:  # the scratch (n, K, TA, TB), turned footprints too; kept
            shape = (n, K, *((max(sa, sb),) * 2 if turn else (sa, sb)))
            if self._room_best.shape != shape:
                self._room_best = torch.empty(shape, dtype=torch.int32, device=self.device)
        out = torch.empty((n, K, k.NUM_MS_FIELDS), dtype=torch.float32, device=self.device)
        s, spec = self.state, self.spec
        k.footprint_measures(
            rows,
            s.heights,
            s.top_id,
            s.top_safe,
            foot,
            self._room_best,
            spec.z_len,
            spec.stable_margin_ticks,
            sa,
            sb,
            sc,
            int(turn),
            int(which),
            out,
        )
        return out

    def footprint_records(self, x, y, a, b, z, top, valid) -> torch.Tensor:
        """int32 ``(n, K, kernels.NUM_FP_FIELDS)``: the footprint records (fields
        ``kernels.FP_*``) of the ``(n, K)`` arrays (integral values; ``valid`` bool), for
        :meth:`footprint_measures` (ValueError on shapes that differ or are not 2-D)."""
        cols = [torch.as_tensor(t, device=self.device) for t in (x, y, a, b, z, top, valid)]
        if cols[0].ndim != 2 or any(t.shape != cols[0].shape for t in cols):
            shapes = [tuple(t.shape) for t in cols]
            raise ValueError(f"footprints must be (n, K) arrays of one shape, got {shapes}")
        return torch.stack([t.to(torch.int32) for t in cols], dim=-1)

    def surface_change(self, x, y, a, b, top, bins=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gap, bump)``, int32 ``(n, K)``: how setting each footprint ``x, y, a, b`` (int
        ``(n, K)``) to height ``top`` would change the gap volume and the bumpiness of the
        height map (:func:`tibin.reference.surface_change`) of bin ``bins[r]`` for row ``r``
        (``bins``: ``(n,)`` indices; all bins in order when ``None``)."""
        top = torch.as_tensor(top, device=self.device)
        foot = self.footprint_records(x, y, a, b, top, top, torch.ones_like(top))
        out = self.footprint_measures(foot, self._k.MEASURE_SURFACE, bins)
        return out[..., self._k.MS_GAP].to(torch.int32), out[..., self._k.MS_BUMP].to(torch.int32)

    def safe_area(self, x, y, a, b, z, valid, bins=None) -> torch.Tensor:
        """int32 ``(n, K)``: the area in ticks^2 (``tibin.types.TICKS_PER_CELL`` per cell side)
        of the ``stable`` rule's safe load rectangle that a box at footprint ``x, y, a, b``
        resting at ``z`` (int ``(n, K)``; ``z`` the footprint's maximum height) would get in bin
        ``bins[r]`` for row ``r`` (:meth:`tibin.reference.ReferenceBin.safe_rect`), whatever
        the engine's rule; 0 where that rectangle is empty and where ``valid`` (bool ``(n, K)``)
        is false (``bins``: ``(n,)`` indices; all bins in order when ``None``)."""
        foot = self.footprint_records(x, y, a, b, z, z, valid)
        out = self.footprint_measures(foot, self._k.MEASURE_SAFE, bins)
        return out[..., self._k.MS_SAFE_AREA].to(torch.int32)

    def room_share(self, x, y, a, b, top, valid, bins=None) -> torch.Tensor:
        """float32 ``(n, K)``: the room for large boxes (:func:`tibin.reference.room_share`) that
        bin ``bins[r]``'s height map would leave for row ``r`` once each footprint ``x, y, a, b``
        (int ``(n, K)``) is at ``top``; 0 where ``valid`` (bool ``(n, K)``) is false (``bins``:
        ``(n,)`` indices; all bins in order when ``None``). ``grid-room``'s measure."""
        foot = self.footprint_records(x, y, a, b, top, top, valid)
        return self.footprint_measures(foot, self._k.MEASURE_ROOM, bins)[..., self._k.MS_ROOM].contiguous()

    # ------------------------------------------------------------------ summaries
    @property
    def num_items(self) -> torch.Tensor:
        return self.state.stats[:, self._k.ST_NUM_ITEMS]

    @property
    def placed_volume(self) -> torch.Tensor:
        return self.state.stats[:, self._k.ST_VOLUME]

    @property
    def total_waste(self) -> torch.Tensor:
        return self.state.stats[:, self._k.ST_WASTE]

    @property
    def ep_overflow(self) -> torch.Tensor:
        return self.state.stats[:, self._k.ST_EP_OVERFLOW]

    @property
    def utilization(self) -> torch.Tensor:
        """``S_ratio`` (paper Eq. 5) per bin as a fraction, float64 ``(B,)``."""
        return self.placed_volume.to(torch.float64) / self.spec.volume

    def floor_free_cells(self) -> torch.Tensor:
        """``(B,)`` floor cells not occupied (``waste_first`` of paper Eq. 4, in cells), from the
        ``floor_cells`` counter that the place kernel keeps (no grid scan)."""
        return self.spec.x_len * self.spec.y_len - self.state.stats[:, self._k.ST_FLOOR_CELLS]
