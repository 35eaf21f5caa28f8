"""sim: a JAX port of the Evolution Gym 2.0.0 voxel mass-spring simulator.

    model = sim.build("Walker-v0", body, (1, 1))     # host side, padded to the world's capacity
    state = sim.init(model)
    state, unstable = sim.step(model, state, action, mode="fast")   # pure; jit/vmap at the top
    r = sim.rollout("Walker-v0", body, (1, 1), actions, mode="exact")

Double precision is enabled on import.
"""
import jax as _jax

_jax.config.update("jax_enable_x64", True)

from .build import build, robot_capacities  # noqa: E402
from .trajectory import Rollout, pad_actions, rollout, rollout_many  # noqa: E402
from .dynamics import EXACT_COMPILER_OPTIONS, MODES, actuator_goals, init, step, substep  # noqa: E402
from .types import Model, State  # noqa: E402
from .world import World, WorldObject, full_connectivity, load_world, world_names  # noqa: E402

__all__ = ["build", "robot_capacities", "Rollout", "rollout", "rollout_many", "pad_actions", "init", "step",
           "substep", "actuator_goals", "EXACT_COMPILER_OPTIONS", "MODES", "Model", "State",
           "World", "WorldObject", "load_world", "world_names", "full_connectivity"]
