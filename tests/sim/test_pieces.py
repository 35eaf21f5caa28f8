"""Objects with pinned and free points on fast mode's lattice engine (docs/engine.md, "Pieces").

BridgeWalker-v0's bridge is one object: FIXED pillars and base, and a SOFT deck whose points on
the pillars are pinned. The lattice engine keeps its fully pinned voxels as terrain and lays the
deck's spans out as pieces on the lattice; these tests hold that split to the world file and
the physics to exact mode (evogym's, bit for bit) where the two meet: the pinned deck points,
which evogym moves within RK4's stages and pushes with contact forces of every kind.
"""
from __future__ import annotations

import importlib

import jax
import numpy as np
import pytest

import sim
from jaxvox.codesign.structure import sample_body
from jaxvox.envs.tasks import TASKS
from sim.lattice_build import pack, pieces

build_mod = importlib.import_module("sim.build")
WORLD = "BridgeWalker-v0"


def _bridge_mesh():
    w = sim.load_world(WORLD)
    (obj,) = [o for o in w.objects]
    return obj, build_mod.build_mesh(obj.structure, obj.connections, obj.pos)


def test_bridge_splits_into_pinned_terrain_and_six_deck_spans():
    obj, mesh = _bridge_mesh()
    parts = pieces(mesh)
    # the deck: 2 rows of SOFT voxels between the pillars at x = 0, 5, 10, 18, 29, 46, 58, 59
    assert sorted(m.w for m, _, _ in parts) == [4, 4, 7, 10, 11, 16]
    assert all(m.h == 2 for m, _, _ in parts)
    assert sum(len(m.cells) for m, _, _ in parts) == 104
    # a span keeps its end columns' points, pinned (3 rows x 2 ends), and every free point
    for m, pts, edges in parts:
        assert m.fixed.sum() == 6 and len(m.points) == 3 * (m.w + 1)
        assert np.array_equal(m.points, mesh.points[pts])
        assert len(edges) == len(m.edge_a)
    free = np.flatnonzero(~mesh.fixed)
    assert set(free) <= {int(p) for _, pts, _ in parts for p in pts}
    # no two spans share a point
    allp = np.concatenate([pts for _, pts, _ in parts])
    assert len(allp) == len(set(allp.tolist()))


def test_pack_keeps_rectangles_one_voxel_apart():
    taken = [(0, 0, 5, 5)]
    shapes = [(2, 16), (2, 11), (2, 10), (2, 7), (2, 4), (2, 4)]
    at = pack(taken, shapes, 6, 5)
    rects = taken + [(r, c, h, w) for (r, c), (h, w) in zip(at, shapes)]
    for i, (r1, c1, h1, w1) in enumerate(rects):
        assert r1 + h1 <= 5 and c1 >= 0
        for r2, c2, h2, w2 in rects[i + 1:]:
            # vertex sets [r, r+h] x [c, c+w] are disjoint
            assert r2 > r1 + h1 or r1 > r2 + h2 or c2 > c1 + w1 or c1 > c2 + w2
    assert max(c + w for (_, c), (_, w) in zip(at, shapes)) <= 36      # two bands of spans


def test_bridge_lattice_pins_the_deck_points_on_the_pillars():
    m = sim.build(WORLD, sample_body(np.random.default_rng(3)), TASKS[WORLD].robot_pos)
    lat = m.lattice
    assert lat is not None and lat.piece_slots is not None
    pad = build_mod._padded(build_mod.place(WORLD, sample_body(np.random.default_rng(3)),
                                            TASKS[WORLD].robot_pos))
    model_of_slot = np.asarray(lat.block_point)[np.asarray(lat.point_of_slot)]
    ps = np.asarray(lat.piece_slots)
    assert np.array_equal(np.asarray(lat.pinned)[ps], pad.fixed[model_of_slot[ps]])
    assert int(np.asarray(lat.pinned).sum()) == 36
    # every bridge point that moves is on the lattice; the bridge's fully pinned voxels are
    # terrain cells owned by the deck's lattice object (same-object weight 2)
    moving = set(np.flatnonzero(pad.point_mask & ~pad.fixed)) - set(range(m.robot_point_capacity))
    assert moving <= set(model_of_slot[ps].tolist())
    cell = np.asarray(lat.terrain.cell)
    owners = cell[(cell & 1) == 1] >> 5
    assert len(owners) > 0 and set(owners.tolist()) == {1}
    assert set(np.asarray(lat.slot_obj)[ps].tolist()) == {1}


@pytest.fixture(scope="module")
def programs():
    body = sample_body(np.random.default_rng(0))
    m = sim.build(WORLD, body, TASKS[WORLD].robot_pos)
    ex, fa = sim.compiler_options("exact", WORLD), sim.compiler_options("fast", WORLD)
    step = jax.jit(lambda s, a: sim.step(m, s, a, mode="exact"), compiler_options=ex)
    cf_ex = jax.jit(lambda s: sim.dynamics.contact_forces_at(m, s, "exact"), compiler_options=ex)
    cf_fa = jax.jit(lambda s: sim.dynamics.contact_forces_at(m, s, "fast"), compiler_options=fa)
    sub = lambda exact, opts: jax.jit(
        lambda s, a: sim.substep(m, s, sim.actuator_goals(m, a), exact)[0].pos,
        compiler_options=opts)
    pad = build_mod._padded(build_mod.place(WORLD, body, TASKS[WORLD].robot_pos))
    return m, pad, step, cf_ex, cf_fa, sub(True, ex), sub(False, fa)


def test_deck_contact_forces_and_substeps_match_exact_mode(programs):
    """From the start (the robot stands on the pillar at x = 5, so its bottom points coincide
    with pinned deck points) and along 12 exact env steps of random actions: fast mode's
    contact forces on every robot and deck point, pinned ones included, agree with exact
    mode's to 1e-9 relative, and one fast substep's positions to 1e-12 m."""
    m, pad, step, cf_ex, cf_fa, sub_ex, sub_fa = programs
    lat = m.lattice
    model_of_slot = np.asarray(lat.block_point)[np.asarray(lat.point_of_slot)]
    deck = model_of_slot[np.asarray(lat.piece_slots)]
    pinned_deck = deck[np.asarray(lat.pinned)[np.asarray(lat.piece_slots)]]
    watched = np.concatenate([np.flatnonzero(pad.point_mask[:m.robot_point_capacity]), deck])
    st = sim.init(m)
    key = jax.random.key(0)
    on_pinned = 0.0
    for t in range(12):
        key, k = jax.random.split(key)
        a = jax.random.uniform(k, (m.action_capacity,), minval=0.6, maxval=1.6)
        fe, ff = np.asarray(cf_ex(st))[watched], np.asarray(cf_fa(st))[watched]
        scale = max(1.0, np.abs(fe).max())
        assert np.abs(fe - ff).max() <= 1e-9 * scale, f"step {t}: contact forces differ"
        on_pinned = max(on_pinned, np.abs(np.asarray(cf_ex(st))[pinned_deck]).max())
        dp = np.abs(np.asarray(sub_ex(st, a)) - np.asarray(sub_fa(st, a)))[watched].max()
        assert dp <= 1e-12, f"step {t}: one substep differs by {dp:.3g} m"
        st, _ = step(st, a)
    assert on_pinned > 0, "no contact force on a pinned deck point: the check is empty"
