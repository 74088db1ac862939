"""Gymnasium environments: a native :class:`BinPackVectorEnv` over many bins and a single-bin env.

Both are registered: ``gym.make("tibin/BinPack-v0")`` (one bin) and
``gym.make_vec("tibin/BinPack-v0", num_envs=1024)`` (the native vector env, one Taichi engine).

Example::

    import gymnasium as gym
    import tibin.env  # registers tibin/BinPack-v0

    envs = gym.make_vec("tibin/BinPack-v0", num_envs=8, preset="paper-m1")
    obs, info = envs.reset(seed=0)
    for _ in range(100):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    envs.close()
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import kernels
from .engine import PackingEngine, describe_sizes, index_tensor, int_arg
from .features import DEFAULT_NUM_FEATURES, FEATURE_NAMES, NUM_FEATURES, action_features, grid_action_features
from .items import ItemSource, SeededGenerator
from .memory import require_memory
from .reward import RewardFn
from .setting import DEFAULT_GRID_ACTIONS, DEFAULT_MAX_EPS, resolve_setting
from .types import GRID_SELECTIONS, NUM_ACTIONS, OCCUPIED, PENALTY_OTHER_POINT, ContainerSpec

INVALID_ACTION_MODES = ("penalty", "mask")
ACTION_MODES = ("ep", "grid")
PREFETCH = 64
"""Items of a new episode loaded at reset; the rest of the sequence is loaded when reached."""


class BinPackVectorEnv(VectorEnv):
    """``num_envs`` bins packed online in parallel, each with its own item stream.

    The HHPPO setting of the paper (2.3): each step shows every bin its current item; the agent
    picks one of 6 heuristic placements; the bin closes when the item fits nowhere.

    Observation (a ``Dict``; ``B = num_envs``, ``E`` extreme points, ``L x W x H`` cells):
        ``grid``            ``(B, L, W, H)`` int8: 0 empty unsupported, 1 empty supported,
                            2 occupied (paper Fig. 2); left out with ``include_grid=False``.
        ``heights``         ``(B, L, W)`` int32: height map.
        ``item``            ``(B, 3)`` int32: the current item ``(l, w, h)`` (0s when a file
                            sequence has ended).
        ``action_features`` ``(B, A, F)`` float32: per action, the first ``F = num_features``
                            of :data:`FEATURE_NAMES` (default 15: all but ``room_share``).
        ``action_mask``     ``(B, A)`` int8: 1 where the action is feasible.

    Action (``A`` = :attr:`num_actions` per bin): ``MultiDiscrete([A] * B)``. ``step`` takes a
    torch tensor (any device), a NumPy array or a list of exactly ``(B,)`` integers (any integer
    dtype) in ``0..A-1``, checked before any cast; anything else (floats, even 2.0, bools,
    strings, objects, another shape) is refused with one ``ValueError`` line, never converted.

    * ``action_mode="ep"`` (the paper's extreme-point actions, ``A = 6``):
      ``action = kind * 2 + orientation`` with kind 0 = front point of the last placed item,
      1 = its right point, 2 = best other point by priority sorting; orientation 0 =
      ``(l, w, h)``, 1 = ``(w, l, h)``.
    * ``action_mode="grid"`` (not in the paper, ``A = grid_actions``): action ``k`` places the
      item at the ``k``-th grid candidate, a footprint anywhere on the grid chosen by
      ``grid_selection`` (:data:`~tibin.types.GRID_SELECTIONS`), in ``x, y, orientation`` order
      (:meth:`tibin.reference.ReferenceBin.grid_candidates`). ``info["placement"]`` tells where
      (its slot field is the grid action used); ``info["grid_candidates"]`` counts the
      footprints selected before the cut at ``grid_actions``.

    Invalid actions: with ``invalid_action="penalty"`` (the paper) an infeasible action places
    the item at the nearest feasible alternative and subtracts 5 or 10 (Eq. 7); with ``"mask"``
    the same fallback happens without the penalty and ``action_mask`` is meant to be used.
    In grid mode the fallback is the best grid candidate by priority sorting (penalty 10).
    ``info["penalty"]`` and ``info["invalid_action"]`` report it either way.

    Reward ``(B,)`` float64: ``S_i`` of Eq. 6 (minus Eq. 7); at the step that closes a bin the
    episode reward ``R_total`` of Eq. 4 is added (see :mod:`tibin.reward`).

    Termination: a bin terminates when its next item fits nowhere (no extreme point in ep mode,
    no footprint of the grid in grid mode; or its file sequence ends);
    it is reset in the same step (``AutoresetMode.SAME_STEP``): the returned observation is the
    new episode's first, ``info["final_obs"]`` holds the closing observation of the terminated
    bins (unless ``final_obs=False``: a learner without truncation never reads it) and
    ``info["episode"]`` (with mask ``info["_episode"]``) their return ``r``, length ``l``,
    ``utilization``, ``num_items`` and item-stream ``index``. There is no truncation.

    Item streams: episode ``k`` (counted over all bins, in reset order) packs sequence ``k`` of
    the item source, so ``reset(seed=s)`` gives the same episodes whatever ``num_envs`` is.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        preset: str | None = "paper-m1",
        items: str | ItemSource | None = None,
        container_dims: tuple[int, int, int] | None = None,
        support_rule: str | None = None,
        allow_rotation: bool | None = None,
        max_eps: int = DEFAULT_MAX_EPS,
        invalid_action: str = "penalty",
        reward_fn: RewardFn | None = None,
        include_grid: bool = True,
        torch_obs: bool = False,
        device: str = "cpu",
        taichi_arch: str = "cpu",
        seed: int | None = None,
        autoreset: bool = True,
        action_mode: str = "ep",
        grid_actions: int = DEFAULT_GRID_ACTIONS,
        grid_selection: str = "bottom-left",
        final_obs: bool = True,
        stable_margin_ticks: int | None = None,
        num_features: int = DEFAULT_NUM_FEATURES,
    ):
        if invalid_action not in INVALID_ACTION_MODES:
            raise ValueError(f"invalid_action must be one of {INVALID_ACTION_MODES}, got {invalid_action!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if grid_selection not in GRID_SELECTIONS:
            raise ValueError(f"grid_selection must be one of {GRID_SELECTIONS}, got {grid_selection!r}")
        # integers are integers: int(True) == 1 and int(2.7) == 2 would pass silently
        B = int_arg(num_envs, "num_envs", 1)
        self.num_features = int_arg(num_features, "num_features", 1)
        if self.num_features > NUM_FEATURES:
            raise ValueError(f"num_features must be in 1..{NUM_FEATURES}, got {num_features}")
        grid_actions = int_arg(grid_actions, "grid_actions", 1 if action_mode == "grid" else 0)
        max_eps = int_arg(max_eps, "max_eps", 4)
        seed = None if seed is None else int_arg(seed, "seed")
        setting = resolve_setting(
            preset,
            items,
            container_dims,
            support_rule,
            allow_rotation,
            max_eps,
            0 if seed is None else seed,
            stable_margin_ticks=stable_margin_ticks,
        )
        self.container, self.source = setting.spec, setting.source
        grid_mode = action_mode == "grid"
        # everything below is sized by these arguments: refuse, with one line, what does not fit
        # before allocating any of it (engine tensors, item buffers, spaces, observations)
        self.require_memory(
            self.container,
            B,
            action_mode=action_mode,
            grid_actions=grid_actions,
            include_grid=include_grid,
            max_len=self.source.max_len,
            torch_obs=torch_obs,
            final_obs=final_obs,
            device=device,
        )
        self.num_envs = B
        self.invalid_action = invalid_action
        self.reward_fn = reward_fn if reward_fn is not None else RewardFn()
        self.include_grid = include_grid
        self.torch_obs = torch_obs
        self.autoreset = autoreset
        self.final_obs = bool(final_obs)
        self.action_mode = action_mode
        self.grid_mode = grid_mode  # grid actions (else the 6 extreme-point actions)
        self.num_actions = grid_actions if self.grid_mode else NUM_ACTIONS
        self.engine = PackingEngine(
            self.container,
            B,
            device=device,
            taichi_arch=taichi_arch,
            grid_actions=self.num_actions if self.grid_mode else 0,
            grid_selection=grid_selection,
        )
        self.device = self.engine.device
        L, W, H = self.container.container_dims
        self.single_observation_space = _observation_space(
            self.container, include_grid, self.num_actions, self.num_features
        )
        self.observation_space = batch_space(self.single_observation_space, B)
        self.single_action_space = spaces.Discrete(self.num_actions)
        self.action_space = spaces.MultiDiscrete(np.full(B, self.num_actions))
        dev = self.device
        self._buf_len = _buffer_length(self.source.max_len)
        self._sentinel = max(L, W, H) + 1  # an item that fits nowhere ends a finite sequence
        self._buf = torch.full((B, self._buf_len, 3), self._sentinel, dtype=torch.int32, device=dev)
        self._ptr = torch.zeros(B, dtype=torch.int64, device=dev)
        # (x, y, orientation) of every placement of the current episodes: state_dict() saves
        # these instead of the grids, load_state_dict() replays them
        self._history = torch.zeros((B, self._buf_len, 3), dtype=torch.int16, device=dev)
        self._episode_index = torch.zeros(B, dtype=torch.int64, device=dev)
        self._more = torch.zeros(B, dtype=torch.bool, device=dev)  # sequence not fully loaded
        self._prev_s = torch.zeros(B, dtype=torch.float64, device=dev)
        self._sum_s = torch.zeros(B, dtype=torch.float64, device=dev)
        self._return = torch.zeros(B, dtype=torch.float64, device=dev)
        self._ar = torch.arange(B, device=dev)
        self._next_episode = 0
        # a file's kept sequence indices (a file source is never replaced; a generator is reseeded)
        self._file_indices = None if self.source.num_sequences is None else self.source.indices()
        self._done = torch.zeros(B, dtype=torch.bool, device=dev)
        self._started = False

    # ------------------------------------------------------------------ memory
    @staticmethod
    def estimate_bytes(
        spec: ContainerSpec,
        num_envs: int,
        *,
        action_mode: str = "ep",
        grid_actions: int = DEFAULT_GRID_ACTIONS,
        include_grid: bool = True,
        max_len: int = PREFETCH,
        torch_obs: bool = False,
        final_obs: bool = True,
    ) -> tuple[int, int]:
        """``(device_bytes, host_bytes)`` an env of these arguments allocates, computed before
        allocating any of it: on the engine's device the engine's tensors
        (:meth:`PackingEngine.estimate_bytes`), the item and history buffers (``max_len`` items
        per sequence) and one step's action features; on the host the observation and action
        spaces (gymnasium keeps low / high / bounded arrays of every Box, once per bin and once
        unbatched) and the NumPy observations a step returns (unless ``torch_obs``)."""
        B = int(num_envs)
        grid = action_mode == "grid"
        K = int(grid_actions) if grid else 0
        A = K if grid else NUM_ACTIONS
        L, W, H = spec.container_dims
        cells = L * W * H if include_grid else 0
        buf_len = _buffer_length(max_len)
        per_bin = (
            buf_len * 3 * (4 + 2)  # _buf int32, _history int16
            + 64  # (B,) pointers, indices, flags and float64 sums
            + A * (NUM_FEATURES * 4 * 4 + 40 * 4 + 2)  # one step's features and their temporaries
        )
        if torch_obs and final_obs:  # the closing observations are copies on the device
            per_bin += cells + 4 * L * W + A * (NUM_FEATURES * 4 + 1)
        device_bytes = PackingEngine.estimate_bytes(spec, B, K) + B * per_bin
        # a Box keeps low, high (its dtype) and bounded_below / above (bool) arrays
        space = cells * 4 + L * W * 10 + 3 * 10 + A * NUM_FEATURES * 10 + A * 4
        host_bytes = (B + 1) * space + B * 16  # batched and single spaces, MultiDiscrete
        host_bytes += B * PREFETCH * 3 * 4  # the item block of a reset
        if not torch_obs:  # the returned observation, the caller's previous one, a final one
            obs = cells + 4 * L * W + 12 + A * (NUM_FEATURES * 4 + 1)
            host_bytes += (3 if final_obs else 2) * B * obs
        return device_bytes, host_bytes

    @classmethod
    def require_memory(cls, spec: ContainerSpec, num_envs: int, *, device="cpu", **kwargs) -> None:
        """Raise :class:`~tibin.memory.MemoryBoundError` (one line naming the sizes: bins,
        container, max_eps, grid_actions, item buffers) when an env of these arguments (those of
        :meth:`estimate_bytes`) does not fit the memory available; nothing is allocated."""
        device = torch.device(device)
        device_bytes, host_bytes = cls.estimate_bytes(spec, num_envs, **kwargs)
        grid = kwargs.get("action_mode", "ep") == "grid"
        K = int(kwargs.get("grid_actions", DEFAULT_GRID_ACTIONS)) if grid else 0
        buf_len = _buffer_length(kwargs.get("max_len", PREFETCH))
        what = describe_sizes(spec, num_envs, K, what="the env") + f", {buf_len} items per item buffer"
        engine_bytes = PackingEngine.estimate_bytes(spec, num_envs, K)
        on_host = device.type == "cpu"
        extra = device_bytes - engine_bytes + (host_bytes if on_host else 0)
        PackingEngine.require_memory(spec, num_envs, K, device, extra_bytes=extra, what=what)
        if not on_host:
            require_memory(host_bytes, what + " (its spaces and observations on the host)")

    # ------------------------------------------------------------------ episodes
    def _episode_source_index(self, k: int) -> int:
        """Sequence index of the ``k``-th episode: ``k`` for a generator; a file's kept
        sequences in order, cycling."""
        if self._file_indices is None:
            return k
        return self._file_indices[k % len(self._file_indices)]

    def _start_episodes(self, bins: torch.Tensor) -> None:
        """Reset ``bins`` (1-D index tensor), load their next sequences, show their first items.

        Only the first :data:`PREFETCH` items are drawn now; :meth:`_current_items` loads the
        rest of a sequence when a bin gets that far.
        """
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        mask[bins] = True
        self.engine.reset(mask)
        block = torch.full((len(bins), PREFETCH, 3), self._sentinel, dtype=torch.int32)
        more = torch.zeros(len(bins), dtype=torch.bool)
        indices = torch.zeros(len(bins), dtype=torch.int64)
        for n in range(len(bins)):
            k = self._episode_source_index(self._next_episode)
            self._next_episode += 1
            seq = self.source.prefix(k, PREFETCH)
            block[n, : len(seq)] = torch.from_numpy(seq)
            more[n] = len(seq) == PREFETCH and self.source.max_len > PREFETCH
            indices[n] = k
        self._buf[bins, :PREFETCH] = block.to(self.device)
        self._episode_index[bins] = indices.to(self.device)
        self._more[bins] = more.to(self.device)
        self._ptr[mask] = 0
        self._prev_s[mask] = 0.0
        self._sum_s[mask] = 0.0
        self._return[mask] = 0.0
        self._done[mask] = False
        self._show(self._current_items(), mask)

    def _show(self, items: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Show the items; ``(B,)`` 1 where the item fits (by this env's action mode)."""
        if self.grid_mode:  # the EP candidates are not used in grid mode
            self.engine.show(items, mask, candidates=False)
            return self.engine.show_grid(mask) > 0
        return self.engine.show(items, mask)

    def _current_items(self) -> torch.Tensor:
        need = self._more & (self._ptr >= PREFETCH)
        if bool(need.any()):
            for b in torch.nonzero(need).flatten().tolist():
                seq = self.source.sequence(int(self._episode_index[b]))
                self._buf[b, : len(seq)] = torch.as_tensor(seq, dtype=torch.int32, device=self.device)
                self._buf[b, len(seq) :] = self._sentinel
            self._more[need] = False
        return self._buf[self._ar, self._ptr]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset every bin. ``seed`` reseeds a generator source and restarts the episode count;
        ``options={"episode": k}`` starts the count at ``k``."""
        seed = None if seed is None else int_arg(seed, "seed")
        episode = None
        if options and "episode" in options:
            episode = int_arg(options["episode"], "options['episode']", 0)
        super().reset(seed=seed)
        if seed is not None:
            if isinstance(self.source, SeededGenerator):
                self.source = self.source.reseeded(seed)
            self._next_episode = 0
        if episode is not None:
            self._next_episode = episode
        self._start_episodes(self._ar)
        self._started = True
        return self._observation(), self._base_info()

    # ------------------------------------------------------------------ stepping
    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        # exactly (num_envs,) integers in range, checked before the int32 cast (no wrap-around,
        # truncation or reshape): the action executed is the one given
        actions = index_tensor(actions, "actions", (self.num_envs,), 0, self.num_actions, self.device)
        live = ~self._done
        if not bool(live.any()):
            raise RuntimeError("every bin has terminated; call reset()")
        eng = self.engine
        all_live = bool(live.all())
        if self.grid_mode:
            invalid = actions >= eng.grid_count
            targets, chosen = eng.grid_targets(actions)  # invalid: rank 0, priority sorting's choice
            placed = eng.place_at(targets, None if all_live else live).clone()
            penalty = torch.where(invalid & live, float(PENALTY_OTHER_POINT), 0.0).to(torch.float64)
            placed[:, kernels.PL_PENALTY] = penalty.to(torch.int32)
            placed[:, kernels.PL_SLOT] = chosen.to(torch.int32)
        else:
            invalid = eng.action_feasible.gather(1, actions.long().unsqueeze(1)).squeeze(1) == 0
            placed = eng.place(actions, None if all_live else live).clone()
            penalty = placed[:, kernels.PL_PENALTY].to(torch.float64)
        if self.invalid_action == "mask":
            penalty = torch.zeros_like(penalty)
        s_i = self.reward_fn.step(
            placed[:, kernels.PL_SCORE].to(torch.float64),
            placed[:, kernels.PL_WASTE].to(torch.float64),
            placed[:, kernels.PL_KIND],
            penalty,
            self._prev_s,
            volume_fraction=(placed[:, kernels.PL_A] * placed[:, kernels.PL_B] * placed[:, kernels.PL_C]).to(
                torch.float64
            )
            / self.container.volume,
            waste_fraction=placed[:, kernels.PL_WASTE].to(torch.float64) / self.container.volume,
        )
        s_i = torch.where(live, s_i, torch.zeros_like(s_i))
        self._prev_s = torch.where(live, s_i, self._prev_s)
        self._sum_s += s_i
        self._history[self._ar, self._ptr] = placed[:, [kernels.PL_X, kernels.PL_Y, kernels.PL_ORI]].to(
            torch.int16
        )
        self._ptr += live.long()
        any_feasible = self._show(self._current_items(), None if all_live else live)
        terminated = live & (any_feasible == 0)
        reward = s_i.clone()
        info = self._base_info()
        info["placement"] = self._to_out(placed)
        info["penalty"] = self._to_out(placed[:, kernels.PL_PENALTY])
        info["invalid_action"] = self._to_out(invalid & live)
        any_terminated = bool(terminated.any())
        if any_terminated:
            n = eng.num_items.to(torch.float64)
            floor_pct = eng.floor_free_cells().to(torch.float64) * (
                100.0 / (self.container.x_len * self.container.y_len)
            )
            ratio_pct = eng.utilization * 100.0
            r_total = self.reward_fn.episode(self._sum_s, n, floor_pct, ratio_pct)
            reward = torch.where(terminated, reward + r_total, reward)
        self._return += reward
        if any_terminated:
            idx = torch.nonzero(terminated).flatten()
            info["episode"] = {
                "r": self._to_out(torch.where(terminated, self._return, 0.0)),
                "l": self._to_out(torch.where(terminated, eng.num_items, 0)),
                "utilization": self._to_out(torch.where(terminated, eng.utilization, 0.0)),
                "num_items": self._to_out(torch.where(terminated, eng.num_items, 0)),
                "index": self._to_out(torch.where(terminated, self._episode_index, -1)),
            }
            info["_episode"] = self._to_out(terminated)
            if self.final_obs:
                info["final_obs"] = self._observation(idx, copy=True)
                info["_final_obs"] = info["_episode"]
            if self.autoreset:
                self._start_episodes(idx)
            else:
                self._done |= terminated
        truncated = torch.zeros_like(terminated)
        return (
            self._observation(),
            self._to_out(reward),
            self._to_out(terminated),
            self._to_out(truncated),
            info,
        )

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue these episodes exactly (a few MB: the placements of
        the current episodes, not the grids). Restore with :meth:`load_state_dict` on an env
        built with the same arguments."""
        if not self._started:
            raise RuntimeError("call reset() before state_dict()")
        n = int(self._ptr.max())
        return {
            "num_envs": self.num_envs,
            "container_dims": list(self.container.container_dims),
            "source_seed": getattr(self.source, "seed", None),
            "next_episode": self._next_episode,
            "episode_index": self._episode_index.cpu().clone(),
            "ptr": self._ptr.cpu().clone(),
            "history": self._history[:, :n].cpu().clone(),
            "prev_s": self._prev_s.cpu().clone(),
            "sum_s": self._sum_s.cpu().clone(),
            "return": self._return.cpu().clone(),
            "done": self._done.cpu().clone(),
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Rebuild the bins of :meth:`state_dict` by replaying their placements."""
        if sd["num_envs"] != self.num_envs or list(sd["container_dims"]) != list(
            self.container.container_dims
        ):
            raise ValueError(
                f"env state is for {sd['num_envs']} bins of {sd['container_dims']}, "
                f"this env has {self.num_envs} of {list(self.container.container_dims)}"
            )
        if sd["source_seed"] is not None and isinstance(self.source, SeededGenerator):
            self.source = self.source.reseeded(int(sd["source_seed"]))
        dev = self.device
        self._episode_index = sd["episode_index"].to(dev).clone()
        ptr = sd["ptr"].to(dev).clone()
        self._buf.fill_(self._sentinel)
        for b in range(self.num_envs):
            seq = self.source.sequence(int(self._episode_index[b]))
            self._buf[b, : len(seq)] = torch.as_tensor(seq, dtype=torch.int32, device=dev)
        self._more.fill_(False)
        history = sd["history"].to(dev)
        self._history.zero_()
        self._history[:, : history.shape[1]] = history
        eng = self.engine
        eng.reset()
        for t in range(history.shape[1]):
            mask = ptr > t
            eng.show(self._buf[:, t], mask)
            eng.place_at(history[:, t].to(torch.int32), mask)
        self._ptr = ptr
        self._next_episode = int(sd["next_episode"])
        self._prev_s = sd["prev_s"].to(dev).clone()
        self._sum_s = sd["sum_s"].to(dev).clone()
        self._return = sd["return"].to(dev).clone()
        self._done = sd["done"].to(dev).clone()
        self._show(self._current_items(), None)
        self._started = True

    def observation(self):
        """The current observation (what the last ``reset`` / ``step`` returned)."""
        return self._observation()

    # ------------------------------------------------------------------ observation
    def _to_out(self, t: torch.Tensor):
        if self.torch_obs:
            return t
        return t.detach().cpu().numpy().copy()

    def action_features(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, A, num_features)`` float32 features of the actions (the first ``num_features``
        of :data:`FEATURE_NAMES`), for the bins ``idx`` only when given."""
        if self.grid_mode:
            return grid_action_features(self.engine, idx, self.num_features)
        return action_features(self.engine, idx, self.num_features)

    def action_mask(self) -> torch.Tensor:
        """``(B, A)`` int8: 1 where the action is feasible."""
        if self.grid_mode:
            return self.engine.grid_cand[..., kernels.CAND_FEASIBLE].to(torch.int8)
        return self.engine.action_feasible.to(torch.int8)

    def _observation(self, idx: torch.Tensor | None = None, copy: bool = False):
        """The batched observation, of the bins ``idx`` only when given (then always copied)."""
        eng = self.engine

        def rows(t):
            return t if idx is None else t[idx]

        items = rows(eng.items).clone()
        items[(items > self._sentinel - 1).any(dim=1)] = 0
        obs = {
            "heights": rows(eng.state.heights),
            "item": items,
            "action_features": self.action_features(idx),
            "action_mask": rows(self.action_mask()),
        }
        if self.include_grid:
            obs["grid"] = rows(eng.state.grid)
        if self.torch_obs:
            return {k: (v.clone() if copy else v) for k, v in obs.items()}
        return {k: v.detach().cpu().numpy().copy() for k, v in obs.items()}

    def _base_info(self) -> dict[str, Any]:
        eng = self.engine
        info = {
            "utilization": self._to_out(eng.utilization),
            "num_items": self._to_out(eng.num_items.clone()),
            "ep_overflow": self._to_out(eng.ep_overflow.clone()),
            "episode_index": self._to_out(self._episode_index.clone()),
        }
        if self.grid_mode:  # footprints selected for the current item before the cut at grid_actions
            info["grid_candidates"] = self._to_out(eng.grid_total.clone())
        return info

    def close_extras(self, **kwargs):
        pass


class BinPackEnv(gym.Env):
    """One bin (the same model as :class:`BinPackVectorEnv` with ``num_envs=1``, unbatched).

    Observation / action / reward as in :class:`BinPackVectorEnv` without the leading ``B``
    axis; ``terminated`` when the next item fits nowhere; call ``reset()`` then.

    Example::

        import gymnasium as gym
        import tibin.env

        env = gym.make("tibin/BinPack-v0", preset="pct")
        obs, info = env.reset(seed=0)
        terminated = False
        while not terminated:
            action = int(obs["action_mask"].argmax())
            obs, reward, terminated, truncated, info = env.step(action)
        print(info["utilization"])
    """

    metadata = {"render_modes": []}

    def __init__(self, **kwargs):
        kwargs.pop("num_envs", None)
        kwargs["torch_obs"] = False
        self._vec = BinPackVectorEnv(num_envs=1, autoreset=False, **kwargs)
        self.container = self._vec.container
        self.observation_space = self._vec.single_observation_space
        self.action_space = self._vec.single_action_space
        self._terminated = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        seed = None if seed is None else int_arg(seed, "seed")
        super().reset(seed=seed)
        obs, info = self._vec.reset(seed=seed, options=options)
        self._terminated = False
        return _unbatch(obs), _unbatch(info)

    def step(self, action):
        if self._terminated:
            raise RuntimeError("the episode has terminated; call reset()")
        # one integer (as Discrete.contains: an int or a 0-d integer array / tensor, not 2.0)
        action = index_tensor(action, "action", (), 0, self._vec.num_actions, self._vec.device)
        obs, reward, terminated, truncated, info = self._vec.step(action.reshape(1))
        self._terminated = bool(terminated[0])
        if self._terminated:
            obs = info.pop("final_obs")  # (1, ...): the closing observation, not a reset one
            info.pop("_final_obs", None)
            info.pop("_episode", None)
        return _unbatch(obs), float(reward[0]), self._terminated, bool(truncated[0]), _unbatch(info)

    @property
    def engine(self) -> PackingEngine:
        return self._vec.engine


def _buffer_length(max_len: int) -> int:
    """Items per bin of the env's item buffer (a sequence, its sentinel, at least PREFETCH)."""
    return max(int(max_len), PREFETCH) + 1


def _unbatch(tree):
    if isinstance(tree, dict):
        return {k: _unbatch(v) for k, v in tree.items()}
    if isinstance(tree, np.ndarray) and tree.ndim >= 1:
        return tree[0]
    return tree


def _observation_space(
    spec: ContainerSpec, include_grid: bool, num_actions: int = NUM_ACTIONS, num_features: int = NUM_FEATURES
) -> spaces.Dict:
    L, W, H = spec.container_dims
    big = max(L, W, H)
    # every feature is in [0, 1] but "waste" (<= H: wasted cells per item cell), "residual_waste"
    # (<= 2: two residuals, each at most the container) and the surface changes: the gap volume
    # of the (a+2) x (b+2) window is at most (a+2)(b+2)H <= 9 abH cells, the bumpiness of its
    # pairs at most 2(a+2)(b+2)H <= 2(max(L, W) + 4)(a+b)H
    feat_high = np.full((num_actions, NUM_FEATURES), float(max(H, 2)), np.float32)
    feat_low = np.zeros_like(feat_high)
    for name, bound in (("gap_change", 9.0 * H), ("bump_change", 2.0 * (max(L, W) + 4))):
        feat_low[:, FEATURE_NAMES.index(name)] = -bound
        feat_high[:, FEATURE_NAMES.index(name)] = bound
    feat_low, feat_high = feat_low[:, :num_features], feat_high[:, :num_features]
    d = {
        "heights": spaces.Box(0, H, (L, W), np.int32),
        "item": spaces.Box(0, big, (3,), np.int32),
        "action_features": spaces.Box(feat_low, feat_high, dtype=np.float32),
        "action_mask": spaces.Box(0, 1, (num_actions,), np.int8),
    }
    if include_grid:
        d["grid"] = spaces.Box(0, OCCUPIED, (L, W, H), np.int8)
    return spaces.Dict(d)


def register_envs() -> None:
    if "tibin/BinPack-v0" not in gym.registry:
        gym.register(
            id="tibin/BinPack-v0",
            entry_point="tibin.env:BinPackEnv",
            vector_entry_point="tibin.env:BinPackVectorEnv",
            disable_env_checker=False,
        )


register_envs()
