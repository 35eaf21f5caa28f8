"""Balancer-v0 and Balancer-v1 (`balance.Balance`, `balance.BalanceJump`)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .base import Task, unstable_penalty
from .common import VOXEL


@dataclasses.dataclass(frozen=True)
class BalancerTask(Task):
    """obs `[ort(1), rel_pos(2n)]`; reward `|X - com_x(pre)| - |X - com_x(post)|` plus the same
    in y with `Y` (X, Y = target * 0.1); -3 and terminated when unstable (no other
    termination). (evogym's `get_obs` helper of these classes is never used.)"""
    target: tuple = (17, 5.0)          # evogym's literals, grid cells

    def observe(self, ctx, pos, vel, tstate):
        return jnp.concatenate([self.ort_obs(ctx, pos), self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, tstate):
        c1, c2 = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        X, Y = self.target[0] * VOXEL, self.target[1] * VOXEL
        r = jnp.abs(X - c1[0]) - jnp.abs(X - c2[0])
        r = r + (jnp.abs(Y - c1[1]) - jnp.abs(Y - c2[1]))
        return unstable_penalty(r, unstable), unstable, tstate


BALANCER_V0 = BalancerTask("Balancer-v0", (15, 3), 600, head=1, tail=0, target=(17, 5.0))
BALANCER_V1 = BalancerTask("Balancer-v1", (10, 1), 600, head=1, tail=0, target=(17.5, 6))
