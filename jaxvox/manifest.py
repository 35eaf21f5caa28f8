"""The experiment folder's own files: the manifest, heartbeats, shards and claims.

`experiment.json` is the manifest (protocol, arms, the runs with their evolve arguments, status
and wall time per session); `heartbeat.json` holds the time, rewritten every minute while the
runner lives, so that a session a kill leaves open is closed at its last beat.

A grid across hosts (docs/cluster.md): `--shard I/N` (or `slurm`, from a job array) trains only
the units k of the grid with k % N == I (a unit: a task and seed's arms side by side, or one run
`--one-by-one`), on one folder shared by all shards. Each run folder being trained is claimed by
FOLDER/<run>.claim (host, pid, shard), so no two processes train it; manifest writes merge only
the writer's run records into the file, under flock on FOLDER/experiment.lock; heartbeat and log
are the shard's own (heartbeat-shard-IofN.json, experiment-shard-IofN.log). The shard whose
write finds the grid complete runs the analysis; the others say how many runs remain.
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import fcntl
import functools
import json
import os
import platform
import socket
import subprocess
import threading
import time
from pathlib import Path

from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.protocols import ARMS, Protocol, RunSpec, grid

MANIFEST = "experiment.json"

LOG = "experiment.log"

HEARTBEAT = "heartbeat.json"

HEARTBEAT_S = 60.0

LOCK = "experiment.lock"

CLAIM = ".claim"                  # FOLDER/<run folder>.claim: the run is being trained

CLAIM_STALE_S = 10 * HEARTBEAT_S  # another host's claim untouched this long is taken over

FORMAT = 1


def now() -> str:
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
            "share_gen0": share_gen0, "lockstep": lockstep, "created": now(),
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


class Heartbeat:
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


def last_beat(exp: Path, name: str = HEARTBEAT) -> dict | None:
    """The last heartbeat ({"start", "alive"} times) in file `name`, or None when missing or
    unreadable (it only dates a killed session; the file times are used then)."""
    try:
        hb = rf.read_json(Path(exp) / name)
        return {"start": float(hb["start"]), "alive": float(hb["alive"])}
    except (RunFolderError, KeyError, TypeError, ValueError):
        return None


def close_killed_sessions(m: dict, exp: Path, keys=None, beats=None) -> None:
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
                hb = beats[name] if beats and name in beats else last_beat(exp, name)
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
def locked(exp: Path):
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


def runs_left(m: dict) -> list[str]:
    return [r["key"] for r in m["runs"] if r["status"] != "done"]


def create_or_join(exp: Path, m: dict) -> dict:
    """The experiment's manifest: `m`, written if the folder has none, else the one there
    (RunFolderError if it is another experiment). Under the lock, so that shards starting
    together on a new folder agree on one manifest."""
    exp.mkdir(parents=True, exist_ok=True)
    with locked(exp):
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


class Claims:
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
            claim = {**self.me, "since": now(), "t0": time.time()}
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


class Book:
    """The manifest as one process writes it. Every write merges this process's run records
    (those of the units it holds) into the file on disk, re-read under the lock, and replaces
    it atomically (`rf.write_json`: temp file + rename): shards never overwrite each other's
    records. `completed` is set by the write that found runs not done and left none: the one
    process that finished the grid, which runs the analysis.

    `write=False`: a process of a grid over several processes (jax.distributed) other than
    process 0, which writes for all of them: it keeps its records in memory only, claims
    nothing and saves nothing."""

    def __init__(self, exp: Path, m: dict, shard: Shard, write: bool = True):
        self.exp, self.m, self.shard, self.write = Path(exp), m, shard, write
        self.by_key = {r["key"]: r for r in m["runs"]}
        self.claims = Claims(exp, shard)
        name = shard.file(HEARTBEAT)
        self.beats = {name: last_beat(exp, name)}   # before this process's heartbeat starts
        self.completed = False

    def session(self) -> dict:
        """What a session entry says of who ran it."""
        return {"shard": self.shard.tag, "host": self.claims.me["host"], "pid": os.getpid()}

    def _merge(self, keys) -> dict:
        self.claims.check([self.by_key[k]["folder"] for k in keys])
        disk = read_manifest(self.exp)
        before = runs_left(disk)
        disk["runs"] = [self.by_key[r["key"]] if r["key"] in keys else r for r in disk["runs"]]
        rf.write_json(self.exp / MANIFEST, disk)
        if before and not runs_left(disk):
            self.completed = True
        return disk

    def save(self, keys) -> None:
        if not self.write:
            return
        with locked(self.exp):
            self._merge(set(keys))

    def left(self) -> list[str]:
        """The grid's runs not done, as the manifest on disk has them."""
        with locked(self.exp):
            return runs_left(read_manifest(self.exp))

    @contextlib.contextmanager
    def unit(self, keys):
        """Hold the runs `keys` (one unit of work): claim their folders, take their records
        as they are on disk, close the sessions a kill left open in them; release at the
        end."""
        if not self.write:
            yield
            return
        keys = set(keys)
        folders = [self.by_key[k]["folder"] for k in keys]
        with locked(self.exp):
            try:
                self.claims.take(folders)
                for r in read_manifest(self.exp)["runs"]:
                    if r["key"] in keys:
                        self.by_key[r["key"]].clear()
                        self.by_key[r["key"]].update(r)
                close_killed_sessions(self.m, self.exp, keys, self.beats)
                self._merge(keys)
            except BaseException:
                self.claims.release(folders)
                raise
        try:
            yield
        finally:
            with locked(self.exp):
                self.claims.release(folders)
