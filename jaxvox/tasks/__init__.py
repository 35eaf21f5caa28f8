"""The seven paper tasks of evogym 2.0.0 on top of `sim` (spec §6-§7).

    task = jaxvox.tasks.get("Walker-v0")

Each task is a static description (`Task`) with pure `observe` / `reward` functions over the
simulator's snapshot arrays; `jaxvox.env` turns one into a functional env.
"""
from .base import Ctx, Task
from .common import Consts
from .manipulate import CARRIER, CARRIER_TABLE, PUSHER, PackageTask
from .multi_goal import BIDIRECTIONAL_WALKER, BiWalkTask, GoalParams, GoalState, draw_goals
from .traverse import OBSTACLE_TRAVERSER, TraverserTask
from .walk import BRIDGE_WALKER, WALKER, WalkerTask

TASKS = {t.name: t for t in (WALKER, BRIDGE_WALKER, BIDIRECTIONAL_WALKER, OBSTACLE_TRAVERSER,
                             CARRIER, CARRIER_TABLE, PUSHER)}
TASK_NAMES = tuple(TASKS)


def get(name: str) -> Task:
    """The task registered as `name` (one of `TASK_NAMES`)."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASK_NAMES)}")
    return TASKS[name]


__all__ = ["Task", "Ctx", "Consts", "TASKS", "TASK_NAMES", "get", "WalkerTask", "TraverserTask",
           "PackageTask", "BiWalkTask", "GoalParams", "GoalState", "draw_goals"]
