"""Co-design of soft robots: a GA over bodies, PPO for each body's controller, Lamarckian
inheritance of the parents' trained weights (Harada & Iba, GECCO '24), or evogym's GA x PPO.

    python -m jaxvox.evolve                         # a small demo run, a few minutes on a CPU
    python -m jaxvox.evolve --task Walker-v0 --method lamarck --crossover-rate 0.5 \\
        --population 25 --budget 250 --ppo-updates 1000 --seed 0 --out runs/walker-lamarck
    python -m jaxvox.evolve --resume runs/walker-lamarck    # continue a killed run

The loop (spec §1): generation 0 samples `population` bodies; every generation trains all its
new robots in one batched PPO training (`jaxvox.trainer`); fitness is the best evaluation return;
`max(2, ceil(rate * P))` elites survive (rate falling linearly from 0.6 to `elite_rate_low`
over the budget) with their fitness and controller, untouched; every other slot gets a child
(crossover with probability `crossover_rate`, else mutation) that inherits from its parents
(`--method lamarck`, `jaxvox.inherit`) or starts fresh (`--method baseline`). The run stops
once `budget` robots are trained (children beyond it stay untrained, as in the reference).

Reproducible: generation g draws its GA randomness from `numpy.random.default_rng([seed, g])`
and trains robot (g, slot) with `fold_in(fold_in(key(seed), g), slot)`, so a resumed run,
rebuilt from the folder, continues exactly where an uninterrupted one would be.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import runfolder as rf
from . import structure as S
from .runfolder import RunFolderError
from .trainer import Trainer, controller_templates

#: Robots trained per run in the paper's experiments (spec §6); Walker-v0 as BridgeWalker-v0.
PAPER_BUDGETS = {
    "Walker-v0": 250, "BridgeWalker-v0": 250, "BidirectionalWalker-v0": 750,
    "ObstacleTraverser-v1": 750, "Carrier-v0": 500, "Carrier-v1": 330, "Pusher-v0": 750,
}
METHODS = ("lamarck", "baseline")
FORMAT_VERSION = 1


class ConfigError(ValueError):
    """Settings that cannot make a run (the message says which and why)."""


@dataclasses.dataclass(frozen=True)
class EvolveConfig:
    """Everything that determines a run (saved as config.json; a resume must match it)."""
    task: str = "Walker-v0"
    method: str = "lamarck"            # "lamarck": inherit parents' controllers; "baseline": fresh
    crossover_rate: float = 0.0        # probability that a child comes from crossover
    mutation_rate: float = 0.1
    population: int = 6
    budget: int = 12                   # robots trained in the whole run
    elite_rate_high: float = 0.6
    elite_rate_low: float = 0.0        # the paper's text and evogym; the Lamarck code uses 0.1
    ppo_updates: int = 8
    ppo_envs: int = 4
    ppo_steps: int = 128
    eval_interval: int = 4
    episode_steps: int | None = None   # time limit of training/evaluation episodes; None: task's
    mode: str = "fast"
    share_hv: bool = True              # H and V actuators at one cell inherit from each other
    inherit_obs_stats: bool = False    # the reference discards the normaliser statistics
    seed: int = 0
    format: int = FORMAT_VERSION

    def validate(self) -> None:
        from .tasks import TASK_NAMES
        if self.task not in TASK_NAMES:
            raise ConfigError(f"unknown task {self.task!r}; known: {', '.join(TASK_NAMES)}")
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; choose one of {METHODS}")
        if self.population < 3:
            raise ConfigError(f"population must be at least 3 (2 elites + 1 child), "
                             f"got {self.population}")
        if self.budget < self.population:
            raise ConfigError(f"budget ({self.budget}) must be at least the population "
                             f"({self.population}): generation 0 trains the whole population")
        for name in ("crossover_rate", "mutation_rate", "elite_rate_high", "elite_rate_low"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{name.replace('_', '-')} must be in [0, 1], got {v}")
        if self.elite_rate_low > self.elite_rate_high:
            raise ConfigError("elite-rate-low must not exceed elite-rate-high")
        for name in ("ppo_updates", "ppo_envs", "ppo_steps", "eval_interval", "episode_steps"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"{name.replace('_', '-')} must be positive")
        if (self.ppo_envs * self.ppo_steps) % 4:
            raise ConfigError("ppo-envs x ppo-steps must be divisible by 4 (minibatches)")
        if self.mode not in ("fast", "exact"):
            raise ConfigError(f"mode must be 'fast' or 'exact', got {self.mode!r}")
        try:
            S.generation_schedule(self.budget, self.population, self.elite_rate_high,
                                  self.elite_rate_low)
        except ValueError as e:
            raise ConfigError(str(e)) from None

    def ppo_config(self):
        from .ppo import PPOConfig
        return PPOConfig(task=self.task, mode=self.mode, num_envs=self.ppo_envs,
                         num_steps=self.ppo_steps, num_updates=self.ppo_updates,
                         eval_interval=self.eval_interval,
                         max_episode_steps=self.episode_steps)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict, path: Path) -> "EvolveConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or set(d) - names or "task" not in d:
            raise RunFolderError(f"{path} is not a jaxvox.evolve config "
                                 f"(unexpected fields: {sorted(set(d) - names)})")
        if d.get("format") != FORMAT_VERSION:
            raise RunFolderError(f"{path}: run format {d.get('format')} is not "
                                 f"{FORMAT_VERSION}")
        return cls(**d)


# ---------------------------------------------------------------------------------------------
# the population
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Robot:
    gen: int                           # generation of birth (folder gen_GG)
    id: int                            # slot (folder id_II)
    body: np.ndarray                   # (5, 5) int64
    operator: str                      # "sample" | "mutation" | "crossover"
    parents: list                      # [[gen, id], ...] of the parents
    cut: list | None = None            # [axis, mid] of a crossover child
    inherited: bool = False
    fitness: float | None = None       # best evaluation return; None: not trained
    best_update: int | None = None
    params: Any = None                 # best params (host arrays), None until trained
    obs_stats: Any = None

    def info(self) -> dict:
        return {"gen": self.gen, "id": self.id, "body": self.body, "operator": self.operator,
                "parents": self.parents, "cut": self.cut, "inherited": self.inherited,
                "trained": self.fitness is not None, "fitness": self.fitness,
                "best_update": self.best_update}


def _sel_fitness(r: Robot) -> float:
    f = r.fitness
    return -math.inf if f is None or not math.isfinite(f) else f


def elites(pop: list[Robot], n: int) -> list[Robot]:
    """The `n` fittest robots (ties: lower slot first)."""
    order = sorted(range(len(pop)), key=lambda i: (-_sel_fitness(pop[i]), i))
    return [pop[i] for i in order[:n]]


def make_child(rng: np.random.Generator, parents: list[Robot], seen: set, cfg: EvolveConfig,
               gen: int, slot: int, max_tries: int = 100) -> Robot:
    """One valid unseen child of the elites (spec §1.4, §2): crossover with probability
    `crossover_rate` (two distinct elites in random order), else mutation of a random elite.
    An operator that gives up flips the coin again, up to `max_tries` times."""
    for _ in range(max_tries):
        if len(parents) >= 2 and rng.random() < cfg.crossover_rate:
            i, j = (int(k) for k in rng.choice(len(parents), size=2, replace=False))
            res = S.crossover(rng, parents[i].body, parents[j].body, seen)
            if res is not None:
                body, axis, mid = res
                return Robot(gen, slot, body, "crossover",
                             [[parents[i].gen, parents[i].id], [parents[j].gen, parents[j].id]],
                             cut=[axis, mid])
        else:
            p = parents[int(rng.integers(len(parents)))]
            body = S.mutate(rng, p.body, seen, rate=cfg.mutation_rate)
            if body is not None:
                return Robot(gen, slot, body, "mutation", [[p.gen, p.id]])
    raise RuntimeError(f"no new valid body for slot {slot} of generation {gen} after "
                       f"{max_tries} tries: the elites' neighbourhood is exhausted")


# ---------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------


class Progress:
    """A tqdm bar over robot-updates: generation, robots trained / budget, best fitness, env
    steps/s (training steps of the real robots, timed between updates: compilation and
    evaluation-free gaps before a batch's first update are not counted)."""

    def __init__(self, cfg: EvolveConfig, steps_per_update: int, enabled: bool = True):
        from tqdm.auto import tqdm
        self.bar = tqdm(total=cfg.budget * cfg.ppo_updates, unit="robot-upd", disable=not enabled,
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


def _save_generation(out: Path, gen: int, pop: list[Robot], survivors: list[int],
                     n_trained: int, born: list[Robot], curves: dict) -> dict:
    rf.fault(f"trained-{gen}")
    for k, r in enumerate(born):
        ctrl = None if r.params is None else rf.controller_bytes(r.params, r.obs_stats)
        rf.save_robot(out, r.info(), ctrl, curves.get(r.id))
        if k == 0:
            rf.fault(f"saving-{gen}")
    rec = {"gen": gen, "n_trained": n_trained, "slots": [[r.gen, r.id] for r in pop],
           "survivors": survivors, "born": [r.id for r in born],
           "fitness": [r.fitness for r in pop]}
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
    """Keep compiled PPO programs on disk (`$JAXVOX_COMPILATION_CACHE`, default
    ~/.cache/jaxvox/xla; "0" disables), so a resumed or repeated run skips compilation."""
    import jax
    if jax.config.jax_compilation_cache_dir:
        return
    d = os.environ.get("JAXVOX_COMPILATION_CACHE", str(Path.home() / ".cache/jaxvox/xla"))
    if d and d != "0":
        jax.config.update("jax_compilation_cache_dir", d)


def run(cfg: EvolveConfig, out: Path, resume: bool = False, progress: bool = True,
        log: Callable[[str], None] = print, devices: int | None = None,
        checkpoint_s: float = 600.0) -> Path:
    """Run (or continue) the co-design GA in folder `out`; returns `out`.

    `devices`: split each generation's bodies over this many devices (None: every CPU core,
    or every local accelerator; see `sim.shard.host_devices`). Results are reproducible for
    a given device count; another count places bodies at other batch positions, where fast
    mode's vectorised arithmetic may round differently.

    `checkpoint_s`: the generation in training is checkpointed (`training.npz`) at least this
    often and after its last update; a resumed run continues it from there, with the bits of
    an uninterrupted run."""
    cfg.validate()
    enable_compilation_cache()
    out = Path(out)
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

    bar: Progress | None = None
    on_update = None
    if progress:
        holder: list[Progress] = []
        on_update = lambda j: holder[0].on_update(j) if holder else None  # noqa: E731
    trainer = Trainer(cfg, on_update=on_update, devices=devices, checkpoint_s=checkpoint_s)
    if trainer.n_devices > 1:
        log(f"training each generation split over {trainer.n_devices} devices")
    gens, records, seen, pop = _load_state(out, cfg)
    if progress:
        bar = Progress(cfg, trainer.pcfg.batch_size)
        holder.append(bar)
    n_trained = records[-1]["n_trained"] if records else 0
    if bar is not None:
        bar.bar.update(n_trained * cfg.ppo_updates)
    best = max((f for rec in records for f in rec["fitness"] if f is not None), default=None)
    gen = len(records)
    if records:
        log(f"resuming {out}: {len(records)} generation(s) done, {n_trained}/{cfg.budget} "
            f"robots trained")
    try:
        while n_trained < cfg.budget:
            rng = np.random.default_rng([cfg.seed, gen])
            if gen == 0:
                born = []
                for slot in range(cfg.population):
                    body = S.sample_body(rng, seen=seen)
                    seen.add(S.body_hash(body))
                    born.append(Robot(0, slot, body, "sample", []))
                survivors: list[int] = []
                parents_pop = None
                new_pop = born
            else:
                k = S.survivor_count(n_trained, cfg.budget, cfg.population,
                                     cfg.elite_rate_high, cfg.elite_rate_low)
                el = elites(pop, k)
                survivors = sorted(r.id for r in el)
                keep = {r.id for r in el}
                born, new_pop = [], []
                for slot, old in enumerate(pop):
                    if slot in keep:
                        new_pop.append(old)
                        continue
                    child = make_child(rng, el, seen, cfg, gen, slot)
                    seen.add(S.body_hash(child.body))
                    born.append(child)
                    new_pop.append(child)
                parents_pop = pop
            to_train = born[:cfg.budget - n_trained]
            if bar is not None:
                bar.start_batch(len(to_train), gen, n_trained, cfg.budget, best)
            curves = trainer.run(to_train, parents_pop, rng, gen, out / rf.TRAINING, log)
            n_trained += len(to_train)
            for r in to_train:
                if r.fitness is not None and math.isfinite(r.fitness):
                    best = r.fitness if best is None else max(best, r.fitness)
            rec = _save_generation(out, gen, new_pop, survivors, n_trained, born,
                                   {r.id: c for r, c in zip(to_train, curves)})
            records.append(rec)
            rf.write_fitness_csv(out, records)
            (out / rf.TRAINING).unlink(missing_ok=True)      # the generation is committed
            _write_summary(out, log)
            rf.fault(f"finished-{gen}")
            pop = new_pop
            gen += 1
            if bar is not None:
                bar.start_batch(0, gen, n_trained, cfg.budget, best)
    finally:
        if bar is not None:
            bar.close()
    _write_best_gif(out, cfg, log)
    log(f"done: {n_trained} robots trained in {gen} generations; best fitness "
        f"{'-' if best is None else f'{best:.4f}'}")
    log(f"results in {out}/ (fitness.csv, summary.png, best.gif, gen_*/id_*/)")
    return out


def _write_summary(out: Path, log) -> None:
    try:
        from . import plot
        plot.summary(out, out / "summary.png")
    except ImportError as e:                   # matplotlib is optional for headless use
        log(f"summary.png skipped: {e}")


def _write_best_gif(out: Path, cfg: EvolveConfig, log) -> None:
    try:
        from . import replay
        replay.best_gif(out, out / "best.gif")
    except ImportError as e:
        log(f"best.gif skipped: {e}")


# ---------------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    d = EvolveConfig()
    p = argparse.ArgumentParser(
        prog="python -m jaxvox.evolve",
        description="Co-design soft robots: a genetic algorithm evolves voxel bodies, PPO "
                    "trains each body's controller, and children inherit their parents' "
                    "trained weights (Lamarckian, Harada & Iba 2024) or start fresh "
                    "(evogym's GA x PPO baseline). Without options: a small demo run.",
        epilog="The paper's setting: --preset paper (population 25, the paper's budget for "
               "the task, 1000 PPO updates, evaluations every 50 updates).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    a = p.add_argument
    a("--task", default=d.task, help="evogym task id, e.g. Walker-v0, Carrier-v0")
    a("--method", default=d.method, choices=METHODS,
      help="lamarck: children inherit the parents' trained controller; baseline: fresh")
    a("--crossover-rate", type=float, default=d.crossover_rate,
      help="probability that a child is a crossover of two elites (else a mutation)")
    a("--mutation-rate", type=float, default=d.mutation_rate,
      help="probability that mutation redraws each voxel")
    a("--population", type=int, default=d.population, help="robots per generation")
    a("--budget", type=int, default=None,
      help=f"robots trained in the whole run (default {d.budget}; with --preset paper the "
           f"paper's budget of the task)")
    a("--ppo-updates", type=int, default=None,
      help=f"PPO updates per robot (default {d.ppo_updates}; paper 1000); one update = "
           f"ppo-envs x ppo-steps env steps")
    a("--ppo-envs", type=int, default=d.ppo_envs, help="parallel envs per robot")
    a("--ppo-steps", type=int, default=d.ppo_steps, help="env steps per env per update")
    a("--eval-interval", type=int, default=None,
      help=f"evaluate the deterministic policy every N updates and after the last "
           f"(default {d.eval_interval}; paper 50)")
    a("--episode-steps", type=int, default=None,
      help="time limit of the episodes (default: the task's, 500 or 1000); shorter runs "
           "are quicker but no longer the task's fitness")
    a("--elite-rate-low", type=float, default=d.elite_rate_low,
      help="final elite rate (the paper's text: 0.0; the Lamarck code: 0.1)")
    a("--elite-rate-high", type=float, default=d.elite_rate_high, help="first elite rate")
    a("--no-share-hv", action="store_true",
      help="do not let H and V actuators at one cell inherit from each other")
    a("--inherit-obs-stats", action="store_true",
      help="children also inherit the observation normaliser statistics")
    a("--mode", default=d.mode, choices=("fast", "exact"),
      help="simulator mode: exact is bit-identical to evogym and slower")
    a("--preset", choices=("demo", "paper"), default="demo",
      help="defaults for budget, PPO updates and evaluation interval")
    a("--seed", type=int, default=d.seed, help="seed of the whole run (reproducible on CPU)")
    a("--out", default=None, help="run folder (default runs/TASK-METHOD-sSEED-TIME)")
    a("--resume", metavar="RUN", default=None,
      help="continue the run in folder RUN (its config.json decides everything else)")
    a("--no-progress", action="store_true", help="no progress bar")
    a("--devices", type=int, default=0,
      help="split each generation's robots over N devices (0: every CPU core, or every "
           "local GPU/TPU); results are reproducible for a given N")
    a("--checkpoint-minutes", type=float, default=10.0,
      help="checkpoint the generation in training at least this often (training.npz in the "
           "run folder; --resume continues it); 0: after every PPO update")
    return p


def config_from_args(ns) -> EvolveConfig:
    paper = ns.preset == "paper"
    d = EvolveConfig()
    budget = ns.budget
    if budget is None:
        budget = PAPER_BUDGETS.get(ns.task, 250) if paper else d.budget
    pop = ns.population if not (paper and ns.population == d.population) else 25
    return EvolveConfig(
        task=ns.task, method=ns.method, crossover_rate=ns.crossover_rate,
        mutation_rate=ns.mutation_rate, population=pop, budget=budget,
        elite_rate_high=ns.elite_rate_high, elite_rate_low=ns.elite_rate_low,
        ppo_updates=ns.ppo_updates if ns.ppo_updates is not None else (1000 if paper
                                                                      else d.ppo_updates),
        ppo_envs=ns.ppo_envs, ppo_steps=ns.ppo_steps,
        eval_interval=ns.eval_interval if ns.eval_interval is not None else (50 if paper
                                                                            else d.eval_interval),
        episode_steps=ns.episode_steps, mode=ns.mode, share_hv=not ns.no_share_hv,
        inherit_obs_stats=ns.inherit_obs_stats,
        seed=ns.seed)


def main(argv=None) -> int:
    ns = parser().parse_args(argv)
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)   # log lines reach a pipe as they happen
    try:
        if ns.resume is not None:
            out = Path(ns.resume)
            cfg_path = out / rf.CONFIG
            if not cfg_path.exists():
                raise RunFolderError(f"nothing to resume: {cfg_path} does not exist")
            cfg = EvolveConfig.from_json(rf.read_json(cfg_path), cfg_path)
            run(cfg, out, resume=True, progress=not ns.no_progress, devices=ns.devices,
                checkpoint_s=60.0 * ns.checkpoint_minutes)
        else:
            cfg = config_from_args(ns)
            cfg.validate()
            out = Path(ns.out) if ns.out else Path("runs") / (
                f"{cfg.task}-{cfg.method}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
            print(f"run folder: {out}")
            run(cfg, out, progress=not ns.no_progress, devices=ns.devices,
                checkpoint_s=60.0 * ns.checkpoint_minutes)
    except (ConfigError, RunFolderError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: finished generations (and the last training checkpoint) are "
              "saved; continue with --resume",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
