"""Climber-v0, Climber-v1, Climber-v2 (`climb.Climb0/1/2`)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .base import Task, bonus, mul, unstable_penalty
from .common import VOXEL


@dataclasses.dataclass(frozen=True)
class ClimberTask(Task):
    """v0/v1: obs `[vel_com(2), rel_pos(2n)]`; reward `dcom_y`; -3 and terminated when
    unstable; terminated and +1 once `com_y(post) > goal_y * 0.1`.
    v2 (`ceiling=True`): obs `[vel_com(2), ort(1), rel_pos(2n), ceil_obs(robot, ['pipe'], 3)(7)]`;
    reward `dcom_y + 0.2 dcom_x`; no finish line."""
    goal_y: int | None = None
    ceiling: bool = False
    sight_dist: int = 3

    def observe(self, ctx, pos, vel, tstate):
        if not self.ceiling:
            return jnp.concatenate([self.vel_com_obs(ctx, vel), self.rel_pos_obs(ctx, pos)])
        return jnp.concatenate([self.vel_com_obs(ctx, vel), self.ort_obs(ctx, pos),
                                self.rel_pos_obs(ctx, pos),
                                self.ceil_obs(ctx, pos, ("pipe",), self.sight_dist)])

    def reward(self, ctx, pre, post, unstable, tstate):
        c1, c2 = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        r = c2[1] - c1[1]
        if self.ceiling:
            r = r + mul(ctx, c2[0] - c1[0], 0.2)
        r = unstable_penalty(r, unstable)
        if self.goal_y is None:
            return r, unstable, tstate
        win = c2[1] > self.goal_y * VOXEL
        return bonus(r, win, 1.0), unstable | win, tstate


CLIMBER_V0 = ClimberTask("Climber-v0", (1, 1), 400, head=2, tail=0, goal_y=86)
CLIMBER_V1 = ClimberTask("Climber-v1", (1, 1), 600, head=2, tail=0, goal_y=65)
CLIMBER_V2 = ClimberTask("Climber-v2", (1, 1), 1000, head=3, tail=7, ceiling=True)
