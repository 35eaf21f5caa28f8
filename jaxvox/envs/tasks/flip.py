"""Flipper-v0 (`flip.Flipping`).

evogym keeps a flip counter `num_flips` across the episode (reset to 0): with the orientations
o1, o2 before and after the step, `o1 < pi/3 and o2 > 5pi/3` counts -1 and `o1 > 5pi/3 and
o2 < pi/3` counts +1; the reward is the change of the unwrapped angle `2 pi num_flips + o`.
"""
from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
from flax import struct

from .base import Task, mul, unstable_penalty
from .common import VOXEL


@struct.dataclass
class FlipState:
    num_flips: jnp.ndarray     # () int64 evogym's `num_flips`


@dataclasses.dataclass(frozen=True)
class FlipperTask(Task):
    """obs `[ort(1), rel_pos(2n)]`; reward `(2 pi f2 + o2) - (2 pi f1 + o1)`; -3 and terminated
    when unstable; terminated (no bonus) once `com_x(post) < 1 * 0.1`."""

    def init_state(self, key, tparams):
        return FlipState(num_flips=jnp.zeros((), jnp.int64))

    def observe(self, ctx, pos, vel, tstate):
        return jnp.concatenate([self.ort_obs(ctx, pos), self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, ts: FlipState):
        o1, o2 = self.ort_obs(ctx, pre)[0], self.ort_obs(ctx, post)[0]
        two_pi = lambda k: mul(ctx, (k * 2).astype(o1.dtype), math.pi)
        flat1 = two_pi(ts.num_flips) + o1
        k = ts.num_flips
        k = jnp.where((o1 < math.pi / 3) & (o2 > 5 * math.pi / 3), k - 1, k)
        k = jnp.where((o1 > 5 * math.pi / 3) & (o2 < math.pi / 3), k + 1, k)
        flat2 = two_pi(k) + o2
        r = unstable_penalty(flat2 - flat1, unstable)
        c2 = self.robot_com(ctx, post)
        done = unstable | (c2[0] < 1 * VOXEL)
        return r, done, ts.replace(num_flips=k)


FLIPPER = FlipperTask("Flipper-v0", (60, 1), 600, head=1, tail=0)
