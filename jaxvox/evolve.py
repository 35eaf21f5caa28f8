"""`python -m jaxvox.evolve`: co-design of soft robots, a GA over bodies with PPO for each
body's controller, inheriting the parents' trained weights (`--method lamarck`, Harada & Iba,
GECCO '24) or starting fresh (`--method baseline`, evogym's GA x PPO). The rules:
docs/codesign.md; the loop: `jaxvox.codesign.loop`.

    python -m jaxvox.evolve                         # a small demo run, a few minutes on a CPU
    python -m jaxvox.evolve --task Walker-v0 --method lamarck --crossover-rate 0.5 \\
        --population 25 --budget 250 --ppo-updates 1000 --seed 0 --out runs/walker-lamarck
    python -m jaxvox.evolve --resume runs/walker-lamarck    # continue a killed run
    python -m jaxvox.evolve ... --coordinator host0:1234 --num-processes 2 --process-id I
                                                    # one generation over several processes

Reproducible: generation g draws its GA randomness from `numpy.random.default_rng([seed, g])`
and trains robot (g, slot) with `fold_in(fold_in(key(seed), g), slot)`, so a resumed run
continues exactly where an uninterrupted one would be.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Callable

import jax

import sim
import sim.shard
from jaxvox.cluster import add_cluster_args, cluster_from_args, stop_lost
from jaxvox.codesign import loop
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.config import METHODS, PAPER_BUDGETS, ConfigError, EvolveConfig
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.viz import plot, replay


def write_summary(out: Path, log) -> None:
    """summary.png: best fitness vs robots trained."""
    plot.summary(out, out / "summary.png")


def write_best_gif(out: Path, log) -> None:
    """best.gif: one evaluation episode of the run's fittest robot."""
    replay.best_gif(out, out / "best.gif")


def run(cfg: EvolveConfig, out: Path, resume: bool = False, progress: bool = True,
        log: Callable[[str], None] = print, devices: int | None = None,
        checkpoint_s: float = 600.0, cluster: sim.shard.Cluster | None = None) -> Path:
    """`jaxvox.codesign.loop.run` that also draws summary.png after every generation and
    best.gif at the end."""
    return loop.run(cfg, out, resume=resume, progress=progress, log=log, devices=devices,
                    checkpoint_s=checkpoint_s, after_generation=write_summary,
                    at_end=write_best_gif, cluster=cluster)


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
    a("--precision", default=d.precision, choices=("float64", "float32"),
      help="fast mode's precision: float64 (evogym's) or float32 (faster, what TPUs and most "
           "GPUs run; docs/engine.md, 'float32')")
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
    add_cluster_args(p, "run")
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
        episode_steps=ns.episode_steps, mode=ns.mode, precision=ns.precision,
        share_hv=not ns.no_share_hv,
        inherit_obs_stats=ns.inherit_obs_stats,
        seed=ns.seed)


def _precision_of(ns) -> str:
    """The run's precision: the saved config's on --resume (float64 for runs older than the
    field), else the flag's."""
    if ns.resume is None:
        return ns.precision
    try:
        return rf.read_json(Path(ns.resume) / rf.CONFIG).get("precision", "float64")
    except (OSError, ValueError, AttributeError, RunFolderError):
        return "float64"                           # the resume below names the problem


def main(argv=None) -> int:
    ns = parser().parse_args(argv)
    if _precision_of(ns) == "float64":
        sim.enable_x64()               # evogym's float64; a float32 run leaves x64 off
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)   # log lines reach a pipe as they happen
    cluster = None
    try:
        cluster = cluster_from_args(ns)
        if ns.resume is None:
            cfg = config_from_args(ns)
            cfg.validate()
            if cluster is not None and ns.out is None:
                raise ConfigError("a run over several processes needs --out (a folder on a "
                                  "file system every process shares)")
        writer = True
        if cluster is not None:
            # JAX's runtime before its first operation (loop.run would start it too)
            sim.shard.start_runtime(ns.devices, cluster)
            writer = jax.process_index() == 0
        if ns.resume is not None:
            out = Path(ns.resume)
            cfg_path = out / rf.CONFIG
            if not cfg_path.exists():
                raise RunFolderError(f"nothing to resume: {cfg_path} does not exist")
            cfg = EvolveConfig.from_json(rf.read_json(cfg_path), cfg_path)
            run(cfg, out, resume=True, progress=not ns.no_progress, devices=ns.devices,
                checkpoint_s=60.0 * ns.checkpoint_minutes, cluster=cluster)
        else:
            out = Path(ns.out) if ns.out else Path("runs") / (
                f"{cfg.task}-{cfg.method}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
            if writer:
                print(f"run folder: {out}")
            run(cfg, out, progress=not ns.no_progress, devices=ns.devices,
                checkpoint_s=60.0 * ns.checkpoint_minutes, cluster=cluster)
    except (ConfigError, RunFolderError, sim.shard.ClusterError) as e:
        if cluster is not None and jax.distributed.is_initialized():
            stop_lost(e, cluster)
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: finished generations (and the last training checkpoint) are "
              "saved; continue with --resume",
              file=sys.stderr)
        if cluster is not None and jax.distributed.is_initialized():
            sys.stderr.flush()
            os._exit(130)
        return 130
    except Exception as e:                  # noqa: BLE001 (several processes: see _stop_lost)
        if cluster is None or not jax.distributed.is_initialized():
            raise
        stop_lost(e, cluster)
    return 0


if __name__ == "__main__":
    sys.exit(main())
