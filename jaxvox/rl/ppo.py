"""PPO for a batch of different bodies of one task, in one program (settings: docs/ppo.md).

    cfg = ppo.PPOConfig(task="Walker-v0")                 # frozen; the paper's settings
    bodies = ppo.make_bodies(cfg, [body_a, body_b])       # host side: env params + slot layouts
    train = jax.jit(ppo.make_train(cfg),                  # pure; jit at the top
                    compiler_options=ppo.compiler_options(cfg))   # XLA options for the task
    res = train(jax.random.key(1), bodies)                # TrainResult, leading axis = body

The stages are public functions of a `Setup` (settings, envs, network, optimiser, mesh):
per body `init_body`, `collect`, `loss`, `update`, `evaluate` (`evaluate_episode` records
it), `eval_point`; per batch `init`, `advance`, `finish`, which `make_train` composes and
`jaxvox.rl.stepwise.StepwisePPO` runs a few updates at a time. `key` is one key (body i uses
`fold_in(key, i)`) or one key per body; `init_params` / `init_obs_stats` (batched, optional)
replace the fresh network / observation statistics, e.g. inherited ones.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

import sim.shard
from sim.batching import batched_like, false_like

from jaxvox.rl import ppo_core as core
from jaxvox.rl import policy as pol
from jaxvox.envs.env import EnvParams, make, stack_params
from jaxvox.envs.wrappers import AutoReset, TimeLimit


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    task: str = "Walker-v0"
    mode: str = "fast"                     # env mode ("fast" or "exact")
    precision: str = "float64"             # the simulator's ("float32": fast mode, sim.precision)
    max_episode_steps: int | None = None   # None: the task's (500 / 1000)
    # rollout
    num_envs: int = 4
    num_steps: int = 128
    num_updates: int = 1001                # updates j = 0 .. 1000 (docs/ppo.md §1)
    # PPO
    update_epochs: int = 4
    num_minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.1
    vf_clip: float | None = 0.1            # None: unclipped value loss
    vf_coef: float = 0.5
    ent_coef: float = 0.01
    max_grad_norm: float = 0.5
    lr: float = 2.5e-4
    adam_eps: float = 1e-5
    anneal_lr: bool = True
    lr_horizon: int = int(1e7) // 128 // 4  # 19531 updates: the paper's schedule denominator
    adv_eps: float = 1e-5
    adv_ddof: int = 1
    timeout_terminal: bool = True          # use_proper_time_limits=False
    # normalisation (SB3 VecNormalize)
    norm_obs: bool = True
    norm_reward: bool = True
    norm_clip: float = 10.0
    norm_eps: float = 1e-8
    # network
    hidden: int = 64
    hidden_gain: float = math.sqrt(2.0)
    mean_gain: float = 1.0
    value_gain: float = math.sqrt(2.0)     # ikostrikov MLPBase critic_linear uses init_ (sqrt 2)
    # evaluation
    eval_interval: int = 50
    eval_min_episodes: int = 2
    # progress: called on the host at every evaluation point with
    # (update, eval_returns (B,), fitness (B,)); None: silent
    progress: Callable | None = None

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    def eval_updates(self) -> np.ndarray:
        """Update indices after which an evaluation runs (if enough episodes finished)."""
        j = set(range(0, self.num_updates, self.eval_interval)) | {self.num_updates - 1}
        return np.array(sorted(j), np.int32)


@struct.dataclass
class Bodies:
    """A batch of bodies of one task (leading axis = body)."""
    env: EnvParams
    layout: pol.Layout


def make_bodies(cfg: PPOConfig, bodies) -> Bodies:
    """Host side: padded env params and policy slot layouts of `bodies`, stacked."""
    env = make(cfg.task, cfg.mode, cfg.precision)
    return Bodies(env=stack_params([env.params(b) for b in bodies]),
                  layout=pol.stack_layouts([pol.body_layout(env, b) for b in bodies]))


@struct.dataclass
class Transition:
    obs: jax.Array        # (E, I) float32 normalised policy input slots
    action: jax.Array     # (E, A) float32 sampled (unclipped) action slots
    logp: jax.Array       # (E,) float32
    value: jax.Array      # (E,) float32
    reward: jax.Array     # (E,) float32 normalised (+ bootstrap at truncation if asked)
    done: jax.Array       # (E,) bool episode ended with this transition (for GAE)


@struct.dataclass
class BodyState:
    """Training state of one body (fields gain a leading body axis under vmap)."""
    params: Any                   # flax variables of pol.ActorCritic
    opt_state: Any
    obs_stats: core.RunningStats  # (I,) float64
    rew_state: core.RewardNormState
    env_state: Any                # (E,) env states
    nobs: jax.Array               # (E, I) float32 current normalised observation
    ep_ret: jax.Array             # (E,) float64 raw return of the running episodes
    episodes: jax.Array           # () int32 finished training episodes
    last_ep_ret: jax.Array        # () float64 mean raw return of the last finished episodes
    key: jax.Array
    # best evaluation so far
    best_return: jax.Array        # () float64, -inf before the first evaluation
    best_update: jax.Array        # () int32, -1 before the first evaluation
    best_params: Any
    best_obs_stats: core.RunningStats


@struct.dataclass
class UpdateMetrics:
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_frac: jax.Array
    episodes: jax.Array           # finished training episodes so far
    last_ep_ret: jax.Array        # mean raw return of the last finished training episodes


@struct.dataclass
class TrainResult:
    fitness: jax.Array            # (B,) best evaluation return (-inf: never evaluated)
    best_update: jax.Array        # (B,) update of that evaluation (-1: none)
    best_params: Any              # network variables at the best evaluation
    best_obs_stats: core.RunningStats
    eval_returns: jax.Array       # (B, n_evals) returns (nan where the evaluation was skipped)
    eval_updates: jax.Array       # (n_evals,) update index of each evaluation point
    final_params: Any             # network after the last update
    final_obs_stats: core.RunningStats
    metrics: UpdateMetrics        # fields (B, num_updates)


def network(cfg: PPOConfig) -> pol.ActorCritic:
    return pol.ActorCritic(hidden=cfg.hidden, hidden_gain=cfg.hidden_gain,
                           mean_gain=cfg.mean_gain, value_gain=cfg.value_gain)


def optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    steps = cfg.update_epochs * cfg.num_minibatches
    lr = (core.linear_decay(cfg.lr, cfg.lr_horizon, steps_per_update=steps)
          if cfg.anneal_lr else cfg.lr)
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                       optax.adam(lr, eps=cfg.adam_eps))


@dataclasses.dataclass(frozen=True)
class Setup:
    """What every stage needs besides its arrays: the settings, the envs, the network, the
    optimiser and (optionally) a 1-D device mesh that the body axis is split over."""
    cfg: PPOConfig
    env: AutoReset              # training env: time limit, then auto-reset
    eval_env: TimeLimit         # evaluation env: one episode under the time limit
    net: pol.ActorCritic
    tx: optax.GradientTransformation
    mesh: Any = None

    @property
    def devices(self) -> int:
        return 1 if self.mesh is None else int(self.mesh.devices.size)

    @property
    def compiler_options(self) -> dict | None:
        """XLA options for jitting the stages (`sim.compiler_options` of the task)."""
        return self.env.compiler_options

    @property
    def sharding(self):
        """The body axis split over the mesh's devices (None on one device)."""
        if self.devices == 1:
            return None
        return NamedSharding(self.mesh, P(self.mesh.axis_names[0]))


def compiler_options(cfg: PPOConfig) -> dict | None:
    """XLA options for jitting `make_train(cfg)` or a stage (`sim.compiler_options` of the
    task): the lattice engine's worlds run faster with XLA's algebraic simplifier off."""
    return make(cfg.task, cfg.mode, cfg.precision).compiler_options


def setup(cfg: PPOConfig, mesh=None) -> Setup:
    """`mesh`: a 1-D `jax.sharding.Mesh` (e.g. `sim.shard.batch_mesh()`) to split the bodies
    over its devices (each update and evaluation then runs as a `shard_map` over the body
    axis; bodies never talk to each other). A body's result does not depend on the device
    count."""
    if cfg.batch_size % cfg.num_minibatches:
        raise ValueError("num_envs * num_steps must be divisible by num_minibatches")
    base = TimeLimit(make(cfg.task, cfg.mode, cfg.precision), cfg.max_episode_steps)
    return Setup(cfg=cfg, env=AutoReset(base), eval_env=base, net=network(cfg),
                 tx=optimizer(cfg), mesh=mesh)


# --- one body: the stages ---------------------------------------------------------------------

def normalise(cfg: PPOConfig, stats, slots, layout):
    """Policy input (float32) from observation slots: normalised and clipped (unless
    `norm_obs` is off), absent slots zero."""
    if not cfg.norm_obs:
        return jnp.where(layout.in_mask, slots, 0.0).astype(jnp.float32)
    return core.normalize_obs(stats, slots, cfg.norm_clip, cfg.norm_eps,
                              mask=layout.in_mask).astype(jnp.float32)


def init_body(su: Setup, key, ep: EnvParams, layout, params=None, stats=None) -> BodyState:
    """Training state of one body before update 0 (`params` / `stats`: inherited ones)."""
    cfg, E = su.cfg, su.cfg.num_envs
    k_net, k_env, key = jax.random.split(key, 3)
    if params is None:
        params = pol.init_params(su.net, k_net, layout)
    obs, env_state = jax.vmap(su.env.reset, (0, None))(jax.random.split(k_env, E), ep)
    slots = pol.obs_to_slots(obs, layout)
    if stats is None:
        stats = core.stats_init(slots.shape[-1], slots.dtype)
    if cfg.norm_obs:                               # VecNormalize.reset updates the statistics
        stats = core.stats_update(stats, slots, mask=layout.in_mask)
    return BodyState(
        params=params, opt_state=su.tx.init(params), obs_stats=stats,
        rew_state=core.reward_norm_init(E, obs.dtype), env_state=env_state,
        nobs=normalise(cfg, stats, slots, layout), ep_ret=jnp.zeros(E, obs.dtype),
        episodes=jnp.zeros((), jnp.int32), last_ep_ret=jnp.zeros((), obs.dtype), key=key,
        best_return=jnp.asarray(-jnp.inf, obs.dtype), best_update=jnp.asarray(-1, jnp.int32),
        best_params=params, best_obs_stats=stats)


def collect(su: Setup, s: BodyState, ep: EnvParams, layout):
    """`num_steps` steps of the `num_envs` envs with the sampled policy:
    `(state, Transition with (num_steps, num_envs) leading)`."""
    cfg, E, mask = su.cfg, su.cfg.num_envs, layout.out_mask

    def step(s: BodyState, _):
        key, k_act, k_env = jax.random.split(s.key, 3)
        obs_t = s.nobs                                                       # acting observation
        mean, log_std, value = su.net.apply(s.params, obs_t, layout)       # (E, A), (A,), (E,)
        action = core.masked_gaussian_sample(k_act, mean, log_std, mask)
        logp = core.masked_gaussian_logp(action, mean, log_std, mask)
        env_action = pol.slots_to_action(action, layout).astype(s.ep_ret.dtype)
        obs, env_state, reward, term, trunc, info = jax.vmap(
            su.env.step, (0, 0, 0, None))(jax.random.split(k_env, E), s.env_state, env_action, ep)
        done = term | trunc
        slots = pol.obs_to_slots(obs, layout)
        stats = s.obs_stats
        if cfg.norm_obs:
            stats = core.stats_update(stats, slots, mask=layout.in_mask)
        nobs = normalise(cfg, stats, slots, layout)
        rew_state, r = s.rew_state, reward
        if cfg.norm_reward:
            rew_state, r = core.reward_norm_update(rew_state, reward, done, cfg.gamma,
                                                   cfg.norm_clip, cfg.norm_eps)
        r = r.astype(jnp.float32)
        if not cfg.timeout_terminal:               # bootstrap V(final obs) through time limits
            fin = normalise(cfg, stats, pol.obs_to_slots(info["final_obs"], layout), layout)
            _, _, v_fin = su.net.apply(s.params, fin, layout)
            r = r + jnp.where(trunc & ~term, cfg.gamma * v_fin, 0.0).astype(jnp.float32)
        ep_ret = s.ep_ret + reward
        n_done = jnp.sum(done)
        fin_mean = jnp.sum(jnp.where(done, ep_ret, 0.0)) / jnp.maximum(n_done, 1)
        s = s.replace(
            env_state=env_state, nobs=nobs, obs_stats=stats, rew_state=rew_state,
            ep_ret=jnp.where(done, 0.0, ep_ret), episodes=s.episodes + n_done.astype(jnp.int32),
            last_ep_ret=jnp.where(n_done > 0, fin_mean, s.last_ep_ret), key=key)
        return s, Transition(obs=obs_t, action=action, logp=logp, value=value,
                             reward=r, done=done)

    return jax.lax.scan(step, s, None, length=cfg.num_steps)


def loss(su: Setup, params, layout, mb):
    """Clipped-PPO loss of one minibatch `mb` (dict of flat transitions with "adv", "ret"):
    `(loss, core.LossTerms)`."""
    cfg = su.cfg
    mean, log_std, value = su.net.apply(params, mb["obs"], layout)
    logp = core.masked_gaussian_logp(mb["action"], mean, log_std, layout.out_mask)
    ent = core.masked_gaussian_entropy(log_std, layout.out_mask)
    terms = core.ppo_loss_terms(logp, mb["logp"], mb["adv"], value, mb["value"], mb["ret"],
                                jnp.broadcast_to(ent, logp.shape), cfg.clip_eps, cfg.vf_clip)
    total = terms.policy_loss + cfg.vf_coef * terms.value_loss - cfg.ent_coef * terms.entropy
    return total, terms


def update(su: Setup, s: BodyState, ep: EnvParams, layout):
    """One PPO update: collect, GAE, `update_epochs` x `num_minibatches` steps:
    `(state, UpdateMetrics)`."""
    cfg = su.cfg
    s, traj = collect(su, s, ep, layout)
    _, _, last_v = su.net.apply(s.params, s.nobs, layout)
    adv, ret = core.gae(traj.reward, traj.value, traj.done, last_v, cfg.gamma, cfg.gae_lambda)
    adv = core.normalize_advantages(adv, cfg.adv_eps, cfg.adv_ddof)
    flat = lambda x: x.reshape((cfg.batch_size,) + x.shape[2:])  # noqa: E731
    data = {"obs": flat(traj.obs), "action": flat(traj.action), "logp": flat(traj.logp),
            "value": flat(traj.value), "ret": flat(ret.astype(jnp.float32)),
            "adv": flat(adv.astype(jnp.float32))}
    grad_fn = jax.grad(functools.partial(loss, su), has_aux=True)

    def epoch(carry, _):
        params, opt_state, key = carry
        key, k = jax.random.split(key)
        perm = jax.random.permutation(k, cfg.batch_size)
        mbs = jax.tree.map(
            lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size) + x.shape[1:]),
            data)

        def minibatch(carry, mb):
            params, opt_state = carry
            grads, terms = grad_fn(params, layout, mb)
            upd, opt_state = su.tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, upd), opt_state), terms

        (params, opt_state), terms = jax.lax.scan(minibatch, (params, opt_state), mbs)
        return (params, opt_state, key), terms

    (params, opt_state, key), terms = jax.lax.scan(
        epoch, (s.params, s.opt_state, s.key), None, length=cfg.update_epochs)
    s = s.replace(params=params, opt_state=opt_state, key=key)
    m = jax.tree.map(jnp.mean, terms)
    return s, UpdateMetrics(policy_loss=m.policy_loss, value_loss=m.value_loss,
                            entropy=m.entropy, approx_kl=m.approx_kl, clip_frac=m.clip_frac,
                            episodes=s.episodes, last_ep_ret=s.last_ep_ret)


def act(su: Setup, params, stats, layout, obs):
    """Deterministic env action (the Gaussian mean, evogym's actuator order first) for env
    observation `obs`, observation statistics `stats` frozen."""
    x = normalise(su.cfg, stats, pol.obs_to_slots(obs, layout), layout)
    mean, _, _ = su.net.apply(params, x, layout)
    return pol.slots_to_action(mean, layout)


def _eval_step(su: Setup, params, stats, ep, layout, key, c):
    """One step of the evaluation episode; carry `(obs, state, return, done, t)`."""
    obs, st, ret, _, t = c
    a = act(su, params, stats, layout, obs).astype(ret.dtype)
    obs, st, r, term, trunc, _ = su.eval_env.step(key, st, a, ep)
    return obs, st, ret + r, term | trunc, t + 1


def _eval_start(su: Setup, ep, key):
    obs, st = su.eval_env.reset(key, ep)
    zeros = (jnp.zeros((), obs.dtype), jnp.zeros((), bool), jnp.zeros((), jnp.int32))
    # batched from the start like obs, so that vmap batches the episode's body once
    return (obs,) + batched_like((st,) + zeros, false_like(obs))


def evaluate(su: Setup, params, stats, ep: EnvParams, layout, key):
    """Raw return of one deterministic episode in a fresh env (statistics frozen): the
    fitness measurement."""
    T = su.eval_env.max_episode_steps
    step = functools.partial(_eval_step, su, params, stats, ep, layout, key)
    c = jax.lax.while_loop(lambda c: ~c[3] & (c[4] < T), step, _eval_start(su, ep, key))
    return c[2]


def evaluate_episode(su: Setup, params, stats, ep: EnvParams, layout, key):
    """`evaluate`'s episode, recorded: `(snapshot positions (T, n_points, 2) before each
    step, done (T,) bool before each step, return)` over the whole time limit T."""
    step = functools.partial(_eval_step, su, params, stats, ep, layout, key)

    def scan_step(c, _):                       # a finished episode stays as it ended
        done = c[3]
        keep = lambda new, old: jnp.where(done, old, new)  # noqa: E731
        return jax.tree.map(keep, step(c), c), (c[1].env_state.sim.snap_pos, done)

    c, (pos, done) = jax.lax.scan(scan_step, _eval_start(su, ep, key), None,
                                  length=su.eval_env.max_episode_steps)
    return pos, done, c[2]


def eval_point(su: Setup, s: BodyState, ep, layout, j):
    """Evaluation after update `j`; keeps the best network: `(state, return or nan where the
    body has not finished `eval_min_episodes` training episodes)`."""
    key, k = jax.random.split(s.key)
    ret = evaluate(su, s.params, s.obs_stats, ep, layout, k)
    ok = s.episodes >= su.cfg.eval_min_episodes
    better = ok & (ret > s.best_return)
    pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(better, a, b), new, old)  # noqa: E731
    # the key moves on only where the evaluation counts, so a body's result does not
    # depend on whether other bodies of its batch made this evaluation point run
    key = jax.tree.map(lambda a, b: jnp.where(ok, a, b), key, s.key)
    s = s.replace(key=key, best_return=jnp.where(better, ret, s.best_return),
                  best_update=jnp.where(better, j, s.best_update),
                  best_params=pick(s.params, s.best_params),
                  best_obs_stats=pick(s.obs_stats, s.best_obs_stats))
    return s, jnp.where(ok, ret, jnp.nan)


# --- the batch: the program that `make_train` and `StepwisePPO` run ---------------------------------

def _per_device(su: Setup, f, n_batched: int, n_shared: int = 0):
    """`f` (over a batch of bodies, its first `n_batched` arguments split on their leading
    axis) on each device's slice, as a `shard_map` over the mesh's devices where there are
    several."""
    if su.devices == 1:
        return f
    split = P(su.mesh.axis_names[0])
    return jax.shard_map(f, mesh=su.mesh, in_specs=(split,) * n_batched + (P(),) * n_shared,
                         out_specs=(split, split), check_vma=False)


def _over_bodies(su: Setup, fn, n_batched: int, n_shared: int = 0):
    """`fn(su, *batched, *shared)` vmapped over the body axis of its first `n_batched`
    arguments, on each device's slice (`_per_device`)."""
    f = jax.vmap(functools.partial(fn, su), (0,) * n_batched + (None,) * n_shared)
    return _per_device(su, f, n_batched, n_shared)


def _eval_if_ready(su: Setup, s: BodyState, env, layout, j, ev):
    """The evaluation at update `j` of a slice of bodies where `ev` and one of them may be
    evaluated, else `(s, nan)`: an evaluation episode is skipped where no body counts (e.g.
    update 0). Each device decides for its own slice, so the devices never meet in a
    collective (XLA's CPU runtime aborts a process whose device comes 40 s late to one,
    benchmarks/cpu_collective_timeout.py); a body's result is the same either way
    (eval_point)."""
    ready = ev & jnp.any(s.episodes >= su.cfg.eval_min_episodes)
    run = jax.vmap(functools.partial(eval_point, su), (0, 0, 0, None))
    nan = jnp.full(s.best_return.shape, jnp.nan, s.best_return.dtype)
    return jax.lax.cond(ready, lambda s: run(s, env, layout, j), lambda s: (s, nan), s)


def init(su: Setup, key, bodies: Bodies, init_params=None, init_obs_stats=None) -> BodyState:
    """Batched training state before update 0 (B a multiple of the device count)."""
    keys = body_keys(key, bodies.layout.n_act.shape[0])
    return jax.vmap(functools.partial(init_body, su))(keys, bodies.env, bodies.layout,
                                                      init_params, init_obs_stats)


def advance(su: Setup, s: BodyState, bodies: Bodies, start, length: int):
    """Updates start .. start + length - 1 (`length` static, `start` may be traced):
    `(state, metrics (length, B), eval returns (length, B), nan off evaluation points)`.
    Running 0 .. num_updates - 1 a few updates per call gives the bits of one call."""
    cfg = su.cfg
    v_update = _over_bodies(su, update, 3)
    v_eval = _per_device(su, functools.partial(_eval_if_ready, su), 3, 2)
    js = jnp.asarray(start, jnp.int32) + jnp.arange(length, dtype=jnp.int32)
    is_eval = np.zeros(cfg.num_updates, bool)
    is_eval[cfg.eval_updates()] = True

    # one scan over updates, vmapped over bodies inside: the update index is not batched,
    # so the evaluation is a real conditional (it only runs at evaluation points)
    def one(s, xs):
        j, ev = xs
        s, m = v_update(s, bodies.env, bodies.layout)
        s, r = v_eval(s, bodies.env, bodies.layout, j, ev)
        if cfg.progress is not None:
            jax.lax.cond(ev, lambda: jax.debug.callback(cfg.progress, j, r, s.best_return,
                                                        ordered=True), lambda: None)
        return s, (m, r)

    s, (metrics, rets) = jax.lax.scan(one, s, (js, jnp.asarray(is_eval)[js]))
    return s, metrics, rets


def finish(su: Setup, s: BodyState, metrics: UpdateMetrics, rets) -> TrainResult:
    """TrainResult from the final state and every update's metrics / returns (num_updates
    leading)."""
    evals = su.cfg.eval_updates()
    return TrainResult(
        fitness=s.best_return, best_update=s.best_update, best_params=s.best_params,
        best_obs_stats=s.best_obs_stats, eval_returns=rets[evals].T,
        eval_updates=jnp.asarray(evals), final_params=s.params, final_obs_stats=s.obs_stats,
        metrics=jax.tree.map(lambda x: x.T, metrics))


def make_train(cfg: PPOConfig, mesh=None):
    """`train(key, bodies: Bodies, init_params=None, init_obs_stats=None) -> TrainResult`
    (pure; jit at the top): `init`, `advance` over every update, `finish`. `mesh`: see
    `setup`; a batch that is not a multiple of its device count is padded by repeating the
    last body, and the padding dropped from the result."""
    su = setup(cfg, mesh)

    def train(key, bodies: Bodies, init_params=None, init_obs_stats=None) -> TrainResult:
        B = bodies.layout.n_act.shape[0]
        if B % su.devices:
            padded = sim.shard.pad_batch((body_keys(key, B), bodies, init_params,
                                          init_obs_stats), su.devices)[0]
            return first_bodies(train(*padded), B)
        s = init(su, key, bodies, init_params, init_obs_stats)
        s, metrics, rets = advance(su, s, bodies, 0, cfg.num_updates)
        return finish(su, s, metrics, rets)

    return train


def first_bodies(res: TrainResult, n: int) -> TrainResult:
    """`res` of its first `n` bodies (padding dropped)."""
    cut = jax.tree.map(lambda x: sim.shard.take_rows(x, slice(0, n)),   # host: numpy
                       res.replace(eval_updates=None))
    return cut.replace(eval_updates=res.eval_updates)


def body_keys(key, B: int):
    """(B,) keys: `key` itself if it is a batch of keys, else fold_in(key, i) for body i."""
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if key.ndim == (1 if typed else 2):
        return key
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(B))
