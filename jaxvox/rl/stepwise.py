"""PPO training stepwise, a few updates per call, with the whole state on the host between
calls (progress without host callbacks, so the programs can be cached on disk; checkpoints
inside a long training as plain npz arrays, never pickle).

    stepwise = StepwisePPO(cfg, mesh)
    keys, bodies, init, stats = stepwise.pad((keys, bodies, init, stats))
    ck = stepwise.begin(keys, bodies, init, stats)
    while ck.done < cfg.num_updates:
        ck = stepwise.advance(ck, bodies, 10)      # save here if wanted: stepwise.to_arrays(ck)
    res = stepwise.result(ck, n)                   # the first n bodies
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

import sim.shard
from jaxvox.rl import ppo
from jaxvox.rl.ppo import Bodies, BodyState, PPOConfig, TrainResult, UpdateMetrics


class StepwisePPO:
    """`ppo.init`, `ppo.advance` and `ppo.finish`, each jitted, with the state in hand between
    them. A body's bits depend on how its updates are cut into calls only through XLA's choices
    for each program; calls of one length always give the same bits."""

    def __init__(self, cfg: PPOConfig, mesh=None):
        self.cfg = cfg
        su = ppo.setup(cfg, mesh)
        self.devices = su.devices
        jit = functools.partial(jax.jit, compiler_options=su.compiler_options)
        self._init = jit(functools.partial(ppo.init, su))
        self._advance = jit(functools.partial(ppo.advance, su), static_argnums=3)
        self._finish = jit(functools.partial(ppo.finish, su))
        self._sharding = su.sharding
        self.mesh = mesh
        #: the mesh spans several processes (jax.distributed): every process runs every call
        #: with the same host data, and results come back to each of them
        self.multiprocess = su.sharding is not None and not su.sharding.is_fully_addressable

    def _place(self, tree):
        """Batched leaves split over the devices, as `advance` returns them: jit compiles a
        program per input sharding, so a state fresh from `begin` or a checkpoint would
        otherwise cost a second compilation of `advance`. Host (numpy) leaves move to the
        device once here, not at every `advance`."""
        if self.multiprocess:
            return sim.shard.place(tree, self._sharding)
        return jax.device_put(tree, self._sharding)     # None: the default device

    def to_host(self, tree):
        """`tree`'s arrays as numpy arrays, the whole batch on every process (typed keys as
        their key data)."""
        if self.multiprocess:
            return sim.shard.gather(tree, self.mesh)
        return jax.tree.map(lambda x: np.asarray(
            jax.random.key_data(x) if sim.shard.is_key(x) else x), tree)

    def pad(self, tree):
        """`tree`'s batch (leading axis; None leaves stay None) padded to the device count
        and split over the devices."""
        return self._place(sim.shard.pad_batch(tree, self.devices)[0])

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
        if self.multiprocess:
            res = self.to_host(res)          # other processes' rows cannot be read locally
        return res if n is None else ppo.first_bodies(res, n)

    # --- checkpoints: plain arrays (npz), never pickle ------------------------------------
    def to_arrays(self, ck: "Checkpoint") -> dict:
        """`ck` as a flat dict of numpy arrays (keys as their raw key data), on every process."""
        state, metrics, returns = self.to_host((jax.tree.leaves(ck.state), ck.metrics,
                                                ck.returns))
        cat = lambda *xs: np.concatenate(xs)  # noqa: E731
        out = {"done": np.asarray(ck.done)}
        for i, leaf in enumerate(state):
            out[f"state_{i}"] = leaf
        if ck.done:
            for i, leaf in enumerate(jax.tree.leaves(jax.tree.map(cat, *metrics))):
                out[f"metrics_{i}"] = leaf
            out["returns"] = cat(*returns)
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
            typed = sim.shard.is_key(t)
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
    """Where a `StepwisePPO` training stands: `done` updates, the batched state after them, and
    their metrics / evaluation returns (lists of calls' results, update axis first)."""
    done: int
    state: BodyState
    metrics: list
    returns: list
