"""jaxvox: a JAX-native re-implementation of Evolution Gym 2.0.0.

    jax.config.update("jax_enable_x64", True)          # the simulator computes in float64
    env = jaxvox.make("Walker-v0")
    params = env.params(body)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

    r = jaxvox.rollout("Walker-v0", body, actions)      # evogym-ordered observations, rewards

Layers, each importing only from those before it: `sim` (the simulator), `jaxvox.envs`
(tasks, env, wrappers, rollouts, gymnasium front ends, drawing), `jaxvox.rl` (policy, PPO),
`jaxvox.codesign` (GA, inheritance, training a generation, run folders), `jaxvox.viz`
(replays, plots), then the command-line modules (`jaxvox.evolve`, `experiment`, `analysis`,
`report`, `render`, `plot`). Importing jaxvox registers the `jaxvox/<Task>` gymnasium ids.
"""
from jaxvox.envs import gym_env, tasks
from jaxvox.envs.env import Env, EnvParams, EnvState, make, stack_params
from jaxvox.envs.rollout import Rollout, rollout, rollouts
from jaxvox.envs.tasks import TASK_NAMES
from jaxvox.envs.wrappers import AutoReset, TimeLimit

__all__ = ["make", "Env", "EnvParams", "EnvState", "stack_params", "rollout", "rollouts",
           "Rollout", "TASK_NAMES", "tasks", "gym_env", "TimeLimit", "AutoReset"]

gym_env.register_envs()
