"""Data-parallel training over several processes and machines (``torchrun``), the plumbing of
``scripts/train_taichi.py``: the process group, agreement on errors and arguments, the
gradient all-reduce, and the per-rank state of a checkpoint.

``torchrun --nproc_per_node N scripts/train_taichi.py ...`` (or ``--nnodes M --rdzv-backend c10d
--rdzv-endpoint HOST:PORT`` across machines) starts N processes per machine with ``WORLD_SIZE``,
``RANK`` and ``LOCAL_RANK`` set; :func:`session` sees them and joins the process group
(``gloo``; ``cpu:gloo,cuda:nccl`` when CUDA is available, so that CUDA gradients go through
NCCL and the small control messages through gloo). Without them (a plain ``python`` run, or
``WORLD_SIZE=1``) it yields :data:`SINGLE`, whose methods do nothing or return their input, so a
plain run is exactly what it was before.

What each rank does (see ``docs/usage.md``, "Training on many processes / machines"):

* its own ``--num-bins`` bins, item seed ``seed + rank`` (a file source: rank r starts at
  sequence ``r * n // N``), torch generator seeded with ``seed + rank`` (rank 0's is the plain
  run's); the initial weights are rank 0's, broadcast;
* after every ``loss.backward()``, :meth:`World.average_gradients`: one flat all-reduce (sum)
  of every parameter's gradient, divided by the world size, before clipping. All ranks then
  hold the same gradient, clip it the same way and take the same Adam step: their weights stay
  identical without ever being sent again. This needs every rank to run the same number of
  minibatches per update: the same ``--num-bins``, ``--num-steps``, ``--num-minibatches`` and
  ``--update-epochs`` (the argument check below), and a ``--target-kl`` early stop decided on
  the mean KL of all ranks (:meth:`World.mean`);
* the reward normaliser and the per-minibatch advantage normalisation stay per rank (each rank
  normalises exactly as a plain run of ``--num-bins`` bins would; no collective per env step).

Rank 0 alone holds the run directory (lock, logs, evaluations, checkpoints); the others never
touch it, nor read ``--resume`` / ``--init-from``: rank 0 reads them and sends the state on.

Every check before training is *agreed*: each rank runs it, the outcomes are all-gathered, and
if any rank failed, rank 0 reports the error (one line, naming the rank that failed) and every
rank raises :class:`Aborted` (exit 2, nothing more printed). No rank waits for a rank that has
given up, and none exits before rank 0 has reported (torchrun stops the others when one exits).
The process group has a timeout (``TIBIN_DIST_TIMEOUT`` seconds, default 600) for a rank that
dies later without torchrun noticing.

``TIBIN_DIST_TRACE=DIR`` (for tests) makes each rank write ``DIR/rank<r>.jsonl`` (the SHA-256
of its parameters after every update) and ``DIR/rank<r>-first.pt`` (its first update: weights
before and after, the rollout batch, its own and the averaged gradient of the first minibatch).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

#: env var: the process group's timeout in seconds (a collective waiting longer fails)
TIMEOUT_ENV = "TIBIN_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 600.0
#: env var (tests): a folder for each rank's trace of its parameters and first update
TRACE_ENV = "TIBIN_DIST_TRACE"

#: the keys of a resumable checkpoint that each rank has its own of (the rest is shared)
PER_RANK_KEYS = ("normalizer", "torch_rng", "cuda_rng", "env", "next_done")
#: training arguments that may differ between ranks: paths only rank 0 opens (whether
#: ``--resume`` / ``--init-from`` is given must still agree), the progress bar, CPU threads
LOCAL_ARGS = ("out_dir", "resume", "init_from", "quiet", "torch_threads")


class DistributedError(ValueError):
    """A launch, an argument or a checkpoint that data-parallel training cannot use (one line)."""


class Aborted(Exception):
    """Raised on every rank when an agreed check failed, after rank 0 has reported the error:
    exit non-zero without another word."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, ValueError | OSError) else f"{type(exc).__name__}: {text}"


@dataclass
class World:
    """This process's place among the training processes, and the collectives training uses.

    ``size == 1`` (:data:`SINGLE`): a plain run; every method is a no-op or the identity."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    trace_dir: Path | None = None
    #: how rank 0 reports an agreed error (one line): the training script prints it
    report: Callable[[str], None] = print
    #: gradient all-reduces so far: calls, bytes, seconds (for the benchmark and the summary)
    allreduce_calls: int = 0
    allreduce_bytes: int = 0
    allreduce_seconds: float = 0.0
    _first: dict | None = None

    @property
    def main(self) -> bool:
        """Rank 0: the process that logs, evaluates and writes checkpoints."""
        return self.rank == 0

    # -------------------------------------------------------------- agreement
    def agree(self, error: BaseException | None) -> None:
        """Every rank says whether it failed; if any did, rank 0 reports one line (its own
        error, or the first failed rank's, named) through ``report``, every rank waits until
        it has, then raises :class:`Aborted` (a rank whose error is not a ValueError / OSError
        re-raises it instead, so that its traceback shows). One process: raise ``error``."""
        if self.size == 1:
            if error is not None:
                raise error
            return
        said = [None] * self.size
        dist.all_gather_object(said, None if error is None else _one_line(error))
        failed = [(r, m) for r, m in enumerate(said) if m is not None]
        if not failed:
            return
        if self.main:
            r, m = failed[0]
            self.report(m if r == 0 else f"rank {r}: {m}")
        dist.all_gather_object([None] * self.size, None)  # nobody exits before rank 0 has said why
        if error is not None and not isinstance(error, ValueError | OSError):
            raise error
        raise Aborted()

    def check(self, fn: Callable, *args, **kwargs):
        """``fn(*args, **kwargs)`` on every rank, its failure on any rank agreed (:meth:`agree`)."""
        if self.size == 1:
            return fn(*args, **kwargs)
        result, error = None, None
        try:
            result = fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - agreed first, then raised
            error = exc
        self.agree(error)
        return result

    def on_main(self, fn: Callable, *args, **kwargs):
        """``fn(*args, **kwargs)`` on rank 0 only (None elsewhere), its failure agreed."""
        if self.size == 1:
            return fn(*args, **kwargs)
        return self.check(fn, *args, **kwargs) if self.main else self.check(lambda: None)

    @contextmanager
    def main_only(self, cm):
        """Hold the context manager ``cm`` on rank 0 only (the run directory); its failure to
        enter is agreed. One process: ``with cm``."""
        if self.size == 1:
            with cm:
                yield
            return
        with ExitStack() as stack:
            if self.main:
                self.check(stack.enter_context, cm)
            else:
                self.check(lambda: None)
            yield

    def check_same_args(self, args: dict, script: Path) -> None:
        """:class:`DistributedError` on rank 0 (one line naming the first differing argument)
        unless every rank has the same :func:`agreeing_values` (training arguments ``args``,
        the code of ``script`` and of tibin, the torch version)."""
        if self.size == 1:
            return
        values = agreeing_values(args, code_files(script))
        every = [None] * self.size
        dist.all_gather_object(every, values)
        error = None
        for key in values:
            seen = [v.get(key) for v in every]
            if any(s != seen[0] for s in seen):
                r = next(i for i, s in enumerate(seen) if s != seen[0])
                what = f"--{key.replace('_', '-')}" if key not in ("torch", "tibin_code") else key
                error = DistributedError(
                    f"the processes disagree on {what} (rank 0: {seen[0]!r}, rank {r}: {seen[r]!r}): "
                    "every process must be started with the same arguments and code"
                )
                break
        self.agree(error if self.main else None)

    # -------------------------------------------------------------- collectives of training
    def broadcast_module(self, module: torch.nn.Module) -> None:
        """Rank 0's parameters and buffers into every rank's ``module`` (in place)."""
        if self.size == 1:
            return
        with torch.no_grad():
            for t in module.state_dict().values():
                dist.broadcast(t, src=0)

    def average_gradients(self, module: torch.nn.Module) -> None:
        """Replace every parameter's gradient by its mean over the ranks: one all-reduce (sum)
        of the gradients flattened into one buffer, divided by the world size (CleanRL's
        ``ppo_atari_multigpu.py`` does the same). Every rank ends with the same values."""
        if self.size == 1:
            return
        grads = [p.grad for p in module.parameters() if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        local = flat.clone() if self._first is not None and "grad_local" not in self._first else None
        if flat.is_cuda:
            torch.cuda.synchronize(flat.device)  # time the all-reduce, not the backward pass
        t0 = time.perf_counter()
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        if flat.is_cuda:
            torch.cuda.synchronize(flat.device)
        self.allreduce_seconds += time.perf_counter() - t0
        self.allreduce_calls += 1
        self.allreduce_bytes += flat.numel() * flat.element_size()
        flat /= self.size
        if local is not None:
            self._first.update(grad_local=local.cpu(), grad_mean=flat.cpu())
        offset = 0
        for g in grads:
            n = g.numel()
            g.copy_(flat[offset : offset + n].view_as(g))
            offset += n

    def mean(self, value: float) -> float:
        """The mean of ``value`` over the ranks (the same float on every rank)."""
        if self.size == 1:
            return value
        t = torch.tensor([float(value)], dtype=torch.float64)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return float(t[0]) / self.size

    def gather_lists(self, *lists: list) -> tuple[list, ...]:
        """On rank 0 each list concatenated over the ranks (rank order); elsewhere as given."""
        if self.size == 1:
            return lists
        out = [None] * self.size if self.main else None
        dist.gather_object(lists, out, dst=0)
        if not self.main:
            return lists
        return tuple([x for rank_lists in out for x in rank_lists[i]] for i in range(len(lists)))

    def gather(self, obj) -> list | None:
        """Every rank's ``obj`` on rank 0 (a list in rank order), None elsewhere."""
        if self.size == 1:
            return [obj]
        out = [None] * self.size if self.main else None
        dist.gather_object(obj, out, dst=0)
        return out

    def scatter(self, objs: list | None):
        """Rank 0's ``objs[r]`` on rank r."""
        if self.size == 1:
            return objs[0]
        got = [None]
        dist.scatter_object_list(got, objs if self.main else None, src=0)
        return got[0]

    # -------------------------------------------------------------- trace (tests)
    def trace_batch(self, model: torch.nn.Module, lr: float, **batch: torch.Tensor) -> None:
        """First update of this process: keep the weights before it and its rollout batch, and
        record its first minibatch's gradients (:meth:`average_gradients`)."""
        if self.trace_dir is None or self._first is not None:
            return
        self._first = {
            "weights_before": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "batch": {k: v.detach().cpu().clone() for k, v in batch.items()},
            "lr": lr,
        }

    def trace_update(self, update: int, model: torch.nn.Module) -> None:
        """After update ``update``: append the SHA-256 of the parameters to ``rank<r>.jsonl``;
        after the first, write ``rank<r>-first.pt``."""
        if self.trace_dir is None:
            return
        self.trace_dir.mkdir(parents=True, exist_ok=True)
        h = hashlib.sha256()
        for k, v in model.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
        with open(self.trace_dir / f"rank{self.rank}.jsonl", "a") as f:
            f.write(json.dumps({"update": update, "params_sha256": h.hexdigest()}) + "\n")
        if self._first is not None and "weights_after" not in self._first:
            self._first["weights_after"] = {
                k: v.detach().cpu().clone() for k, v in model.state_dict().items()
            }
            torch.save(self._first, self.trace_dir / f"rank{self.rank}-first.pt")

    def stats(self, updates: int) -> dict:
        """The gradient all-reduces per update of this process (``updates`` updates run here)."""
        n = max(updates, 1)
        return {
            "world_size": self.size,
            "allreduces_per_update": self.allreduce_calls / n,
            "allreduce_bytes_per_update": self.allreduce_bytes / n,
            "allreduce_ms_per_update": 1000 * self.allreduce_seconds / n,
        }


SINGLE = World()
"""The world of a plain (one-process) run."""


# ------------------------------------------------------------------------------ the session
def _env_int(name: str, low: int) -> int:
    raw = os.environ.get(name)
    try:
        value = int(raw)
    except (TypeError, ValueError):
        value = None
    if value is None or value < low:
        raise DistributedError(
            f"environment variable {name}={raw!r}: torchrun sets it to an integer >= {low}"
        )
    return value


def _narrow_cuda(local_rank: int) -> None:
    """Show this process only the GPU of its ``LOCAL_RANK`` (the LOCAL_RANK-th entry of an
    inherited ``CUDA_VISIBLE_DEVICES``; an inherited single entry stays: a launcher bound one
    GPU per process), so that torch's ``cuda`` and Taichi's CUDA backend (which takes the first
    visible device) are the same GPU. Must run before anything touches CUDA."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is None:
        os.environ["CUDA_VISIBLE_DEVICES"] = str(local_rank)
        return
    entries = [e.strip() for e in visible.split(",") if e.strip()]
    if len(entries) != 1:
        os.environ["CUDA_VISIBLE_DEVICES"] = entries[local_rank] if local_rank < len(entries) else ""


def _timeout() -> timedelta:
    raw = os.environ.get(TIMEOUT_ENV)
    if raw is None:
        return timedelta(seconds=DEFAULT_TIMEOUT_S)
    try:
        seconds = float(raw)
    except ValueError:
        seconds = -1.0
    if not seconds > 0:
        raise DistributedError(f"{TIMEOUT_ENV}={raw!r} must be a number of seconds > 0")
    return timedelta(seconds=seconds)


def _trace_dir() -> Path | None:
    raw = os.environ.get(TRACE_ENV)
    return Path(raw) if raw else None


@contextmanager
def session(device: str = "cpu", report: Callable[[str], None] = print) -> Iterator[World]:
    """The :class:`World` of this process. Under torchrun (``WORLD_SIZE`` > 1) join the process
    group (and leave it at the end): ``gloo``, or with a CUDA ``device`` (``--device``)
    ``cpu:gloo,cuda:nccl`` (CUDA tensors, the gradients, through NCCL; the small CPU messages
    through gloo); in a process that already joined one (tests) use it; else :data:`SINGLE`
    (or, with ``TIBIN_DIST_TRACE``, a one-process world that traces). ``report``: how rank
    0 reports an error all ranks agreed on (:meth:`World.agree`)."""
    trace = _trace_dir()
    if dist.is_available() and dist.is_initialized():
        local = int(os.environ.get("LOCAL_RANK", dist.get_rank()))
        yield World(dist.get_rank(), dist.get_world_size(), local, trace, report)
        return
    if "WORLD_SIZE" not in os.environ or os.environ["WORLD_SIZE"] == "1":
        yield SINGLE if trace is None else World(trace_dir=trace)
        return
    size = _env_int("WORLD_SIZE", 1)
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if rank >= size:
        raise DistributedError(f"RANK={rank} is not below WORLD_SIZE={size}")
    if not dist.is_available():
        raise DistributedError("this torch has no torch.distributed: data-parallel training needs it")
    if not torch.cuda.is_initialized():
        _narrow_cuda(local_rank)  # harmless for a CPU run: nothing of it uses CUDA
    backend = "cpu:gloo,cuda:nccl" if device.startswith("cuda") and dist.is_nccl_available() else "gloo"
    try:
        dist.init_process_group(backend, timeout=_timeout())
    except (RuntimeError, ValueError) as exc:
        raise DistributedError(f"cannot join the process group ({_one_line(exc)})") from None
    try:
        yield World(rank, size, local_rank, trace, report)
    finally:
        dist.destroy_process_group()


# ------------------------------------------------------------------------------ checks
def check_launch(device: str, taichi_arch: str, world: World) -> None:
    """Under torchrun: ``--device`` must be ``cpu`` or ``cuda`` (no index: rank r uses the GPU
    of its LOCAL_RANK) and a CUDA run needs that GPU."""
    if world.size == 1:
        return
    if device.startswith("cuda:"):
        raise DistributedError(
            f"--device {device}: under torchrun give --device cuda "
            "(each process uses the GPU of its LOCAL_RANK)"
        )
    if (device == "cuda" or taichi_arch == "cuda") and torch.cuda.device_count() == 0:
        raise DistributedError(
            f"--device {device} --taichi-arch {taichi_arch}: the process of LOCAL_RANK {world.local_rank} "
            "has no GPU: start at most as many processes per machine as it has GPUs"
        )


def agreeing_values(args: dict, code_files: list[Path]) -> dict:
    """What every rank must share: the training arguments but :data:`LOCAL_ARGS` (whether
    ``--resume`` / ``--init-from`` is given counts), the torch version and a hash of the code."""
    values = {k: v for k, v in args.items() if k not in LOCAL_ARGS}
    values["resume"] = args.get("resume") is not None
    values["init_from"] = args.get("init_from") is not None
    values["torch"] = torch.__version__
    h = hashlib.sha256()
    for p in sorted(code_files):
        h.update(str(p.name).encode())
        h.update(p.read_bytes())
    values["tibin_code"] = h.hexdigest()[:16]
    return values


def code_files(script: Path) -> list[Path]:
    """The training script and the tibin sources (their hash must agree across ranks)."""
    return [script, *sorted(Path(__file__).parent.rglob("*.py"))]


def saved_world_size(data: dict, where) -> int:
    """The number of processes that wrote resumable checkpoint ``data`` (1 for a plain run),
    after checking its per-rank states."""
    size = data.get("world_size", 1)
    ranks = data.get("rank_states", [])
    if not (isinstance(size, int) and size >= 1 and isinstance(ranks, list) and len(ranks) == size - 1):
        raise DistributedError(
            f"{where} is not a resumable checkpoint: its per-rank states do not match its world_size"
        )
    for r in ranks:
        if not (isinstance(r, dict) and all(k in r for k in ("normalizer", "torch_rng", "env", "next_done"))):
            raise DistributedError(f"{where} is not a resumable checkpoint: a rank's state is incomplete")
    return size


def check_world_size(data: dict, where, world: World) -> None:
    """:class:`DistributedError` (one line) unless ``data`` was saved by as many processes as
    this run has: each rank continues its own bins and random streams, so the count is fixed."""
    saved = saved_world_size(data, where)
    if saved != world.size:
        how = "a plain python run" if saved == 1 else f"torchrun with {saved} processes in all"
        raise DistributedError(
            f"{where} was saved by a run of {saved} process{'es' * (saved != 1)}, this run has "
            f"{world.size}: resume it with {how} (each process continues its own bins and random state)"
        )


def check_resume_device(saved: str, given: str, where, world: World) -> None:
    """Under torchrun a resume must name the saved run's device type (``--device``): the
    process group's backend and each process's GPU are chosen from the command line."""
    if world.size > 1 and str(saved).split(":")[0] != str(given).split(":")[0]:
        raise DistributedError(
            f"{where} was trained with --device {saved}: under torchrun resume it with --device {saved}"
        )


def rank_payload(states: list[dict]) -> dict:
    """The checkpoint keys of every rank's state (``states``, rank order, from :meth:`World.gather`):
    rank 0's under the usual keys (a plain checkpoint reader sees a normal one), the others in
    ``rank_states``, and ``world_size``; one rank: just its state (a plain run's checkpoint)."""
    if len(states) == 1:
        return states[0]
    return {**states[0], "world_size": len(states), "rank_states": states[1:]}


def split_resume(loaded: tuple[dict, Any] | None, world: World) -> tuple[dict, Any]:
    """``(checkpoint, args)`` loaded by rank 0 -> on each rank the checkpoint with its own rank's
    state under the usual keys, and the args (a scatter from rank 0)."""
    if world.size == 1:
        return loaded
    parts = None
    if world.main:
        data, args = loaded
        shared = {k: v for k, v in data.items() if k not in PER_RANK_KEYS and k != "rank_states"}
        mine = {k: data[k] for k in PER_RANK_KEYS if k in data}
        parts = [({**shared, **mine}, args)] + [({**shared, **r}, args) for r in data["rank_states"]]
    return world.scatter(parts)


def reset_options(source, world: World) -> dict | None:
    """``envs.reset`` options of this rank: with an item file, rank r starts at sequence
    ``r * n // N`` of its n sequences (a generator is reseeded per rank instead)."""
    if world.size == 1 or source.num_sequences is None:
        return None
    return {"episode": world.rank * len(source.indices()) // world.size}
