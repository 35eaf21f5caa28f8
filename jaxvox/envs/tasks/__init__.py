"""The 32 tasks of evogym 2.0.0 on top of `sim` (docs/tasks.md; evogym's `envs/*.py`).

    task = jaxvox.tasks.get("Walker-v0")

Each task is a static description (`Task`) with pure `observe` / `reward` functions over the
simulator's snapshot arrays; `jaxvox.env` turns one into a functional env. Every observation is
`head` values, the robot's relative positions (x's, then y's), then `tail` values (see
docs/tasks.md for the table). evogym's own id "WingspanMazimizer-v0" is kept; the alias
"WingspanMaximizer-v0" names the same task.
"""
from .balance import BALANCER_V0, BALANCER_V1, BalancerTask
from .base import Ctx, Task
from .change_shape import (AREA_MAXIMIZER, AREA_MINIMIZER, HEIGHT_MAXIMIZER, WINGSPAN_MAXIMIZER,
                           ShapeTask, hull_area)
from .climb import CLIMBER_V0, CLIMBER_V1, CLIMBER_V2, ClimberTask
from .common import Consts
from .flip import FLIPPER, FlipperTask, FlipState
from .jump import JUMPER, JumperTask
from .manipulate import (BEAM_SLIDER, BEAM_TOPPLER, CARRIER, CARRIER_TABLE, CATCHER, LIFTER,
                         PUSHER, PUSHER_V1, THROWER, BeamTask, CatcherTask, CatchParams,
                         CatchState, LifterTask, PackageTask, ThrowerTask)
from .multi_goal import BIDIRECTIONAL_WALKER, BiWalkTask, GoalParams, GoalState, draw_goals
from .traverse import (DOWN_STEPPER, GAP_JUMPER, HURDLER, OBSTACLE_TRAVERSER,
                       OBSTACLE_TRAVERSER_V0, PLATFORM_JUMPER, TRAVERSER, UP_STEPPER,
                       TraverserTask)
from .walk import BRIDGE_WALKER, CAVE_CRAWLER, WALKER, CaveCrawlerTask, WalkerTask

# evogym's registration order (evogym/envs/__init__.py)
TASKS = {t.name: t for t in (
    WALKER, BRIDGE_WALKER, CAVE_CRAWLER, JUMPER, FLIPPER, BALANCER_V0, BALANCER_V1, UP_STEPPER,
    DOWN_STEPPER, OBSTACLE_TRAVERSER_V0, OBSTACLE_TRAVERSER, HURDLER, GAP_JUMPER,
    PLATFORM_JUMPER, TRAVERSER, LIFTER, CARRIER, CARRIER_TABLE, PUSHER, PUSHER_V1,
    BEAM_TOPPLER, BEAM_SLIDER, THROWER, CATCHER, AREA_MAXIMIZER, AREA_MINIMIZER,
    WINGSPAN_MAXIMIZER, HEIGHT_MAXIMIZER, CLIMBER_V0, CLIMBER_V1, CLIMBER_V2,
    BIDIRECTIONAL_WALKER)}
TASK_NAMES = tuple(TASKS)
# the seven tasks of the paper reproduction
PAPER_TASK_NAMES = ("Walker-v0", "BridgeWalker-v0", "BidirectionalWalker-v0",
                    "ObstacleTraverser-v1", "Carrier-v0", "Carrier-v1", "Pusher-v0")
ALIASES = {"WingspanMaximizer-v0": "WingspanMazimizer-v0"}


def get(name: str) -> Task:
    """The task registered as `name` (one of `TASK_NAMES`, or an alias in `ALIASES`)."""
    name = ALIASES.get(name, name)
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASK_NAMES)}")
    return TASKS[name]


__all__ = ["Task", "Ctx", "Consts", "TASKS", "TASK_NAMES", "PAPER_TASK_NAMES", "ALIASES", "get",
           "WalkerTask", "CaveCrawlerTask", "TraverserTask", "JumperTask", "FlipperTask",
           "FlipState", "BalancerTask", "ClimberTask", "ShapeTask", "hull_area", "PackageTask",
           "ThrowerTask", "LifterTask", "BeamTask", "CatcherTask", "CatchParams", "CatchState",
           "BiWalkTask", "GoalParams", "GoalState", "draw_goals"]
