"""BidirectionalWalker-v0 (`multi_goal.BiWalk`) (docs/tasks.md).

evogym draws the goal list with Python's global `random` in every `reset()`:
`cur = 35, dist = 0; while dist < 100: nx = randrange(20, 50); dist += |cur - nx|; cur = nx`.
Here the list is drawn from the reset key into a padded array of `goal_capacity` entries, or
taken from the env params (`env.params(body, goals=[...])`) to replay evogym's goals.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from .base import Task, bonus, mul, unstable_penalty
from .common import VOXEL

GOAL_LOW, GOAL_HIGH, GOAL_DIST, GOAL_START = 20, 50, 100, 35


@struct.dataclass
class GoalParams:
    goals: jax.Array           # (G,) int32 goal x's (grid cells) to replay; padding arbitrary
    n_goals: jax.Array         # () int32
    fixed: jax.Array           # () bool: replay `goals` instead of drawing at reset


@struct.dataclass
class GoalState:
    goals: jax.Array           # (G,) int32 this episode's goal x's
    n_goals: jax.Array         # () int32 number of real goals
    current: jax.Array         # () int32 evogym's `current_goal`


def draw_goals(key: jax.Array, capacity: int):
    """evogym's `set_random_goals(20, 50, 100)` -> ((G,) int32 goals, () int32 count).

    The list stops at the first goal that brings the walked distance to >= 100; it is cut at
    `capacity` goals if that never happens (probability < 1e-20 for capacity 32).
    """
    xs = jax.random.randint(key, (capacity,), GOAL_LOW, GOAL_HIGH, dtype=jnp.int32)
    prev = jnp.concatenate([jnp.array([GOAL_START], jnp.int32), xs[:-1]])
    dist = jnp.cumsum(jnp.abs(prev - xs))
    done = dist >= GOAL_DIST
    n = jnp.where(jnp.any(done), jnp.argmax(done) + 1, capacity).astype(jnp.int32)
    return xs, n


@dataclasses.dataclass(frozen=True)
class BiWalkTask(Task):
    """obs `[vel_com(2), rel_pos(2n), current_goal, g*0.1, g*0.1 - com_x(post)]` (computed
    before the goal update); reward that of the first goal not reached on (pre, post), goals
    reached on the way are skipped; -3 and terminated when unstable; terminated and +1 once all
    goals are reached."""
    goal_capacity: int = 32

    def task_params(self, goals=None):
        G = self.goal_capacity
        if goals is None:
            return GoalParams(goals=jnp.zeros(G, jnp.int32), n_goals=jnp.zeros((), jnp.int32),
                              fixed=jnp.zeros((), bool))
        g = np.asarray(goals, dtype=np.int64).reshape(-1)
        if not 1 <= len(g) <= G:
            raise ValueError(f"need 1..{G} goals, got {len(g)}")
        pad = np.zeros(G, np.int64)
        pad[:len(g)] = g
        return GoalParams(goals=jnp.asarray(pad, jnp.int32),
                          n_goals=jnp.asarray(len(g), jnp.int32), fixed=jnp.ones((), bool))

    def init_state(self, key, tparams: GoalParams):
        drawn, n = draw_goals(key, self.goal_capacity)
        goals = jnp.where(tparams.fixed, tparams.goals, drawn)
        n = jnp.where(tparams.fixed, tparams.n_goals, n)
        return GoalState(goals=goals, n_goals=n, current=jnp.zeros((), jnp.int32))

    def observe(self, ctx, pos, vel, ts: GoalState):
        k = jnp.clip(ts.current, 0, ts.n_goals - 1)   # evogym would raise IndexError past the end
        gx = mul(ctx, ts.goals[k].astype(pos.dtype), VOXEL)
        cx = self.robot_com(ctx, pos)[0]
        tail = jnp.stack([ts.current.astype(pos.dtype), gx, gx - cx])
        return jnp.concatenate([self.vel_com_obs(ctx, vel), self.rel_pos_obs(ctx, pos), tail])

    def reward(self, ctx, pre, post, unstable, ts: GoalState):
        ci, cf = self.robot_com(ctx, pre)[0], self.robot_com(ctx, post)[0]

        def body(carry):
            cur, _, _ = carry
            g = ts.goals[jnp.minimum(cur, self.goal_capacity - 1)].astype(pre.dtype)
            gx = mul(ctx, g, VOXEL)
            dist_final = jnp.abs(gx - cf)
            reached = dist_final < 2 * VOXEL
            return cur + reached.astype(cur.dtype), jnp.abs(gx - ci) - dist_final, reached

        def cond(carry):
            cur, _, reached = carry
            return reached & (cur != ts.n_goals)

        cur, rew, _ = lax.while_loop(cond, body, (ts.current, jnp.zeros((), pre.dtype),
                                                  jnp.ones((), bool)))
        all_done = cur == ts.n_goals
        rew = bonus(unstable_penalty(rew, unstable), all_done, 1.0)
        return rew, unstable | all_done, ts.replace(current=cur)


BIDIRECTIONAL_WALKER = BiWalkTask("BidirectionalWalker-v0", (33, 1), 1000, head=2, tail=3)
