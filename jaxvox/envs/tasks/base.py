"""The task interface: what a task adds on top of the simulator (docs/tasks.md).

A task is a frozen (hashable, static) description plus three pure functions over padded
arrays:

* `init_state(key, tparams) -> tstate` at reset (task-specific episode data, e.g. goals);
* `observe(ctx, pos, vel, tstate) -> obs` from the post-step snapshot, padded to
  `obs_size(R)`: `head` values, then the robot's relative positions (R x's, R y's), then `tail`
  values, so that dropping the padded points gives evogym's vector in evogym's order;
* `reward(ctx, pre, post, unstable, tstate) -> (reward, terminated, tstate)` from the snapshots
  before and after the step (after an unstable step they are equal: evogym's repeated
  snapshot), including the -3 and termination on instability and the success bonus.

`ctx` (`Ctx`) bundles what the functions need of the env params: the model, the runtime
constants and the task's own parameters.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import sim

from . import common as cm


@struct.dataclass
class Ctx:
    model: sim.Model
    consts: cm.Consts
    task: Any                  # the task's own params pytree (None for most tasks)
    zero: Any = None           # () int64 runtime zero for `common.mul` (None: plain products)
    exact: bool = struct.field(pytree_node=False, default=False)   # glibc's acos (exact mode)
    unit: float = struct.field(pytree_node=False, default=1.0)     # length units per metre of
    #                              the model (sim.precision.length_scale: 10 for float32's voxels)


@dataclasses.dataclass(frozen=True)
class Task:
    name: str                          # gym id, also the shipped world's name
    robot_pos: tuple                   # (x, y) grid cell of the robot's bottom-left corner
    max_episode_steps: int
    head: int                          # values before the relative positions
    tail: int                          # values after them

    # --- sizes ----------------------------------------------------------------------------
    def obs_size(self, robot_points: int) -> int:
        return self.head + 2 * robot_points + self.tail

    @property
    def world(self):
        """What `sim.build` builds: the shipped world of this task's name."""
        return self.name

    def obs_mask(self, robot_points: int, n: int) -> np.ndarray:
        """(obs_size,) bool: True at the entries evogym's observation has."""
        pts = np.arange(robot_points) < n
        return np.concatenate([np.ones(self.head, bool), pts, pts, np.ones(self.tail, bool)])

    def evogym_obs_dim(self, n: int) -> int:
        return self.head + 2 * n + self.tail

    # --- per-body and per-episode data ------------------------------------------------------
    def task_params(self, goals=None, **episode):
        if goals is not None:
            raise ValueError(f"{self.name} has no goals")
        if episode:
            raise ValueError(f"{self.name} takes no episode parameters, got {sorted(episode)}")
        return None

    def init_state(self, key: jax.Array, tparams):
        return None

    # --- evogym's quantities -----------------------------------------------------------------
    @staticmethod
    def robot(ctx: Ctx, x: jax.Array) -> jax.Array:
        return x[: ctx.model.robot_point_capacity]

    @staticmethod
    def object_slice(ctx: Ctx, name: str):
        for k, (o, start, count) in enumerate(ctx.model.objects):
            if o == name:
                return k, start, count
        raise KeyError(name)

    def robot_com(self, ctx: Ctx, pos: jax.Array) -> jax.Array:
        """`np.mean(object_pos_at_time(t, 'robot'), 1)`: mean of the (p/0.1)*0.1 points."""
        q = cm.round_trip(self.robot(ctx, pos), self.robot(ctx, ctx.consts.tenth), ctx.zero)
        return cm.seq_mean(q, ctx.consts.n_robot, ctx.model.n_robot_points)

    def walk_reward(self, ctx: Ctx, pre, post, unstable, goal_x, goal_bonus):
        """The walking tasks' reward: forward progress `com_x(post) - com_x(pre)`, -3 when
        unstable, and with a finish line (`goal_x` cells, None: none) `+goal_bonus` and the
        end once `com_x(post)` passes it: `(reward, done, com(post))`."""
        c1, c2 = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        r, done = unstable_penalty(c2[0] - c1[0], unstable), unstable
        if goal_x is not None:
            win = c2[0] > goal_x * cm.VOXEL
            r, done = bonus(r, win, goal_bonus), done | win
        return r, done, c2

    def object_com(self, ctx: Ctx, x: jax.Array, name: str) -> jax.Array:
        """`np.mean(object_{pos,vel}_at_time(t, name), 1)` of a non-robot object."""
        k, s, c = self.object_slice(ctx, name)
        q = cm.round_trip(x[s:s + c], ctx.consts.tenth[s:s + c], ctx.zero)
        return cm.seq_mean(q, ctx.consts.n_objects[k])

    def robot_vox(self, ctx: Ctx, x: jax.Array) -> jax.Array:
        return cm.to_voxels(self.robot(ctx, x), self.robot(ctx, ctx.consts.tenth))

    def vel_com_obs(self, ctx: Ctx, vel: jax.Array) -> jax.Array:
        return cm.vel_com(self.robot_vox(ctx, vel), ctx.consts.n_robot, ctx.model.n_robot_points)

    def rel_pos_obs(self, ctx: Ctx, pos: jax.Array) -> jax.Array:
        return cm.relative_pos(self.robot_vox(ctx, pos), ctx.consts.n_robot,
                               ctx.model.n_robot_points)

    def ort_obs(self, ctx: Ctx, pos: jax.Array) -> jax.Array:
        return cm.orientation(self.robot(ctx, pos), self.robot(ctx, ctx.model.pos0),
                              ctx.consts.n_robot, ctx.model.n_robot_points, ctx.zero,
                              acos=cm.glibc_acos if ctx.exact else jnp.arccos,
                              tiny=cm.ORIENT_TINY * ctx.unit ** 2)[None]

    # --- other objects (packages, beams, terrain) ------------------------------------------------
    def object_vox(self, ctx: Ctx, x: jax.Array, name: str) -> jax.Array:
        """`EvoSim.object_{pos,vel}_at_time(t, name)`: the object's points in voxel units."""
        _, s, c = self.object_slice(ctx, name)
        return cm.to_voxels(x[s:s + c], ctx.consts.tenth[s:s + c])

    def object_vel_com_obs(self, ctx: Ctx, vel: jax.Array, name: str) -> jax.Array:
        """`get_vel_com_obs(name)` of a non-robot object: `mean(v / 0.1) * 0.1`, (2,)."""
        k, _, _ = self.object_slice(ctx, name)
        return cm.vel_com(self.object_vox(ctx, vel, name), ctx.consts.n_objects[k])

    def object_ort_obs(self, ctx: Ctx, pos: jax.Array, name: str) -> jax.Array:
        """`get_ort_obs(name)` of a non-robot object, (1,)."""
        k, s, c = self.object_slice(ctx, name)
        return cm.orientation(pos[s:s + c], ctx.model.pos0[s:s + c], ctx.consts.n_objects[k],
                              c, ctx.zero, acos=cm.glibc_acos if ctx.exact else jnp.arccos,
                              tiny=cm.ORIENT_TINY * ctx.unit ** 2)[None]

    def terrain_vox(self, ctx: Ctx, pos: jax.Array, names) -> jax.Array:
        """The points of the objects `names`, voxel units, concatenated in list order."""
        return jnp.concatenate([self.object_vox(ctx, pos, n) for n in names])

    def floor_obs(self, ctx: Ctx, pos: jax.Array, names, sight_dist: int) -> jax.Array:
        """`get_floor_obs('robot', names, sight_dist)`, (2 sd + 1,)."""
        return cm.floor_obs(self.robot_vox(ctx, pos), ctx.consts.n_robot,
                            ctx.model.n_robot_points, self.terrain_vox(ctx, pos, names),
                            sight_dist)

    def ceil_obs(self, ctx: Ctx, pos: jax.Array, names, sight_dist: int) -> jax.Array:
        """`get_ceil_obs('robot', names, sight_dist)`, (2 sd + 1,)."""
        return cm.ceil_obs(self.robot_vox(ctx, pos), ctx.consts.n_robot,
                           ctx.model.n_robot_points, self.terrain_vox(ctx, pos, names),
                           sight_dist)

    def episode_model(self, model: sim.Model, tstate) -> sim.Model:
        """The simulator model of this episode (tasks that move objects at reset override it)."""
        return model

    # --- to be provided by each task ----------------------------------------------------------
    def observe(self, ctx: Ctx, pos, vel, tstate) -> jax.Array:
        raise NotImplementedError

    def reward(self, ctx: Ctx, pre, post, unstable, tstate):
        raise NotImplementedError


def mul(ctx: Ctx, a, b):
    """A product that feeds a sum (never contracted into an FMA)."""
    return cm.mul(a, b, ctx.zero)


def unstable_penalty(reward, unstable):
    """`if done: reward -= 3.0` (docs/physics.md §3.1)."""
    return jnp.where(unstable, reward - 3.0, reward)


def bonus(reward, cond, value):
    """`if cond: done = True; reward += value`."""
    return jnp.where(cond, reward + value, reward)
