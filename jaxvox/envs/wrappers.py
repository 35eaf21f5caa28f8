"""Time limit and automatic reset, as wrappers around the functional env (gymnax style).

    env = AutoReset(TimeLimit(jaxvox.make("Walker-v0")))

`TimeLimit` counts steps and sets `truncated` at `max_episode_steps` (gymnasium's `TimeLimit`:
evogym registers 500 or 1000 steps per task). `AutoReset` starts a new episode (with a fresh
key, so BidirectionalWalker-v0 draws new goals) whenever an episode ends; the step's own final
observation is kept in `info["final_obs"]`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


class Wrapper:
    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):              # params, obs_size, unpad_obs, task, ...
        return getattr(self.env, name)


@struct.dataclass
class TimeLimitState:
    env_state: object
    steps: jax.Array          # () int32 steps taken in this episode


class TimeLimit(Wrapper):
    def __init__(self, env, max_episode_steps: int | None = None):
        super().__init__(env)
        self.max_episode_steps = int(env.max_episode_steps if max_episode_steps is None
                                     else max_episode_steps)

    def reset(self, key, params):
        obs, st = self.env.reset(key, params)
        return obs, TimeLimitState(st, jnp.zeros((), jnp.int32))

    def step(self, key, state, action, params):
        obs, st, reward, terminated, truncated, info = self.env.step(key, state.env_state,
                                                                     action, params)
        steps = state.steps + 1
        truncated = truncated | (steps >= self.max_episode_steps)
        return obs, TimeLimitState(st, steps), reward, terminated, truncated, info


class AutoReset(Wrapper):
    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        k_step, k_reset = jax.random.split(key)
        obs, st, reward, terminated, truncated, info = self.env.step(k_step, state, action, params)
        done = terminated | truncated
        obs_r, st_r = self.env.reset(k_reset, params)
        st = jax.tree.map(lambda a, b: jnp.where(done, a, b), st_r, st)
        info = dict(info, final_obs=obs)
        obs = jnp.where(done, obs_r, obs)
        return obs, st, reward, terminated, truncated, info
