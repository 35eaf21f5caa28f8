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
evolve saves it. Small generations train faster together (BridgeWalker-v0 on the 2-core CPU:
4 bodies 454.7 env steps/s, 12 bodies 636.8, benchmarks/README.md). A robot gets the bits a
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
`experiment.json` in the experiment folder is the manifest (protocol, arms, the runs with
their evolve arguments, status and wall time per session); `heartbeat.json` holds the time,
rewritten every minute while the runner lives, so that a session a kill leaves open is closed
at its last beat. The analysis (`jaxvox.analysis`) is written to `analysis/` once every run is
finished.

A grid across hosts (docs/cluster.md): `--shard I/N` (or `slurm`, from a job array) trains only
the units k of the grid with k % N == I (a unit: a task and seed's arms side by side, or one run
`--one-by-one`), on one folder shared by all shards. Each run folder being trained is claimed by
FOLDER/<run>.claim (host, pid, shard), so no two processes train it; manifest writes merge only
the writer's run records into the file, under flock on FOLDER/experiment.lock; heartbeat and log
are the shard's own (heartbeat-shard-IofN.json, experiment-shard-IofN.log). The shard whose
write finds the grid complete runs the analysis; the others say how many runs remain.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as _dt
import fcntl
import functools
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import sim
from jaxvox import analysis, evolve
from jaxvox.codesign import loop
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.config import PAPER_BUDGETS, ConfigError, EvolveConfig
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.codesign.trainer import Trainer, train_together
from jaxvox.envs.tasks import TASK_NAMES

MANIFEST = "experiment.json"
LOG = "experiment.log"
HEARTBEAT = "heartbeat.json"
HEARTBEAT_S = 60.0
LOCK = "experiment.lock"
CLAIM = ".claim"                  # FOLDER/<run folder>.claim: the run is being trained
CLAIM_STALE_S = 10 * HEARTBEAT_S  # another host's claim untouched this long is taken over
FORMAT = 1

#: arm name -> (evolve --method, --crossover-rate)
ARMS = {
    "lamarck-cx": ("lamarck", 0.5),
    "lamarck": ("lamarck", 0.0),
    "baseline": ("baseline", 0.0),
}
#: measured seconds per robot-update (task -> (seconds, how)): the dry run's cost estimate
RATES = {
    "Carrier-v0": (0.50, "2026-12-24, 2-core AMD EPYC, 10 bodies: 40 and 80 updates, 236 s "
                         "and 423 s"),
    "BridgeWalker-v0": (0.50, "2026-12-24, 2-core AMD EPYC, the cpu10h grid's seed 2"),
    "Walker-v0": (0.091, "2026-12-24, 2-core AMD EPYC, a paper-size generation of 25 bodies"),
}
#: The paper's tasks (its section 4.2), in the order the issue asks for them.
PAPER_TASKS = ("BridgeWalker-v0", "Carrier-v0", "Carrier-v1", "BidirectionalWalker-v0",
               "ObstacleTraverser-v1", "Pusher-v0")
#: config fields that generation 0 does not depend on (arms differing only here share it)
GEN0_FREE = frozenset({"method", "crossover_rate", "mutation_rate", "elite_rate_high",
                       "elite_rate_low", "share_hv", "inherit_obs_stats", "budget"})


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The settings of every run of an experiment (what differs between runs: task, arm, seed)."""
    name: str
    about: str
    population: int
    budgets: tuple             # ((task, robots trained), ...); a task not listed gets `budget`
    budget: int
    ppo_updates: int
    eval_interval: int
    seeds: tuple
    tasks: tuple
    ppo_envs: int = 4
    ppo_steps: int = 128
    episode_steps: int | None = None
    elite_rate_low: float = 0.0
    for_results: bool = True   # False: a plumbing test, not a test of any claim
    precision: str = "float64" # the simulator's (float32: fast mode, docs/engine.md "float32")

    def budget_of(self, task: str) -> int:
        return dict(self.budgets).get(task, self.budget)

    def robot_updates(self, task: str, arms: int, share_gen0: bool = True) -> int:
        """PPO robot-updates of one seed's arms of `task` (generation 0 once if shared)."""
        b = self.budget_of(task)
        robots = arms * b - (arms - 1) * self.population * share_gen0
        return robots * self.ppo_updates

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["budgets"] = dict(self.budgets)
        d["seeds"], d["tasks"] = list(self.seeds), list(self.tasks)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Protocol":
        d = dict(d)
        d["budgets"] = tuple(sorted(d["budgets"].items()))
        d["seeds"], d["tasks"] = tuple(d["seeds"]), tuple(d["tasks"])
        return cls(**d)


def _paper_budgets():
    return tuple(sorted((t, PAPER_BUDGETS[t]) for t in PAPER_TASKS))


PROTOCOLS = {
    "tiny": Protocol(
        "tiny", "plumbing test only (controllers do not learn in 3 updates): population 3, "
        "5 robots per run, 3 PPO updates of 2 envs x 16 steps, 20-step episodes, evaluation "
        "every 2 updates, seed 0, Walker-v0",
        population=3, budgets=(), budget=5, ppo_updates=3, eval_interval=2, seeds=(0,),
        tasks=("Walker-v0",), ppo_envs=2, ppo_steps=16, episode_steps=20, for_results=False),
    "cpu10h": Protocol(
        "cpu10h", "the largest BridgeWalker-v0 grid that fits ~10 h of the 2-core CPU at the "
        "rates measured on 2026-12-17 (0.86 s per robot-update with 10 bodies, 1.10 s with 6): "
        "population 10, 16 robots per run (one generation of 6 children per arm), 500 PPO "
        "updates of 4 envs x 128 steps, the task's episodes, evaluation every 25 updates, "
        "seeds 0-2; 42,000 robot-updates",
        population=10, budgets=(), budget=16, ppo_updates=500, eval_interval=25,
        seeds=(0, 1, 2), tasks=("BridgeWalker-v0",)),
    "ga-cpu": Protocol(
        "ga-cpu", "the paper's three claims on Carrier-v0 in 17-21 h of the 2-core CPU "
        "(0.47-0.53 s per robot-update measured on 2026-12-24 with 10 bodies; the rounds of "
        "15-24 children train side by side, which was faster per robot on BridgeWalker-v0): "
        "population 10, 40 robots per run (generation 0 shared by the arms, then 5 "
        "generations of 5, 6, 7, 8 and 4 children), 300 PPO updates of 4 envs x 128 steps, "
        "the task's episodes, evaluation every 25 updates, seeds 0-4; 150,000 robot-updates",
        population=10, budgets=(), budget=40, ppo_updates=300, eval_interval=25,
        seeds=(0, 1, 2, 3, 4), tasks=("Carrier-v0",)),
    "paper": Protocol(
        "paper", "the paper's (section 4.2): population 25, its budget per task "
        "(BridgeWalker-v0 250, Carrier-v0 500, Carrier-v1 330, BidirectionalWalker-v0, "
        "ObstacleTraverser-v1 and Pusher-v0 750), 1000 PPO updates of 4 envs x 128 steps, "
        "evaluation every 50 updates, seeds 0-2, the six tasks",
        population=25, budgets=_paper_budgets(), budget=250, ppo_updates=1000,
        eval_interval=50, seeds=(0, 1, 2), tasks=PAPER_TASKS),
}


def customise(p: Protocol, tasks=None, seeds=None, population=None, budget=None,
              ppo_updates=None, eval_interval=None, precision=None) -> Protocol:
    """`p` with a sub-grid (tasks, seeds) or changed sizes; sizes change the name."""
    changes, named = {}, []
    if tasks:
        changes["tasks"] = tuple(tasks)
    if seeds:
        changes["seeds"] = tuple(int(s) for s in seeds)
    for field, v in (("population", population), ("ppo_updates", ppo_updates),
                     ("eval_interval", eval_interval), ("precision", precision)):
        if v is not None and v != getattr(p, field):
            changes[field] = v
            named.append(f"{field}={v}")
    if budget is not None:
        changes["budget"], changes["budgets"] = budget, ()
        named.append(f"budget={budget}")
    if named:
        changes["name"] = f"{p.name}+{','.join(named)}"
        changes["about"] = p.about + f" (changed: {', '.join(named)})"
        if (ppo_updates or p.ppo_updates) < analysis.MIN_UPDATES:
            changes["for_results"] = False
    return dataclasses.replace(p, **changes)


# ---------------------------------------------------------------------------------------------
# the grid
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunSpec:
    task: str
    arm: str
    seed: int
    folder: str                 # relative to the experiment folder
    evolve_args: tuple          # `python -m jaxvox.evolve` arguments (without --out)

    @property
    def key(self) -> str:
        return f"{self.task}/{self.arm}/s{self.seed}"


def run_name(task: str, arm: str, seed: int) -> str:
    return f"{task}-{arm}-s{seed}"


def evolve_args(p: Protocol, task: str, arm: str, seed: int) -> list[str]:
    method, cx = ARMS[arm]
    a = ["--task", task, "--method", method, "--crossover-rate", repr(cx),
         "--population", str(p.population), "--budget", str(p.budget_of(task)),
         "--ppo-updates", str(p.ppo_updates), "--ppo-envs", str(p.ppo_envs),
         "--ppo-steps", str(p.ppo_steps), "--eval-interval", str(p.eval_interval),
         "--elite-rate-low", repr(p.elite_rate_low), "--seed", str(seed)]
    if p.episode_steps is not None:
        a += ["--episode-steps", str(p.episode_steps)]
    if p.precision != "float64":
        a += ["--precision", p.precision]
    return a


def grid(p: Protocol, arms) -> list[RunSpec]:
    """Every run, in the order they are run: task, then seed, then arm."""
    return [RunSpec(t, a, s, run_name(t, a, s), tuple(evolve_args(p, t, a, s)))
            for t in p.tasks for s in p.seeds for a in arms]


def config_of(spec: RunSpec):
    """The EvolveConfig evolve's own command line makes of the run's arguments."""
    cfg = evolve.config_from_args(evolve.parser().parse_args(list(spec.evolve_args)))
    cfg.validate()
    return cfg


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


def gen0_matches(a, b) -> bool:
    da, db = a.to_json(), b.to_json()
    return all(da[k] == db[k] for k in da if k not in GEN0_FREE)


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
# the manifest
# ---------------------------------------------------------------------------------------------


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def session_info() -> dict:
    """This machine's CPU model and core count and the code's commit, kept with each session
    in the manifest: one grid's sessions can run on machines of very different speed
    (benchmarks/README.md) and with later code."""
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "jaxvox_commit": _commit()}


@functools.lru_cache(maxsize=None)
def _commit() -> str | None:
    """HEAD when this process first asks (its code was imported then: a later commit in the
    checkout does not change what the process runs)."""
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def new_manifest(p: Protocol, arms, share_gen0: bool, argv, lockstep: bool = False) -> dict:
    runs = [{"key": s.key, "task": s.task, "arm": s.arm, "seed": s.seed, "folder": s.folder,
             "evolve_args": list(s.evolve_args), "robot_updates": 0, "status": "pending",
             "gen0_from": None, "sessions": []} for s in grid(p, arms)]
    return {"kind": "jaxvox.experiment", "format": FORMAT, "protocol": p.to_json(),
            "arms": {a: {"method": ARMS[a][0], "crossover_rate": ARMS[a][1]} for a in arms},
            "share_gen0": share_gen0, "lockstep": lockstep, "created": _now(),
            "jaxvox_commit": _commit(),
            "command": ["python", "-m", "jaxvox.experiment", *argv], "runs": runs}


def read_manifest(exp: Path) -> dict:
    m = rf.read_json(Path(exp) / MANIFEST)
    if not isinstance(m, dict) or m.get("kind") != "jaxvox.experiment":
        raise RunFolderError(f"{Path(exp) / MANIFEST} is not a jaxvox.experiment manifest")
    if m.get("format") != FORMAT:
        raise RunFolderError(f"{Path(exp) / MANIFEST}: format {m.get('format')} is not {FORMAT}")
    return m


def specs_of(m: dict) -> list[RunSpec]:
    return [RunSpec(r["task"], r["arm"], r["seed"], r["folder"], tuple(r["evolve_args"]))
            for r in m["runs"]]


def _last_write(run: Path) -> float | None:
    times = [f.stat().st_mtime for f in Path(run).rglob("*") if f.is_file()]
    return max(times) if times else None


class _Heartbeat:
    """While the runner lives, FOLDER/heartbeat.json (a shard's: heartbeat-shard-IofN.json)
    holds the time, rewritten every `every` seconds (a daemon thread): a session that a kill
    leaves open ends at the last beat. File times cannot tell that once the folder went through
    git (a checkout stamps every file with its own time: a session of 2026-12-22 was closed
    36 h long that way). Each beat also calls `touch` (the claims' own beat)."""

    def __init__(self, exp: Path, every: float = HEARTBEAT_S, name: str = HEARTBEAT,
                 touch=None, shard: str | None = None):
        self.path, self.every, self.start = Path(exp) / name, every, time.time()
        self.touch, self.shard = touch, shard
        self._stop = threading.Event()
        self.beat()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def beat(self) -> None:
        rf.write_json(self.path, {"pid": os.getpid(), "host": socket.gethostname(),
                                  "shard": self.shard, "start": self.start,
                                  "alive": time.time()})
        if self.touch is not None:
            self.touch()

    def _loop(self) -> None:
        while not self._stop.wait(self.every):
            self.beat()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.beat()


def _last_beat(exp: Path, name: str = HEARTBEAT) -> dict | None:
    """The last heartbeat ({"start", "alive"} times) in file `name`, or None when missing or
    unreadable (it only dates a killed session; the file times are used then)."""
    try:
        hb = rf.read_json(Path(exp) / name)
        return {"start": float(hb["start"]), "alive": float(hb["alive"])}
    except (RunFolderError, KeyError, TypeError, ValueError):
        return None


def _close_killed_sessions(m: dict, exp: Path, keys=None, beats=None) -> None:
    """Sessions a kill left open (of the runs `keys`; default every run) end at the last
    heartbeat of the process that opened them, read from the heartbeat file of the shard the
    session names (`end_from`: "heartbeat"), else at the run folder's last write ("file
    times"). `beats` (file name -> beat) overrides files read before this process's own
    heartbeat replaced them."""
    for r in m["runs"]:
        if keys is not None and r["key"] not in keys:
            continue
        for s in r["sessions"]:
            if s.get("end") is None:
                name = Shard.from_tag(s.get("shard")).file(HEARTBEAT)
                hb = beats[name] if beats and name in beats else _last_beat(exp, name)
                if hb is not None and s["t0"] >= hb["start"] - 1.0:
                    last, s["end_from"] = max(hb["alive"], s["t0"]), "heartbeat"
                else:
                    last, s["end_from"] = _last_write(exp / r["folder"]), "file times"
                s["end"] = None if last is None else _dt.datetime.fromtimestamp(
                    last).astimezone().isoformat(timespec="seconds")
                s["wall_s"] = None if last is None else max(0.0, last - s["t0"])
                s["killed"] = True


def wall_s(r: dict) -> float:
    return sum(s.get("wall_s") or 0.0 for s in r["sessions"])


# ---------------------------------------------------------------------------------------------
# a grid across hosts: shards, claims, the manifest under a lock
# ---------------------------------------------------------------------------------------------


class ShardError(ValueError):
    """A --shard value that names no shard."""


@dataclasses.dataclass(frozen=True)
class Shard:
    """Shard `index` of `count` of a grid (docs/cluster.md). The grid's units of work, in
    grid order (`units`), are dealt out as cards: unit k belongs to shard k % count, so every
    shard finds its part alone, with no coordination. `named` False: a plain run (the whole
    grid, the unsharded file names)."""
    index: int = 0
    count: int = 1
    named: bool = False

    @property
    def tag(self) -> str | None:
        return f"{self.index}/{self.count}" if self.named else None

    @classmethod
    def from_tag(cls, tag: str | None) -> "Shard":
        if tag is None:
            return cls()
        i, n = (int(x) for x in tag.split("/"))
        return cls(i, n, True)

    def file(self, name: str) -> str:
        """The shard's own file for `name`: heartbeat.json -> heartbeat-shard-0of2.json."""
        if not self.named:
            return name
        stem, ext = name.rsplit(".", 1)
        return f"{stem}-shard-{self.index}of{self.count}.{ext}"

    def takes(self, unit: int) -> bool:
        return unit % self.count == self.index


def parse_shard(text: str | None, environ=os.environ) -> Shard:
    """`--shard I/N` (0 <= I < N), or `slurm`: I and N from the job array
    (SLURM_ARRAY_TASK_ID minus SLURM_ARRAY_TASK_MIN, SLURM_ARRAY_TASK_COUNT)."""
    if text is None:
        return Shard()
    if text == "slurm":
        tid, count = environ.get("SLURM_ARRAY_TASK_ID"), environ.get("SLURM_ARRAY_TASK_COUNT")
        if tid is None or count is None:
            raise ShardError("--shard slurm: SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT "
                             "are not set (run it as a task of a job array, sbatch --array "
                             "0-3, or give --shard I/N)")
        try:
            i = int(tid) - int(environ.get("SLURM_ARRAY_TASK_MIN", 0))
            n = int(count)
        except ValueError:
            raise ShardError(f"--shard slurm: SLURM_ARRAY_TASK_ID={tid!r} / "
                             f"SLURM_ARRAY_TASK_COUNT={count!r} are not integers") from None
        where = (f" (SLURM_ARRAY_TASK_ID={tid}, SLURM_ARRAY_TASK_COUNT={count}: the array "
                 f"must be one range without steps, e.g. --array=0-{n - 1})")
    else:
        parts = text.split("/")
        try:
            if len(parts) != 2:
                raise ValueError
            i, n = int(parts[0]), int(parts[1])
        except ValueError:
            raise ShardError(f"--shard {text!r}: expected I/N (shard I of N, counted from 0, "
                             f"e.g. 0/2) or slurm") from None
        where = ""
    if n < 1:
        raise ShardError(f"--shard: {n} shards; there must be at least 1{where}")
    if not 0 <= i < n:
        raise ShardError(f"--shard: shard {i} of {n} does not exist (0 <= I < N){where}")
    return Shard(i, n, True)


def units(specs, lockstep: bool) -> list[list[int]]:
    """The grid's units of work (indices into `specs`), in grid order: a (task, seed)'s arms
    when they run side by side, else each run alone."""
    if not lockstep:
        return [[k] for k in range(len(specs))]
    groups: dict = {}
    for k, s in enumerate(specs):
        groups.setdefault((s.task, s.seed), []).append(k)
    return list(groups.values())


@contextlib.contextmanager
def _locked(exp: Path):
    """The experiment folder's lock (flock on FOLDER/experiment.lock), held by whoever reads
    and writes the manifest or the claims. Not reentrant: never nested."""
    with open(Path(exp) / LOCK, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX)
        except OSError as e:
            raise RunFolderError(f"cannot lock {Path(exp) / LOCK} ({e}): the experiment "
                                 f"folder needs a file system with working flock "
                                 f"(docs/cluster.md)") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _left(m: dict) -> list[str]:
    return [r["key"] for r in m["runs"] if r["status"] != "done"]


def create_or_join(exp: Path, m: dict) -> dict:
    """The experiment's manifest: `m`, written if the folder has none, else the one there
    (RunFolderError if it is another experiment). Under the lock, so that shards starting
    together on a new folder agree on one manifest."""
    exp.mkdir(parents=True, exist_ok=True)
    with _locked(exp):
        if not (exp / MANIFEST).exists():
            rf.write_json(exp / MANIFEST, m)
            return m
        old = read_manifest(exp)
    if not same_experiment(old, m):
        raise RunFolderError(f"{exp} holds another experiment; continue it with --resume "
                             f"{exp} or choose another --out")
    return old


def same_experiment(old: dict, new: dict) -> bool:
    return (Protocol.from_json(old["protocol"]).to_json() == new["protocol"]
            and old["arms"] == new["arms"] and old["share_gen0"] == new["share_gen0"])


class ClaimError(RunFolderError):
    """A run folder that another live process is training."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:                   # another user's process
        return True
    return True


class _Claims:
    """The run folders this process trains, each claimed by a file FOLDER/<run>.claim
    (created with O_CREAT|O_EXCL, holding host, pid, shard and start time; removed when the
    unit is done or the process ends normally). Taken and released under the folder's lock.

    A claim of this host is stale when its process is gone; one of another host when its
    file was not touched for CLAIM_STALE_S (the holder's heartbeat touches it every minute;
    the hosts' clocks must agree to well within that). A stale claim is taken over, with a
    note; an unreadable one can only be a crash's leftover (a claim is written under the
    lock), so it is stale too."""

    def __init__(self, exp: Path, shard: Shard):
        self.exp = Path(exp)
        self.me = {"host": socket.gethostname(), "pid": os.getpid(), "shard": shard.tag}
        self.held: dict[str, dict] = {}       # run folder -> our claim

    def path(self, folder: str) -> Path:
        return self.exp / (folder + CLAIM)

    def read(self, folder: str) -> dict | None:
        try:
            c = json.loads(self.path(folder).read_text())
            return c if isinstance(c, dict) else None
        except (OSError, ValueError):
            return None

    def stale(self, folder: str, c: dict | None) -> str | None:
        """Why claim `c` of `folder` is stale, or None while its holder lives."""
        if c is None:
            return "it is unreadable"
        if c.get("host") == self.me["host"]:
            pid = c.get("pid")
            if isinstance(pid, int) and pid != os.getpid() and _alive(pid):
                return None
            return "its process is gone"
        try:
            age = time.time() - self.path(folder).stat().st_mtime
        except FileNotFoundError:
            return "it is gone"
        if age > CLAIM_STALE_S:
            return f"its holder last touched it {age:.0f} s ago (> {CLAIM_STALE_S:.0f} s)"
        return None

    @staticmethod
    def who(c: dict) -> str:
        shard = f"shard {c['shard']}" if c.get("shard") else "no --shard"
        return f"host {c.get('host')} pid {c.get('pid')} ({shard}, since {c.get('since')})"

    def take(self, folders) -> None:
        """Claim every run folder of `folders` or none (ClaimError naming the holder). The
        caller holds the lock."""
        notes = []
        for f in folders:
            if f in self.held or not self.path(f).exists():
                continue
            c = self.read(f)
            why = self.stale(f, c)
            if why is None:
                raise ClaimError(f"{self.exp / f} is being trained by {self.who(c)}, as its "
                                 f"claim {self.path(f)} says; this process leaves it alone "
                                 f"(if that process is gone, delete the claim)")
            notes.append((f, c, why))
        for f, c, why in notes:
            print(f"note: {f}: taking over the stale claim of "
                  f"{self.who(c) if c else 'an unknown process'} ({why})")
            self.path(f).unlink(missing_ok=True)
        for f in folders:
            if f in self.held:
                continue
            claim = {**self.me, "since": _now(), "t0": time.time()}
            fd = os.open(self.path(f), os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(claim) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            self.held[f] = claim

    def check(self, folders) -> None:
        """ClaimError if a claim of ours was taken over (this process was taken for dead)."""
        for f in folders:
            if f in self.held and self.read(f) != self.held[f]:
                raise ClaimError(f"{self.path(f)} is no longer this process's (taken over by "
                                 f"{self.who(self.read(f) or {})}): stopping without writing")

    def release(self, folders) -> None:
        for f in folders:
            if f in self.held:
                if self.read(f) == self.held[f]:
                    self.path(f).unlink(missing_ok=True)
                del self.held[f]

    def touch(self) -> None:
        for f in list(self.held):
            try:
                os.utime(self.path(f))
            except OSError:
                pass


class _Manifest:
    """The manifest as one process writes it. Every write merges this process's run records
    (those of the units it holds) into the file on disk, re-read under the lock, and replaces
    it atomically (`rf.write_json`: temp file + rename): shards never overwrite each other's
    records. `completed` is set by the write that found runs not done and left none: the one
    process that finished the grid, which runs the analysis."""

    def __init__(self, exp: Path, m: dict, shard: Shard):
        self.exp, self.m, self.shard = Path(exp), m, shard
        self.by_key = {r["key"]: r for r in m["runs"]}
        self.claims = _Claims(exp, shard)
        name = shard.file(HEARTBEAT)
        self.beats = {name: _last_beat(exp, name)}   # before this process's heartbeat starts
        self.completed = False

    def session(self) -> dict:
        """What a session entry says of who ran it."""
        return {"shard": self.shard.tag, "host": self.claims.me["host"], "pid": os.getpid()}

    def _merge(self, keys) -> dict:
        self.claims.check([self.by_key[k]["folder"] for k in keys])
        disk = read_manifest(self.exp)
        before = _left(disk)
        disk["runs"] = [self.by_key[r["key"]] if r["key"] in keys else r for r in disk["runs"]]
        rf.write_json(self.exp / MANIFEST, disk)
        if before and not _left(disk):
            self.completed = True
        return disk

    def save(self, keys) -> None:
        with _locked(self.exp):
            self._merge(set(keys))

    def left(self) -> list[str]:
        """The grid's runs not done, as the manifest on disk has them."""
        with _locked(self.exp):
            return _left(read_manifest(self.exp))

    @contextlib.contextmanager
    def unit(self, keys):
        """Hold the runs `keys` (one unit of work): claim their folders, take their records
        as they are on disk, close the sessions a kill left open in them; release at the
        end."""
        keys = set(keys)
        folders = [self.by_key[k]["folder"] for k in keys]
        with _locked(self.exp):
            try:
                self.claims.take(folders)
                for r in read_manifest(self.exp)["runs"]:
                    if r["key"] in keys:
                        self.by_key[r["key"]].clear()
                        self.by_key[r["key"]].update(r)
                _close_killed_sessions(self.m, self.exp, keys, self.beats)
                self._merge(keys)
            except BaseException:
                self.claims.release(folders)
                raise
        try:
            yield
        finally:
            with _locked(self.exp):
                self.claims.release(folders)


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


def _one_by_one(book: _Manifest, specs, cfgs, devices: int, common) -> int:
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


def _one_run(book: _Manifest, specs, cfgs, k: int, devices: int, common, rate, mine) -> int:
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
    rf.fault(f"experiment-run-{k}")
    argv = (["--resume", str(out)] if st != "new"
            else [*spec.evolve_args, "--out", str(out)]) + common
    print(f"[{k + 1}/{len(specs)}] {spec.key}: "
          f"{'resuming' if st != 'new' else 'starting'} "
          f"python -m jaxvox.evolve {' '.join(argv)}")
    t0, before = time.time(), trained(out)
    rec["status"] = "running"
    rec["sessions"].append({"start": _now(), "t0": t0, "end": None, "devices": devices,
                            **book.session(), **session_info()})
    book.save([spec.key])
    rc = evolve.main(argv)
    sess = rec["sessions"][-1]
    sess.update(end=_now(), wall_s=time.time() - t0, rc=rc)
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


def _lockstep(book: _Manifest, specs, cfgs, devices: int, checkpoint_minutes: float,
              progress: bool) -> int:
    """The runs of each (task, seed) of this process's shard side by side: generation g of
    every arm is trained in one batch (`trainer.train_together`), then each arm's generation
    is saved in its own run folder, as `jaxvox.evolve` saves it."""
    groups = [[(specs[k], cfgs[k]) for k in u] for n, u in enumerate(units(specs, True))
              if book.shard.takes(n)]
    rate = []
    for n, group in enumerate(groups):
        t0 = time.time()
        with book.unit([spec.key for spec, _ in group]):
            ru = _lockstep_group(book, group, devices, checkpoint_minutes, progress)
        if ru:
            rate.append((ru, time.time() - t0))
            later = [sc for g in groups[n + 1:] for sc in g]
            print(f"{group[0][0].task} seed {group[0][0].seed}: " + _pace(rate, book.exp, later))
    return 0


def _lockstep_group(book: _Manifest, group, devices: int, checkpoint_minutes: float,
                    progress: bool) -> int:
    """Run one (task, seed)'s arms side by side; the robot-updates trained."""
    exp, m = book.exp, book.m
    keys = [spec.key for spec, _ in group]
    name = f"{group[0][0].task} seed {group[0][0].seed}"
    outs = [exp / spec.folder for spec, _ in group]
    recs = [book.by_key[k] for k in keys]
    sts = [state(o, c) for o, (_, c) in zip(outs, group)]
    for rec, (_, cfg) in zip(recs, group):
        rec["robot_updates"] = cfg.budget * cfg.ppo_updates
    if all(st == "done" and (o / "best.gif").exists() for st, o in zip(sts, outs)):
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
    runs: dict = {}
    for rec in recs:
        rec["status"] = "running"
        rec["sessions"].append({"start": _now(), "t0": time.time(), "end": None,
                                "devices": devices, "lockstep": keys, **book.session(),
                                **session_info()})
    book.save(keys)

    # the trainers before anything runs on JAX (they set the CPU's device count)
    holder: list = []
    on_update = (lambda j: holder[0].on_update(j)) if progress else None  # noqa: E731
    first = Trainer(donor_cfg, on_update=on_update, devices=devices,
                    checkpoint_s=60.0 * checkpoint_minutes)
    trainers = {k: first if k == 0 else Trainer(c, on_update=on_update, devices=devices,
                                                checkpoint_s=60.0 * checkpoint_minutes,
                                                pieces=first.pieces)
                for k, (_, c) in enumerate(group)}
    if first.n_devices > 1:
        print(f"training each generation split over {first.n_devices} devices")
    # the bar counts robot-updates to train: a generation 0 copied from the first arm is none
    shared = {k for k in range(len(group)) if k in waiting or recs[k].get("gen0_from")}
    total = sum(c.budget * c.ppo_updates for _, c in group) - \
        sum(group[k][1].population * group[k][1].ppo_updates for k in shared)
    bar = loop.Progress(donor_cfg, first.pcfg.batch_size, progress, total=total)
    holder.append(bar)
    before: dict = {}

    def opened(k, run):
        runs[k], before[k] = run, run.n_trained
        copied = run.cfg.population if k in shared and run.n_trained else 0
        bar.bar.update((run.n_trained - copied) * run.cfg.ppo_updates)

    def open_waiting():
        for k in list(waiting):
            spec, cfg = group[k]
            seed_gen0(outs[0], outs[k], cfg)
            recs[k]["gen0_from"] = donor_spec.key
            print(f"{spec.key}: generation 0 copied from {donor_spec.key}")
            opened(k, loop.Run(cfg, outs[k], resume=True))
            waiting.remove(k)
        book.save(keys)                        # gen0_from, before a kill could lose it

    for k, (spec, cfg) in enumerate(group):
        if k not in waiting:
            print(f"{spec.key}: {'starting' if sts[k] == 'new' else 'resuming'} {outs[k]}")
            opened(k, loop.Run(cfg, outs[k], resume=sts[k] != "new"))
    if (outs[0] / "gen_00" / rf.GENERATION).exists():
        open_waiting()
    tag = f"lockstep-{group[0][0].task}-s{group[0][0].seed}"
    try:
        while True:
            active = [k for k in sorted(runs) if not runs[k].done]
            if not active:
                break
            g = min(runs[k].gen for k in active)
            ks = [k for k in active if runs[k].gen == g]
            props = {k: runs[k].propose() for k in ks}
            bar.start_batch(sum(len(props[k].to_train) for k in ks), g,
                            sum(r.n_trained for r in runs.values()),
                            sum(c.budget for _, c in group),
                            max((r.best for r in runs.values() if r.best is not None),
                                default=None))
            jobs = [(props[k].to_train, props[k].parents_pop, props[k].rng, g) for k in ks]
            if len(ks) == 1:                   # alone (generation 0): as jaxvox.evolve trains it
                curves = [trainers[ks[0]].run(*jobs[0], outs[ks[0]] / rf.TRAINING)]
            else:
                # one checkpoint file per round (generation and arms): a kill between the
                # arms' saves leaves a round of the other arms, which starts its own file
                ckpt = exp / f"{tag}-g{g:02d}-{'-'.join(str(k) for k in ks)}.npz"
                curves = train_together([trainers[k] for k in ks], jobs, ckpt)
            for k, c in zip(ks, curves):
                runs[k].commit(props[k], c, evolve.write_summary)
            for f in exp.glob(f"{tag}-g{g:02d}-*.npz"):
                f.unlink()
            if g == 0 and waiting:
                open_waiting()
        bar.close()
        for k in sorted(runs):                 # "done" in the manifest: the folder finished
            if not (outs[k] / "best.gif").exists():
                evolve.write_best_gif(outs[k], print)
    finally:
        bar.close()
        for k, rec in enumerate(recs):
            sess = rec["sessions"][-1]
            sess.update(end=_now(), wall_s=time.time() - sess["t0"])
            done = k in runs and runs[k].done and (outs[k] / "best.gif").exists()
            rec["status"] = "done" if done else "stopped"
        book.save(keys)
    for k, r in sorted(runs.items()):
        r.summary()
    print(f"{name}: {len(runs)} arms finished side by side")
    # robot-updates this process trained: a checkpoint's updates were trained before it
    return sum((r.n_trained - before[k]) * r.cfg.ppo_updates for k, r in runs.items()) \
        - sum(t.resumed_robot_updates for t in trainers.values())


def run_experiment(exp: Path, m: dict, devices: int = 0, checkpoint_minutes: float = 10.0,
                   progress: bool = True, analyse: bool = True, shard: Shard = Shard()) -> int:
    """Run every unfinished run of manifest `m` in folder `exp` (of `shard`'s units only, if
    it is one); 0 when they are done. The analysis is run by a plain run, and by the shard
    whose write finished the grid."""
    exp = Path(exp)
    book = _Manifest(exp, m, shard)
    specs = specs_of(m)
    cfgs = [config_of(s) for s in specs]
    common = ["--devices", str(devices), "--checkpoint-minutes", repr(checkpoint_minutes)]
    if not progress:
        common.append("--no-progress")
    heart = _Heartbeat(exp, name=shard.file(HEARTBEAT), touch=book.claims.touch,
                       shard=shard.tag)
    try:
        if m.get("lockstep"):
            rc = _lockstep(book, specs, cfgs, devices, checkpoint_minutes, progress)
        else:
            rc = _one_by_one(book, specs, cfgs, devices, common)
    finally:
        heart.stop()
    if rc:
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


def describe(p: Protocol, arms, share_gen0: bool) -> str:
    arm_s = ", ".join(f"{a} (--method {ARMS[a][0]} --crossover-rate {ARMS[a][1]})"
                      for a in arms)
    lines = [f"protocol {p.name}: {p.about}", f"arms: {arm_s}",
             f"{len(p.tasks)} task(s) x {len(p.seeds)} seed(s) x {len(arms)} arm(s) = "
             f"{len(p.tasks) * len(p.seeds) * len(arms)} runs"
             + (" (generation 0 shared by the arms of a task and seed)" if share_gen0 else "")]
    total = 0
    for t in p.tasks:
        ru = p.robot_updates(t, len(arms), share_gen0) * len(p.seeds)
        total += ru
        lines.append(f"  {t}: {p.budget_of(t)} robots per run, {ru:,} robot-updates "
                     f"({ru * p.ppo_envs * p.ppo_steps:,} env steps)")
    lines.append(f"total {total:,} robot-updates"
                 + ("" if p.for_results else f"; not meant for results (fewer than "
                                              f"{analysis.MIN_UPDATES} PPO updates per robot)"))
    hours = [(t, p.robot_updates(t, len(arms), share_gen0) * len(p.seeds) * RATES[t][0] / 3600)
             for t in p.tasks if t in RATES]
    for t, h in hours:
        lines.append(f"  {t}: ~{h:.1f} h at {RATES[t][0]} s per robot-update ({RATES[t][1]})")
    if hours and len(hours) == len(p.tasks):
        lines.append(f"cost: ~{sum(h for _, h in hours):.1f} h of this kind of machine")
    return "\n".join(lines)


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
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ns = parser().parse_args(argv)
    try:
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
            m = create_or_join(exp, m)
            if shard.named:
                _same_mode(m, ns.lockstep)
        elif ns.lockstep is not None and not shard.named:
            with _locked(exp):                   # the mode is the manifest's, not a run's
                disk = read_manifest(exp)
                disk["lockstep"] = ns.lockstep
                rf.write_json(exp / MANIFEST, disk)
        print(f"experiment folder: {exp}")
        with open(exp / shard.file(LOG), "a") as logf:
            out, sys.stdout = sys.stdout, _Tee(sys.stdout, logf)
            try:
                print(f"--- {_now()}: python -m jaxvox.experiment {' '.join(argv)}")
                return run_experiment(exp, m, ns.devices, ns.checkpoint_minutes,
                                      not ns.no_progress, not ns.no_analysis, shard)
            finally:
                sys.stdout = out
    except ShardError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (RunFolderError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted; continue with --resume", file=sys.stderr)
        return 130


def _same_mode(m: dict, lockstep: bool | None) -> None:
    """Shards deal out units of the manifest's mode: one shard cannot change it."""
    if lockstep is not None and lockstep != bool(m.get("lockstep")):
        have = "side by side (--lockstep)" if m.get("lockstep") else "--one-by-one"
        raise ShardError(f"the experiment runs {have}, and every shard must deal out the "
                         f"same units: drop --lockstep/--one-by-one here (change the mode "
                         f"with a plain --resume, no shard running)")


if __name__ == "__main__":
    sys.exit(main())
