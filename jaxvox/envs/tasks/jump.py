"""Jumper-v0 (`jump.StationaryJump`)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .base import Task, mul, unstable_penalty


@dataclasses.dataclass(frozen=True)
class JumperTask(Task):
    """obs `[vel_com(2), rel_pos(2n), floor_obs(robot, ['ground'], 2)(5)]`; reward
    `10 dcom_y - 5 |dcom_x|`; -3 and terminated when unstable (no other termination)."""
    sight_dist: int = 2

    def observe(self, ctx, pos, vel, tstate):
        return jnp.concatenate([self.vel_com_obs(ctx, vel), self.rel_pos_obs(ctx, pos),
                                self.floor_obs(ctx, pos, ("ground",), self.sight_dist)])

    def reward(self, ctx, pre, post, unstable, tstate):
        c1, c2 = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        r = mul(ctx, c2[1] - c1[1], 10) - mul(ctx, jnp.abs(c2[0] - c1[0]), 5)
        return unstable_penalty(r, unstable), unstable, tstate


JUMPER = JumperTask("Jumper-v0", (32, 1), 500, head=2, tail=5)
