"""Fast mode's lists (sim/lattice_contacts.py `_self_near`, docs/engine.md): the (A) pairs,
the instability test's box pairs, the (B) slots and the (C) voxels within the margin at the
start of a block of substeps (`NEAR_EVERY`) stand in for the dense tests there. Within the
block they must give the dense tests' forces and count, to the bit."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sim
from jaxvox.codesign.structure import sample_body
from jaxvox.envs.tasks import TASKS
from sim import lattice as L
from sim import lattice_contacts as LC

N_BODIES, N_STEPS = 8, 36


def _listed_and_dense(model, state):
    """From one env's state: contact forces and the instability count through the lists (built
    at this very state, so every point is within the margin's half) and through the dense
    tests, how many (A) and box pairs and how many (B) slots and (C) voxels were listed, and
    whether the terrain lists held every candidate."""
    lat, (X, Y, VX, VY) = L.one_env(model, state)
    H, W = lat.sel.shape[1:3]
    near = LC._self_near(lat, X, Y, H, W)
    listed = LC._contacts(lat, X, Y, VX, VY, H, W, near)
    dense = LC._contacts(lat, X, Y, VX, VY, H, W, None)
    pairs, boxes, points, cells = near.lists
    n_listed = jnp.stack([jnp.sum(pairs.ok) + jnp.sum(boxes.ok), jnp.sum(points.ok),
                          jnp.sum(cells.ok)])
    return listed[:3], dense[:3], n_listed, points.fits & cells.fits


@pytest.mark.parametrize("task", ["Walker-v0", "BridgeWalker-v0"])
def test_lists_equal_the_dense_tests(task):
    """Sampled bodies under extreme actions (0.6 / 1.6 at random), so that boxes come close and
    the instability count is nonzero in some states; every third step's state is compared. On
    BridgeWalker-v0 the robot group's listed records come before the deck window's."""
    TASK = task
    rng = np.random.default_rng(11)
    models = [sim.build(TASK, sample_body(rng), TASKS[TASK].robot_pos) for _ in range(N_BODIES)]
    assert models[0].lattice is not None
    assert (models[0].lattice.window is not None) == (task == "BridgeWalker-v0")
    batch = jax.tree.map(lambda *x: jnp.stack(x), *models)
    state = jax.vmap(sim.init)(batch)
    step = jax.jit(jax.vmap(sim.step), compiler_options=sim.compiler_options("fast", TASK))
    check = jax.jit(jax.vmap(_listed_and_dense), compiler_options=sim.EXACT_COMPILER_OPTIONS)
    acts = jnp.where(jax.random.bernoulli(jax.random.key(4), 0.5,
                                          (N_STEPS, N_BODIES, batch.action_capacity)), 0.6, 1.6)
    counted, listed, fits = 0, np.zeros(3, int), []
    for t in range(N_STEPS):
        state, _ = step(batch, state, acts[t])
        if t % 3:
            continue
        (fx, fy, count), (dfx, dfy, dcount), n, fit = check(batch, state)
        np.testing.assert_array_equal(np.asarray(count), np.asarray(dcount), err_msg=f"step {t}")
        np.testing.assert_array_equal(np.asarray(fx), np.asarray(dfx), err_msg=f"step {t}")
        np.testing.assert_array_equal(np.asarray(fy), np.asarray(dfy), err_msg=f"step {t}")
        counted += int(np.sum(np.asarray(dcount) > 0))
        listed += np.sum(np.asarray(n) > 0, axis=0)
        fits.append(np.asarray(fit))
    # the comparison is not empty: pairs, slots and voxels were listed, some counts were
    # nonzero, and the terrain lists were the ones used (they held every candidate)
    assert np.all(listed > 0) and counted > 0, (listed, counted)
    assert np.mean(fits) > 0.9, np.mean(fits)
