"""ManiSkill / SAPIEN side of tibin.

:mod:`tibin.maniskill_task.audit` checks packing plans with rigid-body physics (SAPIEN 3, CPU
PhysX): every planned box is spawned in order and the boxes that move or tilt are reported
(``tibin audit``). Nothing here imports SAPIEN or ManiSkill until a simulation runs.
"""
