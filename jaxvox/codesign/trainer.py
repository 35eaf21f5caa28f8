"""Training a generation of a co-design run: all its new robots in one batched PPO training
(`jaxvox.rl.pieces.Pieces`, one update per jitted call), their controllers inherited from the
previous generation under `--method lamarck` (`jaxvox.codesign.inherit`), checkpointed to the
run folder's `training.npz` between updates and resumed from it.

    trainer = Trainer(cfg)
    curves = trainer.run(robots, parents_pop, rng, gen, ckpt)   # fills robots' fitness, params
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import sim.shard
from jaxvox.codesign import inherit
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.config import EvolveConfig
from jaxvox.codesign.population import Robot
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.envs.env import make
from jaxvox.rl import policy as pol
from jaxvox.rl import ppo
from jaxvox.rl import ppo_core as core
from jaxvox.rl.pieces import Pieces


def bucket(n: int, population: int) -> int:
    """Padded batch size for `n` robots: the smallest quarter of the population >= n, so a run
    compiles its PPO program for at most 4 batch sizes."""
    sizes = sorted({max(1, math.ceil(population * k / 4)) for k in range(1, 5)})
    return next(s for s in sizes if s >= n)


def controller_templates(cfg: EvolveConfig, body):
    """Fresh (params, obs_stats) of `body`: the structure a controller file restores into."""
    layout = pol.body_layout(make(cfg.task, cfg.mode), body)
    params = pol.init_params(ppo.network(cfg.ppo_config()), jax.random.key(0), layout)
    return params, core.stats_init(int(layout.in_mask.shape[0]))


def _fault_nan(bodies, robots):
    """Fault injection for the tests: `JAXVOX_NAN_ROBOTS=id,...` gives those robots NaN rest
    lengths on their actuated springs. evogym's step then reports every step unstable, as after
    a NaN action, and a test checks that the run and the robot's batch mates are unaffected."""
    ids = os.environ.get("JAXVOX_NAN_ROBOTS")
    if not ids:
        return bodies
    want = {int(i) for i in ids.split(",")}
    sel = np.array([r.id in want for r in robots])[:, None]
    m = bodies.env.model
    rest = jnp.where(sel & (m.act_count > 0), jnp.nan, m.rest)
    return bodies.replace(env=bodies.env.replace(model=m.replace(rest=rest)))


class Trainer:
    """Trains batches of robots of one run, one PPO update per jitted call (`Pieces`: its
    init / update / finish programs compile once per batch size)."""

    def __init__(self, cfg: EvolveConfig, on_update: Callable | None = None,
                 devices: int | None = None, checkpoint_s: float = 600.0):
        self.cfg = cfg
        self.pcfg = cfg.ppo_config()
        self.on_update = on_update
        self.checkpoint_s = checkpoint_s
        self.net = ppo.network(self.pcfg)
        devs = sim.shard.host_devices(devices)
        self.n_devices = len(devs)
        mesh = sim.shard.batch_mesh(devs) if len(devs) > 1 else None
        # one update per jitted piece: progress from the host (no callbacks in the programs,
        # so they can be cached on disk) and a checkpoint between any two updates
        self.pieces = Pieces(self.pcfg, mesh)
        self._apply = self._fresh = None

    def env_steps_per_robot(self) -> int:
        p = self.pcfg
        return p.num_updates * p.num_envs * p.num_steps

    def run(self, robots: list[Robot], parents_pop: list[Robot] | None, rng, gen: int,
            ckpt: Path | None = None, log: Callable[[str], None] = print):
        """Train `robots` (fills fitness, best_update, params, obs_stats) and return their
        learning curves. `parents_pop`: the previous generation (for inheritance). `ckpt`: the
        training checkpoint file, written every `checkpoint_s` seconds and resumed from when
        it holds this generation's training."""
        cfg, n = self.cfg, len(robots)
        B = bucket(n, cfg.population)
        pad = robots + [robots[0]] * (B - n)
        bodies = _fault_nan(ppo.make_bodies(self.pcfg, [r.body for r in pad]), pad)
        base = jax.random.fold_in(jax.random.key(cfg.seed), gen)
        keys = jnp.stack([jax.random.fold_in(base, r.id) for r in pad])
        init = stats = None
        if cfg.method == "lamarck" and parents_pop is not None:
            init, stats = self._inherit(pad, parents_pop, bodies, keys, rng)
            for r in robots:
                r.inherited = True
        keys, bodies, init, stats = self.pieces.pad((keys, bodies, init, stats))
        tag = {"gen": np.asarray(gen), "bodies": np.stack([r.body for r in pad]),
               "devices": np.asarray(self.n_devices)}
        t0 = time.perf_counter()
        ck, before = self._resume(ckpt, tag, keys, bodies, init, stats, log)
        if ck is None:
            ck = self.pieces.begin(keys, bodies, init, stats)
        # wall time of this training, over every process that worked on it (compilation in)
        took = lambda: before + time.perf_counter() - t0  # noqa: E731
        def save(ck):
            arrays = self.pieces.to_arrays(ck)   # waits for the dispatched updates to finish
            rf.write_bytes(ckpt, rf.npz_bytes({**tag, "train_s": np.asarray(took()), **arrays}))
        saved = time.monotonic()
        try:
            while ck.done < self.pcfg.num_updates:
                prev, ck = ck, self.pieces.advance(ck, bodies, 1)
                # at most one update queued behind the running one: the host never runs far
                # ahead of the devices (dispatch is asynchronous), so the checkpoint clock and
                # Ctrl-C's save follow the training itself
                jax.block_until_ready(prev.state.best_return)
                if self.on_update is not None:
                    jax.block_until_ready(ck.state.best_return)
                    self.on_update(ck.done - 1)
                if ckpt is not None and (time.monotonic() - saved >= self.checkpoint_s
                                         or ck.done == self.pcfg.num_updates):
                    save(ck)
                    saved = time.monotonic()
                    rf.fault(f"update-{gen}-{ck.done}")
        except KeyboardInterrupt:
            if ckpt is not None and ck.done:      # Ctrl-C: keep the updates done so far
                save(ck)
            raise
        res = jax.device_get(self.pieces.result(ck, n))
        log(f"generation {gen}: {n} robots x {self.pcfg.num_updates} PPO updates trained in "
            f"{took():.0f} s" + (" (over several processes)" if before else ""))
        curves = []
        for i, r in enumerate(robots):
            f = float(res.fitness[i])
            r.fitness = f if math.isfinite(f) else -math.inf
            r.best_update = int(res.best_update[i])
            r.params = jax.tree.map(lambda x: np.asarray(x[i]), res.best_params)
            r.obs_stats = jax.tree.map(lambda x: np.asarray(x[i]), res.best_obs_stats)
            curves.append(self._curve(res, i))
        return curves

    def _resume(self, ckpt, tag, keys, bodies, init, stats, log):
        """(checkpoint of this very training in `ckpt` or None, its training seconds so far);
        None where there is no file or it was left by a generation already finished."""
        if ckpt is None or not ckpt.exists():
            return None, 0.0
        arrays = rf.read_npz(ckpt)
        if "gen" not in arrays or int(arrays["gen"]) != int(tag["gen"]):
            if "gen" in arrays and int(arrays["gen"]) < int(tag["gen"]):
                return None, 0.0                 # left by a finished generation
            raise RunFolderError(f"{ckpt} is not the checkpoint of generation {int(tag['gen'])}"
                                 f"'s training; remove it to retrain that generation")
        if int(arrays["devices"]) != self.n_devices:
            raise RunFolderError(f"{ckpt} was written training on {int(arrays['devices'])} "
                                 f"device(s); resume with --devices {int(arrays['devices'])} "
                                 f"(or remove it to retrain generation {int(tag['gen'])})")
        if not np.array_equal(arrays["bodies"], tag["bodies"]):
            raise RunFolderError(f"{ckpt} holds other bodies than generation "
                                 f"{int(tag['gen'])}; remove it to retrain that generation")
        try:
            before = float(arrays["train_s"])
            ck = self.pieces.from_arrays(
                {k: v for k, v in arrays.items() if k not in tag and k != "train_s"},
                keys, bodies, init, stats)
        except (KeyError, ValueError, TypeError) as e:
            raise RunFolderError(f"corrupt training checkpoint {ckpt} ({e}); remove it to "
                                 f"retrain generation {int(tag['gen'])}") from None
        log(f"resuming generation {int(tag['gen'])}'s training after update {ck.done} of "
            f"{self.pcfg.num_updates} ({ckpt.name}, {before:.0f} s of training so far)")
        return ck, before

    def _inherit(self, pad, parents_pop, bodies, keys, rng):
        """Children's (params, obs_stats or None) from their parents (docs/codesign.md §3.3-§3.4)."""
        cfg = self.cfg
        slot_of = {(p.gen, p.id): k for k, p in enumerate(parents_pop)}
        parent_idx = np.full((len(pad), 2), -1, np.int64)
        cuts = np.full((len(pad), 2), -1, np.int64)
        for i, r in enumerate(pad):
            for k, pg in enumerate(r.parents):
                parent_idx[i, k] = slot_of[tuple(pg)]
            if r.cut is not None:
                cuts[i] = r.cut
        opts = inherit.InheritOptions(share_hv=cfg.share_hv,
                                      inherit_obs_stats=cfg.inherit_obs_stats)
        tables = inherit.build_tables(cfg.task, np.stack([r.body for r in pad]),
                                      np.stack([p.body for p in parents_pop]), parent_idx, cuts,
                                      rng, options=opts, hidden=self.pcfg.hidden)
        if self._apply is None:
            self._apply = jax.jit(inherit.apply)
            self._fresh = jax.jit(jax.vmap(lambda k, lay: pol.init_params(
                self.net, jax.random.split(k, 3)[0], lay)))       # the key train() would use
        stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
        params = self._apply(tables, stack([p.params for p in parents_pop]),
                             self._fresh(keys, bodies.layout))
        stats = None
        if cfg.inherit_obs_stats:
            I = int(bodies.layout.in_mask.shape[-1])
            fresh = stack([core.stats_init(I) for _ in pad])
            stats = inherit.apply_obs_stats(tables, stack([p.obs_stats for p in parents_pop]),
                                            fresh)
        return params, stats

    def _curve(self, res, i):
        p = self.pcfg
        m = res.metrics
        ev = dict(zip(np.asarray(res.eval_updates).tolist(), np.asarray(res.eval_returns[i])))
        rows = []
        for j in range(p.num_updates):
            e = ev.get(j)
            rows.append([j, (j + 1) * p.batch_size,
                         "" if e is None or not np.isfinite(e) else repr(float(e)),
                         repr(float(m.last_ep_ret[i, j])) if m.episodes[i, j] > 0 else "",
                         int(m.episodes[i, j])])
        return (["update", "env_steps", "eval_return", "train_return", "train_episodes"], rows)
