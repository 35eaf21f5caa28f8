"""sim: a JAX port of the Evolution Gym 2.0.0 voxel mass-spring simulator."""
import jax as _jax

_jax.config.update("jax_enable_x64", True)
