"""Walker-v0 (`walk.WalkingFlat`) and BridgeWalker-v0 (`walk.SoftBridge`) (docs/tasks.md)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .base import Task


@dataclasses.dataclass(frozen=True)
class WalkerTask(Task):
    """obs `[vel_com(2), (ort(1)), rel_pos(2n)]`; reward `com_x(post) - com_x(pre)`; -3 and
    terminated when unstable; terminated and `+1` once `com_x(post) > goal_x * 0.1`."""
    goal_x: int = 99
    with_ort: bool = False

    def observe(self, ctx, pos, vel, tstate):
        parts = [self.vel_com_obs(ctx, vel)]
        if self.with_ort:
            parts.append(self.ort_obs(ctx, pos))
        parts.append(self.rel_pos_obs(ctx, pos))
        return jnp.concatenate(parts)

    def reward(self, ctx, pre, post, unstable, tstate):
        r, done, _ = self.walk_reward(ctx, pre, post, unstable, self.goal_x, 1.0)
        return r, done, tstate


WALKER = WalkerTask("Walker-v0", (1, 1), 500, head=2, tail=0, goal_x=99)
BRIDGE_WALKER = WalkerTask("BridgeWalker-v0", (2, 5), 500, head=3, tail=0, goal_x=60,
                           with_ort=True)


@dataclasses.dataclass(frozen=True)
class CaveCrawlerTask(Task):
    """CaveCrawler-v0 (`walk.Duck`): obs `[vel_com(2), rel_pos(2n), floor_obs(11),
    ceil_obs(11)]` over the object 'terrain' (sight 5); reward `dcom_x`; -3 and terminated when
    unstable; terminated and +1 once `com_x(post) > 69 * 0.1`."""
    goal_x: int = 69
    terrain: tuple = ("terrain",)
    sight_dist: int = 5

    def observe(self, ctx, pos, vel, tstate):
        return jnp.concatenate([self.vel_com_obs(ctx, vel), self.rel_pos_obs(ctx, pos),
                                self.floor_obs(ctx, pos, self.terrain, self.sight_dist),
                                self.ceil_obs(ctx, pos, self.terrain, self.sight_dist)])

    def reward(self, ctx, pre, post, unstable, tstate):
        r, done, _ = self.walk_reward(ctx, pre, post, unstable, self.goal_x, 1.0)
        return r, done, tstate


CAVE_CRAWLER = CaveCrawlerTask("CaveCrawler-v0", (1, 2), 1000, head=2, tail=22)
