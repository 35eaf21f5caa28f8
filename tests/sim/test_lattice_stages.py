"""The stage switch of the profiling benchmarks (`benchmarks/common.py`, `lattice_without`):
the lattice engine has no switch of its own, the benchmark swaps a stage's function from
outside, in the stage module whose code looks it up at call time (`LATTICE_SEAMS`). The switch
must do what it says (no contact force with the contact kinds off, a different step), and
leave nothing behind: the same program compiled after the block gives the bits of one compiled
before it."""
from __future__ import annotations

import importlib
import inspect
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sim
from jaxvox.codesign.structure import sample_body
from jaxvox.envs.tasks import TASKS
from sim import dynamics as D
from sim import lattice as L
from sim import lattice_contacts as LC
from scripts import benchmark

CONTACTS = ("self", "terrain_points", "terrain_vertices")


def test_stages_are_switched_off_from_outside_and_back():
    common = benchmark("common")
    model = sim.build("Walker-v0", sample_body(np.random.default_rng(3)),
                      TASKS["Walker-v0"].robot_pos)
    act = jnp.full(model.action_capacity, 1.4)
    goals = D.actuator_goals(model, act)
    step = jax.jit(lambda s: sim.step(model, s, act)[0])

    def forces():
        lat, (X, Y, VX, VY) = L.one_env(model, state)
        H, W = lat.sel.shape[1:3]
        return jax.jit(lambda: LC._contacts(lat, X, Y, VX, VY, H, W)[:2])()

    # the first state (of the first 40 steps) where the ground pushes back
    state = sim.init(model)
    for _ in range(40):
        state = step(state)
        fx_full = forces()
        if float(jnp.abs(fx_full[1]).max()) > 0:
            break
    assert float(jnp.abs(fx_full[1]).max()) > 0, "no contact in 40 steps"

    def compiled():
        f = jax.jit(lambda m, s, g: L.advance(m, s, g, 2)[0],
                    compiler_options=sim.EXACT_COMPILER_OPTIONS)
        return f.lower(model, state, goals).compile()

    full = compiled()(model, state, goals)
    with common.lattice_without(CONTACTS):
        alone = compiled()(model, state, goals)
        fx_off = forces()
    with common.lattice_without(("edges", "rigid")):
        unprojected = compiled()(model, state, goals)
    again, fx_again = compiled()(model, state, goals), forces()
    assert float(jnp.abs(fx_off[0]).max()) == 0 and float(jnp.abs(fx_off[1]).max()) == 0
    assert not np.array_equal(np.asarray(alone), np.asarray(full))
    assert not np.array_equal(np.asarray(unprojected), np.asarray(full))
    assert np.asarray(again).tobytes() == np.asarray(full).tobytes()
    assert all(np.asarray(a).tobytes() == np.asarray(b).tobytes()
               for a, b in zip(fx_again, fx_full))
    with pytest.raises(ValueError, match="unknown lattice stages"):
        with common.lattice_without(("springs",)):
            pass


def _code_objects(code):
    yield code
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            yield from _code_objects(c)


def test_each_stage_is_swapped_where_its_function_is_looked_up():
    """A swap in a module whose code does not read the name at call time would switch nothing
    off: some function of the seam's module reads it (as a global, nested functions too)."""
    common = benchmark("common")
    assert common.LATTICE_STAGES == tuple(common.LATTICE_SEAMS)
    for stage, (module, name) in common.LATTICE_SEAMS.items():
        mod = importlib.import_module(module)
        assert inspect.isfunction(getattr(mod, name)), stage
        readers = [f for f in vars(mod).values()
                   if inspect.isfunction(f) and f.__module__ == module and f.__name__ != name
                   and any(name in c.co_names for c in _code_objects(f.__code__))]
        assert readers, f"{stage}: no function of {module} reads {name}"
