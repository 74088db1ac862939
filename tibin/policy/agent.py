"""The trained agent as a :class:`~tibin.decision.Policy` (its checkpoint files:
:mod:`tibin.policy.checkpoint`)."""

from __future__ import annotations

import torch

from ..decision import Decision, Policy
from .checkpoint import build_model, check_setting, load_checkpoint, load_model_state, resolve_checkpoint
from .model import ActorCritic


def grid_logits(model: ActorCritic, engine, masked: bool = True, num_features: int | None = None):
    """``(logits (B, K), features (B, K, F), feasible (B, K))``: ``model``'s scores of the grid
    candidates ``engine`` shows (after its ``show_grid``), their action features and feasibility.
    ``num_features`` (default the model's) may exceed the model's, for a caller that reads more
    features than the model does (the model sees the first ones). The one place an agent's grid
    scores are computed: :meth:`PPOPolicy.act`, the group-baseline trainer and the searches."""
    from .. import kernels
    from ..features import grid_action_features

    num_features = model.num_features if num_features is None else num_features
    if num_features < model.num_features:
        raise ValueError(f"num_features {num_features} < the model's {model.num_features}")
    features = grid_action_features(engine, num_features=num_features)
    feasible = engine.grid_cand[..., kernels.CAND_FEASIBLE]
    device = next(model.parameters()).device
    logits, _ = model(
        engine.state.heights.to(device),
        engine.items.to(device),
        features[..., : model.num_features].to(device),
        feasible.to(device),
        masked=masked,
    )
    return logits, features, feasible


class PPOPolicy(Policy):
    """Chooses placements with a trained :class:`ActorCritic` (greedy by default): HHPPO
    actions, or grid candidates when ``grid_options = (grid_actions, grid_selection)`` is given."""

    def __init__(
        self,
        model: ActorCritic,
        masked: bool,
        greedy: bool = True,
        name: str = "ppo",
        grid_options: tuple[int, str] | None = None,
    ):
        self.model = model.eval()
        self.masked = masked
        self.greedy = greedy
        self.name = name
        self.grid_options = grid_options  # (grid_actions, grid_selection) in grid mode, else None
        self._gen = torch.Generator()

    @classmethod
    def for_args(cls, model: ActorCritic, args: dict, name: str = "ppo") -> PPOPolicy:
        """The policy of a model trained with ``args`` (train_taichi's ``Args`` as a dict)."""
        grid_options = None
        if args.get("action_mode", "ep") == "grid":
            grid_options = (int(args["grid_actions"]), args["grid_selection"])
        return cls(model, masked=args["invalid_action"] == "mask", name=name, grid_options=grid_options)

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
        from ..features import action_features

        if self.grid_options is not None:
            engine.enable_grid(*self.grid_options)
            count = engine.show_grid(mask)
            logits, _, _ = grid_logits(self.model, engine, masked=self.masked)
        else:
            features = action_features(engine, num_features=self.model.num_features)
            device = next(self.model.parameters()).device
            logits, _ = self.model(
                engine.state.heights.to(device),
                engine.items.to(device),
                features.to(device),
                engine.action_feasible.to(device),
                masked=self.masked,
            )
        if self.greedy:
            actions = logits.argmax(dim=1)
        else:
            probs = torch.softmax(logits.cpu(), dim=1)
            actions = torch.multinomial(probs, 1, generator=self._gen).squeeze(1)
        actions = actions.to(engine.device)
        if self.grid_options is None:
            return Decision(closed=engine.any_feasible == 0, actions=actions.to(torch.int32))
        # an infeasible grid action falls back to the best by priority sorting (as the env does)
        targets, _ = engine.grid_targets(actions)
        return Decision(closed=count == 0, targets=targets)
