"""Functional (gymnax-style) env for the paper tasks.

    env = jaxvox.make("Walker-v0")                 # mode="fast" (default) or "exact"
    params = env.params(body)                      # padded per-body data (host side, once)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Shapes are fixed per task (capacities for a 5x5 body): `env.obs_size`, `env.action_size`;
`params.obs_mask` / `params.action_mask` mark the entries a given body has, and
`env.unpad_obs(obs, params)` gives evogym's observation vector exactly. Params of bodies of one
task stack into a batch with `jax.tree.map(lambda *x: jnp.stack(x), *params_list)`; a new body
never retraces. Nothing here jits: jit / vmap at the top. Exact mode is bit-identical to
evogym on an x86-64 CPU when jitted with `compiler_options=sim.EXACT_COMPILER_OPTIONS`.

The env itself never truncates (evogym's envs return truncated=False); `TimeLimit` and
`AutoReset` (`jaxvox.wrappers`) add gymnasium's time limit and automatic resets.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import sim
import sim.shard
from sim import precision as P
from jaxvox.envs import tasks as T
from jaxvox.envs.tasks.base import Ctx
from jaxvox.envs.tasks.common import VOXEL, Consts
from sim import constants as C



@struct.dataclass
class EnvParams:
    model: sim.Model           # padded simulator model of this body in the task's world
    consts: Consts             # runtime divisors (tenth, point counts)
    obs_mask: jax.Array        # (obs_size,) bool  entries present in evogym's observation
    action_mask: jax.Array     # (action_size,) bool  actuators of this body (evogym order first)
    task: Any                  # task parameters (BidirectionalWalker-v0: GoalParams), else None


@struct.dataclass
class EnvState:
    sim: sim.State             # simulator state; `sim.snap_pos` is what evogym's observation sees
    task: Any                  # task episode state (BidirectionalWalker-v0: GoalState), else None


@dataclasses.dataclass(frozen=True)
class Env:
    task: T.Task
    mode: str = "fast"
    precision: str = "float64"     # fast mode's precision (sim.precision; exact: float64 only)

    def __post_init__(self):
        if self.mode not in sim.MODES:
            raise ValueError(f"mode must be one of {sim.MODES}, got {self.mode!r}")
        sim.check_precision(self.precision, self.mode, self.task.world)

    # --- static facts ---------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.task.name

    @property
    def max_episode_steps(self) -> int:
        return self.task.max_episode_steps

    @property
    def robot_point_capacity(self) -> int:
        return sim.robot_capacities(C.ROBOT_SIZE)[0]

    @property
    def obs_size(self) -> int:
        return self.task.obs_size(self.robot_point_capacity)

    @property
    def action_size(self) -> int:
        return C.ROBOT_SIZE[0] * C.ROBOT_SIZE[1]

    @property
    def compiler_options(self) -> dict | None:
        """XLA options for jitting a program that steps this env (`sim.compiler_options`)."""
        return sim.compiler_options(self.mode, self.task.world)

    # --- per body ---------------------------------------------------------------------------
    def params(self, body, connections=None, goals=None, modes=None, **episode) -> EnvParams:
        """Padded params of `body` ((h, w) ints, row 0 = top, h, w <= 5).

        `modes`: the modes its model can be stepped in (`sim.build`; None: the env's own),
        e.g. `sim.MODES` to replay an exact env's task layer on fast mode's physics.

        `goals` (BidirectionalWalker-v0 only): goal x's (grid cells) that every reset then uses
        instead of drawing new ones, e.g. the list evogym drew, to replay an evogym episode.
        `episode`: other randomised episode data to replay instead of drawing it at reset
        (Catcher-v0: `offset=(dx, dy)`, evogym's package and peg offset).
        """
        model = sim.build(self.task.world, body, self.task.robot_pos, connections, C.ROBOT_SIZE,
                          precision=self.precision, modes=modes or (self.mode,))
        R = model.robot_point_capacity
        assert R == self.robot_point_capacity and model.action_capacity == self.action_size
        n = int(model.n_robot_points)
        N = model.pos0.shape[0]
        f, i = (jnp.float32, jnp.int32) if self.precision == "float32" else (None, jnp.int64)
        consts = Consts(
            tenth=jnp.full((N, 2), VOXEL * P.length_scale(model), f),   # 1.0 in voxels
            n_robot=jnp.full((2,), float(n), f),
            n_objects=jnp.asarray([[float(c)] * 2 for _, _, c in model.objects],
                                  f).reshape(-1, 2),
            zero=jnp.zeros((), i))
        return EnvParams(
            model=model, consts=consts,
            obs_mask=jnp.asarray(self.task.obs_mask(R, n)),
            action_mask=jnp.arange(self.action_size) < int(model.n_actuators),
            task=self.task.task_params(goals, **episode))

    def unpad_obs(self, obs, params: EnvParams) -> np.ndarray:
        """evogym's observation vector (evogym order, length obs_dim of the body) from `obs`.

        Works on a single obs (obs_size,) or any leading batch/time axes sharing one `params`.
        """
        obs = np.asarray(obs)
        return obs[..., np.asarray(params.obs_mask)]

    def pad_action(self, action, params: EnvParams) -> np.ndarray:
        """(n_actuators,) evogym action -> (action_size,) padded with 1.0 (ignored)."""
        dt = np.float32 if self.precision == "float32" else np.float64
        a = np.asarray(action, dtype=dt)
        n = int(np.asarray(params.action_mask).sum())
        if a.shape[-1] != n:
            raise ValueError(f"this body has {n} actuators, got an action of shape {a.shape}")
        out = np.ones(a.shape[:-1] + (self.action_size,), dt)
        out[..., :n] = a
        return out

    # --- the functional API ----------------------------------------------------------------
    def _ctx(self, params: EnvParams, tstate=None) -> Ctx:
        # the task layer is cheap: keep its products unfused in both modes, so that only the
        # physics differs between fast and exact (the orientation at rest, for one, jumps by
        # ~1e-4 when a rounding pushes a cosine past 1)
        return Ctx(model=self.model(params, tstate), consts=params.consts, task=params.task,
                   zero=params.consts.zero, exact=self.mode == "exact",
                   unit=P.VOXELS_PER_METRE if self.precision == "float32" else 1.0)

    def model(self, params: EnvParams, tstate=None) -> sim.Model:
        """The simulator model of an episode (objects some tasks place at reset, e.g. Catcher-v0)."""
        return self.task.episode_model(params.model, tstate)

    def reset(self, key: jax.Array, params: EnvParams):
        """(obs, state) at t = 0 (evogym's `reset()`); the key draws the episode's goals."""
        ts = self.task.init_state(key, params.task)
        st = sim.init(self.model(params, ts))
        obs = self.task.observe(self._ctx(params, ts), st.snap_pos, st.snap_vel, ts)
        return obs, EnvState(sim=st, task=ts)

    def transition(self, params: EnvParams, tstate, pre_pos, post_pos, post_vel, unstable):
        """The task layer alone: (obs, reward, terminated, tstate) from the snapshots before and
        after one step (evogym's `step` after `EvoGymBase.step` returned `unstable`)."""
        ctx = self._ctx(params, tstate)
        obs = self.task.observe(ctx, post_pos, post_vel, tstate)
        reward, terminated, tstate = self.task.reward(ctx, pre_pos, post_pos, unstable, tstate)
        return obs, reward, terminated, tstate

    def step(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
        """One env step -> (obs, state, reward, terminated, truncated=False, info).

        `action` is (action_size,), evogym's action order first; padding is ignored.
        `info["unstable"]`: evogym's self-collision instability (reward -3, terminated).
        """
        del key                       # the step is deterministic
        pre = state.sim.snap_pos
        st, unstable = sim.step(self.model(params, state.task), state.sim, action, self.mode)
        obs, reward, terminated, ts = self.transition(params, state.task, pre, st.snap_pos,
                                                      st.snap_vel, unstable)
        info = {"unstable": unstable, "overflow": st.overflow}
        return obs, EnvState(sim=st, task=ts), reward, terminated, jnp.zeros((), bool), info


def make(name: str, mode: str = "fast", precision: str = "float64") -> Env:
    """The functional env of a paper task (`jaxvox.tasks.TASK_NAMES`), without time limit.
    `precision="float32"`: fast mode in float32 (sim.precision; runs without x64)."""
    return Env(T.get(name), mode, precision)


def stack_params(params_list) -> EnvParams:
    """Batch the params of several bodies of one task (leading axis = body)."""
    return jax.tree.map(lambda *x: sim.shard.stack_rows(x), *params_list)
