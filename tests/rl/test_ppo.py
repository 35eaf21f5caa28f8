"""Padded masked policy (jaxvox.rl.policy) and the batched PPO trainer (jaxvox.rl.ppo).

The Walker learning test is slow on a loaded 2-core CPU; it runs only with
JAXVOX_SLOW_TESTS=1.
"""
import functools
import math
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvox
from jaxvox.rl import policy as pol
from jaxvox.rl import ppo
from jaxvox.rl import ppo_core as core
from jaxvox.rl.stepwise import StepwisePPO

WALKER_BODY = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3],
                        [3, 3, 0, 3, 3]])
# two voxels touching only at a corner (duplicated point at (2, 2)), few points (n_in < 64)
CORNER_BODY = np.array([[0, 0, 0, 0, 0], [0, 3, 0, 0, 0], [0, 1, 3, 0, 0], [0, 0, 4, 4, 0],
                        [0, 0, 0, 0, 0]])
DIAG_BODY = np.array([[3, 3, 0, 0, 0], [3, 3, 0, 0, 0], [0, 0, 4, 2, 0], [0, 0, 1, 3, 0],
                      [0, 0, 0, 0, 0]])   # only diagonal contact: not a valid GA body, ok here
SMALL_BODY = np.array([[0, 0, 0, 0, 0], [0, 3, 3, 1, 0], [0, 2, 0, 4, 0], [0, 0, 0, 0, 0],
                       [0, 0, 0, 0, 0]])


@pytest.fixture(scope="module")
def walker_env():
    return jaxvox.make("Walker-v0")


# --------------------------------------------------------------------------------------------
# layout
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("body", [WALKER_BODY, CORNER_BODY, SMALL_BODY])
def test_point_keys_follow_simulator_order(walker_env, body):
    params = walker_env.params(body)
    keys = pol.point_keys(body)
    n = int(params.model.n_robot_points)
    assert len(keys) == n
    pos = np.asarray(params.model.pos0[:n])
    pred = np.array([[c, -r] for r, c, _ in keys]) * 0.1
    off = pos - pred
    np.testing.assert_allclose(off, np.broadcast_to(off[0], off.shape), atol=1e-9)
    assert len(set(keys)) == n                      # (r, c, k) identifies a point


def test_corner_contact_gives_duplicate_point():
    keys = pol.point_keys(DIAG_BODY)
    assert (2, 2, 0) in keys and (2, 2, 1) in keys
    slots = {pol.point_slot(*k) for k in keys}
    assert len(slots) == len(keys) and max(slots) < pol.N_POINT_SLOTS


@pytest.mark.parametrize("body", [WALKER_BODY, CORNER_BODY])
def test_layout_maps_env_obs_to_rck_slots(walker_env, body):
    params = walker_env.params(body)
    lay = pol.body_layout(walker_env, body)
    obs = np.arange(walker_env.obs_size, dtype=np.float64) + 1.0
    ev = walker_env.unpad_obs(obs, params)                    # evogym order
    x = np.asarray(pol.obs_to_slots(jnp.asarray(obs), lay))
    n_in = int(lay.n_in)
    assert n_in == ev.shape[0]
    order = np.asarray(lay.in_order)
    np.testing.assert_array_equal(x[order[:n_in]], ev)       # every entry lands in its slot
    assert np.count_nonzero(x) == n_in                          # and nothing else is set
    keys = pol.point_keys(body)
    head, R, n = walker_env.task.head, walker_env.robot_point_capacity, len(keys)
    for p, key in enumerate(keys):                              # x and y of point p
        assert order[head + p] == head + pol.point_slot(*key)
        assert order[head + n + p] == head + R + pol.point_slot(*key)
    # actions: grid-cell slots -> evogym's row-major actuator order
    a = jnp.arange(25.0)
    env_a = np.asarray(pol.slots_to_action(a, lay))
    cells = [r * 5 + c for r, c in pol.actuator_cells(body)]
    np.testing.assert_array_equal(env_a[:len(cells)], cells)
    assert np.all(env_a[len(cells):] == 1.0)


# --------------------------------------------------------------------------------------------
# network
# --------------------------------------------------------------------------------------------


class Unpadded(nn.Module):
    """ikostrikov's MLPBase + DiagGaussian at the body's true sizes, plain flax."""
    n_act: int

    @nn.compact
    def __call__(self, x):
        o = nn.initializers.orthogonal
        d = lambda f, g, name: nn.Dense(f, kernel_init=o(g), bias_init=nn.initializers.zeros,
                                        name=name)
        s2 = math.sqrt(2.0)
        h = jnp.tanh(d(64, s2, "actor_0")(x))
        h = jnp.tanh(d(64, s2, "actor_2")(h))
        g = jnp.tanh(d(64, s2, "critic_0")(x))
        g = jnp.tanh(d(64, s2, "critic_2")(g))
        value = d(1, s2, "critic_linear")(g)[..., 0]
        mean = d(self.n_act, 1.0, "fc_mean")(h)
        log_std = self.param("log_std", nn.initializers.zeros, (self.n_act,))
        return mean, log_std, value


@pytest.mark.parametrize("body", [WALKER_BODY, SMALL_BODY])
def test_padded_init_equals_unpadded_network(walker_env, body):
    lay = pol.body_layout(walker_env, body)
    n_in, n_act = int(lay.n_in), int(lay.n_act)
    key = jax.random.key(7)
    net = pol.ActorCritic()
    pv = jax.jit(pol.init_params, static_argnums=0)(net, key, lay)
    ref = Unpadded(n_act)
    rv = ref.init(key, jnp.zeros(n_in, jnp.float32))
    x = jax.random.normal(jax.random.key(1), (5, n_in), jnp.float32)   # evogym-order inputs
    xp = jnp.zeros((5, lay.in_mask.shape[0]), jnp.float32).at[:, lay.in_order[:n_in]].set(x)
    m, ls, v = net.apply(pv, xp, lay)
    rm, rls, rv_ = ref.apply(rv, x)
    cells = np.asarray(lay.act_cell[:n_act])
    np.testing.assert_allclose(np.asarray(m)[:, cells], rm, atol=2e-5)
    np.testing.assert_allclose(v, rv_, atol=2e-5)
    np.testing.assert_array_equal(np.asarray(ls)[cells], rls)
    # the padded kernel holds exactly the unpadded one in the body's slots, zeros elsewhere
    k = np.asarray(pv["params"]["actor_0"]["kernel"])
    np.testing.assert_allclose(k[np.asarray(lay.in_order[:n_in])],
                               rv["params"]["actor_0"]["kernel"], atol=2e-6)
    absent = ~np.asarray(lay.in_mask)
    assert np.all(k[absent] == 0.0)
    km = np.asarray(pv["params"]["fc_mean"]["kernel"])
    assert np.all(km[:, ~np.asarray(lay.out_mask)] == 0.0)
    # and it is orthogonal with the right gain: (fan_in, 64) columns or rows orthonormal
    kk = k[np.asarray(lay.in_order[:n_in])] / math.sqrt(2.0)
    gram = kk.T @ kk if n_in >= 64 else kk @ kk.T
    np.testing.assert_allclose(gram, np.eye(gram.shape[0]), atol=1e-5)


def test_masked_slots_get_zero_gradient_and_change_nothing(walker_env):
    lay = pol.body_layout(walker_env, CORNER_BODY)
    net = pol.ActorCritic()
    pv = pol.init_params(net, jax.random.key(0), lay)
    I = lay.in_mask.shape[0]
    in_mask, out_mask = np.asarray(lay.in_mask), np.asarray(lay.out_mask)
    x = jax.random.normal(jax.random.key(1), (6, I), jnp.float32)
    a = jax.random.normal(jax.random.key(2), (6, 25), jnp.float32) + 1.0

    def outputs(p, x, a):
        mean, log_std, value = net.apply(p, x, lay)
        lp = pol.log_prob(mean, log_std, a, lay)
        ent = pol.entropy(log_std, lay)
        return lp, ent, value, jnp.where(lay.out_mask, mean, 0.0)

    def loss(p):
        lp, ent, value, _ = outputs(p, x, a)
        return jnp.sum(lp) + ent + jnp.sum(value ** 2)

    g = jax.grad(loss)(pv)["params"]
    for name in ("actor_0", "critic_0"):
        assert np.all(np.asarray(g[name]["kernel"])[~in_mask] == 0.0)
        assert np.any(np.asarray(g[name]["kernel"])[in_mask] != 0.0)
    assert np.all(np.asarray(g["fc_mean"]["kernel"])[:, ~out_mask] == 0.0)
    assert np.all(np.asarray(g["fc_mean"]["bias"])[~out_mask] == 0.0)
    assert np.all(np.asarray(g["log_std"])[~out_mask] == 0.0)
    assert np.any(np.asarray(g["log_std"])[out_mask] != 0.0)

    # garbage in every masked parameter and masked input changes no output
    p2 = jax.tree.map(lambda t: t, pv)
    prm = dict(p2["params"])
    noise = lambda shape, s: 100.0 * jax.random.normal(jax.random.key(s), shape, jnp.float32)
    for s, name in enumerate(("actor_0", "critic_0")):
        k = prm[name]["kernel"]
        prm[name] = dict(prm[name], kernel=jnp.where(lay.in_mask[:, None], k,
                                                     noise(k.shape, 10 + s)))
    km = prm["fc_mean"]["kernel"]
    prm["fc_mean"] = dict(kernel=jnp.where(lay.out_mask[None], km, noise(km.shape, 20)),
                          bias=jnp.where(lay.out_mask, 0.0, noise((25,), 21)))
    prm["log_std"] = jnp.where(lay.out_mask, prm["log_std"], noise((25,), 22))
    p2 = {"params": prm}
    x2 = jnp.where(lay.in_mask, x, noise(x.shape, 23))
    a2 = jnp.where(lay.out_mask, a, noise(a.shape, 24))
    for u, w in zip(outputs(pv, x, a), outputs(p2, x2, a2)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(w))


# --------------------------------------------------------------------------------------------
# trainer
# --------------------------------------------------------------------------------------------


def test_eval_schedule_matches_paper():
    ev = ppo.PPOConfig().eval_updates()
    np.testing.assert_array_equal(ev, np.arange(0, 1001, 50))     # j = 0 skipped by the gate
    assert list(ppo.PPOConfig(num_updates=7, eval_interval=3).eval_updates()) == [0, 3, 6]
    assert list(ppo.PPOConfig(num_updates=5, eval_interval=3).eval_updates()) == [0, 3, 4]


TINY = ppo.PPOConfig(num_envs=2, num_steps=8, num_updates=3, update_epochs=2, num_minibatches=2,
                     eval_interval=2, max_episode_steps=8, eval_min_episodes=1)


@pytest.fixture(scope="module")
def tiny_train():
    return jax.jit(ppo.make_train(TINY), compiler_options=ppo.compiler_options(TINY))


@pytest.mark.xdist_group("ppo-tiny-train")   # one compilation of tiny_train
def test_a_body_trains_the_same_beside_any_other(tiny_train):
    """A body's training depends only on its own body and key: not on the other bodies of the
    batch nor on its slot. [A, B], [A, A] and [B, A] (keys swapped with the bodies) give each
    body the same bits; one batch size, so one compiled program."""
    keys = jax.random.split(jax.random.key(3), 2)
    run = lambda k, bs: tiny_train(k, ppo.make_bodies(TINY, bs))  # noqa: E731
    both = run(keys, [WALKER_BODY, SMALL_BODY])
    twin = run(keys, [WALKER_BODY, WALKER_BODY])
    swapped = run(keys[::-1], [SMALL_BODY, WALKER_BODY])
    pick = lambda r, i: jax.tree.map(lambda x: np.asarray(x[i]), (   # noqa: E731
        r.final_params, r.eval_returns, r.fitness, r.metrics.value_loss))
    for (r, i), j in (((twin, 0), 0), ((swapped, 1), 0), ((swapped, 0), 1)):
        jax.tree.map(np.testing.assert_array_equal, pick(r, i), pick(both, j))
    assert not np.array_equal(np.asarray(twin.eval_returns[1]), np.asarray(both.eval_returns[1]))
    # training changed the network, evaluations ran (episodes of 8 steps finish), and the
    # fitness is the best evaluation
    lay0 = jax.tree.map(lambda x: x[0], ppo.make_bodies(TINY, [WALKER_BODY]).layout)
    p0 = pol.init_params(ppo.network(TINY), jax.random.split(keys[0], 3)[0], lay0)
    d = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a[0] - b))), both.final_params, p0)
    assert max(jax.tree.leaves(d)) > 0
    ev = np.asarray(both.eval_returns)
    assert ev.shape == (2, 2) and np.all(np.isfinite(ev))
    np.testing.assert_allclose(both.fitness, ev.max(axis=1))
    # same key, same result (CPU)
    again = tiny_train(keys, ppo.make_bodies(TINY, [WALKER_BODY, SMALL_BODY]))
    np.testing.assert_array_equal(np.asarray(again.eval_returns), ev)


@pytest.mark.skipif(os.environ.get("JAXVOX_SLOW_TESTS") != "1",
                    reason="slow: set JAXVOX_SLOW_TESTS=1")
def test_short_training_improves_walker():
    cfg = ppo.PPOConfig(num_updates=41, eval_interval=10, max_episode_steps=128)
    train = jax.jit(ppo.make_train(cfg), compiler_options=ppo.compiler_options(cfg))
    res = train(jax.random.key(1), ppo.make_bodies(cfg, [WALKER_BODY]))
    ev = np.asarray(res.eval_returns[0])
    assert np.isfinite(ev[1]) and ev[-1] > ev[1] + 0.1, ev


@pytest.mark.xdist_group("ppo-tiny-train")   # one compilation of tiny_train
def test_stepwise_equals_one_program(tiny_train):
    """Training stepwise, one update per call (with a checkpoint round trip through plain arrays
    after the first) gives every bit of the one-program training."""
    keys = jax.random.split(jax.random.key(3), 2)
    bodies = ppo.make_bodies(TINY, [WALKER_BODY, SMALL_BODY])
    want = tiny_train(keys, bodies)
    stepwise = StepwisePPO(TINY)
    ck = stepwise.advance(stepwise.begin(keys, bodies), bodies, 1)
    arrays = stepwise.to_arrays(ck)
    assert all(isinstance(a, np.ndarray) and a.dtype != object for a in arrays.values())
    ck = stepwise.from_arrays(arrays, keys, bodies)
    while ck.done < TINY.num_updates:
        ck = stepwise.advance(ck, bodies, 1)
    assert stepwise.advance(ck, bodies, 5) is ck                 # nothing left to train
    assert ck.done == TINY.num_updates
    got = stepwise.result(ck)
    for u, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(w))
    with pytest.raises(ValueError, match="does not fit"):
        stepwise.from_arrays(arrays, keys[:1], ppo.make_bodies(TINY, [WALKER_BODY]))


@pytest.mark.xdist_group("ppo-tiny-train")   # one compilation of tiny_train
def test_an_unstable_body_leaves_its_batch_alone(tiny_train):
    """A body that evogym finds unstable at every step (NaN targets on its actuated springs:
    what a NaN action does, here through NaN rest lengths so that the compiled program is the
    same) beside a normal one: the normal body trains to the same bits as beside a healthy
    body, and the unstable one trains on finite numbers, every episode one step of -3."""
    keys = jax.random.split(jax.random.key(3), 2)
    good = ppo.make_bodies(TINY, [WALKER_BODY, SMALL_BODY])
    m = good.env.model
    rest = jnp.where((jnp.arange(2)[:, None] == 1) & (m.act_count > 0), jnp.nan, m.rest)
    bad = good.replace(env=good.env.replace(model=m.replace(rest=rest)))
    r_good, r_bad = tiny_train(keys, good), tiny_train(keys, bad)
    pick = lambda r, i: jax.tree.map(lambda x: np.asarray(x[i]), (   # noqa: E731
        r.final_params, r.final_obs_stats, r.eval_returns, r.fitness, r.metrics))
    jax.tree.map(np.testing.assert_array_equal, pick(r_bad, 0), pick(r_good, 0))
    mine = pick(r_bad, 1)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(mine))
    np.testing.assert_array_equal(np.asarray(r_bad.eval_returns[1]), -3.0)
    # 2 envs x 8 steps per update, every step ends an episode
    np.testing.assert_array_equal(np.asarray(r_bad.metrics.episodes[1]), [16, 32, 48])
    assert not np.array_equal(np.asarray(r_good.eval_returns[1]), -3.0)


@pytest.mark.skipif(os.environ.get("JAXVOX_SLOW_TESTS") != "1",
                    reason="slow: set JAXVOX_SLOW_TESTS=1 (two env-step compilations, ~90 s CPU)")
def test_evaluate_and_its_recorded_episode_agree():
    """`evaluate` (the fitness, a while loop) and `evaluate_episode` (the replay, a scan over
    the time limit) are one episode: the same return, and the recording stops moving once it
    ends."""
    cfg = ppo.PPOConfig(max_episode_steps=12)
    su = ppo.setup(cfg)
    one = jax.tree.map(lambda x: x[0], ppo.make_bodies(cfg, [SMALL_BODY]))
    params = pol.init_params(su.net, jax.random.key(0), one.layout)
    stats = core.stats_init(su.eval_env.obs_size)
    args = (params, stats, one.env, one.layout, jax.random.key(3))
    ret = jax.jit(functools.partial(ppo.evaluate, su))(*args)
    pos, done, ret2 = jax.jit(functools.partial(ppo.evaluate_episode, su))(*args)
    assert np.isfinite(float(ret)) and float(ret) == float(ret2)
    assert pos.shape == (12,) + one.env.model.pos0.shape and not bool(done[0])
    assert not np.array_equal(np.asarray(pos[0]), np.asarray(pos[-1]))     # the robot moved


def test_host_batching_compiles_no_xla_program(walker_env, caplog):
    """Stacking bodies (env params, slot layouts), padding the batch to the devices and cutting
    the padding off a result run on the host: no eager XLA program is compiled (each new shape
    of an eager jnp op compiled one: ~570 at a start of `python -m jaxvox.evolve`), and the
    values, dtypes and typed keys are jnp's."""
    import sim.shard
    plist = [walker_env.params(b) for b in (WALKER_BODY, SMALL_BODY, CORNER_BODY)]
    lays = [pol.body_layout(walker_env, b) for b in (WALKER_BODY, SMALL_BODY, CORNER_BODY)]
    keys = jax.random.split(jax.random.key(3), 3)
    want = jax.tree.map(lambda *x: jnp.stack(x), *plist)
    with jax.log_compiles(True), caplog.at_level("DEBUG"):
        caplog.clear()
        got = jaxvox.stack_params(plist)
        lay = pol.stack_layouts(lays)
        (pk, pb, pl), n = sim.shard.pad_batch((keys, got, lay), 2)
        cut = jax.tree.map(lambda x: sim.shard.take_rows(x, np.arange(3)), pb)
        compiled = [r.getMessage() for r in caplog.records if "XLA compilation" in r.getMessage()]
    assert compiled == [], compiled
    assert n == 3 and pk.shape == (4,) and jax.dtypes.issubdtype(pk.dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.key_data(pk)[3], jax.random.key_data(keys)[2])
    for u, w, c in zip(jax.tree.leaves(got), jax.tree.leaves(want), jax.tree.leaves(cut)):
        assert u.dtype == w.dtype and c.dtype == w.dtype
        np.testing.assert_array_equal(u, w)
        np.testing.assert_array_equal(c, w)
    for u, p in zip(jax.tree.leaves(pb), jax.tree.leaves(got)):
        assert u.shape[0] == 4
        np.testing.assert_array_equal(u[3], p[2])
    np.testing.assert_array_equal(jax.tree.leaves(pl)[0][:3], jax.tree.leaves(lay)[0])
    # under a trace the same helpers stay jnp
    traced = jax.jit(lambda ps: sim.shard.stack_rows(ps))(jax.tree.leaves(plist[0])[:1] * 2)
    np.testing.assert_array_equal(traced, np.stack(jax.tree.leaves(plist[0])[:1] * 2))


_F32_TRAIN = r"""
import dataclasses, json
import jax, jax.numpy as jnp, numpy as np
assert not jax.config.jax_enable_x64
from sim import xla_cache; xla_cache.enable()   # the suite's cache (tests/conftest.py)
from jaxvox.rl import policy as pol, ppo
from tests.rl.test_ppo import TINY, WALKER_BODY, SMALL_BODY
cfg = dataclasses.replace(TINY, precision="float32")
train = jax.jit(ppo.make_train(cfg), compiler_options=ppo.compiler_options(cfg))
bodies = ppo.make_bodies(cfg, [WALKER_BODY, SMALL_BODY])
keys = jax.random.split(jax.random.key(3), 2)
res = train(keys, bodies)
lay0 = jax.tree.map(lambda x: x[0], bodies.layout)
p0 = pol.init_params(ppo.network(cfg), jax.random.split(keys[0], 3)[0], lay0)
d = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a[0] - b))), res.final_params, p0)
print(json.dumps({"model": str(bodies.env.model.pos0.dtype),
                  "eval": np.asarray(res.eval_returns).tolist(),
                  "eval_dtype": str(res.eval_returns.dtype),
                  "fitness": np.asarray(res.fitness).tolist(), "changed": max(jax.tree.leaves(d))}))
"""


def test_float32_trains_without_x64():
    """PPO on float32 envs (sim.precision) in a process without x64, as a float32 user runs
    it: it trains (finite evaluations, a changed network, the fitness the best evaluation)."""
    import json
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    r = subprocess.run([sys.executable, "-c", _F32_TRAIN], cwd=root, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["model"] == "float32" and out["eval_dtype"] == "float32"
    ev = np.asarray(out["eval"], dtype=np.float64)
    assert np.isfinite(ev).all()
    np.testing.assert_array_equal(np.asarray(out["fitness"]), ev.max(axis=1))
    assert out["changed"] > 0
