"""The traversal tasks of `traverse.py` (StairsBase): ObstacleTraverser-v0/v1, UpStepper-v0,
DownStepper-v0, Hurdler-v0, PlatformJumper-v0, GapJumper-v0, Traverser-v0 (docs/tasks.md).

All observe `[vel_com(2), ort(1), rel_pos(2n), floor_obs(robot, terrain, 5)(11)]` and reward
`com_x(post) - com_x(pre)`, then apply, in evogym's order: -3 and terminated when unstable;
`+bonus` and terminated once `com_x(post) > goal_x * 0.1`; -3 and terminated when the robot has
fallen (`com_y(post) < fall_y`); -3 and terminated when it is upside down
(`flip[0] < ort < flip[1]`, evogym's `math.pi` thresholds).
"""
from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from .base import Task, bonus
from .common import VOXEL

FLIP_HALF = (math.pi / 2, 3 * math.pi / 2)
FLIP_STEPS_UP = (math.pi / 2 - math.pi / 12, 3 * math.pi / 2 + math.pi / 12)


@dataclasses.dataclass(frozen=True)
class TraverserTask(Task):
    goal_x: int | None = 59            # grid cells, None: no finish line
    goal_bonus: float = 2.0
    terrain: tuple = ("ground",)
    sight_dist: int = 5
    fall_y: float | None = None        # metres (evogym's literal), None: no fall check
    flip: tuple | None = None          # (lo, hi) radians, None: no flip check

    def observe(self, ctx, pos, vel, tstate):
        return jnp.concatenate([self.vel_com_obs(ctx, vel), self.ort_obs(ctx, pos),
                                self.rel_pos_obs(ctx, pos),
                                self.floor_obs(ctx, pos, self.terrain, self.sight_dist)])

    def reward(self, ctx, pre, post, unstable, tstate):
        r, done, c2 = self.walk_reward(ctx, pre, post, unstable, self.goal_x, self.goal_bonus)
        if self.fall_y is not None:
            fell = c2[1] < self.fall_y
            r, done = bonus(r, fell, -3.0), done | fell
        if self.flip is not None:
            ort = self.ort_obs(ctx, post)[0]
            flipped = (ort > self.flip[0]) & (ort < self.flip[1])
            r, done = bonus(r, flipped, -3.0), done | flipped
        return r, done, tstate


OBSTACLE_TRAVERSER = TraverserTask("ObstacleTraverser-v1", (2, 4), 1000, head=3, tail=11)
OBSTACLE_TRAVERSER_V0 = TraverserTask("ObstacleTraverser-v0", (2, 1), 1000, head=3, tail=11,
                                      goal_x=79, flip=FLIP_HALF)
UP_STEPPER = TraverserTask("UpStepper-v0", (1, 1), 600, head=3, tail=11, goal_x=69,
                           flip=FLIP_STEPS_UP)
DOWN_STEPPER = TraverserTask("DownStepper-v0", (1, 11), 500, head=3, tail=11, goal_x=74,
                             flip=FLIP_HALF)
HURDLER = TraverserTask("Hurdler-v0", (2, 4), 1000, head=3, tail=11, goal_x=None,
                        flip=FLIP_HALF)
PLATFORM_JUMPER = TraverserTask(
    "PlatformJumper-v0", (1, 6), 1000, head=3, tail=11, goal_x=None, fall_y=0.4,
    flip=FLIP_HALF, terrain=tuple(f"platform_{i}" for i in range(1, 8)))
GAP_JUMPER = TraverserTask(
    "GapJumper-v0", (1, 6), 1000, head=3, tail=11, goal_x=None, fall_y=4 * VOXEL,
    terrain=tuple(f"platform_{i}" for i in range(1, 6)))
# Traverser-v0 (`BlockSoup`): the ground plus 27 loose RIGID blocks (sim.world composes them)
TRAVERSER = TraverserTask(
    "Traverser-v0", (1, 9), 600, head=3, tail=11, goal_x=59,
    terrain=("ground",) + tuple(f"block_{i}" for i in range(27)))
