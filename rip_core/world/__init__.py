"""The driving world: CARNOVEL-HE tasks on highway-env (roads, traffic, expert,
observation, tracker, monitor). Importing this package registers every task as
a gymnasium id (``gym.make("ripdash/Roundabouts1-v0")``).

It stands on ``rip_core.names`` and ``rip_core.errors`` alone: nothing here knows the
loop, a model or a planner."""

from __future__ import annotations


def register_envs() -> None:
    """Register all CARNOVEL-HE tasks with gymnasium (idempotent)."""
    import gymnasium as gym

    from .tasks import TASKS

    for task_id in TASKS:
        if task_id not in gym.registry:
            gym.register(id=task_id, entry_point="rip_core.world.env:RipDriveEnv", kwargs={"task_id": task_id})


register_envs()
