"""The seven paper tasks (jaxvox.tasks), the functional env and rollouts, against evogym 2.0.0.

* The task layer alone: evogym's own recorded snapshots go through `env.transition`, and the
  observations and rewards must be bit-identical (the orientation entry: 1e-12, as XLA's acos
  is not glibc's and evogym's voxel-unit positions do not always determine the metres).
* Whole episodes in fast mode (physics included) for every task: 1e-9; one exact-mode episode
  bit-identical; evogym's self-collision instability case (-3, terminated at step 206).
* The env API: fixed shapes, masks, no retrace for a new body, vmap, wrappers, goals.
"""
from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import jaxvox
import sim
from jaxvox.envs.tasks import common as cm
from oracle import cases as C

TASKS = list(C.PAPER_TASKS)
ORT_TASKS = ("BridgeWalker-v0", "ObstacleTraverser-v1")
T_STEPS = 100
BIWALK_SEED = 91          # evogym's reset goals start 34, 34, 34: three reached on step one
KEY = jax.random.PRNGKey(0)


def sampled_bodies(evogym):
    return evogym.sample_bodies([1, 2])


def task_cases(evogym, T=T_STEPS):
    """Per task: 2 evogym-sampled bodies and the full 5x5 actuator body, random actions."""
    bodies = sampled_bodies(evogym) + [C.ALL_H_ACT]
    out = []
    for k, task in enumerate(TASKS):
        for j, b in enumerate(bodies):
            out.append(dict(task=task, body=b, seed=BIWALK_SEED,
                            actions=C.random_actions(C.n_actuators(b), T, 100 * k + j)))
    return out


@pytest.fixture(scope="module")
def recorded(evogym):
    cases = task_cases(evogym)
    unstable = dict(task=C.UNSTABLE_CASE["task"], body=C.UNSTABLE_CASE["body"],
                    actions=C.unstable_case_actions())
    results = evogym.record(cases + [unstable])
    return list(zip(cases, results[:-1])), (unstable, results[-1])


# --- evogym's snapshots into our layout ---------------------------------------------------------

def raw_from_voxels(v):
    """Metres p with p / 0.1 == v exactly (evogym records p / 0.1). Where two doubles map to
    the same v (mantissa >= 1.6), either is returned: only the orientation sees the difference."""
    r = np.asarray(v) * 0.1
    for _ in range(4):
        q = r / 0.1
        r = np.where(q > v, np.nextafter(r, -np.inf), np.where(q < v, np.nextafter(r, np.inf), r))
    assert np.array_equal(r / 0.1, v)
    return r


def to_layout(model, rec, meta):
    """(T, 2, n_points) evogym voxel units -> (T, N, 2) metres in the padded model layout."""
    raw = raw_from_voxels(rec)
    out = np.zeros((raw.shape[0],) + tuple(model.pos0.shape))
    nr = meta["n_robot_points"]
    assert nr == int(model.n_robot_points)
    out[:, :nr] = raw[:, :, :nr].transpose(0, 2, 1)
    off = nr
    assert [o[0] for o in meta["objects"][1:]] == [o[0] for o in model.objects]
    for (name, cnt), (_, start, mcount) in zip(meta["objects"][1:], model.objects):
        assert cnt == mcount
        out[:, start:start + cnt] = raw[:, :, off:off + cnt].transpose(0, 2, 1)
        off += cnt
    return out


_REPLAY = {}


def replay_fn(env, options):
    """jitted (params, P, V, unstable) -> (obs (T+1, O), rewards (T,), terminated (T,))."""
    if (env, options) not in _REPLAY:
        def f(params, P, V, bad):
            ts = env.task.init_state(KEY, params.task)
            obs0 = env.task.observe(env._ctx(params), P[0], V[0], ts)

            def body(ts, x):
                o, r, t, ts = env.transition(params, ts, *x)
                return ts, (o, r, t)
            _, (o, r, t) = lax.scan(body, ts, (P[:-1], P[1:], V[1:], bad))
            return jnp.concatenate([obs0[None], o]), r, t
        opts = sim.EXACT_COMPILER_OPTIONS if options == "exact" else None
        _REPLAY[env, options] = jax.jit(f, compiler_options=opts)
    return _REPLAY[env, options]


def check_obs(task, ours, ref, ort_tol=1e-12):
    assert ours.shape == ref.shape
    cols = np.ones(ref.shape[1], bool)
    if task in ORT_TASKS:
        cols[2] = False
        assert np.max(np.abs(ours[:, 2] - ref[:, 2])) <= ort_tol
    bad = np.argwhere(ours[:, cols] != ref[:, cols])
    assert len(bad) == 0, f"{task}: {len(bad)} obs entries differ, first (step, col) {bad[0]}"


def replay(case, res, options="exact"):
    env = jaxvox.make(case["task"], "exact")
    params = env.params(case["body"], goals=res["goals"])
    P = to_layout(params.model, res["pos"], res)
    V = to_layout(params.model, res["vel"], res)
    p0 = np.asarray(params.model.pos0)
    assert np.array_equal(P[0] / 0.1, p0 / 0.1)
    P[0] = p0                                   # the initial metres are known exactly
    obs, rew, term = jax.device_get(replay_fn(env, options)(params, P, V, res["unstable_flags"]))
    return env, params, env.unpad_obs(obs, params), rew, term


# --- the task layer on evogym's own snapshots ----------------------------------------------------

@pytest.mark.parametrize("options", ["exact", "default"])
@pytest.mark.parametrize("task", TASKS)
def test_task_layer_bit_exact_on_evogym_snapshots(recorded, task, options):
    """Also under XLA's default options: the task layer never needs EXACT_COMPILER_OPTIONS."""
    pairs, _ = recorded
    mine = [(c, r) for c, r in pairs if c["task"] == task]
    assert len(mine) == 3
    for case, res in mine:
        env, params, obs, rew, term = replay(case, res, options)
        assert obs.shape[1] == env.task.evogym_obs_dim(res["n_robot_points"])
        check_obs(task, obs, res["obs"])
        assert np.array_equal(rew, res["rewards"]), np.abs(rew - res["rewards"]).max()
        assert np.array_equal(term, res["terminated"])
        assert np.abs(res["rewards"]).max() > 0         # the steps did something
    if task == "BidirectionalWalker-v0":                # goals reached on step one are skipped
        res = mine[-1][1]
        assert res["goals"][:3] == [34, 34, 34] and res["goal_index"][1] == 3


def test_task_layer_unstable_step(recorded):
    _, (case, res) = recorded
    assert res["unstable_step"] == C.UNSTABLE_CASE["unstable_step"] == 206
    env, params, obs, rew, term = replay(case, res)
    check_obs(case["task"], obs, res["obs"])
    assert np.array_equal(rew, res["rewards"]) and np.array_equal(term, res["terminated"])
    assert term[206] and not term[:206].any()
    assert np.array_equal(obs[207], obs[206])            # the snapshot repeats
    assert rew[206] == -3.0                              # progress exactly 0, then -3


# --- whole episodes, physics included -----------------------------------------------------------

@pytest.mark.parametrize("task", TASKS)
def test_rollouts_fast_match_evogym(recorded, task):
    pairs, _ = recorded
    mine = [(c, r) for c, r in pairs if c["task"] == task]
    outs = jaxvox.rollouts(task, [c["body"] for c, _ in mine], [c["actions"] for c, _ in mine],
                           goals=[r["goals"] for _, r in mine])
    for (case, res), out in zip(mine, outs):
        assert not out.overflow
        assert out.observations.shape == res["obs"].shape
        assert np.max(np.abs(out.observations - res["obs"])) <= 1e-9
        assert np.max(np.abs(out.rewards - res["rewards"])) <= 1e-9
        assert np.array_equal(out.terminated, res["terminated"])
        assert np.array_equal(out.unstable, res["unstable_flags"])
        if res["goals"] is not None:
            assert list(out.goals) == res["goals"]


def test_rollout_exact_is_bit_identical(recorded):
    pairs, _ = recorded
    case, res = next((c, r) for c, r in pairs if c["task"] == "Walker-v0")
    T = 50
    out = jaxvox.rollout("Walker-v0", case["body"], case["actions"][:T], mode="exact")
    assert np.array_equal(out.observations, res["obs"][:T + 1])
    assert np.array_equal(out.rewards, res["rewards"][:T])
    assert not out.terminated.any()


def test_rollout_unstable_case(recorded):
    _, (case, res) = recorded
    out = jaxvox.rollout(case["task"], case["body"], case["actions"])
    assert len(out.rewards) == 207                       # stops after the first terminated step
    assert out.terminated[206] and out.unstable[206] and not out.terminated[:206].any()
    assert out.rewards[206] == -3.0
    assert np.array_equal(out.terminated, res["terminated"])
    # this self-colliding body is chaotic: fast mode leaves evogym's bits after ~110 steps
    # (1e-9 at ~120, 1e-2 by step 200) and still goes unstable at the same step
    assert np.max(np.abs(out.rewards[:100] - res["rewards"][:100])) <= 1e-9
    assert np.max(np.abs(out.observations[:101] - res["obs"][:101])) <= 1e-9


# --- the env API -------------------------------------------------------------------------------

def test_shapes_and_masks():
    bodies = [C.ALL_H_ACT, C.ONE_ROW, C.CORNER_TOUCH]
    for task in TASKS:
        env = jaxvox.make(task)
        reset = jax.jit(env.reset)
        for b in bodies:
            p = env.params(b)
            obs, st = reset(KEY, p)
            n = int(p.model.n_robot_points)
            assert obs.shape == (env.obs_size,) and p.obs_mask.shape == (env.obs_size,)
            assert p.action_mask.shape == (env.action_size,) == (25,)
            assert int(p.action_mask.sum()) == C.n_actuators(b)
            assert env.unpad_obs(obs, p).shape == (env.task.evogym_obs_dim(n),)
            assert np.all(np.asarray(obs)[~np.asarray(p.obs_mask)] == 0)
            # relative positions: x's then y's, centred
            h = env.task.head
            rel = env.unpad_obs(obs, p)[h:h + 2 * n]
            assert abs(rel[:n].sum()) < 1e-12 and abs(rel[n:].sum()) < 1e-12
    with pytest.raises(ValueError):
        jaxvox.make("Walker-v1")
    with pytest.raises(ValueError):
        jaxvox.make("Walker-v0", mode="approximate")


def test_new_body_never_retraces_and_vmap_matches():
    """One trace for batches of different bodies; a body's episode does not depend on its
    batch mates (the vmapped rollouts above match evogym body by body)."""
    env = jaxvox.make("BidirectionalWalker-v0")      # the smallest world, with a task state

    @chex.assert_max_traces(n=1)
    def episode(params, key, actions):
        obs, st = env.reset(key, params)

        def body(st, a):
            obs, st, r, term, trunc, info = env.step(key, st, a, params)
            return st, (obs, r, term)
        return lax.scan(body, st, actions)[1]

    run = jax.jit(jax.vmap(episode, in_axes=(0, None, 0)))
    bodies = [C.ALL_H_ACT, C.U_SHAPE, C.SOFT_ACTS]
    plist = [env.params(b) for b in bodies]
    acts = [env.pad_action(C.random_actions(C.n_actuators(b), 5, i), p)
            for i, (b, p) in enumerate(zip(bodies, plist))]
    batch = lambda sl: (jaxvox.stack_params(plist[sl]), KEY, jnp.asarray(np.stack(acts[sl])))
    first = jax.device_get(run(*batch(slice(0, 2))))
    second = jax.device_get(run(*batch(slice(1, 3))))
    for a, b in zip(first, second):                  # U_SHAPE: slot 1, then slot 0
        np.testing.assert_array_equal(a[1], b[0])
    assert not np.allclose(first[1][0], first[1][1])   # different bodies, different rewards
    assert first[0].shape == (2, 5, env.obs_size)


def test_time_limit_and_auto_reset():
    base = jaxvox.make("Walker-v0")
    assert base.max_episode_steps == 500
    assert jaxvox.TimeLimit(jaxvox.make("BidirectionalWalker-v0")).max_episode_steps == 1000
    env = jaxvox.AutoReset(jaxvox.TimeLimit(base, max_episode_steps=3))
    p = env.params(C.ALL_H_ACT)
    step = jax.jit(env.step)
    obs0, st = env.reset(KEY, p)
    a = jnp.full(25, 1.6)
    flags = []
    for k in range(7):
        obs, st, r, term, trunc, info = step(jax.random.PRNGKey(k), st, a, p)
        flags.append(bool(trunc))
        if trunc:
            np.testing.assert_array_equal(obs, obs0)             # reset observation
            assert int(st.steps) == 0 and int(st.env_state.sim.time) == 0
            assert not np.array_equal(info["final_obs"], obs0)
    assert flags == [False, False, True, False, False, True, False]


def test_success_bonus_and_termination():
    """Hand-made snapshots past each task's finish line (evogym's random episodes never get
    there): the bonus is added and the episode ends; Carrier-v1 has no finish line."""
    finish = {"Walker-v0": (9.9, 1.0), "BridgeWalker-v0": (6.0, 1.0),
              "ObstacleTraverser-v1": (5.9, 2.0), "Carrier-v0": (9.9, 1.0),
              "Pusher-v0": (9.9, 1.0), "Carrier-v1": (None, 0.0)}
    for task, (line, bonus) in finish.items():
        env = jaxvox.make(task)
        p = env.params(C.ALL_H_ACT)
        _, st = env.reset(KEY, p)
        R = p.model.robot_point_capacity
        pos = np.asarray(p.model.pos0)
        shift = (line or 9.9) - pos[:36, 0].mean() + 0.05
        post = pos.copy()
        post[:R, 0] += shift
        obs, rew, term, _ = env.transition(p, st.task, pos, post, np.zeros_like(pos), False)
        com = lambda q: np.mean((q[:36] / 0.1) * 0.1, axis=0)[0]
        if task.startswith("Carrier") or task == "Pusher-v0":
            assert bool(term) == (line is not None)
            continue                                          # package terms: other tests
        assert bool(term)
        assert float(rew) == pytest.approx(com(post) - com(pos) + bonus, abs=1e-12)
        # unstable: -3 on top, terminated
        _, rew_u, term_u, _ = env.transition(p, st.task, pos, pos, np.zeros_like(pos), True)
        assert bool(term_u) and float(rew_u) == -3.0


def test_bidirectional_goals_drawn_and_replayed():
    env = jaxvox.make("BidirectionalWalker-v0")
    task = env.task
    keys = jax.random.split(KEY, 200)
    draw = jax.vmap(lambda k: jaxvox.tasks.draw_goals(k, task.goal_capacity))
    goals, n = jax.device_get(draw(keys))
    for g, k in zip(goals, n):
        g = list(g[:k])
        assert all(20 <= x < 50 for x in g)
        d = np.cumsum(np.abs(np.diff([35] + g)))
        assert d[-1] >= 100 and (len(d) == 1 or d[-2] < 100)     # stops as soon as >= 100
    assert len({tuple(g[:k]) for g, k in zip(goals, n)}) > 150  # different keys, different goals
    # reset draws from its key; params with goals replay them on every reset
    p = env.params(C.ALL_H_ACT)
    _, s1 = env.reset(jax.random.PRNGKey(1), p)
    _, s2 = env.reset(jax.random.PRNGKey(2), p)
    drawn = [np.asarray(s.task.goals[:int(s.task.n_goals)]) for s in (s1, s2)]
    assert not np.array_equal(*drawn)
    pr = env.params(C.ALL_H_ACT, goals=[35, 48])
    obs, s = env.reset(jax.random.PRNGKey(3), pr)
    assert list(np.asarray(s.task.goals[:int(s.task.n_goals)])) == [35, 48]
    o = env.unpad_obs(obs, pr)
    assert o[-3] == 0 and o[-2] == 35 * 0.1
    # the first goal is reached at once (com 3.55 m): skipped, the reward is the second goal's
    pos = np.asarray(pr.model.pos0)
    _, rew, term, ts = env.transition(pr, s.task, pos, pos, np.zeros_like(pos), False)
    assert int(ts.current) == 1 and not bool(term) and float(rew) == 0.0
    # one goal only: reaching it ends the episode with +1
    p1 = env.params(C.ALL_H_ACT, goals=[36])
    _, s = env.reset(KEY, p1)
    _, rew, term, ts = env.transition(p1, s.task, pos, pos, np.zeros_like(pos), False)
    assert bool(term) and float(rew) == 1.0 and int(ts.current) == 1
    with pytest.raises(ValueError):
        env.params(C.ALL_H_ACT, goals=list(range(20, 60)))
    with pytest.raises(ValueError):
        jaxvox.make("Walker-v0").params(C.ALL_H_ACT, goals=[30])


def _packetwise(x):
    """Eigen's row-wise packet sum of the rows of x, transcribed: x[0], then blocks of four
    added pairwise, then the rest one by one."""
    m = len(x)
    s4, p, i = (m - 1) & ~3, x[0].copy(), 1
    while i < s4:
        p = p + ((x[i] + x[i + 1]) + (x[i + 2] + x[i + 3]))
        i += 4
    for j in range(i, m):
        p = p + x[j]
    return p


def np_orientation(pn, po):
    """C++ object_orientation_at_time transcribed in numpy with glibc's acos (math.acos), the
    Eigen orders written out (checked bit-identical to evogym on exact-mode snapshots)."""
    n = len(pn)
    full = lambda x: float(cm.eigen_sum(jnp.asarray(x), jnp.int32(n)))
    dn, do = pn - _packetwise(pn) / n, po - _packetwise(po) / n
    mn = np.sqrt(dn[:, 0] * dn[:, 0] + dn[:, 1] * dn[:, 1])
    mo = np.sqrt(do[:, 0] * do[:, 0] + do[:, 1] * do[:, 1])
    un, uo = dn / mn[:, None], do / mo[:, None]
    c = un[:, 0] * uo[:, 0] + un[:, 1] * uo[:, 1]
    c = np.where(mn * mo < 1e-7, 0.99999, c)
    c = np.where(c > 1, 0.99999, np.where(c < -1, -0.99999, c))
    theta = full(np.array([math.acos(v) for v in c]) * mo) / full(mo)
    cross = full(un[:, 0] * uo[:, 1] - un[:, 1] * uo[:, 0])
    return 2 * 3.1415926 - theta if cross > 0 else theta


def test_orientation_matches_cpp_transcription():
    env = jaxvox.make("BridgeWalker-v0")
    p = env.params(C.ALL_H_ACT)
    R, n = 52, int(p.model.n_robot_points)
    p0 = np.asarray(p.model.pos0[:R])
    f = jax.jit(lambda a, b, c, k, z: cm.orientation(a, b, c, k, z))
    rng = np.random.default_rng(0)
    diffs = []
    for k in range(40):
        ang = 0.0 if k == 0 else rng.uniform(-np.pi, np.pi) * 10.0 ** -rng.uniform(0, 6)
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        pn = p0.copy()
        pn[:n] = (p0[:n] - p0[:n].mean(0)) @ rot.T + p0[:n].mean(0) + rng.normal(size=2)
        pn[:n] += rng.normal(size=(n, 2)) * 1e-4 * (k % 3)
        ours = float(f(pn, p0, p.consts.n_robot, p.model.n_robot_points, p.consts.zero))
        ref = np_orientation(pn[:n], p0[:n])
        diffs.append(abs(ours - ref))
        if k == 0:
            assert ours == ref > 0              # at rest: the 0.99999 quirk, exactly
    diffs = np.array(diffs)
    assert diffs.max() <= 1e-15                 # XLA's acos vs glibc's: at most an ulp or so
    assert np.mean(diffs == 0) >= 0.5


def test_eigen_sums_follow_eigens_order():
    """Eigen's packet reduction orders (the orientation's sums), against a plain transcription."""
    def linear(x):
        n = len(x)
        al, al2 = n & ~1, n & ~3
        if al == 0:
            return x[0]
        p = x[0:2].copy()
        if al > 2:
            q = x[2:4].copy()
            for i in range(4, al2, 4):
                p, q = p + x[i:i + 2], q + x[i + 2:i + 4]
            p = p + q
            if al > al2:
                p = p + x[al2:al2 + 2]
        r = p[0] + p[1]
        for i in range(al, n):
            r = r + x[i]
        return r

    rng = np.random.default_rng(0)
    f = jax.jit(cm.eigen_rowwise_sum, compiler_options=sim.EXACT_COMPILER_OPTIONS)
    g = jax.jit(cm.eigen_sum, compiler_options=sim.EXACT_COMPILER_OPTIONS)
    seq_differs = 0
    for n in range(1, 53):
        x = rng.normal(size=(52, 2)) * 10.0 ** rng.uniform(-3, 3, size=(52, 1))
        assert np.array_equal(np.asarray(f(x, jnp.int32(n))), _packetwise(x[:n]))
        assert float(g(x[:, 0], jnp.int32(n))) == linear(x[:n, 0])
        seq_differs += float(g(x[:, 0], jnp.int32(n))) != float(np.cumsum(x[:n, 0])[-1])
    assert seq_differs > 5                   # the orders matter
