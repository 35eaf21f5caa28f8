"""Fast mode's lattice engine: the substep loop on the capacity lattice, batch on the minor axis.

    pos, vel, vel_true, unstable, overflow = lattice.advance(model, state, goals, n_sub)

`advance` reads and writes `State` in evogym's point order; inside, a batch of bodies is a set
of (..., B) arrays on the lattice of `lattice_build` and every spring, projection and corner
test is a static slice of it. Under `jax.vmap` the batch axis is folded into that minor axis
(`jax.custom_batching.custom_vmap`), also through nested vmaps. Contacts are per-env records,
resolved in passes whose shape depends on the backend (`SHAPES`: a CPU shape and an
accelerator shape without loops that wait on the data). The physics is evogym's
(docs/engine.md); only the summation order and tanh differ from exact mode.

The engine by stage, one module each, each importing only the ones below it:

    lattice            the driver: `advance`, the substep loop `_run`, the batching rule
    lattice_dynamics   springs, RK4, the edge and RIGID projections, one substep
    lattice_contacts   a substep's contact forces, the near lists of a block of substeps
    lattice_self       (A) self contacts, the instability test, the near lists' tests
    lattice_terrain    (B) points in terrain cells, (C) terrain vertices in cells
    lattice_narrow     evogym's resolve_point on records, record compaction and passes
    lattice_base       shared constants, length units, lattice corner and spring helpers
"""
from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from .lattice_base import NEAR_EVERY, Units, units
from .lattice_build import Lattice
from .lattice_contacts import _contacts, _self_near
from .lattice_dynamics import Slots, _rigid_tables, _substep
from .lattice_narrow import _take

# the public face (the stages' own functions are imported from their modules)
__all__ = ["SHAPES", "SHAPE_ENV", "Units", "units", "default_shape", "lattice_goals", "advance",
           "one_env", "contact_forces"]

# the program's two shapes (docs/engine.md, "On an accelerator"): the same physics and the same
# bits, one made for XLA's CPU backend, one for a GPU or TPU (no loop that waits on the data,
# no scatter, no gate that a large batch always opens)
SHAPES = ("cpu", "accelerator")
SHAPE_ENV = "JAXVOX_LATTICE_SHAPE"      # overrides the backend's shape, e.g. to read the
#                                        accelerator program on a CPU (benchmarks/gpu_shape.py)


def default_shape() -> str:
    """The shape for the default backend: "cpu" on a CPU, "accelerator" on a GPU or TPU, or
    `$JAXVOX_LATTICE_SHAPE`."""
    shape = os.environ.get(SHAPE_ENV) or ("cpu" if jax.default_backend() == "cpu"
                                          else "accelerator")
    if shape not in SHAPES:
        raise ValueError(f"${SHAPE_ENV} must be one of {SHAPES}, got {shape!r}")
    return shape


def _run(lat: Lattice, P, V, VT, goals, n_sub, shape):
    """The batched core: blocks P, V, VT (M, 2, B) of the moving points (`Lattice.block_point`),
    goals (6, H, W, B) -> new P, V, VT, unstable (B,), overflow (B,)."""
    accel = shape == "accelerator"
    H, W = lat.sel.shape[1:3]
    B = P.shape[-1]
    valid = lat.slot_mask
    to_lat = lambda A: jnp.where(valid, _take(A, lat.point_of_slot), 0.0)
    X, Y, VX, VY = to_lat(P[:, 0]), to_lat(P[:, 1]), to_lat(V[:, 0]), to_lat(V[:, 1])
    VTX, VTY = to_lat(VT[:, 0]), to_lat(VT[:, 1])
    carry = Slots(X, Y, VX, VY, VTX, VTY, jnp.zeros((B,), bool), jnp.zeros((B,), bool))
    tables = _rigid_tables(lat, H, W)

    def block(carry, n):
        """n substeps with the margin tests and lists (`_self_near`) made at their start."""
        near = _self_near(lat, carry.x, carry.y, H, W)
        body = lambda c, _: (_substep(lat, c, goals, H, W, near, tables, accel), None)
        return lax.scan(body, carry, None, length=n)[0]

    blocks, rest = divmod(n_sub, NEAR_EVERY)
    if blocks:
        carry = lax.scan(lambda c, _: (block(c, NEAR_EVERY), None), carry, None,
                         length=blocks)[0]
    if rest:
        carry = block(carry, rest)
    c = carry
    back = lambda A, old: jnp.where(lat.block_mask, _take(A, lat.slot_of_point), old)
    newP = jnp.stack([back(c.x, P[:, 0]), back(c.y, P[:, 1])], axis=1)
    newV = jnp.stack([back(c.vx, V[:, 0]), back(c.vy, V[:, 1])], axis=1)
    newVT = jnp.stack([back(c.vtx, VT[:, 0]), back(c.vty, VT[:, 1])], axis=1)
    return newP, newV, newVT, c.unstable, c.overflow


def _fold(x, batched, n):
    """A vmapped argument (n, ..., B) -> (..., B * n) (unbatched ones are broadcast first)."""
    if not batched:
        x = jnp.broadcast_to(x, (n,) + x.shape)
    x = jnp.moveaxis(x, 0, -1)
    return x.reshape(x.shape[:-2] + (-1,))


def _unfold(y, n):
    y = y.reshape(y.shape[:-1] + (-1, n))
    return jnp.moveaxis(y, -1, 0)


# `_run` under jit only so that JAX traces it once per shape: custom_vmap traces the core at
# every vmap level it passes (an env step under PPO's vmaps over envs and bodies: three times)
# and a program holds several env steps (rollout, evaluation), so many of these traces repeat
# one already made; a repeated shape is a cache hit here (docs/engine.md, "Tracing"). XLA
# inlines the call: the compiled program computes the same bits.
_run_jit = jax.jit(_run, static_argnums=(5, 6))


@functools.lru_cache(maxsize=None)
def _core(n_sub: int, shape: str):
    @custom_vmap
    def core(lat, P, V, VT, goals):
        return _run_jit(lat, P, V, VT, goals, n_sub, shape)

    @core.def_vmap
    def _core_vmap(axis_size, in_batched, lat, P, V, VT, goals):
        args = (lat, P, V, VT, goals)
        folded = jax.tree.map(lambda x, b: _fold(x, b, axis_size), args, tuple(in_batched))
        out = core(*folded)
        return jax.tree.map(lambda y: _unfold(y, axis_size), out), jax.tree.map(lambda _: True, out)

    return core


def lattice_goals(model, goals):
    """Actuator targets in the Model's spring order (S_springs,) -> lattice layout (6, H, W)."""
    lat = model.lattice
    return jnp.where(lat.spring_mask, goals[lat.spring_edge], lat.rest)


def advance(model, state, goals, n_sub, shape=None):
    """`n_sub` substeps from `state` (goals in spring order) -> (pos, vel, vel_true, unstable,
    overflow) of the whole point set in evogym's order. `shape`: the program's shape (`SHAPES`;
    None: `default_shape()`)."""
    shape = default_shape() if shape is None else shape
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    idx = model.lattice.block_point
    ex = lambda a: a[idx][..., None]
    lat = jax.tree.map(lambda a: a[..., None], model.lattice)
    P, V, VT, bad, over = _core(n_sub, shape)(lat, ex(state.pos), ex(state.vel),
                                                      ex(state.vel_true),
                                                      lattice_goals(model, goals)[..., None])
    put = lambda full, blk: full.at[idx].set(blk[..., 0])
    return put(state.pos, P), put(state.vel, V), put(state.vel_true, VT), bad[0], over[0]


def one_env(model, state):
    """One env on the lattice as a batch of one: its `Lattice` with a minor batch axis and the
    slot arrays X, Y (positions) and VX, VY (vel_true), (S, 1) each, 0 on unused slots."""
    lat = model.lattice
    slot = lat.block_point[lat.point_of_slot]             # the point of each slot
    to_lat = lambda A: jnp.where(lat.slot_mask, A[slot], 0.0)[:, None]
    XY = (to_lat(state.pos[:, 0]), to_lat(state.pos[:, 1]),
          to_lat(state.vel_true[:, 0]), to_lat(state.vel_true[:, 1]))
    return jax.tree.map(lambda a: a[..., None], lat), XY


def contact_forces(model, state):
    """(N, 2) fast mode's contact forces from `state` (zero on pinned terrain points)."""
    lat = model.lattice
    H, W = lat.sel.shape[1:]
    lat1, (X, Y, VX, VY) = one_env(model, state)
    FX, FY, _, _ = _contacts(lat1, X, Y, VX, VY, H, W)
    f = jnp.stack([FX[lat.slot_of_point, 0], FY[lat.slot_of_point, 0]], axis=-1)
    f = jnp.where(lat.block_mask[:, None], f, 0.0)
    return jnp.zeros_like(state.pos).at[lat.block_point].set(f)
