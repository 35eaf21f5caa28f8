"""sim's public API: padding, batching without retracing, bad input, mesh sizes vs evogym."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from pathlib import Path

import numpy as np
import pytest

import sim
from oracle import cases as C

WALKER = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]])
SMALL = np.array([[0, 4, 0], [1, 3, 2]])


def test_world_files_and_names():
    names = sim.world_names()
    for task in C.PAPER_TASKS:
        assert task in names
    # evogym's 32 tasks use 27 task-named files plus ShapeChange (shared by 4 shape tasks);
    # Catcher-v0's world is composed in code (Walker-v0's ground, a package and two pegs)
    files = sorted(f.stem for f in (Path(sim.__file__).parent / "worlds").glob("*-v*.json"))
    assert len(files) == 27 and "ShapeChange" in names and "Catcher-v0" not in files
    assert sorted(n for n in names if n[-3:-1] == "-v") == sorted(files + ["Catcher-v0"])
    w = sim.load_world("Carrier-v0")
    assert sorted(o.name for o in w.objects) == ["ground", "package"]


def test_on_lattice_and_compiler_options_follow_the_world():
    """`sim.on_lattice(world)` says what `sim.build` does for a body with full connectivity,
    on every task's world; `sim.compiler_options` gives exact mode's options to exact mode and
    to fast mode on the lattice engine only (the earlier path keeps XLA's defaults)."""
    from jaxvox.envs.tasks import TASKS
    worlds = sorted({t.world: t.robot_pos for t in TASKS.values()}.items())
    kinds = set()
    for world, pos in worlds:
        on = sim.on_lattice(world)
        model = sim.build(world, SMALL, pos)
        assert on == (model.lattice is not None), world
        assert sim.compiler_options("exact", world) == sim.EXACT_COMPILER_OPTIONS
        assert sim.compiler_options("fast", world) == (sim.EXACT_COMPILER_OPTIONS if on else None)
        assert sim.compiler_options("fast", model) == sim.compiler_options("fast", world)
        kinds.add(on)
    assert kinds == {True, False}
    assert sim.on_lattice("Walker-v0") and sim.on_lattice("BridgeWalker-v0")
    assert not sim.on_lattice("Traverser-v0")
    assert sim.on_lattice(sim.load_world("Walker-v0"))


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b)
            and all(np.array_equal(x, y) for x, y in zip(la, lb)))


@pytest.mark.parametrize("world,pos,fast_engine", [("Carrier-v0", (1, 1), "lattice"),
                                                   ("Traverser-v0", (2, 2), "earlier")])
def test_a_model_carries_only_its_modes_engines(world, pos, fast_engine):
    """`sim.build(..., modes=)` builds the terms of those modes' engines only, and stepping a
    model in a mode it was built without is a clear error; each engine steps a model built
    for its mode alone to the same bits as one built for both modes."""
    both = sim.build(world, WALKER, pos)
    fast = sim.build(world, WALKER, pos, modes=("fast",))
    exact = sim.build(world, WALKER, pos, modes=("exact",))
    D = sim.dynamics
    assert D.engine(both, "fast") == D.engine(fast, "fast") == fast_engine
    assert D.engine(both, "exact") == D.engine(exact, "exact") == "exact"
    on = fast_engine == "lattice"
    assert (fast.mesh is None) == on and (fast.earlier is None) == on
    assert (fast.lattice is None) != on and exact.lattice is None and exact.earlier is None
    assert (both.earlier is None) == on and both.mesh is not None
    core = [f for f, spec in sim.Model.__dataclass_fields__.items()
            if f not in ("mesh", "earlier", "lattice")]
    for m in (fast, exact):
        assert all(_leaves_equal(getattr(m, f), getattr(both, f)) for f in core)
    if on:
        with pytest.raises(ValueError, match="without the terms of exact mode .*mesh missing"):
            D.engine(fast, "exact")
    else:                      # the earlier path's terms include all that exact mode reads
        assert D.engine(fast, "exact") == "exact"
    with pytest.raises(ValueError, match="without the terms of fast mode"):
        D.engine(exact, "fast")
    with pytest.raises(ValueError, match="modes must be a non-empty subset"):
        sim.build(world, WALKER, pos, modes=())
    with pytest.raises(ValueError, match="modes must be"):
        sim.build(world, WALKER, pos, modes=("fast", "quick"))
    st = sim.init(both)
    act = jnp.full(both.action_capacity, 1.4)
    for mode, alone in (("fast", fast), ("exact", exact)):
        step = jax.jit(sim.step, static_argnums=3,
                       compiler_options=sim.compiler_options(mode, world))
        for _ in range(3):
            a, b = step(both, st, act, mode)[0], step(alone, st, act, mode)[0]
            assert _leaves_equal(a, b), (world, mode)
            st = a


def test_fast_engine_earlier_builds_the_earlier_path_on_a_lattice_world():
    """`fast_engine="earlier"` gives a lattice world the earlier fast path (for A/B runs); it
    steps the same physics as the lattice engine (within the chaos of a few steps)."""
    lat = sim.build("Walker-v0", WALKER, (1, 1), modes=("fast",))
    old = sim.build("Walker-v0", WALKER, (1, 1), modes=("fast",), fast_engine="earlier")
    assert old.lattice is None and old.earlier is not None and old.mesh is not None
    assert sim.dynamics.engine(old, "fast") == "earlier"
    with pytest.raises(ValueError, match="fast_engine must be"):
        sim.build("Walker-v0", WALKER, (1, 1), fast_engine="quick")
    with pytest.raises(ValueError, match="lattice engine does not apply"):
        sim.build("Traverser-v0", WALKER, (2, 2), fast_engine="lattice")
    st = sim.init(lat)
    act = jnp.full(lat.action_capacity, 1.4)
    a = jax.jit(sim.step, compiler_options=sim.compiler_options("fast", lat))(lat, st, act)[0]
    b = jax.jit(sim.step)(old, st, act)[0]
    assert np.abs(np.asarray(a.pos) - np.asarray(b.pos)).max() < 1e-9


def test_contact_tests_cover_every_slot_and_voxel_a_body_uses():
    """The (A) test runs on the lattice's contact slots and voxels only, the instability test on
    the robot capacity's voxels: on every lattice world, for sampled and edge-shape bodies, they
    hold every real point, every surface voxel and every robot surface voxel, and they are the
    same for every body of the world (no retrace)."""
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS
    rng = np.random.default_rng(11)
    bodies = [WALKER, SMALL, C.CORNER_TOUCH, C.U_SHAPE, C.RING, C.ONE_COLUMN]
    bodies += [sample_body(rng) for _ in range(3)]
    worlds = sorted({t.world: t.robot_pos for t in TASKS.values() if sim.on_lattice(t.world)}.items())
    strict = set()
    for world, pos in worlds:
        statics = set()
        for body in bodies:
            lat = sim.build(world, body, pos).lattice
            S, HW = lat.slot_mask.shape[0], lat.cell_obj.shape[0]
            every = lambda t, n: np.arange(n) if t is None else np.asarray(t)
            slots, cells = every(lat.contact_slots, S), every(lat.contact_cells, HW)
            robot = every(lat.robot_cells, HW)
            assert np.all(np.diff(slots) > 0) and np.all(np.diff(cells) > 0)
            # the pieces of an object with pinned and free points (BridgeWalker-v0's deck)
            # have a test group of their own, apart from the robot's
            p_slots, p_cells = (np.asarray(t or (), int) for t in (lat.piece_slots, lat.piece_cells))
            assert not set(p_slots) & set(slots) and not set(p_cells) & set(cells), world
            assert lat.not_corner_p.shape == ((len(p_slots), len(p_cells)) if len(p_slots) else (1, 1))
            real = set(np.flatnonzero(np.asarray(lat.slot_mask)))
            assert real <= set(slots) | set(p_slots), world
            assert set(np.flatnonzero(np.asarray(lat.pinned))) <= set(p_slots), world
            surf = np.asarray(lat.surface).reshape(-1)
            assert set(np.flatnonzero(surf)) <= set(cells) | set(p_cells), world
            assert set(np.flatnonzero(surf & (np.asarray(lat.cell_obj) == 0))) <= set(robot), world
            assert lat.not_corner.shape == (len(slots), len(cells))
            statics.add((lat.contact_slots, lat.contact_cells, lat.robot_cells, lat.piece_slots,
                         lat.piece_cells, lat.window))
            if len(slots) < S and len(cells) < HW and len(robot) < HW:
                strict.add(world)
        assert len(statics) == 1, world
    assert {"Carrier-v0", "Carrier-v1", "Pusher-v0"} <= strict


def test_models_of_different_bodies_have_identical_shapes():
    a = sim.build("Pusher-v0", WALKER, (1, 1))
    b = sim.build("Pusher-v0", SMALL, (1, 1))
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb                                     # same static fields
    assert [(x.shape, x.dtype) for x in la] == [(x.shape, x.dtype) for x in lb]
    assert int(a.n_actuators) == 22 and int(b.n_actuators) == 2
    assert a.action_capacity == 25


def test_mesh_sizes_match_evogym(evogym):
    bodies = [WALKER, SMALL, C.CORNER_TOUCH, C.ONE_ROW]
    recs = evogym.record([{"task": "Pusher-v0", "body": b, "actions": np.ones((1, C.n_actuators(b))),
                           "task_level": False} for b in bodies])
    for body, rec in zip(bodies, recs):
        m = sim.build("Pusher-v0", body, rec["robot_pos"])
        assert int(m.n_robot_points) == rec["n_robot_points"]
        assert int(np.asarray(m.point_mask).sum()) == rec["n_points"]
        assert [(n, c) for n, _, c in m.objects] == [tuple(o) for o in rec["objects"][1:]]
        # initial positions, evogym order, voxel units
        p0 = np.asarray(m.pos0)[np.asarray(m.point_mask)].T / 0.1
        assert np.array_equal(p0, rec["pos"][0])


def test_batched_step_equals_unbatched_and_never_retraces():
    bodies = [WALKER, SMALL, C.CORNER_TOUCH, C.U_SHAPE]
    models = [sim.build("Walker-v0", b, (1, 1)) for b in bodies]
    rng = np.random.default_rng(0)
    acts = [jnp.asarray(rng.uniform(0.6, 1.6, m.action_capacity)) for m in models]

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(m, s, a):
        return sim.step(m, s, a)

    singles = []
    for m, a in zip(models, acts):             # a new body: no new trace
        s, bad = step(m, sim.init(m), a)
        singles.append(s)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *models)
    bs, bad = jax.jit(jax.vmap(sim.step))(batch, jax.vmap(sim.init)(batch), jnp.stack(acts))
    for i, s in enumerate(singles):
        np.testing.assert_allclose(np.asarray(bs.snap_pos[i]), np.asarray(s.snap_pos), rtol=0, atol=1e-12)
    assert not np.asarray(bad).any()


def test_rollout_many_equals_rollout():
    bodies = [WALKER, SMALL]
    acts = [C.random_actions(C.n_actuators(b), 5, i) for i, b in enumerate(bodies)]
    many = sim.rollout_many("Walker-v0", bodies, (1, 1), acts)
    for b, a, r in zip(bodies, acts, many):
        one = sim.rollout("Walker-v0", b, (1, 1), a)
        assert r.positions.shape == one.positions.shape == (6, 2, one.positions.shape[2])
        np.testing.assert_allclose(r.positions, one.positions, rtol=0, atol=1e-12)


@pytest.mark.parametrize("body, pos, message", [
    (np.ones((5,)), (1, 1), "2-D"),
    (np.full((6, 5), 3), (1, 1), "capacity"),
    (np.array([[3, 7]]), (1, 1), "outside 0..4"),
    (np.array([[3, 0, 3]]), (1, 1), "not connected"),
    (np.array([[3, 0], [0, 3]]), (1, 1), "not connected"),
    (np.array([[1, 2]]), (1, 1), "no actuator"),
    (np.zeros((2, 2)), (1, 1), "no voxel"),
    (WALKER, (1, 0), "overlaps terrain"),
    (WALKER, (-1, 1), "outside the world"),
    (WALKER, (97, 1), "outside the world"),
])
def test_bad_bodies_raise_clear_errors(body, pos, message):
    with pytest.raises(ValueError, match=message):
        sim.build("Walker-v0", body, pos)


def test_bad_world_mode_and_actions_raise():
    with pytest.raises(ValueError, match="unknown world"):
        sim.build("Walker-v9", WALKER, (1, 1))
    with pytest.raises(ValueError, match="mode"):
        sim.rollout("Walker-v0", SMALL, (1, 1), np.ones((3, 2)), mode="precise")
    with pytest.raises(ValueError, match=r"shape \(T, 2\)"):
        sim.rollout("Walker-v0", SMALL, (1, 1), np.ones((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        sim.rollout("Walker-v0", SMALL, (1, 1), np.array([[1.0, np.nan]]))
    with pytest.raises(ValueError, match="empty voxel"):
        sim.build("Walker-v0", SMALL, (1, 1), connections=np.array([[0, 5]]))
    with pytest.raises(ValueError, match="4-neighbours"):
        sim.build("Walker-v0", SMALL, (1, 1), connections=np.array([[1, 3], [1, 4], [3, 5]]))
    with pytest.raises(ValueError, match="not connected"):   # explicit connections split it
        sim.build("Walker-v0", SMALL, (1, 1), connections=np.array([[1, 4], [3, 4]]))


def test_actions_are_clipped_like_evogym():
    lo = sim.rollout("Walker-v0", SMALL, (1, 1), np.full((3, 2), 0.6))
    below = sim.rollout("Walker-v0", SMALL, (1, 1), np.full((3, 2), -5.0))
    assert np.array_equal(lo.positions, below.positions)
