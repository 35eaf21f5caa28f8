"""PPO building blocks as small pure functions: normalisers, GAE, losses, masked Gaussian.

Everything here is a top-level pure function over arrays (no Python loops over data, no
state outside the arguments), so each piece can be unit-tested alone and the trainer
(`jaxvox.ppo`) can `jit` / `vmap` / `lax.scan` over them freely. Results follow the dtype of
the floating inputs (float32 in, float32 out; float64 in, float64 out); Python scalars such
as `gamma` or `clip_eps` are cast to that dtype, never the other way round.

Semantics follow the code the paper ran (lamarck-algorithm-spec.md §4, §9):

* Observation / reward normalisation is stable-baselines3 `VecNormalize`
  (`RunningMeanStd(epsilon=1e-4)`, clip 10, eps 1e-8, reward divided by the running std of
  the gamma-discounted return with no mean subtracted).
* GAE uses the purejaxrl / cleanrl / ikostrikov convention for `dones` (see `gae`).
* The value loss is clipped as in baselines / cleanrl / ikostrikov:
  `0.5 * mean(max((v - R)^2, (v_old + clip(v - v_old, -c, c) - R)^2))`.
* Padded policies: a body with fewer actuators than the task's capacity has its absent
  action slots masked out; they contribute exactly nothing to log-prob, entropy and gradients.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array

_LOG_2PI = math.log(2.0 * math.pi)


def _float_dtype(*xs) -> jnp.dtype:
    """Result dtype of the inputs, promoted to a floating type (ints/bools -> default float)."""
    dt = jnp.result_type(*xs)
    if not jnp.issubdtype(dt, jnp.floating):
        dt = jnp.result_type(float)
    return dt


# ---------------------------------------------------------------------------------------------
# 1. Running mean / variance (SB3 RunningMeanStd) and VecNormalize-style normalisers
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class RunningStats:
    """Running mean and (population) variance, as SB3 `RunningMeanStd`.

    Under `vmap` over bodies every field gains a leading batch axis.
    """

    mean: Array  # shape, float: running mean per feature (init 0)
    var: Array  # shape, float: running population variance per feature (init 1)
    count: Array  # (), float: number of samples seen, starts at epsilon = 1e-4


def stats_init(shape: tuple[int, ...] | int = (), dtype=None, epsilon: float = 1e-4) -> RunningStats:
    """Fresh statistics: mean 0, var 1, count `epsilon` (RunningMeanStd(epsilon=1e-4))."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return RunningStats(
        mean=jnp.zeros(shape, dtype),
        var=jnp.ones(shape, dtype),
        count=jnp.asarray(epsilon, dtype),
    )


def stats_update(stats: RunningStats, batch: Array, mask: Array | None = None) -> RunningStats:
    """Fold a batch (samples on axis 0) into the running statistics.

    Exactly `RunningMeanStd.update(batch)`: batch mean and population variance (ddof 0) over
    axis 0, combined with the running moments by the parallel-variance formula
    (Chan et al.), as in `update_from_moments`.

    Args:
      stats: current statistics, fields of shape `S` (count scalar).
      batch: `(N, *S)`; cast to the statistics' dtype so a scan carry keeps its dtype.
      mask: optional, broadcastable to `S`; features where it is 0/False keep their mean and
        var unchanged (padded observation slots). Their batch values are ignored entirely,
        NaNs included. `count` is the number of samples and is shared, so it still grows.

    Returns:
      Updated `RunningStats` (same shapes and dtype).
    """
    dtype = stats.mean.dtype
    batch = jnp.asarray(batch, dtype)  # (N, *S)
    if mask is not None:
        mask_b = jnp.broadcast_to(jnp.asarray(mask, bool), stats.mean.shape)  # S
        batch = jnp.where(mask_b, batch, jnp.zeros((), dtype))
    n = batch.shape[0]
    batch_count = jnp.asarray(n, dtype)
    batch_mean = jnp.mean(batch, axis=0)  # S
    batch_var = jnp.var(batch, axis=0)  # S, ddof 0 like np.var

    delta = batch_mean - stats.mean
    tot_count = stats.count + batch_count
    new_mean = stats.mean + delta * batch_count / tot_count
    m_a = stats.var * stats.count
    m_b = batch_var * batch_count
    m2 = m_a + m_b + jnp.square(delta) * stats.count * batch_count / tot_count
    new_var = m2 / tot_count

    if mask is not None:
        new_mean = jnp.where(mask_b, new_mean, stats.mean)
        new_var = jnp.where(mask_b, new_var, stats.var)
    return RunningStats(mean=new_mean, var=new_var, count=tot_count)


def normalize_obs(
    stats: RunningStats,
    obs: Array,
    clip: float = 10.0,
    eps: float = 1e-8,
    mask: Array | None = None,
) -> Array:
    """`clip((obs - mean) / sqrt(var + eps), -clip, clip)`, as `VecNormalize.normalize_obs`.

    Args:
      stats: statistics of shape `S`.
      obs: `(..., *S)`; the output has obs' shape and (floating) dtype.
      mask: optional, broadcastable to `S`; masked slots come out exactly 0 whatever obs holds.
    """
    dtype = _float_dtype(obs)
    obs = jnp.asarray(obs, dtype)
    mean = stats.mean.astype(dtype)
    var = stats.var.astype(dtype)
    out = (obs - mean) / jnp.sqrt(var + jnp.asarray(eps, dtype))
    out = jnp.clip(out, -jnp.asarray(clip, dtype), jnp.asarray(clip, dtype))
    if mask is not None:
        out = jnp.where(jnp.asarray(mask, bool), out, jnp.zeros((), dtype))
    return out


@struct.dataclass
class RewardNormState:
    """VecNormalize's reward normaliser: discounted running return per env and its stats."""

    ret: Array  # (n_envs,) float: gamma-discounted running return, zeroed at episode end
    stats: RunningStats  # shape () : running stats of `ret` (only var is used)


def reward_norm_init(num_envs: int, dtype=None, epsilon: float = 1e-4) -> RewardNormState:
    """Zero returns for `num_envs` envs and fresh scalar statistics."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    return RewardNormState(ret=jnp.zeros((num_envs,), dtype), stats=stats_init((), dtype, epsilon))


def reward_norm_update(
    state: RewardNormState,
    reward: Array,
    done: Array,
    gamma: float,
    clip: float = 10.0,
    eps: float = 1e-8,
) -> tuple[RewardNormState, Array]:
    """One training step of VecNormalize's reward normalisation.

    In order, as `VecNormalize.step_wait` with `training=True`:
      1. `ret = ret * gamma + reward`
      2. the return statistics absorb `ret` (the `n_envs` values form the batch)
      3. `norm_reward = clip(reward / sqrt(var_ret + eps), -clip, clip)` (no mean subtracted,
         uses the statistics *after* step 2)
      4. `ret[done] = 0`

    Args:
      state: `RewardNormState` with `ret` of shape `(n_envs,)`.
      reward: `(n_envs,)` raw rewards of this step.
      done: `(n_envs,)` bool or 0/1; episode ended at this step (terminated or truncated:
        VecNormalize does not distinguish them).
      gamma: discount of the running return (0.99 in the paper).

    Returns:
      `(new_state, norm_reward)`; `norm_reward` has shape `(n_envs,)` and the state's dtype.
    """
    dtype = state.ret.dtype
    reward = jnp.asarray(reward, dtype)
    done = jnp.asarray(done).astype(bool)
    ret = state.ret * jnp.asarray(gamma, dtype) + reward  # (n_envs,)
    stats = stats_update(state.stats, ret)
    norm = reward / jnp.sqrt(stats.var + jnp.asarray(eps, dtype))
    norm = jnp.clip(norm, -jnp.asarray(clip, dtype), jnp.asarray(clip, dtype))
    ret = jnp.where(done, jnp.zeros((), dtype), ret)
    return RewardNormState(ret=ret, stats=stats), norm


# ---------------------------------------------------------------------------------------------
# 2. Generalised advantage estimation
# ---------------------------------------------------------------------------------------------


def gae(
    rewards: Array,
    values: Array,
    dones: Array,
    last_value: Array,
    gamma: float,
    lam: float,
) -> tuple[Array, Array]:
    """Generalised advantage estimation over time axis 0 (reverse `lax.scan`).

    Convention for `dones` (purejaxrl / cleanrl `next_done` / ikostrikov `masks[t+1]`):
    `dones[t]` is True when the episode ended *with* the transition taken at step t, i.e.
    `(obs_t, a_t) -> r_t` was the last transition of its episode. Then nothing is bootstrapped
    from step t+1 (which already belongs to the next, auto-reset episode):

        delta_t = r_t + gamma * V_{t+1} * (1 - done_t) - V_t
        A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1}
        R_t     = A_t + V_t

    with `V_T = last_value` (value of the observation after the last stored step) and
    `A_T = 0`.

    Time limits: to treat truncation as terminal (the paper's setting,
    `use_proper_time_limits=False`) pass `dones = terminated | truncated`. To bootstrap
    through truncation instead, pass `dones = terminated | truncated` and, at the truncated
    steps, add `gamma * V(final_obs)` to `rewards` before calling (ikostrikov's
    `bad_masks` scheme, equivalent for GAE).

    Args:
      rewards: `(T, *B)` rewards (any batch dims `B`, e.g. `(n_envs,)`).
      values: `(T, *B)` value estimates V(obs_t) used when acting.
      dones: `(T, *B)` bool or 0/1, as above.
      last_value: `(*B)` V(obs_T).
      gamma, lam: discount and GAE lambda.

    Returns:
      `(advantages, returns)`, both `(T, *B)` in the promoted floating dtype of the inputs.
    """
    dtype = _float_dtype(rewards, values, last_value)
    rewards = jnp.asarray(rewards, dtype)
    values = jnp.asarray(values, dtype)
    last_value = jnp.asarray(last_value, dtype)
    not_done = 1.0 - jnp.asarray(dones).astype(dtype)  # (T, *B)
    gamma = jnp.asarray(gamma, dtype)
    gl = gamma * jnp.asarray(lam, dtype)

    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)  # (T, *B) V_{t+1}
    deltas = rewards + gamma * next_values * not_done - values  # (T, *B)

    def step(adv_next, xs):
        delta_t, nd_t = xs
        adv_t = delta_t + gl * nd_t * adv_next
        return adv_t, adv_t

    _, advantages = jax.lax.scan(
        step, jnp.zeros_like(last_value), (deltas, not_done), reverse=True
    )
    return advantages, advantages + values


# ---------------------------------------------------------------------------------------------
# 3. PPO losses
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class PPOLossTerms:
    """Scalar terms of the PPO objective; combine as `pg + vf_coef * v - ent_coef * ent`."""

    policy_loss: Array  # () clipped surrogate, to minimise: -mean(min(r A, clip(r) A))
    value_loss: Array  # () 0.5 * mean(max(unclipped, clipped) squared error)
    entropy: Array  # () mean per-sample entropy (to be maximised)
    approx_kl: Array  # () mean((r - 1) - log r), no gradient (diagnostic)
    clip_frac: Array  # () fraction of samples with |r - 1| > clip_eps, no gradient


def ppo_loss_terms(
    new_logp: Array,
    old_logp: Array,
    adv: Array,
    new_value: Array,
    old_value: Array,
    returns: Array,
    entropy: Array,
    clip_eps: float,
    vf_clip: float | None,
) -> PPOLossTerms:
    """Clipped-surrogate PPO terms, all means over every element of the (minibatch) inputs.

    Args:
      new_logp, old_logp: `(N,)` log pi(a|s) under the current and the behaviour policy.
      adv: `(N,)` advantages (already normalised if wanted, see `normalize_advantages`).
      new_value, old_value: `(N,)` current value predictions and those stored at rollout.
      returns: `(N,)` value targets (GAE returns).
      entropy: `(N,)` per-sample policy entropy (summed over action dims).
      clip_eps: ratio clip (0.1 in the paper).
      vf_clip: value clip range (the paper reuses 0.1); `None` gives the unclipped
        `0.5 * mean((v - R)^2)`. Must be a Python value or an array, chosen statically
        between None and not-None.

    Returns:
      `PPOLossTerms` of scalars, dtype promoted from the inputs.
    """
    dtype = _float_dtype(new_logp, old_logp, adv, new_value, old_value, returns, entropy)
    new_logp, old_logp, adv, new_value, old_value, returns, entropy = (
        jnp.asarray(a, dtype)
        for a in (new_logp, old_logp, adv, new_value, old_value, returns, entropy)
    )
    clip_eps = jnp.asarray(clip_eps, dtype)

    log_ratio = new_logp - old_logp
    ratio = jnp.exp(log_ratio)
    surr1 = ratio * adv
    surr2 = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv
    policy_loss = -jnp.mean(jnp.minimum(surr1, surr2))

    v_err = jnp.square(new_value - returns)
    if vf_clip is None:
        value_loss = 0.5 * jnp.mean(v_err)
    else:
        c = jnp.asarray(vf_clip, dtype)
        v_clipped = old_value + jnp.clip(new_value - old_value, -c, c)
        value_loss = 0.5 * jnp.mean(jnp.maximum(v_err, jnp.square(v_clipped - returns)))

    approx_kl = jax.lax.stop_gradient(jnp.mean((ratio - 1.0) - log_ratio))
    clip_frac = jax.lax.stop_gradient(
        jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(dtype))
    )
    return PPOLossTerms(
        policy_loss=policy_loss,
        value_loss=value_loss,
        entropy=jnp.mean(entropy),
        approx_kl=approx_kl,
        clip_frac=clip_frac,
    )


def normalize_advantages(adv: Array, eps: float = 1e-8, ddof: int = 1) -> Array:
    """`(adv - mean) / (std + eps)` over all elements of the batch.

    `ddof=1` (sample std) matches torch's `Tensor.std()` used by ikostrikov and cleanrl; the
    paper's code uses `eps=1e-5` over the full 512-transition batch. `ddof=0` gives
    purejaxrl's `jnp.std`.
    """
    dtype = _float_dtype(adv)
    adv = jnp.asarray(adv, dtype)
    return (adv - jnp.mean(adv)) / (jnp.std(adv, ddof=ddof) + jnp.asarray(eps, dtype))


# ---------------------------------------------------------------------------------------------
# 4. Masked diagonal Gaussian (padded action slots)
# ---------------------------------------------------------------------------------------------


def _safe_masked(mask: Array, shape, *xs):
    """Broadcast mask to `shape` and replace masked entries of each x by 0 (double-where),
    so that neither values nor gradients of masked entries can leak (no 0 * inf = NaN)."""
    m = jnp.broadcast_to(jnp.asarray(mask, bool), shape)
    return m, tuple(jnp.where(m, x, jnp.zeros((), x.dtype)) for x in xs)


def masked_gaussian_logp(x: Array, mean: Array, log_std: Array, mask: Array) -> Array:
    """Log-density of a diagonal Gaussian over the active action slots only.

    `sum_i mask_i * (-0.5 ((x_i - mu_i) / sigma_i)^2 - log sigma_i - 0.5 log 2 pi)`, with masked
    slots (mask 0) contributing exactly 0 to the value and exactly 0 gradient to x, mean and
    log_std there, whatever those entries hold.

    Args:
      x, mean: `(..., A)` actions and means.
      log_std: broadcastable to `(..., A)` (e.g. the state-independent `(A,)` parameter).
      mask: broadcastable to `(..., A)`, 1/True for actuators present in the body.

    Returns:
      `(...)` log-probabilities.
    """
    dtype = _float_dtype(x, mean, log_std)
    x, mean, log_std = (jnp.asarray(a, dtype) for a in (x, mean, log_std))
    shape = jnp.broadcast_shapes(x.shape, mean.shape, log_std.shape, jnp.shape(mask))
    x, mean, log_std = (jnp.broadcast_to(a, shape) for a in (x, mean, log_std))
    m, (x, mean, log_std) = _safe_masked(mask, shape, x, mean, log_std)
    z = (x - mean) * jnp.exp(-log_std)
    per_dim = -0.5 * jnp.square(z) - log_std - jnp.asarray(0.5 * _LOG_2PI, dtype)
    return jnp.sum(jnp.where(m, per_dim, jnp.zeros((), dtype)), axis=-1)


def masked_gaussian_entropy(log_std: Array, mask: Array) -> Array:
    """Entropy of the diagonal Gaussian summed over active slots: `sum mask (0.5 + 0.5 log 2pi + log sigma)`.

    Args:
      log_std: `(..., A)`.
      mask: broadcastable with `log_std`.

    Returns:
      `(...)` over the broadcast leading shape; masked slots add exactly 0 and get 0 gradient.
    """
    dtype = _float_dtype(log_std)
    log_std = jnp.asarray(log_std, dtype)
    shape = jnp.broadcast_shapes(log_std.shape, jnp.shape(mask))
    m, (log_std,) = _safe_masked(mask, shape, jnp.broadcast_to(log_std, shape))
    per_dim = jnp.asarray(0.5 + 0.5 * _LOG_2PI, dtype) + log_std
    return jnp.sum(jnp.where(m, per_dim, jnp.zeros((), dtype)), axis=-1)


def masked_gaussian_sample(key: Array, mean: Array, log_std: Array, mask: Array) -> Array:
    """Sample `mean + sigma * eps` on active slots; masked slots come out exactly 0.

    Args:
      key: PRNG key.
      mean: `(..., A)`; log_std and mask broadcastable to it.

    Returns:
      `(..., A)` actions in mean's floating dtype.
    """
    dtype = _float_dtype(mean, log_std)
    mean = jnp.asarray(mean, dtype)
    shape = jnp.broadcast_shapes(mean.shape, jnp.shape(log_std), jnp.shape(mask))
    m, (mean, log_std) = _safe_masked(
        mask, shape, jnp.broadcast_to(mean, shape), jnp.broadcast_to(jnp.asarray(log_std, dtype), shape)
    )
    noise = jax.random.normal(key, shape, dtype)
    return jnp.where(m, mean + jnp.exp(log_std) * noise, jnp.zeros((), dtype))


# ---------------------------------------------------------------------------------------------
# 5. Learning-rate schedule
# ---------------------------------------------------------------------------------------------


def linear_decay(lr: float, total_updates: int, steps_per_update: int = 1) -> Callable[[Array], Array]:
    """Optax schedule `count -> lr * max(0, 1 - update / total_updates)`.

    `update = count // steps_per_update`, where `count` is optax's optimiser-step counter.
    ikostrikov sets the rate once at the start of update j to `lr * (1 - j / total)`, and
    each update makes `ppo_epochs * num_minibatches` optimiser steps, so the paper's
    schedule is `linear_decay(2.5e-4, 19531, steps_per_update=16)`; with the default
    `steps_per_update=1` each optimiser step counts as one update.
    """
    if total_updates <= 0:
        raise ValueError(f"total_updates must be positive, got {total_updates}")
    if steps_per_update <= 0:
        raise ValueError(f"steps_per_update must be positive, got {steps_per_update}")

    def schedule(count: Array) -> Array:
        update = jnp.asarray(count) // steps_per_update
        frac = 1.0 - update / total_updates
        return lr * jnp.maximum(frac, 0.0)

    return schedule
