"""The 25 tasks beyond the paper's seven (issue #8), each against `gym.make(task, body=...)` of
evogym 2.0.0.

Cases per task: 5 bodies from evogym's own sampler (seeds of their own per task) and hand-made
edge bodies, uniform random and slow sinusoidal actions (alternating), 200 steps; Catcher-v0's
package offset is whatever evogym drew in its reset (read back from its initial snapshot and
replayed). evogym is recorded once per task (one subprocess, cached under
oracle/cache/).

Default (CI) protocol, one test per task:
* the world: evogym's point count per object, in load order, and its initial positions equal
  ours bit for bit (robot start cell, shipped world, composed objects, Catcher's offset);
* the task layer on evogym's own snapshots (`env.transition`): observations, rewards and
  termination flags bit-identical at every step, except the orientation entries (robot or
  object): evogym records voxel units, which do not determine the metres' last bit, and near
  rest the orientation's cosines sit within ~1e-7 of 1, where acos turns that last bit into
  ~1e-12; for an object that has barely turned the last bit decides whether a cosine passes 1
  (evogym then uses 0.99999: a 4.5e-3 jump) and whether evogym reports theta or 2 pi - theta.
  So on replay they are compared to 1e-10 (up to that mirror) where the angle exceeds 0.02
  rad, and below it only as small; Flipper-v0's reward, a difference of orientations, to 1e-10.
  (Exact rollouts below have the true metres and glibc's acos: bit-identical there too.)
* relocation (Catcher-v0): a Model moved to another package offset equals a fresh build;
* one whole exact-mode episode per task, physics included (`test_one_rollout_exact_matches_
  evogym`): evogym's first sampled body of the task under its random actions (case 0 of the
  recording above, no extra evogym run), 200 steps, no capacity overflow, positions,
  observations (orientations included), rewards, terminated and unstable bit-identical at every
  step. The physics runs as one jitted program taking the model as an argument, so the four
  tasks of the ShapeChange world share one executable (22 compiles for 25 tasks), and the task
  layer runs over our own snapshots through the replay program of `test_task_matches_evogym`;
  both tests of a world are in one xdist group, so the replay compile is shared. Measured in
  three runs between commits 02ce063 and 8b86b2c (`-n 0`, after the task-layer tests) on the
  2-core x86-64 CPU while another job kept it busy (load average 3-4): the 25 tests took 348,
  431 and 377 s; Traverser-v0 49-60 s of it (its 27 blocks: 36-46 s of run time in a separate
  timing), each other world 10-25 s (separately timed: physics compile 7-17 s, 200 exact
  steps 2-9 s), the three tasks sharing AreaMaximizer-v0's executable 2.3-3.5 s.
* the same episode in fast mode for T_FAST steps (`test_one_rollout_fast_matches_evogym`):
  every point within 1e-9 voxel units (Traverser-v0: the robot's points; its blocks are
  chaotic, see CHAOTIC_OBJECTS), observations and rewards within 1e-9, terminated and unstable
  equal. Measured at 5bf1cbe with the curve benchmark on both cores (`nice -n 10 python -m
  pytest tests/envs/test_tasks_all.py -n 0 -k one_rollout_fast`): 25 passed in 266 s; worst
  position 1.2e-10 voxels (CaveCrawler-v0), observation 3.5e-10, reward 1.2e-12.

Full protocol (`JAXVOX_SLOW_TESTS=1`, ~1-3 min per task on 2 cores; too slow for CI's
budget): all 8 edge bodies, and whole rollouts with physics through `jaxvox.rollouts`, exact
mode bit-identical for 200 steps (every entry, orientations and Flipper-v0's reward included)
and fast mode within 1e-9 for 100 steps, one compile per (task, mode) over the stacked bodies;
exact and fast are separate tests. Exact mode has passed for all 25 tasks (at the commits
docs/tasks.md names, "Equivalence status"). Known to fail: fast mode on some symmetric edge bodies of about half
the tasks, where evogym's orientation mirror, floor-sight bins or a chaotic bounce turn fast
physics' last-bit differences into jumps (exact mode is bit-identical there).
"""
from __future__ import annotations

import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import jaxvox
import sim
import sim.relocate
import sim.world
from oracle import cases as C
from oracle.recorder import episode_params
from tests.envs.test_tasks import to_layout

TASKS = C.OTHER_TASKS
SLOW = os.environ.get("JAXVOX_SLOW_TESTS", "") == "1"
N_SAMPLED = 5
T_STEPS, T_FAST = 200, 100
EDGES = tuple(C.EDGE_BODIES) if SLOW else ("corner_touch", "u_shape", "all_h_act")
KEY = jax.random.PRNGKey(0)

# evogym observation columns that hold an orientation (robot or object)
ORT_COLS = {t: (2,) for t in ("UpStepper-v0", "DownStepper-v0", "ObstacleTraverser-v0",
                              "Hurdler-v0", "GapJumper-v0", "PlatformJumper-v0", "Traverser-v0",
                              "Climber-v2")}
ORT_COLS.update({t: (0,) for t in ("Flipper-v0", "Balancer-v0", "Balancer-v1")})
ORT_COLS.update({t: (6,) for t in ("Lifter-v0", "BeamToppler-v0", "BeamSlider-v0",
                                   "Catcher-v0")})
ORT_TOL = 1e-10                       # replay only (see the module docstring)
ORT_REWARD = ("Flipper-v0",)          # the reward is a difference of orientations
# Traverser-v0's 1x1 block has no connection; evogym then hands its C++ loader an
# uninitialised `np.empty((2, 1))` connection, which crashes (or worse) the second env built in
# a process: record each of its cases in a fresh process
ONE_PER_PROCESS = ("Traverser-v0",)


def _cases(task, sampled):
    i = TASKS.index(task)
    bodies = list(sampled) + [C.EDGE_BODIES[k] for k in EDGES]
    out = []
    for k, body in enumerate(bodies):
        n, seed = C.n_actuators(body), 5000 + 100 * i + k
        acts = (C.random_actions(n, T_STEPS, seed) if k % 2 == 0
                else C.sine_actions(n, T_STEPS, 40.0 + k, seed))
        out.append(dict(task=task, body=body, actions=acts, seed=seed))
    return out


_RECORDED: dict = {}


@pytest.fixture(scope="module")
def recorded(evogym):
    """task -> [(case, evogym result)], recorded on first use (one evogym process per task)."""
    def get(task):
        if task not in _RECORDED:
            i = TASKS.index(task)
            sampled = evogym.sample_bodies(range(7000 + 10 * i, 7000 + 10 * i + N_SAMPLED))
            cases = _cases(task, sampled)
            if task in ONE_PER_PROCESS:
                results = [evogym.record([c])[0] for c in cases]
            else:
                results = evogym.record(cases)
            _RECORDED[task] = list(zip(cases, results))
        return _RECORDED[task]
    return get


def _params(env, case, res):
    return env.params(case["body"], goals=res["goals"], modes=sim.MODES,
                      **episode_params(case["task"], res))


_REPLAY = {}


def _replay_fn(env):
    """jitted (params, P, V, unstable) -> (obs (T+1, O), rewards (T,), terminated (T,))."""
    if env not in _REPLAY:
        def f(params, P, V, bad):
            ts = env.task.init_state(KEY, params.task)
            obs0 = env.task.observe(env._ctx(params, ts), P[0], V[0], ts)

            def body(ts, x):
                o, r, t, ts = env.transition(params, ts, *x)
                return ts, (o, r, t)
            _, (o, r, t) = lax.scan(body, ts, (P[:-1], P[1:], V[1:], bad))
            return jnp.concatenate([obs0[None], o]), r, t
        _REPLAY[env] = jax.jit(f, compiler_options=sim.EXACT_COMPILER_OPTIONS)
    return _REPLAY[env]


def _check_obs(task, ours, ref, where="", replay=True):
    assert ours.shape == ref.shape, where
    cols = np.ones(ref.shape[1], bool)
    for c in ORT_COLS.get(task, ()) if replay else ():
        cols[c] = False
        # evogym's angle is theta or 2 pi - theta by the sign of a cross sum, which is rounding
        # noise for an object that has barely turned; and there a cosine's last bit decides
        # whether it passes 1 and becomes 0.99999 (acos 4.5e-3): below 0.02 rad, only "small"
        a, b = ours[:, c], ref[:, c]
        small = lambda x: np.minimum(x, 2 * 3.1415926 - x) < 0.02
        assert np.array_equal(small(a), small(b)), f"{where}: orientation"
        d = np.minimum(np.abs(a - b), np.abs(a - (2 * 3.1415926 - b)))
        d = np.where(small(b), 0.0, d)
        assert np.max(d) <= ORT_TOL, f"{where}: orientation off by {np.max(d)}"
    bad = np.argwhere(ours[:, cols] != ref[:, cols])
    assert len(bad) == 0, f"{task}{where}: {len(bad)} obs entries differ, first (step, col) {bad[0]}"


def _check_rewards(task, ours, ref, where="", replay=True):
    if replay and task in ORT_REWARD:
        assert np.max(np.abs(ours - ref)) <= ORT_TOL, where
    else:
        assert np.array_equal(ours, ref), f"{where} max |dr| {np.abs(ours - ref).max()}"


def _world_group(task):
    """xdist group of a task: its world (tasks of one world share the physics executable, and
    a task's CI tests share its task-layer executable, when they run in one worker)."""
    return pytest.param(task, marks=pytest.mark.xdist_group("tasks_all-" + jaxvox.tasks.get(
        task).world))


BY_WORLD = [_world_group(t) for t in TASKS]


@pytest.mark.parametrize("task", BY_WORLD)
def test_task_matches_evogym(recorded, task):
    """World, start cell and the task layer, bit for bit, on every recorded step."""
    pairs = recorded(task)
    assert len(pairs) == N_SAMPLED + len(EDGES)
    env = jaxvox.make(task, "exact")
    fn = _replay_fn(env)
    moved = 0.0
    for k, (case, res) in enumerate(pairs):
        where = f" case {k}"
        assert res["robot_pos"] == list(C.ROBOT_START[task]) == list(env.task.robot_pos)
        params = _params(env, case, res)
        n = res["n_robot_points"]
        assert res["n_act"] == int(params.action_mask.sum())
        assert res["obs"].shape[1] == env.task.evogym_obs_dim(n) == int(params.obs_mask.sum())
        model = env.model(params, env.reset(KEY, params)[1].task)
        P = to_layout(model, res["pos"], res)          # also: same objects, same point counts
        V = to_layout(model, res["vel"], res)
        p0 = np.asarray(model.pos0)
        keep = np.asarray(model.point_mask)
        assert np.array_equal(P[0][keep] / 0.1, p0[keep] / 0.1), f"{where}: initial geometry"
        P[0] = p0
        # pad to T steps (an early stop repeats the last snapshot; only real steps compared)
        steps = res["steps"]
        P = np.concatenate([P, np.repeat(P[-1:], T_STEPS - steps, 0)])
        V = np.concatenate([V, np.repeat(V[-1:], T_STEPS - steps, 0)])
        bad = np.zeros(T_STEPS, bool)
        bad[:steps] = res["unstable_flags"]
        obs, rew, term = jax.device_get(fn(params, P, V, bad))
        obs = env.unpad_obs(obs, params)[:steps + 1]
        _check_obs(task, obs, res["obs"], where)
        _check_rewards(task, rew[:steps], res["rewards"], where)
        assert np.array_equal(term[:steps], res["terminated"]), where
        moved = max(moved, np.abs(res["rewards"]).max())
    assert moved > 0                                   # the episodes did something


def test_task_registry_and_layouts():
    """32 ids in evogym's order, the alias, gymnasium ids, obs = head + 2 n + tail."""
    assert len(jaxvox.TASK_NAMES) == 32 and set(jaxvox.TASK_NAMES) == set(C.ALL_TASKS)
    assert jaxvox.tasks.get("WingspanMaximizer-v0") is jaxvox.tasks.get("WingspanMazimizer-v0")
    import gymnasium
    for name in jaxvox.TASK_NAMES:
        assert "jaxvox/" + name in gymnasium.registry
        t = jaxvox.tasks.get(name)
        assert t.robot_pos == C.ROBOT_START[name]
        assert t.obs_size(52) == t.head + 104 + t.tail


def test_readme_task_table_matches_the_tasks():
    """The README's table: every id once, obs size head + 72 + tail (the 5x5 body's 36 points),
    25 actions, the task's episode length."""
    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == 5 and cells[0] in jaxvox.TASK_NAMES:
            rows[cells[0]] = cells
    assert sorted(rows) == sorted(jaxvox.TASK_NAMES)
    for name, (_, _, obs, act, steps) in rows.items():
        t = jaxvox.tasks.get(name)
        assert (int(obs), int(act), int(steps)) == (t.head + 72 + t.tail, 25,
                                                   t.max_episode_steps), name


def test_catcher_relocation_equals_fresh_build():
    """The new sim feature: objects moved without a rebuild equal a build at that offset (the
    bounding-box trees of the package and pegs do change with the offset), and reset draws the
    offsets from its key."""
    body = C.CORNER_TOUCH
    pos = C.ROBOT_START["Catcher-v0"]
    worlds = [sim.world.catcher_world(o) for o in sim.world.CATCHER_OFFSETS]
    base = sim.build(sim.world.catcher_world((0, 0)), body, pos)
    table = sim.relocate.relocation(base, worlds, ("package", "peg1", "peg2"))
    assert table.pos.shape[0] == 66
    trees = {tuple(np.asarray(table.node_child[v]).ravel()) for v in range(66)}
    assert len(trees) > 1                              # the trees depend on the offset
    for off in [(-6, 5), (4, 0), (2, 3)]:
        v = sim.world.CATCHER_OFFSETS.index(off)
        moved = sim.relocate.relocate(base, table, v)
        fresh = sim.build(sim.world.catcher_world(off), body, pos)
        assert jax.tree.structure(moved) == jax.tree.structure(fresh)
        for a, b in zip(jax.tree.leaves(moved), jax.tree.leaves(fresh)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    env = jaxvox.make("Catcher-v0")
    p = env.params(body)
    offs = {tuple(np.asarray(env.reset(jax.random.PRNGKey(k), p)[1].task.offset))
            for k in range(40)}
    assert len(offs) > 10 and all(o in sim.world.CATCHER_OFFSETS for o in offs)
    pr = env.params(body, offset=(-6, 5))
    _, st = env.reset(KEY, pr)
    ref = sim.build(sim.world.catcher_world((-6, 5)), body, pos)
    np.testing.assert_array_equal(np.asarray(st.sim.pos), np.asarray(ref.pos0))
    with pytest.raises(ValueError):
        env.params(body, offset=(5, 0))


# --- CI: one whole exact rollout per task ------------------------------------------------------

def _first_diff(ours, ref):
    """(step, col) of the first entry that differs, or None."""
    bad = np.argwhere(ours != ref)
    return None if len(bad) == 0 else tuple(bad[0].tolist())


def _physics(model, actions, mode):
    """The physics alone, `model` an argument: snapshots (T+1, N, 2) in metres, the unstable
    flag per step and the overflow flag. One executable per mode and set of model shapes."""
    def body(st, a):
        st, bad = sim.step(model, st, a, mode)
        return st, (st.snap_pos, st.snap_vel, bad)
    s0 = sim.init(model)
    last, (P, V, bad) = lax.scan(body, s0, actions)
    return (jnp.concatenate([s0.snap_pos[None], P]), jnp.concatenate([s0.snap_vel[None], V]),
            bad, last.overflow)


_PHYSICS = jax.jit(functools.partial(_physics, mode="exact"),
                   compiler_options=sim.EXACT_COMPILER_OPTIONS)


@pytest.mark.parametrize("task", BY_WORLD)
def test_one_rollout_exact_matches_evogym(recorded, task):
    """A whole exact-mode episode with physics: evogym's first sampled body of the task under
    its random actions, T_STEPS steps from the reset; positions, observations, rewards,
    terminated and unstable bit-identical to evogym's at every step.

    `env.step` is `sim.step` then `env.transition`; they run here as two programs, the physics
    over the whole episode first, then the task layer over our own snapshots, so that the
    physics executable is shared by the tasks of one world and the task layer's with
    `test_task_matches_evogym` (same xdist group)."""
    case, res = recorded(task)[0]
    assert res["steps"] == T_STEPS, "evogym's episode ended early: pick another case"
    env = jaxvox.make(task, "exact")
    params = _params(env, case, res)
    model = env.model(params, env.reset(KEY, params)[1].task)
    acts = jnp.asarray(env.pad_action(case["actions"][:T_STEPS], params))
    P, V, bad, overflow = jax.device_get(_PHYSICS(model, acts))
    assert not overflow, f"{task}: contact capacity overflow"
    keep = np.asarray(model.point_mask)
    pos = np.transpose(P[:, keep], (0, 2, 1)) / 0.1          # evogym records voxel units
    assert pos.shape == res["pos"].shape, f"{task}: point count"
    assert _first_diff(pos.reshape(T_STEPS + 1, -1), res["pos"].reshape(T_STEPS + 1, -1)) \
        is None, f"{task}: first position difference (step, entry) " \
        f"{_first_diff(pos.reshape(T_STEPS + 1, -1), res['pos'].reshape(T_STEPS + 1, -1))}"
    assert np.array_equal(bad, res["unstable_flags"]), f"{task}: unstable"
    obs, rew, term = jax.device_get(_replay_fn(env)(params, P, V, bad))
    obs = env.unpad_obs(obs, params)
    assert obs.shape == res["obs"].shape, f"{task}: observation size"
    assert _first_diff(obs, res["obs"]) is None, \
        f"{task}: first obs difference (step, col) {_first_diff(obs, res['obs'])}"
    assert _first_diff(rew, res["rewards"]) is None, \
        f"{task}: first reward difference (step,) {_first_diff(rew, res['rewards'])}"
    assert np.array_equal(term, res["terminated"]), f"{task}: terminated"


_PHYSICS_FAST: dict = {}


def _physics_fast(world):
    """Fast mode as users run it, with its world's XLA options (`sim.compiler_options`); one
    program per option set."""
    opts = sim.compiler_options("fast", world)
    key = None if opts is None else tuple(sorted(opts.items()))
    if key not in _PHYSICS_FAST:
        _PHYSICS_FAST[key] = jax.jit(functools.partial(_physics, mode="fast"),
                                     compiler_options=opts)
    return _PHYSICS_FAST[key]
# objects whose trajectory no non-bit-exact simulation can follow (docs/tasks.md): Traverser-v0's
# 27 loose blocks start exactly touching, and exact mode with every movable x moved by one ulp
# is 4.2e-2 voxel units off its own run after 2 steps; the robot and its observations are not
CHAOTIC_OBJECTS = {"Traverser-v0": "block"}


@pytest.mark.parametrize("task", BY_WORLD)
def test_one_rollout_fast_matches_evogym(recorded, task):
    """Fast mode, physics included, on the same episode as the exact test above for T_FAST
    steps: every point within 1e-9 voxel units of evogym's (Traverser-v0: the robot's; its
    blocks are chaotic, see CHAOTIC_OBJECTS), observations and rewards within 1e-9,
    terminated and unstable equal, no capacity overflow. (Symmetric edge bodies, where evogym's
    own discontinuities turn fast mode's last bits into jumps, are in the full protocol:
    docs/tasks.md.)"""
    case, res = recorded(task)[0]
    env = jaxvox.make(task, "exact")                 # the exact task layer on fast snapshots
    params = _params(env, case, res)
    model = env.model(params, env.reset(KEY, params)[1].task)
    acts = jnp.asarray(env.pad_action(case["actions"][:T_FAST], params))
    run = _physics_fast(env.task.world)
    P, V, bad, overflow = jax.device_get(run(model, acts))
    assert not overflow, f"{task}: contact capacity overflow"
    pos = np.transpose(P[:, np.asarray(model.point_mask)], (0, 2, 1)) / 0.1   # voxel units
    ref = res["pos"][:T_FAST + 1]
    assert pos.shape == ref.shape, f"{task}: point count"
    follow = np.ones(pos.shape[-1], bool)
    start = 0
    for name, count in res["objects"]:
        if CHAOTIC_OBJECTS.get(task) and name.startswith(CHAOTIC_OBJECTS[task]):
            follow[start:start + count] = False
        start += count
    dpos = np.abs(pos - ref)[:, :, follow].reshape(T_FAST + 1, -1).max(1)
    assert np.array_equal(bad, res["unstable_flags"][:T_FAST]), f"{task}: unstable"
    obs, rew, term = jax.device_get(_replay_fn(env)(params, P, V, bad))
    obs = env.unpad_obs(obs, params)
    dobs = np.abs(obs - res["obs"][:T_FAST + 1]).max(1)
    drew = np.abs(rew - res["rewards"][:T_FAST])
    print(f"{task}: fast over {T_FAST} steps, max |dpos| {dpos.max():.2g} voxels, "
          f"|dobs| {dobs.max():.2g}, |drew| {drew.max():.2g}")
    for name, d in (("position", dpos), ("observation", dobs), ("reward", drew)):
        assert d.max() <= 1e-9, f"{task}: {name} off by {d.max():.3g} (first step over " \
            f"1e-9: {int(np.argmax(d > 1e-9))})"
    assert np.array_equal(term, res["terminated"][:T_FAST]), f"{task}: terminated"


# --- the full protocol: whole rollouts with physics -----------------------------------------------

@pytest.mark.skipif(not SLOW, reason="whole rollouts of 25 tasks: set JAXVOX_SLOW_TESTS=1")
@pytest.mark.parametrize("task", TASKS)
def test_rollouts_exact_match_evogym(recorded, task):
    """Exact mode, physics included: every entry bit-identical for T_STEPS steps."""
    pairs = recorded(task)
    exact = jaxvox.rollouts(task, [c["body"] for c, _ in pairs],
                            [c["actions"][:T_STEPS] for c, _ in pairs], mode="exact",
                            goals=[r["goals"] for _, r in pairs],
                            episodes=[episode_params(task, r) for _, r in pairs])
    for k, ((case, res), ex) in enumerate(zip(pairs, exact)):
        where = f"{task} case {k}"
        assert not ex.overflow, f"{where}: contact capacity overflow"
        assert ex.observations.shape == res["obs"].shape, f"{where}: episode length"
        assert _first_diff(ex.observations, res["obs"]) is None, \
            f"{where}: first obs difference (step, col) {_first_diff(ex.observations, res['obs'])}"
        assert _first_diff(ex.rewards, res["rewards"]) is None, \
            f"{where}: first reward difference (step,) {_first_diff(ex.rewards, res['rewards'])}"
        assert np.array_equal(ex.terminated, res["terminated"]), f"{where}: terminated"
        assert np.array_equal(ex.unstable, res["unstable_flags"]), f"{where}: unstable"
    print(f"{task}: exact bit-identical x {T_STEPS}")


@pytest.mark.skipif(not SLOW, reason="whole rollouts of 25 tasks: set JAXVOX_SLOW_TESTS=1")
@pytest.mark.parametrize("task", TASKS)
def test_rollouts_fast_match_evogym(recorded, task):
    """Fast mode, physics included: within 1e-9 for T_FAST steps (docs/tasks.md lists the tasks
    where evogym's own discontinuities turn fast mode's last-bit differences into jumps)."""
    pairs = recorded(task)
    fast = jaxvox.rollouts(task, [c["body"] for c, _ in pairs],
                           [c["actions"][:T_FAST] for c, _ in pairs],
                           goals=[r["goals"] for _, r in pairs],
                           episodes=[episode_params(task, r) for _, r in pairs])
    worst, where_worst = 0.0, ""
    for k, ((case, res), fa) in enumerate(zip(pairs, fast)):
        where = f"{task} case {k}"
        assert not fa.overflow, f"{where}: contact capacity overflow"
        n = min(T_FAST, res["steps"])
        assert np.array_equal(fa.terminated[:n], res["terminated"][:n]), f"{where}: terminated"
        # dev[s - 1]: the worst entry of step s (its observation and reward), s = 1..n
        dev = np.maximum(np.abs(fa.observations[1:n + 1] - res["obs"][1:n + 1]).max(1),
                         np.abs(fa.rewards[:n] - res["rewards"][:n]))
        dev = np.maximum(dev, np.abs(fa.observations[0] - res["obs"][0]).max())
        if dev.max() > worst:
            over = np.argwhere(dev > 1e-9)
            worst = dev.max()
            where_worst = f"{where}, first step over 1e-9: {over[0][0] + 1 if len(over) else None}"
    print(f"{task}: fast max |d| {worst:.3g} over {T_FAST} ({where_worst})")
    assert worst <= 1e-9, f"fast max |d| {worst:.3g} ({where_worst})"
