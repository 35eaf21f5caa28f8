"""Training a generation of a co-design run: all its new robots in one batched PPO training
(`jaxvox.rl.stepwise.StepwisePPO`, one update per jitted call), their controllers inherited from the
previous generation under `--method lamarck` (`jaxvox.codesign.inherit`), checkpointed to the
run folder's `training.npz` between updates and resumed from it.

    trainer = Trainer(cfg)
    curves = trainer.run(robots, parents_pop, rng, gen, ckpt)   # fills robots' fitness, params
"""
from __future__ import annotations

import dataclasses
import math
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
from jaxvox.rl.stepwise import StepwisePPO


def bucket(n: int, population: int, parts: int = 4) -> int:
    """Padded batch size for `n` robots: the smallest multiple of 1/`parts` of the population
    >= n, so a run compiles its PPO program for at most `parts` batch sizes."""
    sizes = sorted({max(1, math.ceil(population * k / parts)) for k in range(1, parts + 1)})
    return next(s for s in sizes if s >= n)


def fresh_controller(cfg: EvolveConfig, body):
    """Fresh (params, obs_stats) of `body` (the network PPO would start it with, key 0)."""
    layout = pol.body_layout(make(cfg.task, cfg.mode, cfg.precision), body)
    params = pol.init_params(ppo.network(cfg.ppo_config()), jax.random.key(0), layout)
    return params, core.stats_init(int(layout.in_mask.shape[0]))


def controller_templates(cfg: EvolveConfig, body):
    """The structure a controller file of `body` restores into: `fresh_controller`'s shapes
    and dtypes only (computing the fresh network op by op runs one small program per op)."""
    return jax.eval_shape(lambda: fresh_controller(cfg, body))


@dataclasses.dataclass
class Batch:
    """Robots of one generation made ready to train: their per-body keys, bodies, inherited
    (params, obs_stats) or None (fresh), and the bodies as a host array (the checkpoint's
    tag); the batch's rows past `len(robots)` repeat its first robot (padding)."""
    robots: list
    gen: int
    keys: jax.Array
    bodies: ppo.Bodies
    init: object
    stats: object
    grids: np.ndarray


def _stack(xs):
    return jax.tree.map(lambda *x: jnp.stack(x), *xs)


def fresh_stats(bodies: ppo.Bodies):
    """Fresh observation statistics of each of `bodies` (as PPO starts them when given none)."""
    B, I = bodies.layout.in_mask.shape
    return _stack([core.stats_init(int(I)) for _ in range(B)])


class Trainer:
    """Trains batches of robots of one run, one PPO update per jitted call (`StepwisePPO`: its
    init / update / finish programs compile once per batch size). Trainers of runs with the
    same PPO settings can share one `StepwisePPO` and train their generations together
    (`train_together`).

    `devices`: the devices its batches are split over, as `sim.shard.start_runtime(n,
    cluster)` returns them (every process's, under jax.distributed). The runtime is started
    there, before JAX's first operation, because that is when the CPU's device count and the
    cluster are fixed; None: the devices of the runtime as it is (this process's)."""

    def __init__(self, cfg: EvolveConfig, on_update: Callable | None = None,
                 devices: list | None = None, checkpoint_s: float = 600.0,
                 stepwise: StepwisePPO | None = None):
        if isinstance(devices, int):
            raise TypeError("Trainer(devices=...) takes the devices of "
                            "sim.shard.start_runtime(n), not a count")
        self.cfg = cfg
        self.pcfg = cfg.ppo_config()
        self.on_update = on_update
        self.checkpoint_s = checkpoint_s
        self.net = ppo.network(self.pcfg)
        devs = list(devices) if devices is not None else sim.shard.batch_devices(
            jax.local_device_count())
        self.n_devices = len(devs)
        if stepwise is None:
            mesh = sim.shard.batch_mesh(devs) if len(devs) > 1 else None
            # one update per jitted piece: progress from the host (no callbacks in the
            # programs, so they can be cached on disk) and a checkpoint between any two updates
            stepwise = StepwisePPO(self.pcfg, mesh)
        elif stepwise.cfg != self.pcfg:
            raise ValueError("a shared StepwisePPO must have this run's PPO settings")
        self.stepwise = stepwise
        #: several processes train each batch together (jax.distributed): they decide the
        #: same way at every step and only process 0 writes the checkpoint
        self.multiprocess = stepwise.multiprocess
        self.writer = jax.process_index() == 0
        self._apply = self._fresh = None
        #: robot-updates taken over from checkpoints by `train` (not trained by this process)
        self.resumed_robot_updates = 0

    def env_steps_per_robot(self) -> int:
        p = self.pcfg
        return p.num_updates * p.num_envs * p.num_steps

    def run(self, robots: list[Robot], parents_pop: list[Robot] | None, rng, gen: int,
            ckpt: Path | None = None, log: Callable[[str], None] = print):
        """Train `robots` (fills fitness, best_update, params, obs_stats) and return their
        learning curves. `parents_pop`: the previous generation (for inheritance). `ckpt`: the
        training checkpoint file, written every `checkpoint_s` seconds and resumed from when
        it holds this generation's training."""
        batch = self.prepare(robots, parents_pop, rng, gen)
        return self.fill(robots, self.train(batch, ckpt, log))

    def prepare(self, robots: list[Robot], parents_pop: list[Robot] | None, rng, gen: int,
                size: int | None = None) -> Batch:
        """`robots` as a Batch of `size` rows (default: `bucket`), their controllers inherited
        from `parents_pop` under --method lamarck (draws from `rng`)."""
        cfg, n = self.cfg, len(robots)
        B = bucket(n, cfg.population) if size is None else size
        pad = robots + [robots[0]] * (B - n)
        bodies = ppo.make_bodies(self.pcfg, [r.body for r in pad])
        base = jax.random.fold_in(jax.random.key(cfg.seed), gen)
        keys = jnp.stack([jax.random.fold_in(base, r.id) for r in pad])
        init = stats = None
        if cfg.method == "lamarck" and parents_pop is not None:
            init, stats = self._inherit(pad, parents_pop, bodies, keys, rng)
            for r in robots:
                r.inherited = True
        return Batch(robots, gen, keys, bodies, init, stats, np.stack([r.body for r in pad]))

    def train(self, batch: Batch, ckpt: Path | None = None,
              log: Callable[[str], None] = print):
        """The TrainResult (on the host) of `batch`'s robots, checkpointed to `ckpt`."""
        n = len(batch.robots)
        keys, bodies, init, stats = self.stepwise.pad((batch.keys, batch.bodies, batch.init,
                                                     batch.stats))
        tag = {"gen": np.asarray(batch.gen), "bodies": batch.grids,
               "devices": np.asarray(self.n_devices)}
        if self.multiprocess:    # every process must have proposed this very batch
            sim.shard.check_same(f"generation {batch.gen}'s batch of bodies",
                                 [batch.gen, batch.grids, jax.random.key_data(batch.keys)])
        t0 = time.perf_counter()
        ck, before = self._resume(ckpt, tag, keys, bodies, init, stats, log)
        if ck is None:
            ck = self.stepwise.begin(keys, bodies, init, stats)
        else:
            self.resumed_robot_updates += n * int(ck.done)
        # wall time of this training, over every process that worked on it (compilation in)
        took = lambda: before + time.perf_counter() - t0  # noqa: E731
        def save(ck):
            arrays = self.stepwise.to_arrays(ck)   # waits for the dispatched updates to finish
            if self.writer:
                rf.write_bytes(ckpt, rf.npz_bytes({**tag, "train_s": np.asarray(took()),
                                                   **arrays}))
        saved = time.monotonic()
        try:
            while ck.done < self.pcfg.num_updates:
                prev, ck = ck, self.stepwise.advance(ck, bodies, 1)
                # at most one update queued behind the running one: the host never runs far
                # ahead of the devices (dispatch is asynchronous), so the checkpoint clock and
                # Ctrl-C's save follow the training itself
                jax.block_until_ready(prev.state.best_return)
                if self.on_update is not None:
                    jax.block_until_ready(ck.state.best_return)
                    self.on_update(ck.done - 1)
                if ckpt is not None and self._checkpoint_now(saved, ck.done):
                    save(ck)
                    saved = time.monotonic()
        except KeyboardInterrupt:
            # Ctrl-C: keep the updates done so far (one process alone cannot: saving is a
            # collective; there the last periodic checkpoint stays)
            if ckpt is not None and ck.done and not self.multiprocess:
                save(ck)
            raise
        res = jax.device_get(self.stepwise.result(ck, n))
        log(f"generation {batch.gen}: {n} robots x {self.pcfg.num_updates} PPO updates "
            f"trained in {took():.0f} s" + (" (over several processes)" if before else ""))
        return res

    def _checkpoint_now(self, saved: float, done: int) -> bool:
        """Checkpoint after update `done`? Every `checkpoint_s` seconds since `saved` and after
        the last update. Several processes save together (a collective): process 0's clock
        decides for all of them."""
        now = time.monotonic() - saved >= self.checkpoint_s or done == self.pcfg.num_updates
        if self.multiprocess:
            now = bool(sim.shard.broadcast(now))
        return now

    def fill(self, robots: list[Robot], res, first: int = 0) -> list:
        """Give `robots` (rows `first`, `first + 1`, ... of `res`) their fitness, best update
        and controller; their learning curves."""
        curves = []
        for k, r in enumerate(robots):
            i = first + k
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
            ck = self.stepwise.from_arrays(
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
        params = self._apply(tables, _stack([p.params for p in parents_pop]),
                             self.fresh_params(keys, bodies))
        stats = None
        if cfg.inherit_obs_stats:
            stats = inherit.apply_obs_stats(tables, _stack([p.obs_stats for p in parents_pop]),
                                            fresh_stats(bodies))
        return params, stats

    def fresh_params(self, keys, bodies: ppo.Bodies):
        """The networks PPO starts `bodies` with when given none (the same key, the same bits)."""
        if self._fresh is None:
            self._fresh = jax.jit(jax.vmap(lambda k, lay: pol.init_params(
                self.net, jax.random.split(k, 3)[0], lay)))       # the key train() would use
        return self._fresh(keys, bodies.layout)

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


def train_together(trainers: list[Trainer], jobs: list[tuple], ckpt: Path | None = None,
                   log: Callable[[str], None] = print) -> list[list]:
    """Train one generation of several runs in one batch: `jobs[k]` = (robots, parents_pop,
    rng, gen) of the run of `trainers[k]` (the trainers share one `StepwisePPO`, so the runs have
    the same PPO settings). Each run's robots are prepared as `Trainer.run` prepares them
    (their keys and inheritance are the run's own); the joint batch is padded (with its first
    robot) to a `bucket` of the summed populations in steps of a quarter of one population, so
    a group of runs compiles for a bounded set of sizes. Returns each run's learning curves. A
    robot's bits can differ from a training of its run alone: another batch size is another
    program."""
    stepwise = trainers[0].stepwise
    if any(t.stepwise is not stepwise for t in trainers):
        raise ValueError("train_together needs trainers that share one StepwisePPO")
    parts = [t.prepare(*job, size=len(job[0])) for t, job in zip(trainers, jobs)]
    gens = {p.gen for p in parts}
    if len(gens) != 1:
        raise ValueError(f"train_together trains one generation of every run, got {sorted(gens)}")
    n = sum(len(p.robots) for p in parts)
    size = bucket(n, sum(t.cfg.population for t in trainers), 4 * len(trainers))
    rows = np.concatenate([np.arange(n), np.zeros(size - n, np.int64)])   # pads: robot 0

    def join(get, fresh):
        xs = [get(p) for p in parts]
        if all(x is None for x in xs):
            return None
        xs = [fresh(t, p) if x is None else x for t, p, x in zip(trainers, parts, xs)]
        return jax.tree.map(lambda *a: jnp.concatenate(a)[rows], *xs)

    joint = Batch(
        robots=[r for p in parts for r in p.robots], gen=parts[0].gen,
        keys=join(lambda p: p.keys, None), bodies=join(lambda p: p.bodies, None),
        init=join(lambda p: p.init, lambda t, p: t.fresh_params(p.keys, p.bodies)),
        stats=join(lambda p: p.stats, lambda t, p: fresh_stats(p.bodies)),
        grids=np.concatenate([p.grids for p in parts])[rows])
    res = trainers[0].train(joint, ckpt, log)
    curves, first = [], 0
    for t, p in zip(trainers, parts):
        curves.append(t.fill(p.robots, res, first))
        first += len(p.robots)
    return curves
