"""Gymnasium front ends of the functional env: `jaxvox/<Task>` ids and a batched `VectorEnv`.

    import gymnasium, jaxvox                      # importing jaxvox registers the ids
    env = gymnasium.make("jaxvox/Walker-v0", body=body, connections=None, render_mode=None)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    venv = gymnasium.make_vec("jaxvox/Walker-v0", num_envs=64, body=body)   # copies of one body
    venv = jaxvox.gym_env.JaxvoxVectorEnv("Walker-v0", bodies=[b1, b2, b3], padded=True)

evogym's spaces, clipping, seeds, rendering and the vector env's modes: docs/gymnasium.md.
"""
from __future__ import annotations

import collections
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

import sim
from sim import precision as P
from jaxvox.envs import draw
from jaxvox.envs import tasks as _tasks
from jaxvox.envs.env import make, stack_params

ACTION_LOW, ACTION_HIGH = 0.6, 1.6       # evogym's action bounds (it clips to them)
OBS_LOW, OBS_HIGH = -100.0, 100.0        # evogym's observation_space bounds
ID_PREFIX = "jaxvox/"

#: Number of times each cached function was traced, keyed (task, mode, name).
TRACE_COUNTS: collections.Counter = collections.Counter()
_CACHE: dict = {}


def _jit(fn, env):
    return jax.jit(fn, compiler_options=env.compiler_options)


def _counted(name, task, mode, fn):
    def wrapped(*args):
        TRACE_COUNTS[(task, mode, name)] += 1
        return fn(*args)
    return wrapped


def _keyed_reset(env):
    """reset(key, params) -> (next key, obs, state): the env's reset on a split of `key`."""
    def reset(key, params):
        key, sub = jax.random.split(key)
        obs, st = env.reset(sub, params)
        return key, obs, st
    return reset


def _tag(mode: str, precision: str) -> str:
    """The cache's and TRACE_COUNTS' mode entry: the mode, with a float32 precision named."""
    return mode if precision == "float64" else f"{mode}/{precision}"


def _single_fns(task: str, mode: str, precision: str = "float64"):
    """jitted (reset, step) of one env, cached per (task, mode, precision)."""
    k = (task, _tag(mode, precision), "single")
    if k not in _CACHE:
        env = make(task, mode, precision)
        mode = _tag(mode, precision)

        reset = _keyed_reset(env)

        def step(state, action, params):
            obs, st, r, term, _, info = env.step(jax.random.PRNGKey(0), state, action, params)
            return obs, st, r, term, info["unstable"], info["overflow"]

        _CACHE[k] = (_jit(_counted("reset", task, mode, reset), env),
                     _jit(_counted("step", task, mode, step), env))
    return _CACHE[k]


def _vector_fns(task: str, mode: str, autoreset: AutoresetMode, precision: str = "float64"):
    """jitted batched (reset, step) with time limit and autoreset, cached per (task, mode,
    precision)."""
    k = (task, _tag(mode, precision), "vector", autoreset)
    if k not in _CACHE:
        env = make(task, mode, precision)
        mode = _tag(mode, precision)

        reset_one = _keyed_reset(env)

        def step_one(key, state, steps, action, params, needs_reset, max_steps):
            obs_s, st_s, r, term, _, info = env.step(jax.random.PRNGKey(0), state, action,
                                                     params)
            steps_s = steps + 1
            trunc = steps_s >= max_steps                  # gymnasium's TimeLimit
            key_r, obs_r, st_r = reset_one(key, params)
            if autoreset == AutoresetMode.NEXT_STEP:
                # the step after an episode's last one resets that env and ignores its action
                sel = lambda a, b: jnp.where(needs_reset, a, b)      # noqa: E731
                st = jax.tree.map(sel, st_r, st_s)
                return (sel(key_r, key), st, sel(0, steps_s), sel(obs_r, obs_s),
                        sel(0.0, r), sel(False, term), sel(False, trunc),
                        sel(False, info["unstable"]), info["overflow"] & ~needs_reset, obs_s)
            done = term | trunc                                       # SAME_STEP
            sel = lambda a, b: jnp.where(done, a, b)                  # noqa: E731
            st = jax.tree.map(sel, st_r, st_s)
            return (sel(key_r, key), st, sel(0, steps_s), sel(obs_r, obs_s), r, term, trunc,
                    info["unstable"], info["overflow"], obs_s)

        reset = jax.vmap(reset_one)
        step = jax.vmap(step_one, in_axes=(0, 0, 0, 0, 0, 0, None))
        _CACHE[k] = (_jit(_counted("vreset", task, mode, reset), env),
                     _jit(_counted(f"vstep-{autoreset.value}", task, mode, step), env))
    return _CACHE[k]


def _host_action(action, n: int, pad: int | None = None, dtype=np.float64) -> np.ndarray:
    """evogym's `np.clip(a, 0.6, 1.6)` (and `a[|a| < 1e-8] = 0`), padded with 1.0 to `pad`,
    as `dtype` (the env's precision)."""
    a = np.array(action, dtype=dtype)
    if a.shape[-1:] != (n,):
        raise ValueError(f"expected actions of length {n}, got shape {a.shape}")
    a = np.clip(a, ACTION_LOW, ACTION_HIGH)
    a[np.abs(a) < 1e-8] = 0
    if pad is None or pad == n:
        return a
    out = np.ones(a.shape[:-1] + (pad,), dtype)
    out[..., :n] = a
    return out


def _seed_key(seed) -> jax.Array:
    return jax.random.PRNGKey(int(seed) % (2 ** 63))


class JaxvoxEnv(gymnasium.Env):
    """evogym's task env `task` for one body, on the jitted functional env (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str = "Walker-v0", body=None, connections=None,
                 render_mode: str | None = None, render_options: dict | None = None,
                 mode: str = "fast", goals=None, precision: str = "float64"):
        if precision == "float64":
            sim.enable_x64()                       # a gymnasium entry point: evogym's float64
        if body is None:
            raise ValueError("body is required: an (h, w) voxel matrix, h, w <= 5")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.task_name = task
        self.mode, self.precision = mode, precision
        self.functional = make(task, mode, precision)
        self._dtype = np.dtype(precision)
        self.body = np.asarray(body)
        self.connections = connections
        self.params = self.functional.params(body, connections, goals)
        self.n_robot_points = int(self.params.model.n_robot_points)
        self.n_actuators = int(np.asarray(self.params.action_mask).sum())
        self._obs_mask = np.asarray(self.params.obs_mask)
        obs_dim = self.functional.task.evogym_obs_dim(self.n_robot_points)
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, (obs_dim,), self._dtype)
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, (self.n_actuators,),
                                       self._dtype)
        self.render_mode = render_mode
        self.render_options = dict(render_options or {})
        self._reset_fn, self._step_fn = _single_fns(task, mode, precision)
        self._key = None
        self.state = None
        self._layout = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = _seed_key(seed)
        elif self._key is None:
            self._key = _seed_key(self.np_random.integers(2 ** 63))
        self._key, obs, self.state = self._reset_fn(self._key, self.params)
        return self._obs_mask_apply(obs), {}

    def _obs_mask_apply(self, obs) -> np.ndarray:
        return np.asarray(obs)[self._obs_mask]

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        a = _host_action(action, self.n_actuators, self.functional.action_size, self._dtype)
        obs, self.state, r, term, bad, over = self._step_fn(self.state, a, self.params)
        obs, r, term, bad, over = jax.device_get((obs, r, term, bad, over))
        info = {"unstable": bool(bad), "overflow": bool(over)}
        return self._obs_mask_apply(obs), float(r), bool(term), False, info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode "
                                  "(gymnasium.make(..., render_mode='rgb_array'))")
            return None
        if self._layout is None:
            self._layout = draw.layout(self.task_name, self.body, self.connections)
        pos = (self.params.model.pos0 if self.state is None else self.state.sim.snap_pos)
        pos = P.metres(self.params.model, np.asarray(pos, np.float64))   # float32: voxels
        return draw.render_frame(self._layout, pos, **self.render_options)


class JaxvoxVectorEnv(VectorEnv):
    """`num_envs` envs of one task stepped in one batched jitted call (module docstring).

    Give `bodies` (one per env, with `connections` a matching list or None) or `body` (copied
    `num_envs` times). `max_episode_steps` defaults to evogym's.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, task: str = "Walker-v0", num_envs: int | None = None, body=None,
                 bodies=None, connections=None, max_episode_steps: int | None = None,
                 mode: str = "fast", autoreset_mode=AutoresetMode.NEXT_STEP,
                 padded: bool = False, render_mode: str | None = None,
                 render_options: dict | None = None, goals=None, precision: str = "float64"):
        if precision == "float64":
            sim.enable_x64()                       # a gymnasium entry point: evogym's float64
        if (body is None) == (bodies is None):
            raise ValueError("give exactly one of body (copied num_envs times) or bodies")
        if bodies is None:
            bodies = [body] * (1 if num_envs is None else int(num_envs))
            connections = [connections] * len(bodies)
        else:
            bodies = list(bodies)
            if num_envs is not None and int(num_envs) != len(bodies):
                raise ValueError(f"num_envs={num_envs} but {len(bodies)} bodies")
            connections = [None] * len(bodies) if connections is None else list(connections)
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode == AutoresetMode.DISABLED:
            raise ValueError("autoreset_mode DISABLED is not supported; use NEXT_STEP or SAME_STEP")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.metadata = dict(self.metadata, autoreset_mode=autoreset_mode)
        self.autoreset_mode = autoreset_mode
        self.task_name, self.mode, self.precision = task, mode, precision
        self.functional = make(task, mode, precision)
        self._dtype = dt = np.dtype(precision)
        self.num_envs = len(bodies)
        self.bodies, self.connections = bodies, connections
        plist = [self.functional.params(b, c, goals) for b, c in zip(bodies, connections)]
        self.params = jax.device_put(stack_params(plist))    # on the device once, not per step
        self.max_episode_steps = int(self.functional.max_episode_steps
                                     if max_episode_steps is None else max_episode_steps)
        self.obs_mask = np.asarray(self.params.obs_mask)          # (num_envs, obs_size)
        self.action_mask = np.asarray(self.params.action_mask)    # (num_envs, 25)
        n_pts = {int(p.model.n_robot_points) for p in plist}
        n_act = {int(np.asarray(p.action_mask).sum()) for p in plist}
        self.padded = bool(padded)
        if not self.padded and (len(n_pts) > 1 or len(n_act) > 1):
            raise ValueError("bodies with different point or actuator counts have different "
                             "evogym spaces: pass padded=True for the padded layout")
        if self.padded:
            obs_dim, self._n_act = self.functional.obs_size, self.functional.action_size
        else:
            obs_dim = self.functional.task.evogym_obs_dim(n_pts.pop())
            self._n_act = n_act.pop()
        self.single_observation_space = spaces.Box(OBS_LOW, OBS_HIGH, (obs_dim,), dt)
        self.single_action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, (self._n_act,), dt)
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, (self.num_envs, obs_dim), dt)
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, (self.num_envs, self._n_act),
                                       dt)
        self.render_mode = render_mode
        self.render_options = dict(render_options or {})
        self._reset_fn, self._step_fn = _vector_fns(task, mode, autoreset_mode, precision)
        self._keys = None
        self.state = None
        self._steps = None
        self._needs_reset = np.zeros(self.num_envs, bool)
        self._layouts = None

    def _out_obs(self, obs) -> np.ndarray:
        obs = np.asarray(obs)
        if self.padded:
            return obs
        return obs[self.obs_mask].reshape(self.num_envs, -1)    # masks select equal counts

    def reset(self, *, seed=None, options: dict | None = None):
        """`seed`: an int (env i gets seed + i, as gymnasium's vector envs), a list, or None."""
        if isinstance(seed, (list, tuple, np.ndarray)):
            seeds = [int(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
            super().reset(seed=seeds[0])
        else:
            super().reset(seed=seed)
            if seed is not None:
                seeds = [int(seed) + i for i in range(self.num_envs)]
            elif self._keys is None:
                seeds = [int(s) for s in self.np_random.integers(2 ** 63, size=self.num_envs)]
            else:
                seeds = None
        if seeds is not None:
            self._keys = jnp.stack([_seed_key(s) for s in seeds])
        self._keys, obs, self.state = self._reset_fn(self._keys, self.params)
        self._steps = jnp.zeros(self.num_envs, jnp.int32)
        self._needs_reset = np.zeros(self.num_envs, bool)
        return self._out_obs(obs), {}

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=self._dtype)
        if a.shape != (self.num_envs, self._n_act):
            raise ValueError(f"expected actions of shape {(self.num_envs, self._n_act)}, "
                             f"got {a.shape}")
        if self.padded:
            a = np.where(self.action_mask, _host_action(a, self._n_act, dtype=self._dtype),
                         1.0).astype(self._dtype)
        else:
            a = _host_action(a, self._n_act, self.functional.action_size, self._dtype)
        out = self._step_fn(self._keys, self.state, self._steps, a, self.params,
                            jnp.asarray(self._needs_reset), jnp.int32(self.max_episode_steps))
        self._keys, self.state, self._steps = out[:3]
        obs, r, term, trunc, bad, over, final = jax.device_get(out[3:])
        term, trunc = np.asarray(term, bool), np.asarray(trunc, bool)
        info: dict[str, Any] = {"unstable": np.asarray(bad, bool),
                                "overflow": np.asarray(over, bool)}
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = term | trunc
        else:
            done = term | trunc
            if done.any():
                info["final_obs"] = self._out_obs(final)
                info["_final_obs"] = done
        return (self._out_obs(obs), np.asarray(r, self._dtype), term, trunc, info)

    def render(self):
        """A tuple of (H, W, 3) uint8 images, one per env (None without a render_mode)."""
        if self.render_mode is None:
            return None
        if self._layouts is None:
            self._layouts = [draw.layout(self.task_name, b, c)
                             for b, c in zip(self.bodies, self.connections)]
        pos = np.asarray(self.params.model.pos0 if self.state is None
                         else self.state.sim.snap_pos, np.float64)
        pos = P.metres(self.params.model, pos)                            # float32: voxels
        return tuple(draw.render_frame(lay, p, **self.render_options)
                     for lay, p in zip(self._layouts, pos))


def register_envs() -> list[str]:
    """Register `jaxvox/<Task>` for every task (idempotent); returns the ids."""
    ids = []
    for name in _tasks.TASK_NAMES:
        env_id = ID_PREFIX + name
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="jaxvox.envs.gym_env:JaxvoxEnv",
                               vector_entry_point="jaxvox.envs.gym_env:JaxvoxVectorEnv",
                               max_episode_steps=_tasks.get(name).max_episode_steps,
                               kwargs={"task": name})
        ids.append(env_id)
    return ids


__all__ = ["JaxvoxEnv", "JaxvoxVectorEnv", "register_envs", "TRACE_COUNTS"]
