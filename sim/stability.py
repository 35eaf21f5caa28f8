"""evogym's instability test, including what it does with NaN positions.

evogym ends a step as "unstable" when, at some substep, more ordered pairs of the robot's
non-neighbouring surface cells have overlapping bounding boxes than the robot has surface
cells. The boxes are those refreshed from the positions at the start of the substep.

evogym's overlap test rejects a pair only when a comparison such as `min_a > max_b` is true.
A comparison with NaN is false, so a box holding NaN overlaps every other box: a robot whose
points went NaN (a NaN action makes the actuated springs' target lengths NaN; the NaN reaches
every robot point through the springs within a few substeps) counts every one of its
non-neighbour pairs and is declared unstable, unless it is so small that this count cannot
exceed its surface cells (e.g. a 2x2 or 1x3 body). Those bodies run on with NaN positions,
which then show in the snapshot, the observation and the reward, as in evogym.

The contact code counts the pairs with overlapping finite boxes (`self_count`, its comparisons
are false for NaN); `nan_pairs` counts the pairs with a NaN box, and `unstable` adds the two and
applies evogym's threshold (in the Model's layout; the lattice engine calls `nan_pairs` on its
own).

A cell's box is taken as NaN when any of its corners has a NaN coordinate. evogym's boxes
come from Eigen's min/max, which (as we read them) keep a NaN only from the first corner they
reduce, and its tree traversal prunes on inner-node boxes that may have dropped a NaN child;
so while NaN is still spreading through a robot the two can differ on the substep at which the
test fires. Once the robot is entirely NaN they count the same pairs. That substep is not
visible: the snapshot stays at the previous step either way, and every later step of a NaN
robot is unstable at its first substep; every case recorded from evogym agrees
(tests/sim/test_bad_states.py). inf is not NaN: boxes with inf corners compare as evogym's do.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .types import Model


def nan_pairs(nan_a: jax.Array, nan_b: jax.Array, counted: jax.Array) -> jax.Array:
    """The pairs evogym's test counts as overlapping because a box holds NaN.

    nan_a, nan_b: (P, ...) bool, the box of each pair's first / second cell holds NaN;
    counted: (P, ...) bool, the pair counts for the test (surface cells, not grid neighbours).
    Returns the number of such pairs, summed over the first axis. Add it to the count of
    pairs whose (finite) boxes overlap before comparing with the robot's surface cells.
    """
    return jnp.sum(counted & (nan_a | nan_b), axis=0)


def unstable(model: Model, pos: jax.Array, self_count: jax.Array) -> jax.Array:
    """() bool: evogym's instability flag of a substep whose boxes come from `pos` (N, 2)
    (the positions at the start of the substep), given `self_count`, the ordered robot cell
    pairs that count for the test (`model.mesh.robot_self`) whose finite boxes overlap."""
    h, w = model.robot_size
    cells = h * w                                  # the robot's cell slots come first
    pairs = cells * (cells - 1)                    # and so do its ordered cell pairs
    nan_box = jnp.any(jnp.isnan(pos[model.mesh.cell_pts[:cells]]), axis=(1, 2))
    x, y = model.mesh.pair_x[:pairs], model.mesh.pair_y[:pairs]
    extra = nan_pairs(nan_box[x], nan_box[y], model.mesh.robot_self[:pairs])
    return self_count + extra > model.n_robot_surface
