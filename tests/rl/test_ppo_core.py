"""Unit tests for jaxvox.rl.ppo_core: normalisers, GAE, PPO losses, masked Gaussian, LR schedule.

References are written out here in plain NumPy (float64): a RunningMeanStd / VecNormalize
re-implementation, a Python GAE loop, hand-worked GAE numbers and direct loss formulas.
"""

import math

import jax

jax.config.update("jax_enable_x64", True)  # the package does this too; needed for f64 cases

import chex
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxvox.rl import ppo_core as pc

DTYPES = [jnp.float32, jnp.float64]


def _tol(dtype):
    return dict(rtol=2e-5, atol=2e-5) if dtype == jnp.float32 else dict(rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# NumPy references
# ---------------------------------------------------------------------------------------------


class NpRunningMeanStd:
    """SB3 RunningMeanStd semantics, re-written in NumPy float64."""

    def __init__(self, shape=(), epsilon=1e-4):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = epsilon

    def update(self, arr):
        arr = np.asarray(arr, np.float64)
        b_mean, b_var, b_count = arr.mean(axis=0), arr.var(axis=0), arr.shape[0]
        delta = b_mean - self.mean
        tot = self.count + b_count
        self.mean = self.mean + delta * b_count / tot
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / tot
        self.var = m2 / tot
        self.count = tot


def np_welford(samples, prior_count=1e-4):
    """One-sample-at-a-time Welford over rows, starting from RunningMeanStd's prior
    (mean 0, var 1, weight `prior_count`): returns (mean, population var)."""
    mean = np.zeros(samples.shape[1:])
    m2 = np.ones(samples.shape[1:]) * prior_count
    k = prior_count
    for x in samples:
        k += 1.0
        d = x - mean
        mean = mean + d / k
        m2 = m2 + d * (x - mean)
    return mean, m2 / k


def np_gae(rewards, values, dones, last_value, gamma, lam):
    T = rewards.shape[0]
    adv = np.zeros_like(rewards, dtype=np.float64)
    next_adv = np.zeros_like(last_value, dtype=np.float64)
    for t in reversed(range(T)):
        next_v = last_value if t == T - 1 else values[t + 1]
        nd = 1.0 - dones[t].astype(np.float64)
        delta = rewards[t] + gamma * next_v * nd - values[t]
        next_adv = delta + gamma * lam * nd * next_adv
        adv[t] = next_adv
    return adv, adv + values


# ---------------------------------------------------------------------------------------------
# 1. Normalisers
# ---------------------------------------------------------------------------------------------


def test_stats_init_matches_running_mean_std():
    s = pc.stats_init((3,), jnp.float64)
    np.testing.assert_array_equal(np.asarray(s.mean), np.zeros(3))
    np.testing.assert_array_equal(np.asarray(s.var), np.ones(3))
    assert float(s.count) == pytest.approx(1e-4, rel=0, abs=0)
    assert s.mean.dtype == jnp.float64 and s.count.shape == ()


@pytest.mark.parametrize("dtype", DTYPES)
def test_stats_update_matches_numpy_running_mean_std(dtype):
    rng = np.random.default_rng(0)
    ref = NpRunningMeanStd((5,))
    stats = pc.stats_init((5,), dtype)
    update = jax.jit(pc.stats_update)
    batches = []
    for i in range(8):
        n = 4 if i % 2 == 0 else 7  # different batch sizes
        batch = rng.normal(loc=[0.0, 3.0, -2.0, 10.0, 0.5], scale=[1.0, 0.1, 5.0, 2.0, 0.01], size=(n, 5))
        batches.append(batch)
        ref.update(batch)
        stats = update(stats, jnp.asarray(batch, dtype))
        assert stats.mean.dtype == dtype and stats.var.dtype == dtype and stats.count.dtype == dtype
        np.testing.assert_allclose(np.asarray(stats.mean), ref.mean, **_tol(dtype))
        np.testing.assert_allclose(np.asarray(stats.var), ref.var, **_tol(dtype))
        np.testing.assert_allclose(float(stats.count), ref.count, rtol=1e-7)
    # And against a sample-by-sample Welford over all data with the same prior.
    w_mean, w_var = np_welford(np.concatenate(batches))
    np.testing.assert_allclose(np.asarray(stats.mean), w_mean, **_tol(dtype))
    np.testing.assert_allclose(np.asarray(stats.var), w_var, rtol=1e-5 if dtype == jnp.float32 else 1e-10)


def test_stats_update_mask_leaves_padded_slots_untouched():
    rng = np.random.default_rng(1)
    mask = np.array([1, 1, 0, 1, 0], bool)
    stats = pc.stats_init((5,), jnp.float64)
    ref = NpRunningMeanStd((3,))
    for _ in range(5):
        batch = rng.normal(size=(6, 5)) * 3 + 1
        batch[:, ~mask] = np.nan  # garbage in padded slots must not leak
        stats = pc.stats_update(stats, jnp.asarray(batch), mask=jnp.asarray(mask))
        ref.update(batch[:, mask])
    np.testing.assert_array_equal(np.asarray(stats.mean)[~mask], 0.0)
    np.testing.assert_array_equal(np.asarray(stats.var)[~mask], 1.0)
    np.testing.assert_allclose(np.asarray(stats.mean)[mask], ref.mean, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(stats.var)[mask], ref.var, rtol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_normalize_obs_formula_clip_and_mask(dtype):
    rng = np.random.default_rng(2)
    stats = pc.RunningStats(
        mean=jnp.asarray([1.0, -2.0, 0.0, 5.0], dtype),
        var=jnp.asarray([4.0, 0.25, 1e-12, 9.0], dtype),
        count=jnp.asarray(10.0, dtype),
    )
    obs = rng.normal(size=(3, 4))
    obs[0, 2] = 1.0  # var ~0 -> huge value -> clipped to 10
    expected = np.clip((obs - np.asarray(stats.mean, np.float64)) / np.sqrt(np.asarray(stats.var, np.float64) + 1e-8), -10, 10)
    out = jax.jit(pc.normalize_obs)(stats, jnp.asarray(obs, dtype))
    assert out.dtype == dtype and out.shape == (3, 4)
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-5 if dtype == jnp.float32 else 1e-12)
    assert float(out[0, 2]) == 10.0

    mask = jnp.asarray([1, 0, 1, 0], bool)
    obs_nan = obs.copy()
    obs_nan[:, 1] = np.nan
    obs_nan[:, 3] = np.inf
    out_m = pc.normalize_obs(stats, jnp.asarray(obs_nan, dtype), mask=mask)
    out_m = np.asarray(out_m)
    assert np.all(out_m[:, [1, 3]] == 0.0) and not np.any(np.signbit(out_m[:, [1, 3]]))
    np.testing.assert_allclose(out_m[:, [0, 2]], expected[:, [0, 2]], rtol=1e-5 if dtype == jnp.float32 else 1e-12)


def np_vecnormalize_rewards(rewards, dones, gamma, clip=10.0, eps=1e-8):
    """VecNormalize(training=True) reward path over a (T, n_envs) rollout, NumPy float64."""
    T, n = rewards.shape
    rms = NpRunningMeanStd(())
    returns = np.zeros(n)
    out = np.zeros((T, n))
    for t in range(T):
        returns = returns * gamma + rewards[t]
        rms.update(returns)
        out[t] = np.clip(rewards[t] / np.sqrt(rms.var + eps), -clip, clip)
        returns[dones[t]] = 0.0
    return out, returns, rms


@pytest.mark.parametrize("dtype", DTYPES)
def test_reward_norm_matches_numpy_vecnormalize(dtype):
    rng = np.random.default_rng(3)
    T, n = 60, 4
    rewards = rng.normal(loc=0.3, scale=2.0, size=(T, n))
    rewards[0] = 1.0 + 1e-3 * rng.normal(size=n)  # tiny return spread at t=0 -> clipped at 10
    rewards[5, 1] = 500.0  # a spike
    dones = rng.random((T, n)) < 0.1
    ref_out, ref_ret, ref_rms = np_vecnormalize_rewards(rewards, dones, 0.99)

    def body(state, xs):
        r, d = xs
        return pc.reward_norm_update(state, r, d, 0.99)

    state0 = pc.reward_norm_init(n, dtype)
    state, out = jax.jit(lambda s, r, d: jax.lax.scan(body, s, (r, d)))(
        state0, jnp.asarray(rewards, dtype), jnp.asarray(dones)
    )
    assert out.dtype == dtype and state.ret.dtype == dtype
    tol = dict(rtol=5e-5, atol=5e-5) if dtype == jnp.float32 else dict(rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out), ref_out, **tol)
    np.testing.assert_allclose(np.asarray(state.ret), ref_ret, **tol)
    np.testing.assert_allclose(float(state.stats.var), ref_rms.var, **tol)
    np.testing.assert_allclose(float(state.stats.mean), ref_rms.mean, **tol)
    # the reference itself clipped something and zeroed some returns -> paths exercised
    assert np.any(np.abs(ref_out) == 10.0)
    assert np.any(dones)


def test_reward_norm_first_step_by_hand():
    # ret = r, var of the 2-sample batch {1, 3} combined with the prior (var 1, count 1e-4).
    state = pc.reward_norm_init(2, jnp.float64)
    state, out = pc.reward_norm_update(state, jnp.array([1.0, 3.0]), jnp.array([False, True]), 0.99)
    c0, n = 1e-4, 2.0
    delta = 2.0
    var = (1.0 * c0 + 1.0 * n + delta**2 * c0 * n / (c0 + n)) / (c0 + n)
    np.testing.assert_allclose(np.asarray(out), np.array([1.0, 3.0]) / math.sqrt(var + 1e-8), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(state.ret), [1.0, 0.0])  # env 1 done -> zeroed


# ---------------------------------------------------------------------------------------------
# 2. GAE
# ---------------------------------------------------------------------------------------------


def test_gae_hand_worked_example():
    # gamma 0.9, lam 0.8 -> gamma*lam = 0.72; episode ends after step 1.
    rewards = jnp.array([1.0, 2.0, 0.0, 3.0])
    values = jnp.array([0.5, 1.0, 2.0, 1.5])
    dones = jnp.array([False, True, False, False])
    last_value = jnp.array(2.0)
    # delta_3 = 3 + 0.9*2.0 - 1.5       = 3.3     A_3 = 3.3
    # delta_2 = 0 + 0.9*1.5 - 2.0       = -0.65   A_2 = -0.65 + 0.72*3.3 = 1.726
    # delta_1 = 2 + 0 (done)  - 1.0     = 1.0     A_1 = 1.0  (no continuation past done)
    # delta_0 = 1 + 0.9*1.0 - 0.5       = 1.4     A_0 = 1.4 + 0.72*1.0 = 2.12
    expected_adv = np.array([2.12, 1.0, 1.726, 3.3])
    expected_ret = np.array([2.62, 2.0, 3.726, 4.8])
    adv, ret = pc.gae(rewards, values, dones, last_value, 0.9, 0.8)
    np.testing.assert_allclose(np.asarray(adv), expected_adv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ret), expected_ret, rtol=1e-12, atol=1e-12)


def test_gae_last_step_done_ignores_last_value():
    r = jnp.array([1.0, 1.0])
    v = jnp.array([0.0, 0.0])
    adv_a, _ = pc.gae(r, v, jnp.array([0, 1]), jnp.array(100.0), 0.5, 1.0)
    adv_b, _ = pc.gae(r, v, jnp.array([0, 1]), jnp.array(-7.0), 0.5, 1.0)
    np.testing.assert_array_equal(np.asarray(adv_a), np.asarray(adv_b))
    np.testing.assert_allclose(np.asarray(adv_a), [1.5, 1.0])  # A_0 = 1 + 0.5*1*... lam 1


@pytest.mark.parametrize("dtype", DTYPES)
def test_gae_matches_numpy_loop(dtype):
    rng = np.random.default_rng(4)
    T, n = 37, 5
    rewards = rng.normal(size=(T, n))
    values = rng.normal(size=(T, n))
    dones = rng.random((T, n)) < 0.15
    last_value = rng.normal(size=(n,))
    ref_adv, ref_ret = np_gae(rewards, values, dones, last_value, 0.99, 0.95)
    adv, ret = jax.jit(pc.gae)(
        jnp.asarray(rewards, dtype), jnp.asarray(values, dtype), jnp.asarray(dones),
        jnp.asarray(last_value, dtype), 0.99, 0.95,
    )
    assert adv.dtype == dtype and ret.dtype == dtype and adv.shape == (T, n)
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == jnp.float32 else dict(rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, **tol)
    np.testing.assert_allclose(np.asarray(ret), ref_ret, **tol)


# ---------------------------------------------------------------------------------------------
# 3. PPO losses
# ---------------------------------------------------------------------------------------------


def _loss_inputs(rng, n=64):
    old_logp = rng.normal(size=n)
    new_logp = old_logp + rng.normal(scale=0.2, size=n)  # ratios spread across the clip edges
    adv = rng.normal(size=n)
    old_value = rng.normal(size=n)
    new_value = old_value + rng.normal(scale=0.3, size=n)
    returns = old_value + rng.normal(size=n)
    entropy = rng.normal(size=n) + 2.0
    return new_logp, old_logp, adv, new_value, old_value, returns, entropy


def np_ppo_terms(new_logp, old_logp, adv, new_value, old_value, returns, entropy, clip_eps, vf_clip):
    ratio = np.exp(new_logp - old_logp)
    pg = -np.mean(np.minimum(ratio * adv, np.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv))
    vu = (new_value - returns) ** 2
    if vf_clip is None:
        vl = 0.5 * np.mean(vu)
    else:
        vc = old_value + np.clip(new_value - old_value, -vf_clip, vf_clip)
        vl = 0.5 * np.mean(np.maximum(vu, (vc - returns) ** 2))
    kl = np.mean((ratio - 1) - np.log(ratio))
    cf = np.mean(np.abs(ratio - 1) > clip_eps)
    return pg, vl, np.mean(entropy), kl, cf


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("vf_clip", [0.1, None])
def test_ppo_loss_terms_match_numpy(dtype, vf_clip):
    rng = np.random.default_rng(5)
    inputs = _loss_inputs(rng)
    ref = np_ppo_terms(*inputs, 0.1, vf_clip)
    f = jax.jit(pc.ppo_loss_terms, static_argnames=("vf_clip",))
    out = f(*(jnp.asarray(a, dtype) for a in inputs), clip_eps=0.1, vf_clip=vf_clip)
    got = (out.policy_loss, out.value_loss, out.entropy, out.approx_kl, out.clip_frac)
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == jnp.float32 else dict(rtol=1e-12, atol=1e-14)
    for g, r in zip(got, ref):
        assert g.dtype == dtype and g.shape == ()
        np.testing.assert_allclose(float(g), r, **tol)
    assert 0.05 < ref[4] < 0.95  # the clip is active for some samples, inactive for others


def test_value_clip_changes_loss_and_gradient_is_pessimistic():
    # One sample: old 0, new 1, target 2. Clipped value = 0.1 -> (0.1-2)^2 = 3.61 > (1-2)^2 = 1.
    args = dict(new_logp=jnp.zeros(1), old_logp=jnp.zeros(1), adv=jnp.ones(1), old_value=jnp.zeros(1),
                returns=jnp.full(1, 2.0), entropy=jnp.zeros(1), clip_eps=0.1)
    vloss = lambda v, vf_clip: pc.ppo_loss_terms(new_value=v, vf_clip=vf_clip, **args).value_loss
    assert float(vloss(jnp.ones(1), 0.1)) == pytest.approx(0.5 * 3.61, rel=1e-12)
    assert float(vloss(jnp.ones(1), None)) == pytest.approx(0.5, rel=1e-12)
    g = jax.jit(jax.grad(lambda v: vloss(v, 0.1)))(jnp.ones(1))
    assert float(g[0]) == 0.0  # the clipped branch wins and is flat in v


def test_policy_loss_gradient_zero_outside_clip():
    # ratio e^0.5 > 1.1 with positive advantage: clipped branch, zero gradient.
    f = lambda nl: pc.ppo_loss_terms(nl, jnp.zeros(2), jnp.array([1.0, 1.0]), jnp.zeros(2), jnp.zeros(2),
                                     jnp.zeros(2), jnp.zeros(2), 0.1, 0.1).policy_loss
    g = jax.jit(jax.grad(f))(jnp.array([0.5, 0.0]))
    assert float(g[0]) == 0.0
    assert float(g[1]) == pytest.approx(-0.5, rel=1e-12)  # d/dnl of -mean(exp(nl)*1) at 0


@pytest.mark.parametrize("dtype", DTYPES)
def test_normalize_advantages(dtype):
    rng = np.random.default_rng(6)
    adv = rng.normal(loc=3.0, scale=5.0, size=512)
    out = pc.normalize_advantages(jnp.asarray(adv, dtype), eps=1e-5)
    expected = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-5)  # torch .std() is unbiased
    assert out.dtype == dtype
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == jnp.float32 else dict(rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(out), expected, **tol)
    np.testing.assert_allclose(float(jnp.std(out, ddof=1)), 1.0, rtol=1e-4)
    out0 = pc.normalize_advantages(jnp.asarray(adv), ddof=0)
    np.testing.assert_allclose(np.asarray(out0), (adv - adv.mean()) / (adv.std() + 1e-8), rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# 4. Masked Gaussian
# ---------------------------------------------------------------------------------------------


def np_diag_gauss_logp(x, mean, log_std):
    std = np.exp(log_std)
    return np.sum(-0.5 * ((x - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_masked_gaussian_equals_active_subvector(dtype):
    rng = np.random.default_rng(7)
    A = 6
    mask = np.array([1, 0, 1, 1, 0, 1], bool)
    x = rng.normal(size=(10, A))
    mean = rng.normal(size=(10, A))
    log_std = rng.normal(scale=0.5, size=A)
    # garbage in padded slots
    x[:, ~mask] = 1e30
    mean[:, ~mask] = -1e30
    log_std[~mask] = -1e4
    ref_logp = np_diag_gauss_logp(x[:, mask], mean[:, mask], log_std[mask])
    ref_ent = np.sum(0.5 + 0.5 * np.log(2 * np.pi) + log_std[mask])
    cast = lambda a: jnp.asarray(a, dtype)
    logp = jax.jit(pc.masked_gaussian_logp)(cast(x), cast(mean), cast(log_std), jnp.asarray(mask))
    ent = jax.jit(pc.masked_gaussian_entropy)(cast(log_std), jnp.asarray(mask))
    assert logp.dtype == dtype and logp.shape == (10,) and ent.dtype == dtype and ent.shape == ()
    rtol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(np.asarray(logp), ref_logp, rtol=rtol)
    np.testing.assert_allclose(float(ent), ref_ent, rtol=rtol)
    # all-active mask equals the ordinary Gaussian
    full = pc.masked_gaussian_logp(cast(x[:, mask]), cast(mean[:, mask]), cast(log_std[mask]), jnp.ones(4, bool))
    np.testing.assert_allclose(np.asarray(full), ref_logp, rtol=rtol)
    # a fully masked body contributes exactly nothing
    none = pc.masked_gaussian_logp(cast(x), cast(mean), cast(log_std), jnp.zeros(A, bool))
    np.testing.assert_array_equal(np.asarray(none), 0.0)


def test_masked_gaussian_gradients_exactly_zero_on_masked_slots():
    rng = np.random.default_rng(8)
    A = 5
    mask = jnp.asarray([1, 1, 0, 1, 0], bool)
    x = rng.normal(size=(4, A))
    mean = rng.normal(size=(4, A))
    log_std = rng.normal(scale=0.3, size=A)
    mean[:, 2] = 1e300  # extreme values in padded slots must not produce NaN/inf gradients
    log_std[4] = -1e4

    def loss(mean, log_std):
        return jnp.sum(pc.masked_gaussian_logp(jnp.asarray(x), mean, log_std, mask)) + 0.01 * pc.masked_gaussian_entropy(log_std, mask)

    g_mean, g_log_std = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.asarray(mean), jnp.asarray(log_std))
    g_mean, g_log_std = np.asarray(g_mean), np.asarray(g_log_std)
    m = np.asarray(mask)
    assert np.all(g_mean[:, ~m] == 0.0) and np.all(g_log_std[~m] == 0.0)
    assert np.all(np.isfinite(g_mean)) and np.all(np.isfinite(g_log_std))
    # active gradients equal the analytic ones of the plain Gaussian on the active dims
    xa, ma, sa = x[:, m], mean[:, m], np.exp(log_std[m])
    np.testing.assert_allclose(g_mean[:, m], (xa - ma) / sa**2, rtol=1e-12)
    np.testing.assert_allclose(g_log_std[m], np.sum(((xa - ma) / sa) ** 2 - 1.0, axis=0) + 0.01, rtol=1e-12)


def test_masked_gaussian_sample_masked_slots_zero_and_logp_consistent():
    mask = jnp.asarray([1, 0, 1], bool)
    mean = jnp.asarray([0.5, 3.0, -1.0])
    log_std = jnp.asarray([-1.0, 2.0, 0.0])
    a = pc.masked_gaussian_sample(jax.random.PRNGKey(0), jnp.broadcast_to(mean, (20000, 3)), log_std, mask)
    a = np.asarray(a)
    assert np.all(a[:, 1] == 0.0)
    np.testing.assert_allclose(a[:, [0, 2]].mean(0), [0.5, -1.0], atol=0.03)
    np.testing.assert_allclose(a[:, [0, 2]].std(0), np.exp([-1.0, 0.0]), rtol=0.03)


# ---------------------------------------------------------------------------------------------
# jit / vmap: vmapped == looped (different bodies = different masks), no retrace per body
# ---------------------------------------------------------------------------------------------


def test_vmapped_equals_looped():
    rng = np.random.default_rng(9)
    B, T, n, D, A = 3, 9, 4, 6, 5
    obs_masks = jnp.asarray(rng.random((B, D)) < 0.7)
    act_masks = jnp.asarray(rng.random((B, A)) < 0.6)
    batches = jnp.asarray(rng.normal(size=(B, n, D)))
    stats0 = jax.vmap(lambda _: pc.stats_init((D,), jnp.float64))(jnp.arange(B))

    s_v = jax.jit(jax.vmap(pc.stats_update))(stats0, batches, obs_masks)
    o_v = jax.jit(jax.vmap(lambda s, o, m: pc.normalize_obs(s, o, mask=m)))(s_v, batches, obs_masks)
    rew, val, last = (jnp.asarray(rng.normal(size=sh)) for sh in [(B, T, n), (B, T, n), (B, n)])
    don = jnp.asarray(rng.random((B, T, n)) < 0.2)
    adv_v, ret_v = jax.jit(jax.vmap(pc.gae, in_axes=(0, 0, 0, 0, None, None)))(rew, val, don, last, 0.99, 0.95)
    x, mu = jnp.asarray(rng.normal(size=(B, n, A))), jnp.asarray(rng.normal(size=(B, n, A)))
    ls = jnp.asarray(rng.normal(size=(B, A)))
    lp_v = jax.jit(jax.vmap(pc.masked_gaussian_logp))(x, mu, ls, act_masks)
    en_v = jax.jit(jax.vmap(pc.masked_gaussian_entropy))(ls, act_masks)
    rn0 = jax.vmap(lambda _: pc.reward_norm_init(n, jnp.float64))(jnp.arange(B))
    rn_v, nr_v = jax.jit(jax.vmap(pc.reward_norm_update, in_axes=(0, 0, 0, None)))(rn0, rew[:, 0], don[:, 0], 0.99)
    loss_in = [jnp.asarray(a) for a in zip(*[_loss_inputs(rng, 16) for _ in range(B)])]
    loss_v = jax.jit(jax.vmap(lambda *a: pc.ppo_loss_terms(*a, 0.1, 0.1)))(*loss_in)

    # the per-body reference: the same functions, one body at a time (jitted once each)
    stats_update, gae, logp, entropy, reward_norm_update, loss_terms = (
        jax.jit(f) for f in (pc.stats_update, pc.gae, pc.masked_gaussian_logp, pc.masked_gaussian_entropy,
                             pc.reward_norm_update, lambda *a: pc.ppo_loss_terms(*a, 0.1, 0.1)))
    normalize_obs = jax.jit(lambda s, o, m: pc.normalize_obs(s, o, mask=m))
    for b in range(B):
        s_b = stats_update(pc.stats_init((D,), jnp.float64), batches[b], obs_masks[b])
        np.testing.assert_allclose(s_v.mean[b], s_b.mean, rtol=1e-13)
        np.testing.assert_allclose(s_v.var[b], s_b.var, rtol=1e-13)
        np.testing.assert_allclose(o_v[b], normalize_obs(s_b, batches[b], obs_masks[b]), rtol=1e-13)
        a_b, r_b = gae(rew[b], val[b], don[b], last[b], 0.99, 0.95)
        np.testing.assert_allclose(adv_v[b], a_b, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ret_v[b], r_b, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(lp_v[b], logp(x[b], mu[b], ls[b], act_masks[b]), rtol=1e-13)
        np.testing.assert_allclose(en_v[b], entropy(ls[b], act_masks[b]), rtol=1e-13)
        rn_b, nr_b = reward_norm_update(pc.reward_norm_init(n, jnp.float64), rew[b, 0], don[b, 0], 0.99)
        np.testing.assert_allclose(nr_v[b], nr_b, rtol=1e-13)
        np.testing.assert_allclose(rn_v.ret[b], rn_b.ret, rtol=1e-13)
        l_b = loss_terms(*(a[b] for a in loss_in))
        for f in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac"):
            np.testing.assert_allclose(getattr(loss_v, f)[b], getattr(l_b, f), rtol=1e-12, atol=1e-15)
    # bodies really differ (otherwise the comparison is vacuous)
    assert not np.array_equal(np.asarray(obs_masks[0]), np.asarray(obs_masks[1])) or not np.array_equal(
        np.asarray(act_masks[0]), np.asarray(act_masks[1]))


def test_new_mask_does_not_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(x, mean, log_std, mask):
        return pc.masked_gaussian_logp(x, mean, log_std, mask)

    chex.clear_trace_counter()
    x = jnp.zeros((2, 4))
    r1 = f(x, x, jnp.zeros(4), jnp.asarray([1, 1, 0, 0], bool))
    r2 = f(x, x, jnp.zeros(4), jnp.asarray([1, 1, 1, 0], bool))  # a different body: same trace
    assert float(r2[0]) < float(r1[0])  # one more active dim adds -0.5 log(2 pi) < 0


# ---------------------------------------------------------------------------------------------
# 5. Linear LR decay
# ---------------------------------------------------------------------------------------------


def test_linear_decay_values_and_floor():
    sched = pc.linear_decay(2.5e-4, 19531, steps_per_update=16)
    assert float(sched(0)) == pytest.approx(2.5e-4, rel=1e-12)
    assert float(sched(15)) == pytest.approx(2.5e-4, rel=1e-12)  # same update j = 0
    assert float(sched(16 * 1000)) == pytest.approx(2.5e-4 * (1 - 1000 / 19531), rel=1e-9)
    assert float(sched(16 * 1000)) == pytest.approx(2.372e-4, abs=1e-7)  # spec: ~2.37e-4
    assert float(sched(16 * 19531)) == 0.0
    assert float(sched(16 * 40000)) == 0.0  # floored, never negative
    simple = pc.linear_decay(1.0, 4)
    np.testing.assert_allclose([float(simple(i)) for i in range(6)], [1.0, 0.75, 0.5, 0.25, 0.0, 0.0])


def test_linear_decay_is_an_optax_schedule():
    sched = pc.linear_decay(0.1, 10)
    opt = optax.chain(optax.scale_by_adam(eps=1e-12), optax.scale_by_learning_rate(sched))
    params = jnp.asarray([1.0, -2.0])
    state = opt.init(params)

    @jax.jit
    def step(params, state):
        grads = jnp.asarray([3.0, -0.5])
        upd, state = opt.update(grads, state, params)
        return optax.apply_updates(params, upd), state, upd

    params, state, upd0 = step(params, state)
    _, _, upd1 = step(params, state)
    # Adam's first steps move by ~lr * sign(g); lr is 0.1 at step 0 and 0.09 at step 1.
    np.testing.assert_allclose(np.asarray(upd0), [-0.1, 0.1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(upd1), [-0.09, 0.09], rtol=1e-6)
