"""Fast mode's two precisions: float64 in metres (evogym's units and bits) and float32 in voxels.

    model = sim.build("Walker-v0", body, (1, 1), precision="float32")   # x64 not needed
    state = sim.init(model)                                             # float32, voxel units
    state, unstable = sim.step(model, state, action)                    # fast mode

A float32 model measures lengths in voxels (`Lattice.scale` = 10 length units per metre): grid
lines and starting points are then small integers, exact in float32, so evogym's boundary
tests (a robot starts exactly on the terrain's top, y = 0.1 m) see the same equalities as in
exact arithmetic (docs/engine.md, "float32"). Stiffness, damping and friction keep their
values: every force law is linear in length, so forces come out in the same unit per voxel as
accelerations; gravity, the contact offset and the thresholds that are lengths scale by 10
(`sim.lattice.units`). Positions and velocities of a float32 `State` are in voxels and voxels
per second (`metres` converts). Only fast mode's lattice engine runs in float32; exact mode and
the worlds off the lattice (`sim.on_lattice`) are float64 only.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import constants as C
from .lattice_build import Static

PRECISIONS = ("float64", "float32")
VOXELS_PER_METRE = 10.0             # a float32 model's length unit: 1 / C.CELL
assert VOXELS_PER_METRE * C.CELL == 1.0


class PrecisionError(ValueError):
    """A precision the simulator does not have, or a path that has only float64."""


def check(precision: str) -> None:
    if precision not in PRECISIONS:
        raise PrecisionError(f"precision must be one of {PRECISIONS}, got {precision!r}")


def of(model) -> str:
    """The precision of a Model ("float64" or "float32")."""
    return "float32" if model.pos0.dtype == jnp.float32 else "float64"


def length_scale(model) -> float:
    """Length units per metre of a Model's positions (1.0 or VOXELS_PER_METRE)."""
    return VOXELS_PER_METRE if of(model) == "float32" else 1.0


def metres(model, x):
    """Lengths (or velocities) `x` of `model`'s units in metres (float64 input: unchanged)."""
    return x if of(model) == "float64" else x / VOXELS_PER_METRE


def _host(x):
    """A float64 model leaf as numpy (it was built under x64)."""
    return np.asarray(x) if hasattr(x, "dtype") else x


def _narrow(a, length: bool = False, dtype=np.float32):
    """numpy leaf -> the voxel model's device array: lengths in voxels, float64 -> `dtype`,
    int64 -> int32 (every index of a world fits; float64 voxel models keep int64), bool
    unchanged."""
    a = np.asarray(a)
    if a.dtype == np.float64:
        return jnp.asarray((a * VOXELS_PER_METRE if length else a).astype(dtype))
    if a.dtype == np.int64 and dtype == np.float64:
        return jnp.asarray(a)
    if a.dtype == np.int64:
        if a.size and (a.max() > np.iinfo(np.int32).max or a.min() < np.iinfo(np.int32).min):
            raise PrecisionError("an index table does not fit int32")
        return jnp.asarray(a.astype(np.int32))
    return jnp.asarray(a)


def _static32(st: Static | None, lengths=(), dtype=np.float32) -> Static | None:
    """A `Static` table with float64 -> `dtype` (lengths `lengths` in voxels), int64 -> int32
    (kept with float64)."""
    if st is None:
        return None
    out = {}
    for k, v in st.arrays.items():
        if v.dtype == np.float64:
            v = (v * VOXELS_PER_METRE if k in lengths else v).astype(dtype)
        elif v.dtype == np.int64 and dtype != np.float64:
            v = v.astype(np.int32)
        out[k] = v
    return Static(**out)


#: the Model's and Lattice's leaves that are lengths (metres in float64, voxels in float32)
MODEL_LENGTHS = ("pos0", "rest")
LATTICE_LENGTHS = ("rest", "gs_rest")


def to_float32(model64):
    """The float32 form of a float64 Model (built under x64): lengths in voxels, every float
    float32 and every integer int32, the lattice's `scale` set. Works with x64 off."""
    return _to_voxels(model64, np.float32)


def to_voxels64(model64):
    """The float64 Model in voxel units: float32's formulas at float64's precision. Against
    the model in metres it changes only roundings, by float64 ulps: how much a quantity moves
    under that change is the problem's own sensitivity to last bits, the yardstick float32's
    errors are read against (docs/engine.md, "float32"). Needs x64."""
    return _to_voxels(model64, np.float64)


def _to_voxels(model64, dtype):
    if model64.lattice is None:
        raise PrecisionError("float32 runs on fast mode's lattice engine only, and this "
                             "world's objects are off the lattice (sim.on_lattice); use "
                             "precision='float64'")
    # the mesh engines' terms are float64 exact mode's and the earlier path's: not carried
    h = jax.tree.map(_host, model64.replace(mesh=None, earlier=None))
    lat = h.lattice
    nar = lambda a, length=False: _narrow(a, length, dtype)
    lat32 = lat.replace(**{f: nar(getattr(lat, f), f in LATTICE_LENGTHS)
                           for f in lat.__dataclass_fields__
                           if lat.__dataclass_fields__[f].metadata.get("pytree_node", True)},
                        terrain=_static32(lat.terrain, ("xs", "ys"), dtype),
                        window=_static32(lat.window, (), dtype), scale=VOXELS_PER_METRE)
    skip = {"lattice", "mesh", "earlier"}
    fields = {f: nar(getattr(h, f), f in MODEL_LENGTHS)
              for f, spec in h.__dataclass_fields__.items()
              if f not in skip and spec.metadata.get("pytree_node", True)}
    return h.replace(lattice=lat32, **fields)


def state_to_float32(state64, dtype=np.float32):
    """A float64 `State` (metres) as the float32 model's state (voxels; `dtype` float64 for
    `to_voxels64`'s model): for comparing one substep of the precisions from one state."""
    s = VOXELS_PER_METRE
    f = lambda a: jnp.asarray((np.asarray(a) * s).astype(dtype))
    return state64.replace(pos=f(state64.pos), vel=f(state64.vel), pos_last=f(state64.pos_last),
                           vel_true=f(state64.vel_true), snap_pos=f(state64.snap_pos),
                           snap_vel=f(state64.snap_vel),
                           time=jnp.asarray(np.asarray(state64.time).astype(
                               np.int32 if dtype == np.float32 else np.asarray(state64.time).dtype)),
                           overflow=jnp.asarray(np.asarray(state64.overflow)))
