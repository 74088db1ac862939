"""The HHPPO actor-critic: scores the candidate placements and values the bin.

Inputs (batched, ``B`` bins):
    heights          ``(B, L, W)``: the height map (divided by ``H`` inside)
    item             ``(B, 3)``: the current item (divided by the container sides inside)
    action_features  ``(B, A, F)``: :data:`tibin.features.FEATURE_NAMES` of each action (``A = 6``
                     heuristic candidates, or ``A`` grid candidates in grid mode); the model
                     reads the first ``num_features`` of them
    action_mask      ``(B, A)``: 1 where feasible (used only when ``masked`` is true)

Architecture (sized for 2 CPU cores): an encoder of the height map (the 3-state grid collapses
to it for top-down placement: every cell below the height map is out of reach) and the item
gives a bin context; a shared MLP scores each action from its features, a learned embedding of
its slot (front / right / other x orientation; none for grid actions, whose slots are just list
positions) and the context; the critic reads the context and the mean action embedding (over
the feasible actions for grid actions).

Heuristic prior (``prior > 0``, not in the paper): each logit is lowered by a learned scale
(initialised to ``prior``) times :func:`heuristic_order`, the number of feasible actions that
the rule ranks better. With ``prior_rule="priority"`` the rule is the priority sorting: rank 0
is ep-priority's choice (``grid-priority``'s with grid actions); with ``prior_rule="flat"`` it
is ``grid-flat``'s linear score, with ``"safe"`` ``grid-safe``'s. The MLP's logits start near 0
(gain 0.01), so the untrained greedy agent packs exactly like that heuristic and PPO learns
corrections to it instead of starting from a random policy.

Local view (``patch > 0``, not in the paper): each action also sees a small window of the height
map at its footprint (:func:`local_patches`): which neighbours it touches, the gaps it leaves.

After-state view (``afterstate > 0``, not in the paper): each action also sees the whole height
map as the placement would leave it (:func:`after_states`), through a small MLP of that width
whose output layer starts at zero (so a model given it by ``--init-from`` first acts as the
checkpoint did). The bin context sees the map before the placement only.

Candidate attention (``attention > 0``, not in the paper): residual self-attention blocks over
the feasible actions' embeddings (:class:`CandidateAttention`), so an action's score can depend
on the other candidates, not only on the bin. Their output layers start at zero, so a model
given attention by ``--init-from`` first acts exactly as the checkpoint did.
"""

from __future__ import annotations

import torch
from torch import nn

from ..features import (
    DEFAULT_NUM_FEATURES,
    FEATURE_NAMES,
    FLAT_WEIGHTS,
    LEGACY_NUM_FEATURES,
    NUM_FEATURES,
    SAFE_WEIGHTS,
    linear_score,
    weight_vector,
)
from ..types import NUM_ACTIONS


def _init(layer: nn.Module, gain: float = 2**0.5) -> nn.Module:
    if isinstance(layer, nn.Linear | nn.Conv2d):
        nn.init.orthogonal_(layer.weight, gain)
        nn.init.zeros_(layer.bias)
    return layer


ENCODERS = ("pool", "conv")

_RANK = FEATURE_NAMES.index("rank")
_FEASIBLE = FEATURE_NAMES.index("feasible")


#: rules the prior can follow: the priority sorting's ``rank`` feature, ``grid-flat``'s score or
#: ``grid-safe``'s
PRIOR_RULES = ("priority", "flat", "safe")


def heuristic_order(action_features: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, A)`` float: for each action, how many feasible actions the rule ranks strictly
    better (0 for the rule's choice and any action that ties with it). The rule is the priority
    sorting (the ``rank`` feature) or, with ``weights`` ``(NUM_FEATURES,)``, the lowest
    :func:`tibin.heuristics.linear_score` (:class:`tibin.heuristics.GridScore`'s rule)."""
    rank = action_features[..., _RANK] if weights is None else linear_score(action_features, weights)
    feasible = action_features[..., _FEASIBLE] > 0
    better = (rank[:, None, :] < rank[:, :, None]) & feasible[:, None, :]
    return better.sum(-1).to(action_features.dtype)


#: channels of :func:`local_patches`
PATCH_CHANNELS = 3
_X, _Y, _Z = (FEATURE_NAMES.index(k) for k in ("x", "y", "z"))
_SX, _SY, _SZ = (FEATURE_NAMES.index(k) for k in ("size_x", "size_y", "size_z"))


def local_patches(heights, action_features, container_dims, size: int) -> torch.Tensor:
    """``(B, A, 3, size, size)`` float32: the height map around each action's footprint, in a
    window whose corner cell ``(0, 0)`` is the cell diagonally before the footprint's corner
    (so the footprint starts at ``(1, 1)``; cells outside the bin are walls). Channels, for an
    item resting at ``z`` with top ``z + c``: ``(h - z) / H`` and ``(h - z - c) / H``, both
    clipped to [-1, 1] (walls are 1), and 1 on the footprint's cells, else 0. Positions and
    sizes are read back from the action features (``x * L`` ...), so no extra observation."""
    L, W, H = container_dims
    f = action_features.to(torch.float32)
    B, A, _ = f.shape
    x = (f[..., _X] * L).round().long()
    y = (f[..., _Y] * W).round().long()
    z = f[..., _Z : _Z + 1, None] * H  # (B, A, 1, 1)
    c = f[..., _SZ : _SZ + 1, None] * H
    a = (f[..., _SX] * L).round()
    b = (f[..., _SY] * W).round()
    wall = 3 * H
    padded = torch.full((B, L + size + 1, W + size + 1), float(wall), device=f.device)
    padded[:, 1 : L + 1, 1 : W + 1] = heights.to(torch.float32)
    offs = torch.arange(size, device=f.device)
    ix = (x[..., None] + offs).clamp(max=L + size)  # (B, A, size): padded rows x-1+i -> x+i
    iy = (y[..., None] + offs).clamp(max=W + size)
    rows = torch.arange(B, device=f.device)[:, None, None, None]
    window = padded[rows, ix[..., :, None], iy[..., None, :]]  # (B, A, size, size)
    rel = ((window - z) / H).clamp(-1.0, 1.0)
    rel_top = ((window - z - c) / H).clamp(-1.0, 1.0)
    inside_x = (offs >= 1) & (offs <= a[..., None])  # (B, A, size)
    inside_y = (offs >= 1) & (offs <= b[..., None])
    foot = (inside_x[..., :, None] & inside_y[..., None, :]).to(torch.float32)
    return torch.stack([rel, rel_top, foot], dim=2)


def after_states(heights, action_features, container_dims) -> torch.Tensor:
    """``(B, A, L * W)`` float32: the height map divided by ``H`` as each action would leave it
    (its footprint cells at the item's top ``z + c``); an infeasible action (zero features,
    an empty footprint) leaves the map as it is. Read back from the action features, as
    :func:`local_patches`."""
    L, W, H = container_dims
    f = action_features.to(torch.float32)
    x = (f[..., _X] * L).round()[..., None]  # (B, A, 1)
    y = (f[..., _Y] * W).round()[..., None]
    a = (f[..., _SX] * L).round()[..., None]
    b = (f[..., _SY] * W).round()[..., None]
    top = (f[..., _Z] + f[..., _SZ])[..., None, None]  # (B, A, 1, 1), already / H
    ix = torch.arange(L, device=f.device, dtype=torch.float32)
    iy = torch.arange(W, device=f.device, dtype=torch.float32)
    inside_x = (ix >= x) & (ix < x + a)  # (B, A, L)
    inside_y = (iy >= y) & (iy < y + b)
    foot = inside_x[..., :, None] & inside_y[..., None, :]  # (B, A, L, W)
    h = (heights.to(torch.float32) / H)[:, None]  # (B, 1, L, W)
    return torch.where(foot, top, h).flatten(2)


#: bytes per cell of :func:`after_states` in a forward and backward pass: the float32 map, the
#: footprint masks and what autograd keeps for the first layer's gradient (an upper estimate)
AFTER_STATE_BYTES_PER_CELL = 12


def after_state_bytes(num_steps: int, num_actions: int, container_dims) -> int:
    """Bytes the after-state view takes when the model reads ``num_steps`` steps at once (a
    minibatch, or the bins of one rollout step): ``num_actions`` maps of ``L x W`` cells each,
    so it grows with the bin's floor (``paper-m1``'s 40 x 30 is 12 times ``pct``'s 10 x 10)."""
    L, W, _ = container_dims
    return int(num_steps) * int(num_actions) * L * W * AFTER_STATE_BYTES_PER_CELL


class CandidateAttention(nn.Module):
    """A light residual self-attention block over the action embeddings ``e (B, A, hidden)``:
    one head whose queries and keys are ``key_dim``-wide projections of the normalised
    embeddings, whose values are the normalised embeddings themselves, attending only to the
    feasible actions (``feasible (B, A)`` bool; a bin with none attends over all, its logits are
    masked anyway); the mix goes through an output layer that starts at zero (so the block
    starts as the identity) and is added to ``e``. Light because it runs on CPU inside every PPO
    minibatch: a standard block (4 heads, feed-forward) made training 2.6x slower on ``pct``."""

    def __init__(self, hidden: int, key_dim: int = 16):
        super().__init__()
        self.key_dim = int(key_dim)
        self.norm = nn.LayerNorm(hidden)
        self.query_key = _init(nn.Linear(hidden, 2 * self.key_dim), gain=1.0)
        self.out = nn.Linear(hidden, hidden)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, e: torch.Tensor, feasible: torch.Tensor) -> torch.Tensor:
        ignore = ~feasible
        ignore = ignore & ~ignore.all(dim=1, keepdim=True)  # no feasible action: attend over all
        n = self.norm(e)
        q, k = self.query_key(n).split(self.key_dim, dim=-1)
        scores = q @ k.transpose(1, 2) / self.key_dim**0.5  # (B, A, A): query, key
        scores = scores.masked_fill(ignore[:, None, :], torch.finfo(scores.dtype).min / 2)
        return e + self.out(torch.softmax(scores, dim=-1) @ n)


class ActorCritic(nn.Module):
    """``encoder="pool"`` (default): the height map average-pooled to at most 16 x 16 and a linear
    layer; ``"conv"``: two strided convolutions. Measured on 2 CPU cores (paper-m1, 256 bins x 64
    steps, whole PPO iterations): 7,000-10,500 steps/s with the pooled encoder, 850-2,000 with
    the convolutions, whose backward pass dominates; so the default is the pooled encoder and
    the convolutions are an option for GPUs. Their packing quality has not been compared yet."""

    def __init__(
        self,
        container_dims,
        hidden: int = 64,
        channels: int = 16,
        encoder: str = "pool",
        prior: float = 0.0,
        num_actions: int = NUM_ACTIONS,
        slot_embedding: bool = True,
        prior_rule: str = "priority",
        patch: int = 0,
        num_features: int = DEFAULT_NUM_FEATURES,
        attention: int = 0,
        afterstate: int = 0,
    ):
        super().__init__()
        if encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {encoder!r}")
        if prior_rule not in PRIOR_RULES:
            raise ValueError(f"prior_rule must be one of {PRIOR_RULES}, got {prior_rule!r}")
        L, W, H = (int(v) for v in container_dims)
        self.container_dims = (L, W, H)
        if encoder == "conv":
            self.encoder = nn.Sequential(
                _init(nn.Conv2d(1, channels, 4, stride=2, padding=1)),
                nn.ReLU(),
                _init(nn.Conv2d(channels, 2 * channels, 3, stride=2, padding=1)),
                nn.ReLU(),
                nn.AdaptiveAvgPool2d((4, 4)),
                nn.Flatten(),
            )
            enc_out = 2 * channels * 16
        else:
            pooled = (min(L, 16), min(W, 16))
            self.encoder = nn.Sequential(nn.AdaptiveAvgPool2d(pooled), nn.Flatten())
            enc_out = pooled[0] * pooled[1]
        self.context = nn.Sequential(_init(nn.Linear(enc_out + 3, hidden)), nn.ReLU())
        # first layer of the per-action MLP, split: features + slot embedding per action, the
        # bin context once per bin (the same as concatenating them, without repeating it 6x)
        self.num_actions = int(num_actions)
        self.slot_embedding = nn.Parameter(
            torch.zeros(self.num_actions, hidden), requires_grad=slot_embedding
        )
        # the critic pools the action embeddings over the feasible actions when the slots are
        # list positions (grid actions), over all 6 otherwise
        self.pool_feasible = not slot_embedding
        # the model reads the first ``num_features`` action features (agents trained before
        # ``safe_share`` existed read LEGACY_NUM_FEATURES)
        if not LEGACY_NUM_FEATURES <= int(num_features) <= NUM_FEATURES:
            raise ValueError(
                f"num_features must be in {LEGACY_NUM_FEATURES}..{NUM_FEATURES}, got {num_features}"
            )
        self.num_features = int(num_features)
        self.action_in = _init(nn.Linear(self.num_features, hidden))
        # the local view (``patch > 0``): a patch x patch window of the height map at each
        # action's footprint, 3 channels (see :func:`local_patches`), into the same first layer
        self.patch = int(patch)
        if self.patch < 0:
            raise ValueError(f"patch must be >= 0, got {patch}")
        if self.patch:
            self.patch_in = _init(nn.Linear(PATCH_CHANNELS * self.patch**2, hidden))
        # the after-state view (``afterstate > 0``): each action's resulting height map, through
        # a ``afterstate``-wide MLP into the same first layer; its output starts at zero
        self.afterstate = int(afterstate)
        if self.afterstate < 0:
            raise ValueError(f"afterstate must be >= 0, got {afterstate}")
        if self.afterstate:
            out = nn.Linear(self.afterstate, hidden)
            nn.init.zeros_(out.weight)
            nn.init.zeros_(out.bias)
            self.after_in = nn.Sequential(_init(nn.Linear(L * W, self.afterstate)), nn.ReLU(), out)
        self.context_in = _init(nn.Linear(hidden, hidden))
        self.action_mlp = nn.Sequential(nn.ReLU(), _init(nn.Linear(hidden, hidden)), nn.ReLU())
        # candidate attention (``attention > 0``): blocks over the feasible actions' embeddings
        if int(attention) < 0:
            raise ValueError(f"attention must be >= 0, got {attention}")
        self.attention = nn.ModuleList(CandidateAttention(hidden) for _ in range(int(attention)))
        self.logit = _init(nn.Linear(hidden, 1), gain=0.01)
        # the heuristic prior: logit -= prior_scale * (how many feasible actions rank better)
        self.use_prior = prior != 0.0
        self.prior_scale = nn.Parameter(torch.tensor(float(prior)), requires_grad=self.use_prior)
        self.prior_rule = prior_rule
        if prior_rule == "safe" and self.num_features <= FEATURE_NAMES.index("safe_share"):
            raise ValueError("prior_rule 'safe' weighs safe_share: it needs num_features >= 15")
        if prior_rule != "priority":  # a buffer, so the checkpoint keeps the weights it was trained with
            weights = FLAT_WEIGHTS if prior_rule == "flat" else SAFE_WEIGHTS
            self.register_buffer("prior_weights", weight_vector(weights)[: self.num_features])
        else:
            self.prior_weights = None
        self.critic = nn.Sequential(
            _init(nn.Linear(2 * hidden, hidden)), nn.ReLU(), _init(nn.Linear(hidden, 1), gain=1.0)
        )

    def forward(self, heights, item, action_features, action_mask=None, masked: bool = False):
        """``(logits (B, A), value (B,))``."""
        action_features = action_features[..., : self.num_features]
        L, W, H = self.container_dims
        h = heights.to(torch.float32).unsqueeze(1) / H
        scale = torch.tensor([L, W, H], dtype=torch.float32, device=h.device)
        ctx = self.context(torch.cat([self.encoder(h), item.to(torch.float32) / scale], dim=1))
        x = self.action_in(action_features.to(torch.float32)) + self.slot_embedding
        if self.patch:
            p = local_patches(heights, action_features, self.container_dims, self.patch)
            x = x + self.patch_in(p.flatten(2))
        if self.afterstate:
            x = x + self.after_in(after_states(heights, action_features, self.container_dims))
        e = self.action_mlp(x + self.context_in(ctx)[:, None, :])  # (B, A, hidden)
        if len(self.attention):
            feasible = action_features[..., _FEASIBLE] > 0
            for block in self.attention:
                e = block(e, feasible)
        logits = self.logit(e).squeeze(-1)
        if self.use_prior:
            logits = logits - self.prior_scale * heuristic_order(action_features, self.prior_weights)
        if masked and action_mask is not None:
            logits = torch.where(action_mask.bool(), logits, torch.finfo(logits.dtype).min / 2)
        if self.pool_feasible:  # grid actions: most slots are empty
            feasible = action_features[..., _FEASIBLE : _FEASIBLE + 1]  # (B, A, 1): 0 / 1
            pooled = (e * feasible).sum(dim=1) / feasible.sum(dim=1).clamp(min=1.0)
        else:  # the 6 HHPPO actions, as the HHPPO runs in the README were trained
            pooled = e.mean(dim=1)
        value = self.critic(torch.cat([ctx, pooled], dim=-1)).squeeze(-1)
        return logits, value


def widen_state(state: dict, model: ActorCritic) -> dict:
    """The weights ``state`` of a narrower :class:`ActorCritic` (``hidden = h``) spread over
    ``model`` (the same shape but ``hidden = H > h``), computing the same logits and value.

    Net2Net-style: each layer's first ``h`` units keep their weights and the new units keep
    ``model``'s fresh initialisation, but every weight *from* a new unit *into* an old one (and
    into the logit and the value) is zero. So the old network is unchanged, and training grows
    the new units from there (the zero weights get gradients at once). ``--init-from`` uses
    this when a run asks for a larger ``--hidden`` than its checkpoint's."""
    new = {k: v.detach().clone() for k, v in model.state_dict().items()}
    h = state["context_in.weight"].shape[0]
    H = new["context_in.weight"].shape[0]
    if h > H:
        raise ValueError(f"cannot narrow hidden {h} to {H}")
    if set(state) != set(new):
        raise ValueError("the two models differ in more than their hidden width")
    for key, old in state.items():
        w = new[key]
        if key == "critic.0.weight":  # input: [context (hidden), pooled actions (hidden)]
            w[:h] = 0.0
            w[:h, :h] = old[:, :h]
            w[:h, H : H + h] = old[:, h:]
        elif key in ("context_in.weight", "action_mlp.1.weight"):  # hidden -> hidden
            w[:h] = 0.0
            w[:h, :h] = old
        elif key in ("logit.weight", "critic.2.weight", "slot_embedding"):  # hidden -> out
            w.zero_()
            w[:, :h] = old
        elif w.ndim >= 1 and w.shape[0] == H and old.shape[0] == h:  # features -> hidden
            w[:h] = old
        elif w.shape == old.shape:  # the logit / value biases, the prior
            w.copy_(old)
        else:
            raise ValueError(f"{key}: cannot widen {tuple(old.shape)} to {tuple(w.shape)}")
    return new
