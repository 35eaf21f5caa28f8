"""The co-design experiment: arms x seeds x tasks, each a `jaxvox.evolve` run folder.

    python -m jaxvox.experiment --protocol tiny --out runs/exp-tiny          # a test-sized grid
    python -m jaxvox.experiment --protocol paper --tasks BridgeWalker-v0 --out runs/paper
    python -m jaxvox.experiment --resume runs/paper        # continue after a kill (even -9)
    python -m jaxvox.experiment --protocol cpu10h --dry-run          # the grid and its cost

The arms are the paper's three (Harada & Iba, GECCO '24): `lamarck-cx` (inheritance, crossover
rate 0.5), `lamarck` (inheritance, mutation only) and `baseline` (evogym's GA x PPO, fresh
controllers). Every (task, seed, arm) is an ordinary run folder of `python -m jaxvox.evolve`,
made from evolve's own settings (the manifest keeps each run's evolve arguments, so any run
can be continued or redone by hand).

By default the arms of a (task, seed) run side by side: generation g of every arm is trained
in one batch (`jaxvox.codesign.trainer.train_together`), then saved in each arm's folder as
evolve saves it. Small generations train faster together (benchmarks/README.md has the
measurements). A robot gets the bits a
batch of that size trained for its run alone gives it (tests/codesign/test_trainer.py), which
can differ in the last bits from evolve's own batch. `--one-by-one` runs each run alone
through evolve's command line instead.

Generation 0 does not depend on the arm (the same seed samples the same bodies and trains them
with the same keys), so, as in the paper's protocol, the arms of one (task, seed)
share it: the first arm trains it, the others start from a copy of its `gen_00` and continue
with evolve's `--resume` (`--no-share-gen0`: every run trains its own; the test checks that
both give the same folder).

Resumable as a whole: a finished run is skipped, an unfinished one continues with evolve's
resume (from its last generation, or from its training checkpoint), a missing one starts.
The experiment folder's own files (manifest, heartbeats, and for a grid across hosts
`--shard`'s claims and lock) are `jaxvox.manifest`'s; the protocols and the grid are
`jaxvox.protocols`'. The analysis (`jaxvox.analysis`) is written to `analysis/` once every
run is finished.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

import sim
import sim.shard
from jaxvox import analysis, evolve
from jaxvox.cluster import add_cluster_args, cluster_from_args, stop_lost
from jaxvox.codesign import loop
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.config import ConfigError, EvolveConfig
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.codesign.trainer import Trainer
from jaxvox.envs.tasks import TASK_NAMES
from jaxvox.manifest import (HEARTBEAT, LOG, MANIFEST, Book, Heartbeat, Shard, ShardError,
                             create_or_join, locked, new_manifest, now, parse_shard,
                             read_manifest, same_experiment, session_info, specs_of, units)
from jaxvox.protocols import (ARMS, PROTOCOLS, Protocol, config_of, customise, describe,
                              gen0_matches)


# ---------------------------------------------------------------------------------------------
# the run folders
# ---------------------------------------------------------------------------------------------


def saved_config(run: Path):
    path = Path(run) / rf.CONFIG
    return EvolveConfig.from_json(rf.read_json(path), path)


def trained(run: Path) -> int:
    """Robots trained in the finished generations of a run folder (0 if none)."""
    gens = rf.finished_generations(run)
    if not gens:
        return 0
    return int(rf.read_json(rf.gen_dir(run, gens[-1]) / rf.GENERATION)["n_trained"])


def state(run: Path, cfg) -> str:
    """"new" (no run there), "partial" or "done" (its budget trained); RunFolderError if the
    folder holds another run or something else."""
    run = Path(run)
    if not run.exists() or not any(run.iterdir()):
        return "new"
    if not (run / rf.CONFIG).exists():
        raise RunFolderError(f"{run} exists, is not empty and holds no run (no "
                             f"{rf.CONFIG}); move it away")
    if saved_config(run) != cfg:
        raise RunFolderError(f"{run} holds a run with other settings than this experiment's "
                             f"(compare its {rf.CONFIG} with the manifest)")
    return "done" if trained(run) >= cfg.budget else "partial"


def seed_gen0(donor: Path, run: Path, cfg) -> None:
    """Make `run` a run folder of `cfg` whose generation 0 is a copy of `donor`'s (built
    beside it and renamed into place: a kill leaves either no run or the whole copy)."""
    tmp = run.with_name(run.name + ".seeding")
    if tmp.exists():
        shutil.rmtree(tmp)                 # left by a killed copy of ours
    tmp.mkdir(parents=True)
    rf.write_json(tmp / rf.CONFIG, cfg.to_json())
    shutil.copytree(rf.gen_dir(donor, 0), rf.gen_dir(tmp, 0),
                    ignore=shutil.ignore_patterns("*.tmp"))
    rec = rf.read_json(rf.gen_dir(tmp, 0) / rf.GENERATION)
    rf.write_fitness_csv(tmp, [rec])
    if run.exists():
        run.rmdir()                        # empty (checked by state())
    os.replace(tmp, run)


# ---------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------


class _Tee:
    """stdout to the terminal and to the experiment's log file."""

    def __init__(self, *streams):
        self.streams = streams

    def write(self, s):
        for st in self.streams:
            st.write(s)
            st.flush()
        return len(s)

    def flush(self):
        for st in self.streams:
            st.flush()


def _pace(rate, exp: Path, later) -> str:
    """This session's seconds per robot-update (`rate`: (robot-updates, seconds) pairs) and
    what the runs `later` ((spec, cfg) pairs) still need at that pace."""
    left = sum(max(c.budget - trained(exp / s.folder), 0) * c.ppo_updates for s, c in later)
    done, secs = map(sum, zip(*rate))
    per = secs / max(done, 1)
    return (f"{per:.3f} s per robot-update in this session, at which the at most {left} "
            f"robot-updates left take {left * per / 3600:.1f} h")


def _one_by_one(book: Book, specs, cfgs, devices: int, common) -> int:
    """Each run of this process's shard in turn, through `jaxvox.evolve`'s own command
    line."""
    mine = [k for n, (k,) in enumerate(units(specs, False)) if book.shard.takes(n)]
    rate = []                    # (robot-updates trained, seconds) of this session's runs
    for k in mine:
        with book.unit([specs[k].key]):
            rc = _one_run(book, specs, cfgs, k, devices, common, rate, mine)
        if rc:
            return rc
    return 0


def _one_run(book: Book, specs, cfgs, k: int, devices: int, common, rate, mine) -> int:
    exp, m = book.exp, book.m
    spec, cfg = specs[k], cfgs[k]
    rec = book.by_key[spec.key]
    out = exp / spec.folder
    st = state(out, cfg)
    rec["robot_updates"] = cfg.budget * cfg.ppo_updates
    if st == "done" and (out / "best.gif").exists():
        print(f"[{k + 1}/{len(specs)}] {spec.key}: finished, skipped")
        rec["status"] = "done"
        book.save([spec.key])
        return 0
    if st == "new" and m["share_gen0"]:
        # another shard's donor counts once its generation 0 is written (its generation.json
        # comes last); if it is not yet, this run trains its own, the same robots
        donor = next((o for o, c in zip(specs[:k], cfgs[:k])
                      if c.task == cfg.task and c.seed == cfg.seed and gen0_matches(c, cfg)
                      and (exp / o.folder / "gen_00" / rf.GENERATION).exists()), None)
        if donor is not None:
            seed_gen0(exp / donor.folder, out, cfg)
            rec["gen0_from"] = donor.key
            st = "partial"
            print(f"[{k + 1}/{len(specs)}] {spec.key}: generation 0 copied from "
                  f"{donor.key}")
    argv = (["--resume", str(out)] if st != "new"
            else [*spec.evolve_args, "--out", str(out)]) + common
    print(f"[{k + 1}/{len(specs)}] {spec.key}: "
          f"{'resuming' if st != 'new' else 'starting'} "
          f"python -m jaxvox.evolve {' '.join(argv)}")
    t0, before = time.time(), trained(out)
    rec["status"] = "running"
    rec["sessions"].append({"start": now(), "t0": t0, "end": None, "devices": devices,
                            **book.session(), **session_info()})
    book.save([spec.key])
    rc = evolve.main(argv)
    sess = rec["sessions"][-1]
    sess.update(end=now(), wall_s=time.time() - t0, rc=rc)
    rec["status"] = "done" if rc == 0 and trained(out) >= cfg.budget else "stopped"
    book.save([spec.key])
    if rc != 0:
        print(f"{spec.key}: jaxvox.evolve ended with code {rc}; the experiment stops "
              f"(continue with python -m jaxvox.experiment --resume {exp})")
        return rc
    rate.append(((trained(out) - before) * cfg.ppo_updates, sess["wall_s"]))
    later = [(specs[j], cfgs[j]) for j in mine if j > k]
    print(f"[{k + 1}/{len(specs)}] {spec.key}: done in {sess['wall_s']:.0f} s; "
          + _pace(rate, exp, later))
    return 0


def _lockstep(book: Book, specs, cfgs, devs: list, checkpoint_minutes: float,
              progress: bool) -> int:
    """The runs of each (task, seed) of this process's shard side by side: generation g of
    every arm is trained in one batch (`loop.train_generations`), then each arm's generation
    is saved in its own run folder, as `jaxvox.evolve` saves it. `devs`: the devices
    (`sim.shard.start_runtime`'s)."""
    groups = [[(specs[k], cfgs[k]) for k in u] for n, u in enumerate(units(specs, True))
              if book.shard.takes(n)]
    rate = []
    for n, group in enumerate(groups):
        t0 = time.time()
        with book.unit([spec.key for spec, _ in group]):
            ru = _lockstep_group(book, group, devs, checkpoint_minutes, progress)
        if ru:
            rate.append((ru, time.time() - t0))
            later = [sc for g in groups[n + 1:] for sc in g]
            print(f"{group[0][0].task} seed {group[0][0].seed}: " + _pace(rate, book.exp, later))
    return 0


_STATES = ("new", "partial", "done", "finished")      # finished: done, best.gif drawn


def _agreed_states(outs, group) -> list[str]:
    """Each run's `state` (or "finished": done with its best.gif) as process 0 reads it, on
    every process (over several processes the others could read a folder process 0 is
    writing); process 0's RunFolderError on every process."""
    err, codes = None, []
    if jax.process_index() == 0:
        try:
            for o, (_, c) in zip(outs, group):
                st = state(o, c)
                codes.append(3 if st == "done" and (o / "best.gif").exists() else
                             _STATES.index(st))
        except RunFolderError as e:
            err, codes = e, []
    codes = (codes + [-1] * len(group))[:len(group)]
    if jax.process_count() > 1:
        codes = [int(c) for c in sim.shard.broadcast(np.asarray(codes, np.int64))]
    if -1 in codes:
        raise err or RunFolderError(f"process 0 refused a run folder of {outs[0].parent} "
                                    f"(its log says why)")
    return [_STATES[c] for c in codes]


def _lockstep_group(book: Book, group, devs: list, checkpoint_minutes: float,
                    progress: bool) -> int:
    """Run one (task, seed)'s arms side by side; the robot-updates trained."""
    exp, m, writer = book.exp, book.m, book.write
    keys = [spec.key for spec, _ in group]
    name = f"{group[0][0].task} seed {group[0][0].seed}"
    outs = [exp / spec.folder for spec, _ in group]
    recs = [book.by_key[k] for k in keys]
    sts = _agreed_states(outs, group)
    for rec, (_, cfg) in zip(recs, group):
        rec["robot_updates"] = cfg.budget * cfg.ppo_updates
    if all(st == "finished" for st in sts):
        for rec, (spec, _) in zip(recs, group):
            rec["status"] = "done"
            print(f"{spec.key}: finished, skipped")
        book.save(keys)
        return 0
    loop.enable_compilation_cache()
    donor_spec, donor_cfg = group[0]
    # arms that take generation 0 from the first arm once it has one
    waiting = [k for k, (st, (_, c)) in enumerate(zip(sts, group))
               if k and st == "new" and m["share_gen0"] and gen0_matches(donor_cfg, c)]
    for rec in recs:
        rec["status"] = "running"
        rec["sessions"].append({"start": now(), "t0": time.time(), "end": None,
                                "devices": len(devs), "lockstep": keys, **book.session(),
                                **session_info()})
    book.save(keys)

    # the bar counts robot-updates to train: a generation 0 copied from the first arm is none
    shared = {k for k in range(len(group)) if k in waiting or recs[k].get("gen0_from")}
    total = sum(c.budget * c.ppo_updates for _, c in group) - \
        sum(group[k][1].population * group[k][1].ppo_updates for k in shared)
    bar = loop.Progress(donor_cfg, donor_cfg.ppo_config().batch_size, progress, total=total)
    on_update = bar.on_update if progress else None
    first = Trainer(donor_cfg, on_update=on_update, devices=devs,
                    checkpoint_s=60.0 * checkpoint_minutes)
    trainers = {k: first if k == 0 else Trainer(c, on_update=on_update, devices=devs,
                                                checkpoint_s=60.0 * checkpoint_minutes,
                                                stepwise=first.stepwise)
                for k, (_, c) in enumerate(group)}
    if first.n_devices > 1:
        print(f"training each generation split over {first.n_devices} devices"
              + (f" of {jax.process_count()} processes" if jax.process_count() > 1 else ""))
    runs: dict = {}
    before: dict = {}

    def opened(k, run):
        runs[k], before[k] = run, run.n_trained
        copied = run.cfg.population if k in shared and run.n_trained else 0
        bar.bar.update((run.n_trained - copied) * run.cfg.ppo_updates)

    def open_waiting():
        for k in list(waiting):
            spec, cfg = group[k]
            if writer:
                seed_gen0(outs[0], outs[k], cfg)
            recs[k]["gen0_from"] = donor_spec.key
            print(f"{spec.key}: generation 0 copied from {donor_spec.key}")
            opened(k, loop.open_run(cfg, outs[k], resume=True))
            waiting.remove(k)
        book.save(keys)                        # gen0_from, before a kill could lose it

    for k, (spec, cfg) in enumerate(group):
        if k not in waiting:
            print(f"{spec.key}: {'starting' if sts[k] == 'new' else 'resuming'} {outs[k]}")
            opened(k, loop.open_run(cfg, outs[k], resume=sts[k] != "new"))
    if runs[0].gen > 0:                        # the first arm has its generation 0
        open_waiting()
    tag = f"lockstep-{group[0][0].task}-s{group[0][0].seed}"

    def after_round(g):
        if writer:
            for f in exp.glob(f"{tag}-g{g:02d}-*.npz"):
                f.unlink()
        if g == 0 and waiting:
            open_waiting()

    # one checkpoint file per round (generation and arms): a kill between the arms' saves
    # leaves a round of the other arms, which starts its own file
    round_file = lambda g, ks: exp / f"{tag}-g{g:02d}-{'-'.join(map(str, ks))}.npz"  # noqa: E731
    try:
        loop.train_generations(runs, trainers, bar, round_file, evolve.write_summary,
                               after_round)
        bar.close()
        for k in sorted(runs):                 # "done" in the manifest: the folder finished
            if writer and not (outs[k] / "best.gif").exists():
                evolve.write_best_gif(outs[k], print)
    finally:
        bar.close()
        for k, rec in enumerate(recs):
            sess = rec["sessions"][-1]
            sess.update(end=now(), wall_s=time.time() - sess["t0"])
            done = k in runs and runs[k].done and (not writer or (outs[k] / "best.gif").exists())
            rec["status"] = "done" if done else "stopped"
        book.save(keys)
    for k, r in sorted(runs.items()):
        r.summary()
    print(f"{name}: {len(runs)} arms finished side by side")
    # robot-updates this process trained: a checkpoint's updates were trained before it
    return sum((r.n_trained - before[k]) * r.cfg.ppo_updates for k, r in runs.items()) \
        - sum(t.resumed_robot_updates for t in trainers.values())


def run_experiment(exp: Path, m: dict, devices: int = 0, checkpoint_minutes: float = 10.0,
                   progress: bool = True, analyse: bool = True, shard: Shard = Shard(),
                   cluster: sim.shard.Cluster | None = None) -> int:
    """Run every unfinished run of manifest `m` in folder `exp` (of `shard`'s units only, if
    it is one); 0 when they are done. The analysis is run by a plain run, and by the shard
    whose write finished the grid.

    `cluster`: this process is one of several (`jax.distributed`) that train every
    generation together, side by side only: every process goes through the same grid from
    the folder (a file system they share) and process 0 alone writes it (manifest, run
    folders, checkpoints, log, analysis)."""
    exp = Path(exp)
    if cluster is not None and not m.get("lockstep"):
        raise ConfigError("over several processes the experiment runs its arms side by side: "
                          "drop --one-by-one (or run each run with jaxvox.evolve's own "
                          "cluster flags)")
    # JAX's runtime before its first operation: the CPU's device count, the cluster
    devs = sim.shard.start_runtime(devices, cluster) if m.get("lockstep") else None
    writer = cluster is None or jax.process_index() == 0
    book = Book(exp, m, shard, write=writer)
    specs = specs_of(m)
    cfgs = [config_of(s) for s in specs]
    common = ["--devices", str(devices), "--checkpoint-minutes", repr(checkpoint_minutes)]
    if not progress:
        common.append("--no-progress")
    heart = Heartbeat(exp, name=shard.file(HEARTBEAT), touch=book.claims.touch,
                      shard=shard.tag) if writer else None
    try:
        if m.get("lockstep"):
            rc = _lockstep(book, specs, cfgs, devs, checkpoint_minutes, progress and writer)
        else:
            rc = _one_by_one(book, specs, cfgs, devices, common)
    finally:
        if heart is not None:
            heart.stop()
    if rc or not writer:
        return rc
    left = book.left()
    if shard.named and not book.completed:
        if left:
            print(f"shard {shard.tag}: its part of the grid is done; {len(left)} of the "
                  f"grid's {len(specs)} runs remain, for the other shards")
        else:
            print(f"shard {shard.tag}: its part is done and so is the grid (the analysis is "
                  f"the shard's that finished it; again: python -m jaxvox.analysis {exp})")
        return 0
    if left:                                     # a plain run leaves none; say so if it did
        print(f"{len(left)} runs are not done: {', '.join(left)}")
        return 1
    print(f"all {len(specs)} runs finished")
    if analyse:
        try:
            res = analysis.analyse([exp / s.folder for s in specs], exp / "analysis")
        except ImportError as e:                 # matplotlib is optional for headless use
            print(f"analysis skipped ({e}); run python -m jaxvox.analysis {exp}")
        else:
            print(f"analysis written to {exp / 'analysis'} ({len(res['files'])} files); the "
                  f"report: python -m jaxvox.report {exp}")
    return 0


def parser() -> argparse.ArgumentParser:
    prot = "\n".join(f"  {k}: {v.about}" for k, v in PROTOCOLS.items())
    p = argparse.ArgumentParser(
        prog="python -m jaxvox.experiment",
        description="Run the co-design experiment: arms (lamarck-cx: inheritance + crossover "
                    "0.5; lamarck: inheritance; baseline: evogym's GA x PPO) x seeds x tasks, "
                    "each a resumable python -m jaxvox.evolve run folder, the arms of a task "
                    "and seed side by side (or --one-by-one); "
                    "then the analysis (python -m jaxvox.analysis).",
        epilog=f"protocols:\n{prot}\n\nPPO updates of 4 envs x 128 steps (512 env steps) "
               f"unless stated. A robot-update is one PPO update of one robot.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--protocol", choices=sorted(PROTOCOLS), default="tiny", help="the grid's settings")
    a("--tasks", nargs="+", default=None, help="only these tasks (default: the protocol's)")
    a("--seeds", nargs="+", type=int, default=None, help="only these seeds")
    a("--arms", nargs="+", choices=list(ARMS), default=None, help="only these arms")
    a("--population", type=int, default=None, help="change the protocol's population")
    a("--budget", type=int, default=None, help="robots per run, every task (changes it)")
    a("--ppo-updates", type=int, default=None, help="change the PPO updates per robot")
    a("--eval-interval", type=int, default=None, help="change the evaluation interval")
    a("--precision", choices=("float64", "float32"), default=None,
      help="change the simulator's precision (float32: fast mode, faster; changes the name)")
    a("--no-share-gen0", action="store_true",
      help="every run trains its own generation 0 (default: the arms share it)")
    a("--one-by-one", dest="lockstep", action="store_false", default=None,
      help="run each run alone, through jaxvox.evolve's command line (default: the arms of a "
           "task and seed side by side, each generation of all arms trained in one batch)")
    a("--lockstep", dest="lockstep", action="store_true",
      help="the arms side by side (the default for a new experiment; with --resume, switch "
           "an experiment begun --one-by-one to it)")
    a("--out", default=None, help="experiment folder (default runs/exp-PROTOCOL)")
    a("--resume", metavar="EXP", default=None,
      help="continue the experiment in EXP (its experiment.json decides the grid)")
    a("--dry-run", action="store_true", help="print the grid and its cost, run nothing")
    a("--no-analysis", action="store_true", help="do not run the analysis at the end")
    a("--devices", type=int, default=0, help="passed to jaxvox.evolve (0: every core)")
    a("--checkpoint-minutes", type=float, default=10.0, help="passed to jaxvox.evolve")
    a("--no-progress", action="store_true", help="no progress bars")
    a("--shard", metavar="I/N", default=None,
      help="train only shard I of N (0-based) of the grid, for N hosts or a Slurm job array "
           "on one shared folder ('slurm': I and N from SLURM_ARRAY_TASK_ID and "
           "SLURM_ARRAY_TASK_COUNT); unit k of the grid (a task and seed's arms side by side, "
           "or one run --one-by-one) is shard k %% N's. docs/cluster.md")
    add_cluster_args(p, "experiment")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ns = parser().parse_args(argv)
    cluster = None
    try:
        cluster = cluster_from_args(ns)
        return _main(ns, argv, cluster)
    except (ShardError, RunFolderError, ConfigError, sim.shard.ClusterError) as e:
        if cluster is not None and jax.distributed.is_initialized():
            stop_lost(e, cluster)
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted; continue with --resume", file=sys.stderr)
        if cluster is not None and jax.distributed.is_initialized():
            sys.stderr.flush()
            os._exit(130)
        return 130
    except Exception as e:                  # noqa: BLE001 (several processes: see stop_lost)
        if cluster is None or not jax.distributed.is_initialized():
            raise
        stop_lost(e, cluster)


def _main(ns, argv, cluster) -> int:
    shard = parse_shard(ns.shard)
    if ns.resume is not None:
        exp = Path(ns.resume)
        m = read_manifest(exp)
        p = Protocol.from_json(m["protocol"])
        arms = list(m["arms"])
    else:
        p = customise(PROTOCOLS[ns.protocol], ns.tasks, ns.seeds, ns.population,
                      ns.budget, ns.ppo_updates, ns.eval_interval, ns.precision)
        arms = ns.arms or list(ARMS)
        bad = [t for t in p.tasks if t not in TASK_NAMES]
        if bad:
            print(f"error: unknown task(s) {', '.join(bad)}", file=sys.stderr)
            return 2
        if cluster is not None and ns.out is None:
            raise ConfigError("an experiment over several processes needs --out (a folder on "
                              "a file system every process shares)")
        exp = Path(ns.out or f"runs/exp-{p.name}")
        m = new_manifest(p, arms, not ns.no_share_gen0, argv,
                         lockstep=ns.lockstep is not False)
        for s in specs_of(m):
            config_of(s)                     # evolve refuses bad settings here
        if (exp / MANIFEST).exists():
            old = read_manifest(exp)
            if not same_experiment(old, m):
                print(f"error: {exp} holds another experiment; continue it with --resume "
                      f"{exp} or choose another --out", file=sys.stderr)
                return 2
            m = old
    if p.precision == "float64":
        sim.enable_x64()           # evogym's float64; a float32 grid leaves x64 off
    if ns.resume is not None and ns.lockstep is not None and not shard.named:
        m["lockstep"] = ns.lockstep
    if shard.named:
        _same_mode(m, ns.lockstep)
    if cluster is not None:
        # JAX's runtime before its first operation (run_experiment would start it too)
        sim.shard.start_runtime(ns.devices, cluster)
    writer = cluster is None or jax.process_index() == 0
    with contextlib.ExitStack() as quiet:
        if not writer:          # the processes other than 0 keep quiet (errors go to stderr)
            quiet.enter_context(contextlib.redirect_stdout(
                quiet.enter_context(open(os.devnull, "w"))))
        return _grid(ns, argv, cluster, shard, exp, m, p, arms, writer)


def _grid(ns, argv, cluster, shard: Shard, exp: Path, m: dict, p: Protocol, arms,
          writer: bool) -> int:
    print(describe(p, arms, m["share_gen0"]))
    print("runs: " + ("the arms of a task and seed side by side (one batch per generation)"
                      if m.get("lockstep") else "one after another"))
    if ns.dry_run:
        specs = specs_of(m)
        mine = [k for n, u in enumerate(units(specs, m.get("lockstep")))
                if shard.takes(n) for k in u]
        if shard.named:
            print(f"shard {shard.tag} trains {len(mine)} of the {len(specs)} runs "
                  f"(unit k of the grid is shard k % {shard.count}'s):")
        for k in mine:
            s = specs[k]
            done = (exp / s.folder / "best.gif").exists() and \
                state(exp / s.folder, config_of(s)) == "done"
            print(f"  {s.folder}: " + ("finished, skipped" if done else
                                       f"python -m jaxvox.evolve {' '.join(s.evolve_args)}"))
        return 0
    if ns.resume is None:
        def start():
            nonlocal m
            m = create_or_join(exp, m)
            if shard.named:
                _same_mode(m, ns.lockstep)
        loop.by_process_0(start, f"start the experiment in {exp}",
                          (RunFolderError, ConfigError, ShardError))
        if not writer:
            m = read_manifest(exp)
    elif ns.lockstep is not None and not shard.named and writer:
        with locked(exp):                   # the mode is the manifest's, not a run's
            disk = read_manifest(exp)
            disk["lockstep"] = ns.lockstep
            rf.write_json(exp / MANIFEST, disk)
    print(f"experiment folder: {exp}")
    if not writer:
        return run_experiment(exp, m, ns.devices, ns.checkpoint_minutes, False, False, shard,
                              cluster)
    with open(exp / shard.file(LOG), "a") as logf:
        out, sys.stdout = sys.stdout, _Tee(sys.stdout, logf)
        try:
            print(f"--- {now()}: python -m jaxvox.experiment {' '.join(argv)}")
            return run_experiment(exp, m, ns.devices, ns.checkpoint_minutes,
                                  not ns.no_progress, not ns.no_analysis, shard, cluster)
        finally:
            sys.stdout = out


def _same_mode(m: dict, lockstep: bool | None) -> None:
    """Shards deal out units of the manifest's mode: one shard cannot change it."""
    if lockstep is not None and lockstep != bool(m.get("lockstep")):
        have = "side by side (--lockstep)" if m.get("lockstep") else "--one-by-one"
        raise ShardError(f"the experiment runs {have}, and every shard must deal out the "
                         f"same units: drop --lockstep/--one-by-one here (change the mode "
                         f"with a plain --resume, no shard running)")


if __name__ == "__main__":
    sys.exit(main())
