"""Whole task episodes under given actions, in evogym's terms (tests, benchmarks, users).

    r = jaxvox.rollout("Walker-v0", body, actions)            # actions (T, n_actuators)
    r.observations   # (T'+1, obs_dim) evogym order, reset observation first
    r.rewards, r.terminated, r.unstable                       # (T',)

The episode stops after the first terminated step (T' <= T); no time limit is applied.
`rollouts` runs several bodies of one task in one vmapped program.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sim.batching import batched_like, false_like

from jaxvox.envs.env import Env, EnvParams, make, stack_params


@dataclasses.dataclass(frozen=True)
class Rollout:
    observations: np.ndarray   # (T'+1, obs_dim) evogym's observation vectors (env's float)
    rewards: np.ndarray        # (T',) (env's float)
    terminated: np.ndarray     # (T',) bool; only the last entry can be True
    unstable: np.ndarray       # (T',) bool evogym's instability flag per step
    goals: np.ndarray | None   # BidirectionalWalker-v0: the episode's goal x's, else None
    overflow: bool             # a simulator contact capacity was exceeded (not faithful then)


def _episode(env: Env, params: EnvParams, key, actions):
    k_reset, k_step = jax.random.split(key)
    obs0, s0 = env.reset(k_reset, params)

    def body(carry, a):
        st, dead = carry
        obs, new, r, term, _, info = env.step(k_step, st, a, params)
        new = jax.tree.map(lambda x, y: jnp.where(dead, x, y), st, new)
        return (new, dead | term), (obs, r, term, info["unstable"])

    no = false_like(s0.sim.pos)                   # the carry starts batched (see false_like)
    (last, _), (obs, rew, term, bad) = lax.scan(body, (batched_like(s0, no), no), actions)
    return jnp.concatenate([obs0[None], obs]), rew, term, bad, last.sim.overflow, s0.task


@functools.lru_cache(maxsize=None)
def _compiled(env: Env, batched: bool):
    fn = functools.partial(_episode, env)
    if batched:
        fn = jax.vmap(fn)
    return jax.jit(fn, compiler_options=env.compiler_options)


def _finish(env: Env, params: EnvParams, out) -> Rollout:
    obs, rew, term, bad, overflow, ts = out
    T = len(rew)
    if term.any():
        T = int(np.argmax(term)) + 1
    goals = None
    if ts is not None and hasattr(ts, "goals"):
        goals = np.asarray(ts.goals)[: int(ts.n_goals)]
    return Rollout(observations=env.unpad_obs(obs[: T + 1], params), rewards=rew[:T],
                   terminated=term[:T], unstable=bad[:T], goals=goals, overflow=bool(overflow))


def _inputs(env: Env, body, actions, goals, connections, episode=None):
    params = env.params(body, connections, goals, **(episode or {}))
    acts = np.asarray(actions, dtype=np.float64)      # pad_action gives the env's precision
    if acts.ndim != 2 or not np.all(np.isfinite(acts)):
        raise ValueError(f"actions must be a finite (T, n_actuators) array, got {acts.shape}")
    return params, env.pad_action(acts, params)


def rollout(task: str, body, actions, mode: str = "fast", goals=None, key=None,
            connections=None, episode=None, precision: str = "float64") -> Rollout:
    """One episode of `task` for `body` under `actions` (T, n_actuators), evogym order.

    `goals` (BidirectionalWalker-v0): replay these goal x's, else they are drawn from `key`
    (default PRNGKey(0)). `episode`: other episode data to replay (`Env.params` keywords, e.g.
    Catcher-v0's `{"offset": (dx, dy)}`). Exact mode is bit-identical to evogym on an x86-64
    CPU (slow). `precision="float32"`: fast mode in float32 (sim.precision).
    """
    env = make(task, mode, precision)
    params, acts = _inputs(env, body, actions, goals, connections, episode)
    key = jax.random.PRNGKey(0) if key is None else key
    out = jax.device_get(_compiled(env, False)(params, key, jnp.asarray(acts)))
    return _finish(env, params, out)


def rollouts(task: str, bodies, actions, mode: str = "fast", goals=None, keys=None,
             connections=None, episodes=None, precision: str = "float64") -> list[Rollout]:
    """`rollout` for several bodies of one task at once (one vmapped, jitted program).

    `actions`: one (T, n_actuators_i) array per body, the same T for all. `goals`, `keys`,
    `connections` and `episodes`: None or one entry per body.
    """
    env = make(task, mode, precision)
    B = len(bodies)
    goals = [None] * B if goals is None else list(goals)
    connections = [None] * B if connections is None else list(connections)
    episodes = [None] * B if episodes is None else list(episodes)
    ins = [_inputs(env, b, a, g, c, e)
           for b, a, g, c, e in zip(bodies, actions, goals, connections, episodes)]
    if len({a.shape[0] for _, a in ins}) != 1:
        raise ValueError("all bodies need the same number of steps")
    plist = [p for p, _ in ins]
    params = stack_params(plist)
    acts = jnp.asarray(np.stack([a for _, a in ins]))
    keys = (jax.random.split(jax.random.PRNGKey(0), B) if keys is None else jnp.stack(keys))
    out = jax.device_get(_compiled(env, True)(params, keys, acts))
    return [_finish(env, p, jax.tree.map(lambda x: x[i], out)) for i, p in enumerate(plist)]
