"""ObstacleTraverser-v1 (`traverse.WalkingBumpy2`), spec §7.4."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from . import common as cm
from .base import Task, bonus, unstable_penalty
from .common import VOXEL


@dataclasses.dataclass(frozen=True)
class TraverserTask(Task):
    """obs `[vel_com(2), ort(1), rel_pos(2n), floor_obs(robot, ['ground'], 5)(11)]`; reward
    `dcom_x`; -3 and terminated when unstable; terminated and `+2` once
    `com_x(post) > 59 * 0.1`. (v1 has no flipped-over failure.)"""
    goal_x: int = 59
    terrain: tuple = ("ground",)
    sight_dist: int = 5

    def observe(self, ctx, pos, vel, tstate):
        terrain = []
        for name in self.terrain:
            _, s, c = self.object_slice(ctx, name)
            terrain.append(cm.to_voxels(pos[s:s + c], ctx.consts.tenth[s:s + c]))
        floor = cm.floor_obs(self.robot_vox(ctx, pos), ctx.consts.n_robot,
                             ctx.model.n_robot_points, jnp.concatenate(terrain),
                             self.sight_dist)
        return jnp.concatenate([self.vel_com_obs(ctx, vel), self.ort_obs(ctx, pos),
                                self.rel_pos_obs(ctx, pos), floor])

    def reward(self, ctx, pre, post, unstable, tstate):
        c1, c2 = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        r = unstable_penalty(c2[0] - c1[0], unstable)
        win = c2[0] > self.goal_x * VOXEL
        return bonus(r, win, 2.0), unstable | win, tstate


OBSTACLE_TRAVERSER = TraverserTask("ObstacleTraverser-v1", (2, 4), 1000, head=3, tail=11)
