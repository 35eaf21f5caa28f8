"""Carrier-v0, Carrier-v1 and Pusher-v0 (`manipulate.py`, PackageBase), spec §7.5-§7.7.

obs `[rv.x, rv.y, b.x - r.x, b.y - r.y, bv.x, bv.y, rel_pos(robot)(2n)]` with r, rv, b, bv the
means of the `(x/0.1)*0.1` arrays of the robot's and the package's points.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .base import Task, bonus, mul, unstable_penalty
from .common import VOXEL


@dataclasses.dataclass(frozen=True)
class PackageTask(Task):
    kind: str = "carry"                # "carry" (Carrier-v0), "table" (Carrier-v1), "push"

    def observe(self, ctx, pos, vel, tstate):
        r, rv = self.robot_com(ctx, pos), self.robot_com(ctx, vel)
        b, bv = self.object_com(ctx, pos, "package"), self.object_com(ctx, vel, "package")
        head = jnp.stack([rv[0], rv[1], b[0] - r[0], b[1] - r[1], bv[0], bv[1]])
        return jnp.concatenate([head, self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, tstate):
        bi, bf = self.object_com(ctx, pre, "package"), self.object_com(ctx, post, "package")
        ri, rf = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        if self.kind == "carry":                       # CarrySmallRect.get_reward_carry
            rew = mul(ctx, bf[0] - bi[0], 0.5)
            rew = rew + mul(ctx, rf[0] - ri[0], 0.5)
            thresh = 3.0 * VOXEL
        elif self.kind == "table":                     # CarrySmallRectToTable.get_reward_carry
            # evogym first computes 2*(|48.5*0.1 - bi.x| - |48.5*0.1 - bf.x|) and then
            # overwrites it (kept as coded): only the robot's progress to x = 4 m counts
            rew = jnp.abs(40 * VOXEL - ri[0]) - jnp.abs(40 * VOXEL - rf[0])
            thresh = jnp.where(bf[0] > 20 * VOXEL, 4.0 * VOXEL, 6.0 * VOXEL)
        else:                                          # PackageBase.get_reward
            rew = mul(ctx, bf[0] - bi[0], 0.75)
            rew = rew + mul(ctx, rf[0] - ri[0], 0.5)
            rew = rew + (jnp.abs(ri[0] - bi[0]) - jnp.abs(rf[0] - bf[0]))
            thresh = 0.0 * VOXEL
        rew = jnp.where(bf[1] < thresh, rew + mul(ctx, 10.0, bf[1] - bi[1]), rew)
        rew = unstable_penalty(rew, unstable)
        if self.kind == "table":                       # no success termination
            return rew, unstable, tstate
        win = rf[0] > 99 * VOXEL
        return bonus(rew, win, 1.0), unstable | win, tstate


CARRIER = PackageTask("Carrier-v0", (1, 1), 500, head=6, tail=0, kind="carry")
CARRIER_TABLE = PackageTask("Carrier-v1", (1, 4), 1000, head=6, tail=0, kind="table")
PUSHER = PackageTask("Pusher-v0", (1, 1), 500, head=6, tail=0, kind="push")
