"""jaxvox: a JAX-native re-implementation of Evolution Gym 2.0.0.

    env = jaxvox.make("Walker-v0")
    params = env.params(body)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

    r = jaxvox.rollout("Walker-v0", body, actions)      # evogym-ordered observations, rewards

Double precision is enabled on import (through `sim`).
"""
import sim as _sim  # noqa: F401  (enables jax_enable_x64 before any array is built)

from . import tasks  # noqa: E402
from .env import Env, EnvParams, EnvState, make, stack_params  # noqa: E402
from .rollout import Rollout, rollout, rollouts  # noqa: E402
from .tasks import TASK_NAMES  # noqa: E402
from .wrappers import AutoReset, TimeLimit  # noqa: E402

__all__ = ["make", "Env", "EnvParams", "EnvState", "stack_params", "rollout", "rollouts",
           "Rollout", "TASK_NAMES", "tasks", "TimeLimit", "AutoReset"]

# gymnasium ids "jaxvox/<Task>" (jaxvox.gym_env; rendering imports nothing until used)
from .gym_env import register_envs as _register_envs  # noqa: E402

_register_envs()
