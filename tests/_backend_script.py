"""One fixed workload on the Taichi backend ``argv[1]``; prints one JSON line of digests.
On ``cuda`` the engine's state lives in torch CUDA tensors (the training path); elsewhere on the CPU.

``tests/test_backends.py`` runs it once per backend in a subprocess (Taichi starts once per
process) and compares the lines. The workload touches every kernel, with masks that leave bins
out (autoresets of some bins, a closed bin among open ones):

- ``ep``: the vector env with random HHPPO actions (the fallback and penalties included),
  ``reset_bins`` / ``see_items`` / ``evaluate_candidates`` / ``select_actions`` / ``place_items``;
- ``grid``: the vector env in grid mode (``footprint_heights``, ``grid_candidates``, ``place_at``);
- ``dblf`` and ``grid-flat``: two heuristics through :func:`tibin.evaluate.evaluate`
  (``best_grid_positions``, ``surface_change``).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np  # noqa: E402

from tibin.engine import init_taichi  # noqa: E402


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()[:16]


def env_digest(action_mode: str, device: str) -> str:
    from tibin.env import BinPackVectorEnv

    kw = dict(grid_actions=16, grid_selection="corners") if action_mode == "grid" else {}
    env = BinPackVectorEnv(
        num_envs=6, preset="pct", seed=3, include_grid=True, action_mode=action_mode, device=device, **kw
    )
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    out = [obs[k] for k in sorted(obs)]
    for _ in range(80):
        if action_mode == "grid":  # a random valid grid action (a masked-out one where none is)
            mask = obs["action_mask"].astype(bool)
            actions = [rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in mask]
        else:
            actions = rng.integers(0, env.num_actions, env.num_envs)
        obs, reward, terminated, _, _ = env.step(np.asarray(actions))
        out += [obs[k] for k in sorted(obs)] + [reward, terminated]
    return _digest(out)


def heuristic_utilizations(name: str, device: str) -> list[float]:
    from tibin.evaluate import evaluate
    from tibin.items import get_preset
    from tibin.policies import make_policy

    preset = get_preset("pct")
    spec = preset.spec()
    res = evaluate(
        spec, preset.make_source(5), make_policy(name, spec), list(range(6)), num_bins=4, device=device
    )
    return [round(e.utilization, 9) for e in res.episodes]


def main() -> None:
    arch = sys.argv[1]
    init_taichi(arch)
    device = "cuda" if arch == "cuda" else "cpu"  # cuda: the state in torch's CUDA tensors, no copies
    out = {mode: env_digest(mode, device) for mode in ("ep", "grid")}
    out.update({name: heuristic_utilizations(name, device) for name in ("dblf", "grid-flat")})
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
