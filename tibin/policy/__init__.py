"""The HHPPO agent (torch): actor-critic, PPO pieces, checkpoints; trained by
``scripts/train_taichi.py``."""

from .agent import PPOPolicy
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .model import ActorCritic

__all__ = ["ActorCritic", "CheckpointError", "PPOPolicy", "load_checkpoint", "save_checkpoint"]
