"""ManiSkill's trajectory replay tool, for ``BinPackSuction-v1`` trajectories.

``python -m tibin.maniskill_task.replay --traj-path T.h5 [options]`` runs ManiSkill's own
``mani_skill.trajectory.replay_trajectory`` unchanged (the same options: ``--help``;
``--use-env-states`` replays by states, the default by actions; ``--save-traj`` writes the
replayed trajectory beside ``T.h5``). ManiSkill's ``python -m`` entry makes the env by its id,
and only ManiSkill's own tasks are registered there; this module registers tibin's task first.
Trajectories come from ManiSkill's ``RecordEpisode`` wrapper around the env.
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> None:
    from mani_skill.trajectory import replay_trajectory

    import tibin.maniskill_task  # noqa: F401  (registers BinPackSuction-v1)

    replay_trajectory.main(replay_trajectory.parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
