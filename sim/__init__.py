"""sim: a JAX port of the Evolution Gym 2.0.0 voxel mass-spring simulator.

    model = sim.build("Walker-v0", body, (1, 1))     # host side, padded to the world's capacity
    state = sim.init(model)
    state, unstable = sim.step(model, state, action, mode="fast")   # pure; jit/vmap at the top
    r = sim.rollout("Walker-v0", body, (1, 1), actions, mode="exact")
    jax.jit(f, compiler_options=sim.compiler_options("fast", "Walker-v0"))   # XLA options of a
    #                                      program that steps the world (exact mode needs them)

The simulator computes in float64: call `sim.enable_x64()` (or
`jax.config.update("jax_enable_x64", True)`) first; `sim.build` raises `sim.X64Error` otherwise.
Fast mode also runs in float32, without x64, in voxel units: `sim.build(..., precision=
"float32")` (`sim.precision`; docs/engine.md, "float32").
"""
from .build import build, check_precision, compiler_options, on_lattice, robot_capacities
from .dynamics import EXACT_COMPILER_OPTIONS, MODES, actuator_goals, init, step, substep
from .trajectory import Rollout, pad_actions, rollout, rollout_many
from .types import Model, State
from .world import World, WorldObject, full_connectivity, load_world, world_names
from .precision import PRECISIONS, PrecisionError
from .x64 import X64Error, enable_x64, require_x64

__all__ = ["build", "compiler_options", "on_lattice", "robot_capacities", "Rollout", "rollout", "rollout_many", "pad_actions", "init", "step",
           "substep", "actuator_goals", "EXACT_COMPILER_OPTIONS", "MODES", "Model", "State",
           "World", "WorldObject", "load_world", "world_names", "full_connectivity", "X64Error",
           "enable_x64", "require_x64", "PRECISIONS", "PrecisionError", "check_precision"]
