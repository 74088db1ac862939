"""PPO pieces, small and separately tested: GAE, the clipped losses, reward normalisation, RNG state."""

from __future__ import annotations

from dataclasses import dataclass

import torch


def compute_gae(rewards, values, dones, next_value, next_done, gamma: float, gae_lambda: float):
    """Generalised advantage estimation over a rollout shaped ``(num_steps, num_envs)``.

    ``dones[t]`` is 1 when the observation of step ``t`` started a new episode (the env was
    reset before it: CleanRL's convention), ``next_value`` / ``next_done`` describe the
    observation after the last step. Returns ``(advantages, returns)``.
    """
    T = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        if t == T - 1:
            not_done = 1.0 - next_done
            nxt = next_value
        else:
            not_done = 1.0 - dones[t + 1]
            nxt = values[t + 1]
        delta = rewards[t] + gamma * nxt * not_done - values[t]
        last = delta + gamma * gae_lambda * not_done * last
        advantages[t] = last
    return advantages, advantages + values


@dataclass
class LossInfo:
    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float


def ppo_loss(
    new_logprob,
    old_logprob,
    advantages,
    new_value,
    old_value,
    returns,
    entropy,
    clip_coef: float,
    clip_vloss: bool,
    ent_coef: float,
    vf_coef: float,
    norm_adv: bool = True,
):
    """The PPO objective of CleanRL's ``ppo.py`` on one minibatch; returns ``(loss, LossInfo)``."""
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip_coef).float().mean()
    if norm_adv and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pg1 = -advantages * ratio
    pg2 = -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    policy_loss = torch.max(pg1, pg2).mean()
    if clip_vloss:
        v_unclipped = (new_value - returns) ** 2
        v_clipped = old_value + torch.clamp(new_value - old_value, -clip_coef, clip_coef)
        value_loss = 0.5 * torch.max(v_unclipped, (v_clipped - returns) ** 2).mean()
    else:
        value_loss = 0.5 * ((new_value - returns) ** 2).mean()
    ent = entropy.mean()
    loss = policy_loss - ent_coef * ent + vf_coef * value_loss
    info = LossInfo(*(float(v.detach()) for v in (policy_loss, value_loss, ent, approx_kl, clip_fraction)))
    return loss, info


class RewardNormalizer:
    """Divides rewards by the running std of the discounted return (gymnasium's NormalizeReward),
    batched on the rollout's device; its state goes into checkpoints."""

    def __init__(self, num_envs: int, gamma: float, device="cpu", epsilon: float = 1e-8):
        self.gamma = gamma
        self.epsilon = epsilon
        self.returns = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.mean = torch.zeros((), dtype=torch.float64, device=device)
        self.var = torch.ones((), dtype=torch.float64, device=device)
        self.count = torch.tensor(epsilon, dtype=torch.float64, device=device)

    def __call__(self, rewards, terminated):
        self.returns = self.returns * self.gamma + rewards
        self._update(self.returns)
        out = rewards / torch.sqrt(self.var + self.epsilon)
        self.returns = torch.where(terminated, torch.zeros_like(self.returns), self.returns)
        return out

    def _update(self, x):
        batch_mean, batch_var, n = x.mean(), x.var(unbiased=False), x.numel()
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.var = m2 / total
        self.count = total

    def state_dict(self):
        return {k: getattr(self, k).cpu().clone() for k in ("returns", "mean", "var", "count")}

    def load_state_dict(self, sd):
        for k, v in sd.items():
            setattr(self, k, v.to(self.returns.device).clone())


def rng_state(device: str | torch.device) -> dict:
    """torch's random state for a checkpoint: the CPU generator's and, on a CUDA device, that
    device's generator too (``--device cuda`` draws its action samples and minibatch shuffles
    from the CUDA generator, so a resumed run needs both to repeat an uninterrupted one)."""
    state = {"torch_rng": torch.get_rng_state()}
    dev = torch.device(device)
    if dev.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(dev)
    return state


def set_rng_state(state: dict, device: str | torch.device) -> None:
    """Restore :func:`rng_state`'s ``state`` (a checkpoint holding it among other keys will do)."""
    torch.set_rng_state(state["torch_rng"])
    dev = torch.device(device)
    if dev.type == "cuda":
        if "cuda_rng" not in state:
            raise ValueError(
                "the checkpoint holds no CUDA random state: it was not saved by a --device cuda run"
            )
        torch.cuda.set_rng_state(state["cuda_rng"], dev)
