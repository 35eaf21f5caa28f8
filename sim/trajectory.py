"""Whole rollouts in evogym's units and point order, for tests, benchmarks and users."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import constants as C
from .build import _options, build
from .batching import false_like
from .dynamics import MODES, init, step
from .types import Model


@dataclasses.dataclass(frozen=True)
class Rollout:
    positions: np.ndarray    # (T+1, 2, n_points) float64 voxel units, evogym point order
    velocities: np.ndarray   # (T+1, 2, n_points) float64 voxel units per second
    unstable: np.ndarray     # (T,) bool; the rollout stops after the first unstable step
    overflow: bool           # a contact capacity was exceeded (results then not faithful)


def _scan(model: Model, actions, mode):
    def body(carry, a):
        state, dead = carry
        new, bad = step(model, state, a, mode)
        new = jax.tree.map(lambda x, y: jnp.where(dead, x, y), state, new)
        return (new, dead | bad), (new.snap_pos, new.snap_vel, bad & ~dead)

    s0 = init(model)
    # the carry starts batched (see false_like): s0 is, and so is this flag
    (last, _), (P, V, bad) = lax.scan(body, (s0, false_like(s0.pos)), actions)
    return (jnp.concatenate([s0.snap_pos[None], P]), jnp.concatenate([s0.snap_vel[None], V]),
            bad, last.overflow)


@functools.lru_cache(maxsize=None)
def _program(mode: str, on_lattice: bool, many: bool):
    """The jitted rollout of `mode` (vmapped over bodies if `many`), with the XLA options of
    `sim.compiler_options`: exact mode's, also for fast mode on the lattice engine."""
    fn = functools.partial(_scan, mode=mode)
    return jax.jit(jax.vmap(fn) if many else fn, compiler_options=_options(mode, on_lattice))


def pad_actions(model: Model, actions) -> np.ndarray:
    """(T, n_actuators) actions in evogym order -> (T, action_capacity), checked."""
    a = np.asarray(actions, dtype=np.float64)
    n = int(model.n_actuators)
    if a.ndim != 2 or a.shape[1] != n:
        raise ValueError(f"actions must have shape (T, {n}) for this body, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("actions contain NaN or inf")
    out = np.full((a.shape[0], model.action_capacity), 1.0)
    out[:, :n] = a
    return out


def _unpad(model: Model, P, V, bad, overflow) -> Rollout:
    keep = np.asarray(model.point_mask)
    T = len(bad)
    if bad.any():
        T = int(np.argmax(bad)) + 1
    # evogym's EvoSim reports voxel units: metres / 0.1 (a true division, as here)
    P = np.transpose(P[: T + 1][:, keep], (0, 2, 1)) / C.CELL
    V = np.transpose(V[: T + 1][:, keep], (0, 2, 1)) / C.CELL
    return Rollout(positions=P, velocities=V, unstable=np.asarray(bad[:T]), overflow=bool(overflow))


def rollout(world, body, robot_pos, actions, mode: str = "fast", connections=None) -> Rollout:
    """Simulate `body` at `robot_pos` in `world` under `actions` (T, n_actuators)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    model = build(world, body, robot_pos, connections, modes=(mode,))
    acts = pad_actions(model, actions)
    run = _program(mode, model.lattice is not None, False)
    return _unpad(model, *jax.device_get(run(model, jnp.asarray(acts))))


def rollout_many(world, bodies, robot_pos, actions, mode: str = "fast") -> list[Rollout]:
    """Many bodies of one world in one batched (vmapped) call; same results as `rollout`.

    `actions[i]` is (T, n_actuators of body i), the same T for every body.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if len(bodies) != len(actions):
        raise ValueError(f"got {len(bodies)} bodies but {len(actions)} action sequences")
    models = [build(world, b, robot_pos, modes=(mode,)) for b in bodies]
    acts = [pad_actions(m, a) for m, a in zip(models, actions)]
    if len({a.shape[0] for a in acts}) > 1:
        raise ValueError("every body needs the same number of steps")
    batch = jax.tree.map(lambda *x: jnp.stack(x), *models)
    if len({m.lattice is None for m in models}) > 1:
        raise ValueError("bodies with custom connections that leave the lattice engine cannot "
                         "share a batch with bodies on it")
    run = _program(mode, models[0].lattice is not None, True)
    out = jax.device_get(run(batch, jnp.asarray(np.stack(acts))))
    return [_unpad(m, *(o[i] for o in out)) for i, m in enumerate(models)]
