"""PPO of the paper's code (spec §4) for a batch of different bodies of one task, one program.

    cfg = ppo.PPOConfig(task="Walker-v0")                 # frozen; paper defaults
    bodies = ppo.make_bodies(cfg, [body_a, body_b])       # host side: env params + slot layouts
    train = jax.jit(ppo.make_train(cfg))                  # pure; jit at the top
    res = train(jax.random.key(1), bodies)                # TrainResult, leading axis = body
    res.fitness                                           # (B,) best evaluation return

As purejaxrl's `make_train`, but with the pieces (`rollout`, `update`, `evaluate`) as
functions of one body that the trainer `vmap`s over bodies and `lax.scan`s over updates.
Per body: `num_envs` auto-resetting envs x `num_steps` per update, `update_epochs` x
`num_minibatches` clipped-PPO steps (value loss clipped too), advantages normalised over the
update's batch (std + 1e-5, torch's ddof 1), Adam with ikostrikov's linear decay towards
`lr_horizon` updates, global-norm clipping, SB3 VecNormalize observation and reward
normalisation (`ppo_core`, their own state). Time-limit ends count as terminal unless
`timeout_terminal=False` (then the value of the final observation is bootstrapped).

Evaluation (spec §4.2-§4.4): after update j when j % eval_interval == 0 or j is the last update,
provided at least `eval_min_episodes` training episodes have finished: one deterministic
episode (Gaussian mean) in a fresh env, observation statistics frozen, raw env return. The
fitness is the best evaluation return; `TrainResult.best_params` / `best_obs_stats` keep the
network and observation statistics of that evaluation (what children inherit).

`key` is one key (body i then uses `fold_in(key, i)`) or a (B,) batch of keys, one per body;
with per-body keys, training a body in a batch gives the same result as training it alone.
`init_params` (optional, batched like `TrainResult.best_params`) replaces the fresh network,
e.g. an inherited one; `init_obs_stats` (optional) likewise replaces the fresh observation
statistics (the reference discards them: spec §3.3); the reward normaliser, Adam and the
schedule always start fresh.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from . import ppo_core as core
from . import policy as pol
from .env import EnvParams, make, stack_params
from .wrappers import AutoReset, TimeLimit


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    task: str = "Walker-v0"
    mode: str = "fast"                     # env mode ("fast" or "exact")
    max_episode_steps: int | None = None   # None: the task's (500 / 1000)
    # rollout
    num_envs: int = 4
    num_steps: int = 128
    num_updates: int = 1001                # updates j = 0 .. 1000 (spec §4.1)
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
    # called on the host after every update with the update index; None: silent
    on_update: Callable | None = None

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
    env = make(cfg.task, cfg.mode)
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


def make_train(cfg: PPOConfig, mesh=None):
    """`train(key, bodies: Bodies, init_params=None, init_obs_stats=None) -> TrainResult`
    (pure; jit at the top).

    `mesh`: a 1-D `jax.sharding.Mesh` (e.g. `sim.shard.batch_mesh()`) to split the bodies over
    its devices: each update and evaluation runs as a `shard_map` over the body axis (bodies
    never talk to each other), the batch padded to a multiple of the device count by
    repeating the last body and the padding dropped from the result. On a CPU, XLA runs these
    small programs on one core, so forced host devices (`jax_num_cpu_devices`) put every core
    to work. A body's result does not depend on the device count."""
    if cfg.batch_size % cfg.num_minibatches:
        raise ValueError("num_envs * num_steps must be divisible by num_minibatches")
    base = TimeLimit(make(cfg.task, cfg.mode), cfg.max_episode_steps)
    env = AutoReset(base)
    T_eval = base.max_episode_steps
    net = network(cfg)
    tx = optimizer(cfg)
    E = cfg.num_envs

    def apply(params, x, layout):
        return net.apply(params, x, layout)

    def normalise(stats, slots, layout):
        if not cfg.norm_obs:
            return jnp.where(layout.in_mask, slots, 0.0).astype(jnp.float32)
        return core.normalize_obs(stats, slots, cfg.norm_clip, cfg.norm_eps,
                                  mask=layout.in_mask).astype(jnp.float32)

    # --- one body ---------------------------------------------------------------------------
    def init_body(key, ep: EnvParams, layout, params=None, stats=None) -> BodyState:
        k_net, k_env, key = jax.random.split(key, 3)
        if params is None:
            params = pol.init_params(net, k_net, layout)
        obs, env_state = jax.vmap(env.reset, (0, None))(jax.random.split(k_env, E), ep)
        slots = pol.obs_to_slots(obs, layout)
        if stats is None:
            stats = core.stats_init(slots.shape[-1], slots.dtype)
        if cfg.norm_obs:                           # VecNormalize.reset updates the statistics
            stats = core.stats_update(stats, slots, mask=layout.in_mask)
        return BodyState(
            params=params, opt_state=tx.init(params), obs_stats=stats,
            rew_state=core.reward_norm_init(E, obs.dtype), env_state=env_state,
            nobs=normalise(stats, slots, layout), ep_ret=jnp.zeros(E, obs.dtype),
            episodes=jnp.zeros((), jnp.int32), last_ep_ret=jnp.zeros((), obs.dtype), key=key,
            best_return=jnp.asarray(-jnp.inf, obs.dtype), best_update=jnp.asarray(-1, jnp.int32),
            best_params=params, best_obs_stats=stats)

    def rollout(s: BodyState, ep: EnvParams, layout):
        mask = layout.out_mask

        def step(s: BodyState, _):
            key, k_act, k_env = jax.random.split(s.key, 3)
            obs_t = s.nobs                                                   # acting observation
            mean, log_std, value = apply(s.params, obs_t, layout)          # (E, A), (A,), (E,)
            action = core.masked_gaussian_sample(k_act, mean, log_std, mask)
            logp = core.masked_gaussian_logp(action, mean, log_std, mask)
            env_action = pol.slots_to_action(action, layout).astype(s.ep_ret.dtype)
            obs, env_state, reward, term, trunc, info = jax.vmap(
                env.step, (0, 0, 0, None))(jax.random.split(k_env, E), s.env_state,
                                           env_action, ep)
            done = term | trunc
            slots = pol.obs_to_slots(obs, layout)
            stats = s.obs_stats
            if cfg.norm_obs:
                stats = core.stats_update(stats, slots, mask=layout.in_mask)
            nobs = normalise(stats, slots, layout)
            rew_state, r = s.rew_state, reward
            if cfg.norm_reward:
                rew_state, r = core.reward_norm_update(rew_state, reward, done, cfg.gamma,
                                                       cfg.norm_clip, cfg.norm_eps)
            r = r.astype(jnp.float32)
            if not cfg.timeout_terminal:           # bootstrap V(final obs) through time limits
                fin = normalise(stats, pol.obs_to_slots(info["final_obs"], layout), layout)
                _, _, v_fin = apply(s.params, fin, layout)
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

        s, traj = jax.lax.scan(step, s, None, length=cfg.num_steps)
        return s, traj

    def loss_fn(params, layout, mb):
        mean, log_std, value = apply(params, mb["obs"], layout)
        logp = core.masked_gaussian_logp(mb["action"], mean, log_std, layout.out_mask)
        ent = core.masked_gaussian_entropy(log_std, layout.out_mask)
        terms = core.ppo_loss_terms(logp, mb["logp"], mb["adv"], value, mb["value"], mb["ret"],
                                    jnp.broadcast_to(ent, logp.shape), cfg.clip_eps, cfg.vf_clip)
        loss = terms.policy_loss + cfg.vf_coef * terms.value_loss - cfg.ent_coef * terms.entropy
        return loss, terms

    grad_fn = jax.grad(loss_fn, has_aux=True)

    def update(s: BodyState, ep: EnvParams, layout):
        """One PPO update: rollout, GAE, `update_epochs` x `num_minibatches` steps."""
        s, traj = rollout(s, ep, layout)
        _, _, last_v = apply(s.params, s.nobs, layout)
        adv, ret = core.gae(traj.reward, traj.value, traj.done, last_v, cfg.gamma,
                            cfg.gae_lambda)
        adv = core.normalize_advantages(adv, cfg.adv_eps, cfg.adv_ddof)
        flat = lambda x: x.reshape((cfg.batch_size,) + x.shape[2:])
        data = {"obs": flat(traj.obs), "action": flat(traj.action), "logp": flat(traj.logp),
                "value": flat(traj.value), "ret": flat(ret.astype(jnp.float32)),
                "adv": flat(adv.astype(jnp.float32))}

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k = jax.random.split(key)
            perm = jax.random.permutation(k, cfg.batch_size)
            mbs = jax.tree.map(
                lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size)
                                          + x.shape[1:]), data)

            def minibatch(carry, mb):
                params, opt_state = carry
                grads, terms = grad_fn(params, layout, mb)
                upd, opt_state = tx.update(grads, opt_state, params)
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

    def evaluate(params, stats, ep: EnvParams, layout, key):
        """Raw return of one deterministic episode (mean action), statistics frozen."""
        obs, st = base.reset(key, ep)

        def cond(c):
            return ~c[3] & (c[4] < T_eval)

        def body(c):
            obs, st, ret, _, t = c
            x = normalise(stats, pol.obs_to_slots(obs, layout), layout)
            mean, _, _ = apply(params, x, layout)
            a = pol.slots_to_action(mean, layout).astype(ret.dtype)
            obs, st, r, term, trunc, _ = base.step(key, st, a, ep)
            return obs, st, ret + r, term | trunc, t + 1

        c = (obs, st, jnp.zeros((), obs.dtype), jnp.zeros((), bool), jnp.zeros((), jnp.int32))
        return jax.lax.while_loop(cond, body, c)[2]

    def eval_point(s: BodyState, ep, layout, j):
        key, k = jax.random.split(s.key)
        ret = evaluate(s.params, s.obs_stats, ep, layout, k)
        ok = s.episodes >= cfg.eval_min_episodes
        better = ok & (ret > s.best_return)
        pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(better, a, b), new, old)
        # the key moves on only where the evaluation counts, so a body's result does not
        # depend on whether other bodies of its batch made this evaluation point run
        key = jax.tree.map(lambda a, b: jnp.where(ok, a, b), key, s.key)
        s = s.replace(key=key, best_return=jnp.where(better, ret, s.best_return),
                      best_update=jnp.where(better, j, s.best_update),
                      best_params=pick(s.params, s.best_params),
                      best_obs_stats=pick(s.obs_stats, s.best_obs_stats))
        return s, jnp.where(ok, ret, jnp.nan)

    # --- the batch ----------------------------------------------------------------------------
    v_update = jax.vmap(update)
    v_eval = jax.vmap(eval_point, (0, 0, 0, None))
    n_dev = 1 if mesh is None else int(mesh.devices.size)
    sharding = None
    if n_dev > 1:
        from jax.sharding import NamedSharding, PartitionSpec as P
        split = P(mesh.axis_names[0])
        sharding = NamedSharding(mesh, split)
        v_update = jax.shard_map(v_update, mesh=mesh, in_specs=(split, split, split),
                                 out_specs=(split, split), check_vma=False)
        v_eval = jax.shard_map(v_eval, mesh=mesh, in_specs=(split, split, split, P()),
                               out_specs=(split, split), check_vma=False)
    evals = cfg.eval_updates()
    is_eval = np.zeros(cfg.num_updates, bool)
    is_eval[evals] = True

    def init(key, bodies: Bodies, init_params=None, init_obs_stats=None) -> BodyState:
        """Batched training state before update 0 (B a multiple of the device count)."""
        keys = _body_keys(key, bodies.layout.n_act.shape[0])
        return jax.vmap(init_body)(keys, bodies.env, bodies.layout, init_params,
                                   init_obs_stats)

    def advance(s: BodyState, bodies: Bodies, start, length: int):
        """Updates start .. start + length - 1 (`length` static, `start` may be traced):
        `(state, metrics (length, B), eval returns (length, B), nan off evaluation points)`.
        Running 0 .. num_updates - 1 in pieces gives the bits of one piece."""
        B = bodies.layout.n_act.shape[0]
        nan = jnp.full((B,), jnp.nan, s.best_return.dtype)
        js = jnp.asarray(start, jnp.int32) + jnp.arange(length, dtype=jnp.int32)

        # one scan over updates, vmapped over bodies inside: the update index is not batched,
        # so the evaluation is a real conditional (it only runs at evaluation points)
        def one(s, xs):
            j, ev = xs
            s, m = v_update(s, bodies.env, bodies.layout)
            if cfg.on_update is not None:
                jax.debug.callback(cfg.on_update, j, ordered=True)

            def do_eval(s):
                s, r = v_eval(s, bodies.env, bodies.layout, j)
                if cfg.progress is not None:
                    jax.debug.callback(cfg.progress, j, r, s.best_return, ordered=True)
                return s, r

            # skip the episode entirely where no body may be evaluated yet (e.g. update 0)
            ready = ev & jnp.any(s.episodes >= cfg.eval_min_episodes)
            s, r = jax.lax.cond(ready, do_eval, lambda s: (s, nan), s)
            return s, (m, r)

        s, (metrics, rets) = jax.lax.scan(one, s, (js, jnp.asarray(is_eval)[js]))
        return s, metrics, rets

    def finish(s: BodyState, metrics: UpdateMetrics, rets) -> TrainResult:
        """TrainResult from the final state and every update's metrics / returns (num_updates
        leading)."""
        return TrainResult(
            fitness=s.best_return, best_update=s.best_update, best_params=s.best_params,
            best_obs_stats=s.best_obs_stats, eval_returns=rets[evals].T,
            eval_updates=jnp.asarray(evals), final_params=s.params, final_obs_stats=s.obs_stats,
            metrics=jax.tree.map(lambda x: x.T, metrics))

    def train(key, bodies: Bodies, init_params=None, init_obs_stats=None) -> TrainResult:
        B = bodies.layout.n_act.shape[0]
        if B % n_dev:
            return _first_bodies(train(*pad_rows(
                (_body_keys(key, B), bodies, init_params, init_obs_stats), n_dev - B % n_dev)), B)
        s = init(key, bodies, init_params, init_obs_stats)
        s, metrics, rets = advance(s, bodies, 0, cfg.num_updates)
        return finish(s, metrics, rets)

    train.stages = Stages(init=init, advance=advance, finish=finish, devices=n_dev,
                          sharding=sharding)
    return train


class Stages(NamedTuple):
    """`make_train`'s pieces, for training in pieces (a checkpoint between them): `init(key,
    bodies, init_params, init_obs_stats) -> BodyState`, `advance(state, bodies, start, length)
    -> (state, metrics, returns)` and `finish(state, metrics, returns) -> TrainResult`, with
    metrics and returns concatenated over the pieces. The batch must be a multiple of
    `devices` (pad with `pad_rows`); `sharding`: the batch axis split over them, as
    `advance` returns its state (None on one device)."""
    init: Callable
    advance: Callable
    finish: Callable
    devices: int
    sharding: Any = None


def _first_bodies(res: TrainResult, n: int) -> TrainResult:
    """`res` of its first `n` bodies (padding dropped)."""
    cut = jax.tree.map(lambda x: x[:n], res.replace(eval_updates=None))
    return cut.replace(eval_updates=res.eval_updates)


def _body_keys(key, B: int):
    """(B,) keys: `key` itself if it is a batch of keys, else fold_in(key, i) for body i."""
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if key.ndim == (1 if typed else 2):
        return key
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(B))


def pad_rows(tree, extra: int):
    """Every leaf's leading axis grown by `extra` copies of its last row."""
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]),
                        tree)


def policy_actions(cfg: PPOConfig, params, obs_stats, env_params: EnvParams, layout, obs):
    """Deterministic env action (evogym order first) of one body for env observation `obs`."""
    net = network(cfg)
    slots = pol.obs_to_slots(obs, layout)
    x = core.normalize_obs(obs_stats, slots, cfg.norm_clip, cfg.norm_eps, mask=layout.in_mask)
    mean, _, _ = net.apply(params, x.astype(jnp.float32), layout)
    return pol.slots_to_action(mean, layout)


class Pieces:
    """Training on the host in pieces of `make_train`'s program, with the whole state in hand
    between pieces: for progress reports without host callbacks (so the compiled programs can
    live in the persistent compilation cache) and checkpoints within a long training.

        pieces = ppo.Pieces(cfg, mesh)
        keys, bodies, init, stats = pieces.pad((keys, bodies, init, stats))
        ck = pieces.begin(keys, bodies, init, stats)
        while ck.done < cfg.num_updates:
            ck = pieces.advance(ck, bodies, 10)      # save ck here if wanted (`to_arrays`)
        res = pieces.result(ck, n)                   # the first n bodies

    A body's bits depend on how its updates are cut into pieces only through XLA's choices
    for each program; the pieces of one length always give the same bits."""

    def __init__(self, cfg: PPOConfig, mesh=None):
        self.cfg = cfg
        st = make_train(cfg, mesh).stages
        self.devices = st.devices
        self._init = jax.jit(st.init)
        self._advance = jax.jit(st.advance, static_argnums=3)
        self._finish = jax.jit(st.finish)
        self._sharding = st.sharding

    def _place(self, tree):
        """Batched leaves split over the devices, as `advance` returns them: jit compiles a
        program per input sharding, so a state fresh from `begin` or a checkpoint would
        otherwise cost a second compilation of `advance`."""
        return tree if self._sharding is None else jax.device_put(tree, self._sharding)

    def pad(self, tree):
        """`tree`'s batch (leading axis; None leaves stay None) padded to the device count
        and split over the devices."""
        n = jax.tree.leaves(tree)[0].shape[0]
        if n % self.devices:
            tree = pad_rows(tree, self.devices - n % self.devices)
        return self._place(tree)

    def begin(self, key, bodies: Bodies, init_params=None, init_obs_stats=None) -> "Checkpoint":
        s = self._place(self._init(key, bodies, init_params, init_obs_stats))
        return Checkpoint(done=0, state=s, metrics=[], returns=[])

    def advance(self, ck: "Checkpoint", bodies: Bodies, length: int) -> "Checkpoint":
        length = min(int(length), self.cfg.num_updates - ck.done)
        if length <= 0:
            return ck
        s, m, r = self._advance(ck.state, bodies, ck.done, length)
        return Checkpoint(done=ck.done + length, state=s, metrics=ck.metrics + [m],
                          returns=ck.returns + [r])

    def result(self, ck: "Checkpoint", n: int | None = None) -> TrainResult:
        if ck.done != self.cfg.num_updates:
            raise ValueError(f"training stopped after {ck.done} of {self.cfg.num_updates} "
                             f"updates")
        cat = lambda *xs: jnp.concatenate(xs)  # noqa: E731
        res = self._finish(ck.state, jax.tree.map(cat, *ck.metrics), cat(*ck.returns))
        return res if n is None else _first_bodies(res, n)

    # --- checkpoints: plain arrays (npz), never pickle ------------------------------------
    def to_arrays(self, ck: "Checkpoint") -> dict:
        """`ck` as a flat dict of numpy arrays (keys as their raw key data)."""
        cat = lambda *xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
        out = {"done": np.asarray(ck.done)}
        for i, leaf in enumerate(jax.tree.leaves(ck.state)):
            if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
                leaf = jax.random.key_data(leaf)
            out[f"state_{i}"] = np.asarray(leaf)
        if ck.done:
            for i, leaf in enumerate(jax.tree.leaves(jax.tree.map(cat, *ck.metrics))):
                out[f"metrics_{i}"] = leaf
            out["returns"] = cat(*ck.returns)
        return out

    def from_arrays(self, arrays, key, bodies: Bodies, init_params=None,
                    init_obs_stats=None) -> "Checkpoint":
        """The Checkpoint `to_arrays` wrote, checked against the state this training's
        `begin(key, bodies, ...)` would build (a mismatch raises ValueError)."""
        tmpl = jax.eval_shape(self._init, key, bodies, init_params, init_obs_stats)
        leaves, tdef = jax.tree.flatten(tmpl)
        got = []
        for i, t in enumerate(leaves):
            a = np.asarray(arrays[f"state_{i}"]) if f"state_{i}" in arrays else None
            typed = jax.dtypes.issubdtype(t.dtype, jax.dtypes.prng_key)
            want = jax.random.key_data(jax.random.key(0)).dtype if typed else t.dtype
            if a is None or a.dtype != want or a.shape[:t.ndim] != t.shape or \
                    (not typed and a.ndim != t.ndim):
                raise ValueError(f"checkpoint state leaf {i} does not fit this training")
            got.append(jax.random.wrap_key_data(a) if typed else jnp.asarray(a))
        if f"state_{len(leaves)}" in arrays:
            raise ValueError("checkpoint holds more state than this training")
        done = int(arrays["done"])
        if not 0 <= done <= self.cfg.num_updates:
            raise ValueError(f"checkpoint says {done} updates done of {self.cfg.num_updates}")
        metrics, returns = [], []
        if done:
            m_leaves, m_def = jax.tree.flatten(
                UpdateMetrics(*[0] * len(dataclasses.fields(UpdateMetrics))))
            ms = [jnp.asarray(arrays[f"metrics_{i}"]) for i in range(len(m_leaves))]
            metrics = [jax.tree.unflatten(m_def, ms)]
            returns = [jnp.asarray(arrays["returns"])]
            if returns[0].shape[0] != done or any(m.shape[0] != done for m in ms):
                raise ValueError("checkpoint metrics do not cover its updates")
        return Checkpoint(done=done, state=self._place(jax.tree.unflatten(tdef, got)),
                          metrics=metrics, returns=returns)


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """Where a `Pieces` training stands: `done` updates, the batched state after them, and
    their metrics / evaluation returns (lists of pieces, update axis first)."""
    done: int
    state: BodyState
    metrics: list
    returns: list
