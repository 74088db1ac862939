"""ManiSkill / SAPIEN side of tibin.

- :mod:`tibin.maniskill_task.bin_pack_suction`: the ``BinPackSuction-v1`` task, a suction Panda
  that measures each box with a camera and packs it where a tibin policy says::

      import gymnasium as gym
      import tibin.maniskill_task  # registers BinPackSuction-v1 (cheap: ManiSkill loads on make)

      env = gym.make("BinPackSuction-v1", items="paper-m1", num_boxes=10,
                     sim_backend="cpu", render_backend="cpu")

- :mod:`tibin.maniskill_task.agents` (the ``panda_suction`` agent),
  :mod:`~tibin.maniskill_task.perception` (box size and pose from depth + segmentation),
  :mod:`~tibin.maniskill_task.motion` (Cartesian moves, reachability, suction).
- The physics audit of packing plans (SAPIEN alone, no ManiSkill) is :mod:`tibin.audit`.

Importing this package imports neither SAPIEN nor ManiSkill: the env id is registered with
gymnasium under a stub entry point that imports the task module (which registers the real
ManiSkill entry, replacing the stub) on the first ``gym.make``.
"""

ENV_ID = "BinPackSuction-v1"


def _make_env(**kwargs):
    """gymnasium entry point of the stub: import the task, then make it through ManiSkill."""
    import gymnasium as gym
    from gymnasium.envs.registration import registry

    registry.pop(ENV_ID, None)  # the task module's @register_env puts the real entry back
    from . import bin_pack_suction  # noqa: F401

    return gym.make(ENV_ID, **kwargs)


def _register_stub() -> None:
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # pragma: no cover - gymnasium is a dependency
        return
    if ENV_ID not in registry:
        register(
            ENV_ID,
            entry_point=_make_env,
            disable_env_checker=True,
            order_enforce=False,
            max_episode_steps=None,
        )


_register_stub()


def __getattr__(name):
    if name == "BinPackSuctionEnv":
        from .bin_pack_suction import BinPackSuctionEnv

        return BinPackSuctionEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
