"""The co-design loop: generations of robots trained, saved and selected in a run folder.

    loop.run(cfg, out)                     # or resume=True to continue the run in `out`
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np
from tqdm.auto import tqdm

import sim.shard
from sim import xla_cache
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign import structure as S
from jaxvox.codesign.config import ConfigError, EvolveConfig
from jaxvox.codesign.population import Robot, next_generation
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.codesign.trainer import Trainer, controller_templates, train_together



class Progress:
    """A tqdm bar over robot-updates: generation, robots trained / budget, best fitness, env
    steps/s (training steps of the real robots, timed between updates: compilation and
    evaluation-free gaps before a batch's first update are not counted)."""

    def __init__(self, cfg: EvolveConfig, steps_per_update: int, enabled: bool = True,
                 total: int | None = None):
        total = cfg.budget * cfg.ppo_updates if total is None else total
        self.bar = tqdm(total=total, unit="robot-upd", disable=not enabled,
                        dynamic_ncols=True, file=sys.stderr, smoothing=0.1)
        self.spu = steps_per_update
        self.batch = 0
        self.last = None
        self.busy = 0.0
        self.steps = 0

    def start_batch(self, n: int, gen: int, trained: int, budget: int, best: float | None):
        self.batch = n
        self.last = None
        best_s = "-" if best is None else f"{best:.3f}"
        self.bar.set_description(f"gen {gen} | robots {trained}/{budget} | best {best_s}")

    def on_update(self, j):
        now = time.perf_counter()
        self.bar.update(self.batch)
        if self.last is not None:
            self.busy += now - self.last
            self.steps += self.batch * self.spu
            self.bar.set_postfix_str(f"{self.steps / max(self.busy, 1e-9):.0f} env steps/s")
        self.last = now

    def close(self):
        self.bar.close()


def _generation_record(gen: int, pop: list[Robot], survivors: list[int], n_trained: int,
                       born: list[Robot]) -> dict:
    return {"gen": gen, "n_trained": n_trained, "slots": [[r.gen, r.id] for r in pop],
            "survivors": survivors, "born": [r.id for r in born],
            "fitness": [r.fitness for r in pop]}


def _save_generation(out: Path, gen: int, pop: list[Robot], survivors: list[int],
                     n_trained: int, born: list[Robot], curves: dict) -> dict:
    for r in born:
        ctrl = None if r.params is None else rf.controller_bytes(r.params, r.obs_stats)
        rf.save_robot(out, r.info(), ctrl, curves.get(r.id))
    rec = _generation_record(gen, pop, survivors, n_trained, born)
    rf.write_json(rf.gen_dir(out, gen) / rf.GENERATION, rec)
    return rec


def _load_state(out: Path, cfg: EvolveConfig):
    """Population, seen set, generation records of the finished generations of `out`."""
    gens = rf.finished_generations(out)
    records, seen, robots = [], set(), {}
    for g in gens:
        rec = rf.read_json(rf.gen_dir(out, g) / rf.GENERATION)
        path = rf.gen_dir(out, g) / rf.GENERATION
        if not isinstance(rec, dict) or rec.get("gen") != g or \
                len(rec.get("slots", [])) != cfg.population:
            raise RunFolderError(f"corrupt generation record {path}")
        records.append(rec)
        for slot in rec["born"]:
            info = rf.load_robot_info(out, g, slot)
            seen.add(S.body_hash(info["body"]))
            robots[(g, slot)] = info
    pop = []
    if records:
        for g, slot in records[-1]["slots"]:
            info = robots.get((g, slot))
            if info is None:
                raise RunFolderError(f"generation record {len(records) - 1} names robot "
                                     f"gen {g} id {slot}, which is missing")
            r = Robot(g, slot, np.asarray(info["body"], np.int64), info["operator"],
                      info["parents"], info["cut"], info["inherited"], info["fitness"],
                      info["best_update"])
            if r.fitness is not None:
                r.params, r.obs_stats = rf.load_controller(
                    out, g, slot, *controller_templates(cfg, r.body))
            pop.append(r)
    return gens, records, seen, pop


def enable_compilation_cache() -> None:
    """Keep compiled programs on disk (`sim.xla_cache`: $JAXVOX_COMPILATION_CACHE, default
    ~/.cache/jaxvox/xla; "0" disables), so a resumed or repeated run skips compilation; safe
    for several processes and hosts on one folder."""
    xla_cache.enable()


def open_folder(cfg: EvolveConfig, out: Path, resume: bool) -> None:
    """Check that `out` holds this run (`resume`) or start it there (writes config.json);
    RunFolderError when the folder holds something else."""
    cfg_path = out / rf.CONFIG
    if resume:
        if not cfg_path.exists():
            raise RunFolderError(f"nothing to resume: {cfg_path} does not exist")
        saved = EvolveConfig.from_json(rf.read_json(cfg_path), cfg_path)
        if saved != cfg:
            raise RunFolderError(f"{cfg_path} holds different settings than asked")
    else:
        if out.exists() and any(out.iterdir()):
            if cfg_path.exists():
                saved = EvolveConfig.from_json(rf.read_json(cfg_path), cfg_path)
                if saved != cfg:
                    raise RunFolderError(f"{out} already holds a different run; choose "
                                         f"another --out (nothing was changed)")
                raise RunFolderError(f"{out} already holds this run; continue it with "
                                     f"--resume {out}")
            raise RunFolderError(f"{out} exists and is not empty; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        rf.write_json(cfg_path, cfg.to_json())


@dataclasses.dataclass
class Proposal:
    """The next generation of a run, before training: `to_train` (the born robots the budget
    still allows) are trained with `rng` and `parents_pop` (the previous generation)."""
    gen: int
    rng: np.random.Generator
    born: list
    new_pop: list
    survivors: list
    parents_pop: list | None
    to_train: list


class Run:
    """A co-design run in its folder, generation by generation: `propose()` the next
    generation, train its robots (alone, `Trainer.run`, or beside other runs' robots,
    `trainer.train_together`), `commit()` it. Opening checks the folder (`open_folder`)
    and loads its finished generations. `write=False`: keep the run in memory only (the
    processes of a run over several processes other than process 0, which writes)."""

    def __init__(self, cfg: EvolveConfig, out: Path, resume: bool = False,
                 log: Callable[[str], None] = print, write: bool = True):
        cfg.validate()
        self.cfg, self.out, self.log, self.write = cfg, Path(out), log, write
        open_folder(cfg, self.out, resume)
        _, self.records, self.seen, self.pop = _load_state(self.out, cfg)
        self.n_trained = self.records[-1]["n_trained"] if self.records else 0
        self.best = max((f for rec in self.records for f in rec["fitness"] if f is not None),
                        default=None)
        self.gen = len(self.records)
        if self.records:
            log(f"resuming {self.out}: {len(self.records)} generation(s) done, "
                f"{self.n_trained}/{cfg.budget} robots trained")

    @property
    def done(self) -> bool:
        return self.n_trained >= self.cfg.budget

    def propose(self) -> Proposal | None:
        """The next generation (None once the budget is trained)."""
        if self.done:
            return None
        cfg, gen = self.cfg, self.gen
        rng = np.random.default_rng([cfg.seed, gen])
        born, new_pop, survivors = next_generation(rng, cfg, gen, self.pop, self.seen,
                                                   self.n_trained)
        return Proposal(gen, rng, born, new_pop, survivors, self.pop if gen else None,
                        born[:cfg.budget - self.n_trained])

    def commit(self, p: Proposal, curves: list, after_generation: Callable | None = None):
        """Save generation `p` once its robots are trained (`curves`: their learning curves)."""
        out = self.out
        self.n_trained += len(p.to_train)
        for r in p.to_train:
            if r.fitness is not None and math.isfinite(r.fitness):
                self.best = r.fitness if self.best is None else max(self.best, r.fitness)
        if self.write:
            rec = _save_generation(out, p.gen, p.new_pop, p.survivors, self.n_trained, p.born,
                                   {r.id: c for r, c in zip(p.to_train, curves)})
        else:
            rec = _generation_record(p.gen, p.new_pop, p.survivors, self.n_trained, p.born)
        self.records.append(rec)
        if self.write:
            rf.write_fitness_csv(out, self.records)
            (out / rf.TRAINING).unlink(missing_ok=True)      # the generation is committed
            if after_generation is not None:
                after_generation(out, self.log)
        self.pop = p.new_pop
        self.gen += 1

    def summary(self) -> None:
        self.log(f"done: {self.n_trained} robots trained in {self.gen} generations; best "
                 f"fitness {'-' if self.best is None else f'{self.best:.4f}'}")
        self.log(f"results in {self.out}/ (fitness.csv, summary.png, best.gif, gen_*/id_*/)")


def open_run(cfg: EvolveConfig, out: Path, resume: bool = False,
             log: Callable[[str], None] = print) -> Run:
    """`Run(cfg, out, resume)` as every process of a run over several processes opens it:
    process 0 opens the folder (and starts the run there if it is new), the others learn
    whether it succeeded (a broadcast: none of them goes on to train alone, none reads the
    folder before process 0 has written it) and then read it as a resume, keeping the run in
    memory only (`write=False`). In one process: `Run(cfg, out, resume, log)`."""
    run = by_process_0(lambda: Run(cfg, out, resume=resume, log=log),
                       f"open the run folder {out}")
    return run if run is not None else Run(cfg, out, resume=True, log=lambda msg: None,
                                           write=False)


def by_process_0(write: Callable, what: str, errors=(RunFolderError, ConfigError)):
    """`write()`'s result, computed by process 0 alone when this process is one of several
    (`jax.distributed`; None on the others, which wait for it and learn whether it succeeded,
    process 0's error in `errors` being its to tell), by this process otherwise. Starts no
    JAX backend without a cluster."""
    if not jax.distributed.is_initialized():
        return write()
    refused, result = None, None
    if jax.process_index() == 0:
        try:
            result = write()
        except errors as e:
            refused = e
    if not bool(sim.shard.broadcast(refused is None)):
        raise refused or RunFolderError(f"process 0 could not {what} (its log says why)")
    return result


def train_generations(runs: dict, trainers: dict, bar: Progress,
                      round_file: Callable[[int, list], Path] | None = None,
                      after_generation: Callable | None = None,
                      after_round: Callable[[int], None] | None = None,
                      log: Callable[[str], None] = print) -> None:
    """The one generation driver: train the runs `runs` (key -> `Run`, trained by
    `trainers[key]`) until each has trained its budget. Round by round, the unfinished runs at
    the lowest generation propose it, train it in one batch and commit it: a run alone as
    `Trainer.run` trains it (checkpointing to its folder's training.npz), several side by
    side (`train_together`, checkpointing to `round_file(gen, keys)`). `after_generation`
    goes to each `Run.commit`; `after_round(gen)` runs once a round is committed and may add
    runs to `runs` (the experiment's arms that copy generation 0)."""
    while True:
        active = [k for k in sorted(runs) if not runs[k].done]
        if not active:
            return
        g = min(runs[k].gen for k in active)
        ks = [k for k in active if runs[k].gen == g]
        props = {k: runs[k].propose() for k in ks}
        bar.start_batch(sum(len(props[k].to_train) for k in ks), g,
                        sum(r.n_trained for r in runs.values()),
                        sum(r.cfg.budget for r in runs.values()),
                        max((r.best for r in runs.values() if r.best is not None), default=None))
        jobs = [(props[k].to_train, props[k].parents_pop, props[k].rng, g) for k in ks]
        if len(ks) == 1:
            curves = [trainers[ks[0]].run(*jobs[0], runs[ks[0]].out / rf.TRAINING, log)]
        else:
            curves = train_together([trainers[k] for k in ks], jobs, round_file(g, ks), log)
        for k, c in zip(ks, curves):
            runs[k].commit(props[k], c, after_generation)
        if after_round is not None:
            after_round(g)


def run(cfg: EvolveConfig, out: Path, resume: bool = False, progress: bool = True,
        log: Callable[[str], None] = print, devices: int | None = None,
        checkpoint_s: float = 600.0, after_generation: Callable | None = None,
        at_end: Callable | None = None, cluster: sim.shard.Cluster | None = None) -> Path:
    """Run (or continue) the co-design GA in folder `out`; returns `out`.

    `devices`: split each generation's bodies over this many devices (None: every CPU core,
    or every local accelerator; see `sim.shard.host_devices`). Results are reproducible for
    a given device count; another count places bodies at other batch positions, where fast
    mode's vectorised arithmetic may round differently.

    `checkpoint_s`: the generation in training is checkpointed (`training.npz`) at least this
    often and after its last update; a resumed run continues it from there, with the bits of
    an uninterrupted run.

    `after_generation(out, log)` runs once a generation is saved, `at_end(out, log)` once the
    budget is trained (`jaxvox.evolve` draws summary.png and best.gif there).

    `cluster`: this process is one of several that train each generation together
    (`jax.distributed`, `sim.shard.Cluster`; `devices` then counts this process's devices).
    Every process computes the same generations from the run folder (a file system they
    share) and keeps the same state; process 0 alone writes the folder and logs."""
    enable_compilation_cache()
    out = Path(out)
    cfg.validate()
    # JAX's runtime first, before its first operation: the CPU's device count, the cluster
    devs = sim.shard.start_runtime(devices, cluster)
    writer = jax.process_index() == 0
    if not writer:
        log, progress = (lambda msg: None), False
    bar = Progress(cfg, cfg.ppo_config().batch_size, progress)
    r = open_run(cfg, out, resume, log)          # refused before any compiling
    trainer = Trainer(cfg, on_update=bar.on_update if progress else None, devices=devs,
                      checkpoint_s=checkpoint_s)
    if trainer.n_devices > 1:
        log(f"training each generation split over {trainer.n_devices} devices"
            + (f" of {jax.process_count()} processes" if jax.process_count() > 1 else ""))
    bar.bar.update(r.n_trained * cfg.ppo_updates)
    try:
        train_generations({0: r}, {0: trainer}, bar, after_generation=after_generation,
                          log=log)
    finally:
        bar.close()
    if at_end is not None and writer:
        at_end(out, log)
    r.summary()
    return out
