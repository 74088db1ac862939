"""Memory bounds (issue 21): what cannot be allocated is refused with one line, before any of it
is allocated. ``TIBIN_MEMORY_LIMIT_BYTES`` makes the machine small; the allocating functions are
replaced by ones that fail, so a test passes only if the refusal comes first."""

import time

import numpy as np
import pytest
import torch

import tibin.env
from tibin.engine import MAX_KERNEL_ELEMENTS, PackingEngine
from tibin.env import BinPackVectorEnv
from tibin.memory import MemoryBoundError
from tibin.types import ContainerSpec, SpecError

MiB = 2**20


def _allocated(*args, **kwargs):
    raise AssertionError("allocated before the memory check")


@pytest.fixture
def small_machine(monkeypatch):
    """64 MiB of memory (51 MiB usable) and no allocation allowed."""
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(64 * MiB))
    for name in ("zeros", "full", "ones", "empty", "zeros_like", "full_like"):
        monkeypatch.setattr(torch, name, _allocated)
    monkeypatch.setattr(tibin.env, "_observation_space", _allocated)
    monkeypatch.setattr(tibin.env, "batch_space", _allocated)


def _refused(make, *words):
    t0 = time.perf_counter()
    with pytest.raises(MemoryBoundError) as err:
        make()
    assert time.perf_counter() - t0 < 2.0
    msg = str(err.value)
    assert "\n" not in msg and "needs" in msg and "available" in msg, msg
    for w in words:
        assert w in msg, (w, msg)
    return msg


def test_too_many_bins_are_refused_before_the_engine_allocates(small_machine):
    _refused(
        lambda: PackingEngine(ContainerSpec((10, 10, 10)), 100_000),
        "100000 bins",
        "10 x 10 x 10 cells",
        "max_eps 256 (--max-eps)",
    )


def test_too_many_bins_are_refused_before_the_env_allocates(small_machine):
    _refused(lambda: BinPackVectorEnv(num_envs=50_000, preset="pct"), "the env of 50000 bins", "10 x 10 x 10")


def test_a_big_container_is_refused(small_machine):
    _refused(
        lambda: BinPackVectorEnv(num_envs=4, preset="pct", container_dims=(200, 200, 100)), "200 x 200 x 100"
    )


def test_many_grid_actions_are_refused_before_the_spaces_and_tensors(small_machine):
    """grid_actions=10**7 (one bin) allocated 2.8 GB in the observation spaces (a Box's low,
    high and bounded arrays, unbatched and batched) before the check."""
    _refused(
        lambda: BinPackVectorEnv(num_envs=1, preset="pct", action_mode="grid", grid_actions=10**7),
        "grid_actions 10000000 (--grid-actions)",
    )


def test_the_spaces_and_observations_count(monkeypatch):
    """Of grid_actions=10**7 (one bin) the spaces alone take about 2.8 GB: with memory for the
    engine and the item buffers but not for them, the env is refused."""
    kw = dict(action_mode="grid", grid_actions=10**7)
    dev, host = BinPackVectorEnv.estimate_bytes(ContainerSpec((10, 10, 10)), 1, max_len=1001, **kw)
    assert host > 2.6e9
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(int((dev + host / 2) / 0.8)))
    for name in ("zeros", "full", "ones", "empty"):
        monkeypatch.setattr(torch, name, _allocated)
    monkeypatch.setattr(tibin.env, "_observation_space", _allocated)
    _refused(lambda: BinPackVectorEnv(num_envs=1, preset="pct", **kw), "grid_actions 10000000")


def test_off_the_cpu_the_host_part_is_bounded_on_its_own(monkeypatch):
    kw = dict(action_mode="grid", grid_actions=10**7)
    spec = ContainerSpec((10, 10, 10))
    dev, host = BinPackVectorEnv.estimate_bytes(spec, 1, **kw)
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(int((dev + host) / 2 / 0.8)))
    assert dev < (dev + host) / 2 < host
    with pytest.raises(MemoryBoundError, match="on the host"):
        BinPackVectorEnv.require_memory(spec, 1, device="cuda", **kw)


def test_enable_grid_is_bounded_before_replacing_the_grid_tensors(monkeypatch):
    eng = PackingEngine(ContainerSpec((6, 6, 6)), 2, grid_actions=8)
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(64 * MiB))
    monkeypatch.setattr(torch, "full", _allocated)
    monkeypatch.setattr(torch, "zeros", _allocated)
    _refused(lambda: eng.enable_grid(10**8), "the grid actions", "grid_actions 100000000")
    assert eng.grid_actions == 8 and eng.grid_pos.shape == (2, 8, 3)


def test_max_eps_beyond_what_a_floor_can_use_is_refused():
    """``--max-eps 100000000`` grew to 12 GB: a live extreme point sits on top of its column,
    so more than ``L * W`` slots are never used (the default 256 stays valid on any floor)."""
    with pytest.raises(SpecError, match="use at most 1200") as err:
        ContainerSpec((40, 30, 20), max_eps=100_000_000)
    assert "\n" not in str(err.value)
    assert ContainerSpec((40, 30, 20), max_eps=1200).max_eps == 1200
    assert ContainerSpec((2, 2, 2)).max_eps == 256  # the default, whatever the floor
    assert ContainerSpec((2, 2, 2), max_eps=256).max_eps == 256
    with pytest.raises(SpecError):
        ContainerSpec((2, 2, 2), max_eps=257)
    with pytest.raises(ValueError, match="max_eps"):
        BinPackVectorEnv(num_envs=1, preset="paper-m1", max_eps=100_000_000)


def test_many_extreme_points_are_bounded(small_machine):
    spec = ContainerSpec((1000, 1000, 1), max_eps=10**6)  # a floor where 10**6 slots can be used
    _refused(lambda: PackingEngine(spec, 4), "max_eps 1000000 (--max-eps)", "4 bins")


def test_tensors_the_kernels_cannot_index_are_refused(monkeypatch):
    """Taichi 1.7 indexes external arrays with int32: more elements would wrap around."""
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(2**60))
    monkeypatch.setattr(torch, "zeros", _allocated)
    spec = ContainerSpec((40, 30, 20))
    bins = MAX_KERNEL_ELEMENTS // (40 * 30 * 20) + 1
    with pytest.raises(MemoryBoundError, match="kernels can index"):
        PackingEngine(spec, bins)


def test_a_cuda_device_is_bounded_by_its_free_memory(monkeypatch):
    monkeypatch.delenv("TIBIN_MEMORY_LIMIT_BYTES", raising=False)
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (100 * MiB, 1000 * MiB))
    monkeypatch.setattr(torch.cuda, "memory_reserved", lambda device=None: 0)
    monkeypatch.setattr(torch.cuda, "memory_allocated", lambda device=None: 0)
    monkeypatch.setattr(torch, "zeros", _allocated)
    msg = _refused(lambda: PackingEngine(ContainerSpec((10, 10, 10)), 10_000, device="cuda"), "10000 bins")
    assert "of cuda memory" in msg


def test_the_estimate_is_what_the_engine_allocates():
    """The estimate lists every tensor: a new one must be added to ``tensor_sizes``."""
    spec = ContainerSpec((7, 5, 4), max_eps=32)
    eng = PackingEngine(spec, 3, grid_actions=6)
    eng.show(torch.tensor([[2, 2, 2]] * 3), candidates=False)
    eng.show_grid()  # makes the footprint heights
    tensors = [v for v in vars(eng).values() if torch.is_tensor(v)]
    tensors += [v for v in vars(eng.state).values() if torch.is_tensor(v)]
    allocated = sum(t.numel() * t.element_size() for t in tensors)
    assert allocated - 4 <= PackingEngine.estimate_bytes(spec, 3, 6) <= allocated * 1.01  # 4: _num_bad


def test_the_env_estimate_is_close_to_its_arrays():
    env = BinPackVectorEnv(num_envs=3, preset="pct", action_mode="grid", grid_actions=16)
    obs, _ = env.reset(seed=0)
    dev, host = BinPackVectorEnv.estimate_bytes(
        env.container, 3, action_mode="grid", grid_actions=16, max_len=env.source.max_len
    )
    spaces = [env.observation_space, env.single_observation_space]
    space_bytes = sum(
        a.nbytes
        for s in spaces
        for box in s.spaces.values()
        for a in (box.low, box.high, box.bounded_below, box.bounded_above)
    )
    obs_bytes = sum(np.asarray(v).nbytes for v in obs.values())
    assert space_bytes + 2 * obs_bytes <= host
    buffers = env._buf.nbytes + env._history.nbytes
    assert PackingEngine.estimate_bytes(env.container, 3, 16) + buffers <= dev


def test_the_good_path_is_not_bounded_by_a_big_machine(monkeypatch):
    monkeypatch.setenv("TIBIN_MEMORY_LIMIT_BYTES", str(2**30))
    env = BinPackVectorEnv(num_envs=8, preset="paper-m1")
    env.reset(seed=0)
    env.step(np.zeros(8, dtype=np.int64))
