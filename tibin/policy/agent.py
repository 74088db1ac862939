"""The trained agent as a :class:`~tibin.heuristics.Policy`, and its checkpoint files.

A checkpoint (``torch.save`` of a dict, written atomically) holds the model, the optimizer, the
RNG states, the training arguments, the step counter, the env state (for an exact resume) and
the *setting* it was trained for: container, support rule, rotation, item source. Loading it
for another setting is a clear error.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from .._io import atomic_write
from ..heuristics import Decision, Policy
from ..types import NUM_ACTIONS
from .model import ActorCritic

CHECKPOINT_FORMAT = "tibin-hhppo/1"
PRETRAINED_DIR = Path(__file__).with_name("pretrained")


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or for another setting (one clear line)."""


def setting_of(spec, source_name: str) -> dict:
    return {
        "container_dims": list(spec.container_dims),
        "support_rule": spec.support_rule,
        "allow_rotation": bool(spec.allow_rotation),
        "max_eps": int(spec.max_eps),
        "items": source_name,
    }


def save_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save(payload)`` through a temporary file and a rename (never a torn file)."""
    payload = {"format": CHECKPOINT_FORMAT, **payload}
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


def load_checkpoint(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same error for the user
        raise CheckpointError(f"checkpoint {path} is not readable: {type(exc).__name__}") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a tibin HHPPO checkpoint")
    return data


def load_model_state(model, state: dict, where: str) -> None:
    """``model.load_state_dict(state)``, a :class:`CheckpointError` if the shapes differ (a
    checkpoint from a tibin with other action features or another architecture)."""
    try:
        model.load_state_dict(state)
    except RuntimeError:
        raise CheckpointError(
            f"{where} does not fit this tibin's model (made with other action features or layer "
            "sizes; retrain it with scripts/train_taichi.py)"
        ) from None


def check_setting(data: dict, spec, where: str) -> None:
    """Raise :class:`CheckpointError` unless the checkpoint was trained for ``spec``."""
    s = data["setting"]
    mine = setting_of(spec, s["items"])
    for key in ("container_dims", "support_rule", "allow_rotation"):
        if s[key] != mine[key]:
            raise CheckpointError(
                f"{where} was trained for {key} {s[key]}, not {mine[key]} "
                f"(container {s['container_dims']}, {s['support_rule']}, rotation {s['allow_rotation']})"
            )


def build_model(args: dict, container_dims) -> ActorCritic:
    """The :class:`ActorCritic` described by training arguments ``args`` (a dict of
    ``scripts/train_taichi.py``'s ``Args``; keys added later have their old defaults)."""
    grid = args.get("action_mode", "hhppo") == "grid"
    return ActorCritic(
        container_dims,
        hidden=args["hidden"],
        channels=args["channels"],
        encoder=args.get("encoder", "pool"),
        prior=args.get("prior", 0.0),
        num_actions=args["grid_actions"] if grid else NUM_ACTIONS,
        slot_embedding=not grid,
        prior_rule=args.get("prior_rule", "priority"),
        patch=args.get("patch", 0),
    )


def resolve_checkpoint(name: str) -> Path:
    """``checkpoint:PATH`` -> PATH; ``pretrained:NAME`` -> the file shipped in the package."""
    if name.startswith("checkpoint:"):
        return Path(name.split(":", 1)[1])
    if not name.startswith("pretrained:"):
        raise CheckpointError(f"{name!r}: name a model as checkpoint:PATH or pretrained:NAME")
    key = name.split(":", 1)[1]
    available = sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt")) if PRETRAINED_DIR.is_dir() else []
    path = PRETRAINED_DIR / f"{key}.pt"
    if not path.is_file():
        listed = ", ".join(available) if available else "none are shipped yet"
        raise CheckpointError(f"no pretrained model {key!r} ({listed})")
    return path


class PPOPolicy(Policy):
    """Chooses placements with a trained :class:`ActorCritic` (greedy by default): HHPPO
    actions, or grid candidates when ``grid = (grid_actions, grid_selection)`` is given."""

    def __init__(
        self,
        model: ActorCritic,
        masked: bool,
        greedy: bool = True,
        name: str = "hhppo",
        grid: tuple[int, str] | None = None,
    ):
        self.model = model.eval()
        self.masked = masked
        self.greedy = greedy
        self.name = name
        self.grid = grid
        self._gen = torch.Generator()

    @classmethod
    def for_args(cls, model: ActorCritic, args: dict, name: str = "hhppo") -> PPOPolicy:
        """The policy of a model trained with ``args`` (train_taichi's ``Args`` as a dict)."""
        grid = None
        if args.get("action_mode", "hhppo") == "grid":
            grid = (int(args["grid_actions"]), args["grid_selection"])
        return cls(model, masked=args["invalid_action"] == "mask", name=name, grid=grid)

    def reset(self, num_bins: int, seed: int = 0) -> None:
        self._gen.manual_seed(int(seed))

    @classmethod
    def from_checkpoint(cls, name: str, spec=None) -> PPOPolicy:
        path = resolve_checkpoint(name)
        data = load_checkpoint(path)
        if spec is not None:
            check_setting(data, spec, str(path))
        args = data["args"]
        model = build_model(args, data["setting"]["container_dims"])
        load_model_state(model, data["model"], str(path))
        return cls.for_args(model, args, name=name)

    @torch.no_grad()
    def act(self, engine, mask) -> Decision:
        from .. import kernels as K
        from ..env import action_features, grid_action_features

        if self.grid is not None:
            engine.enable_grid(*self.grid)
            count = engine.show_grid(mask)
            features = grid_action_features(engine)
            feasible = engine.grid_cand[..., K.CAND_FEASIBLE]
        else:
            features = action_features(engine)
            feasible = engine.action_feasible
        model_device = next(self.model.parameters()).device
        logits, _ = self.model(
            engine.state.heights.to(model_device),
            engine.items.to(model_device),
            features.to(model_device),
            feasible.to(model_device),
            masked=self.masked,
        )
        if self.greedy:
            actions = logits.argmax(dim=1)
        else:
            probs = torch.softmax(logits.cpu(), dim=1)
            actions = torch.multinomial(probs, 1, generator=self._gen).squeeze(1)
        actions = actions.to(engine.device)
        if self.grid is None:
            return Decision(closed=engine.any_feasible == 0, actions=actions.to(torch.int32))
        # an infeasible grid action falls back to the best by priority sorting (as the env does)
        actions = torch.where(actions < count, actions, engine.grid_rank.argmin(dim=1))
        targets = engine.grid_pos[torch.arange(engine.num_bins, device=engine.device), actions]
        return Decision(closed=count == 0, targets=targets.contiguous())
