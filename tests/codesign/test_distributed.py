"""`python -m jaxvox.evolve` over two processes (jax.distributed: local CPU processes, gloo
between them, one forced CPU device each) against one process with two devices; a process
killed mid-generation; bad cluster flags.

The run: Walker-v0, population 6, budget 10, elite rates 0 (generation 0 trains 6 robots, then
the 2 elites' 4 children, a batch bucket of 5 padded to 6 on two devices: one PPO program for
both generations), --method lamarck (the children inherit controllers that every process must
hold alike), 3 PPO updates of 2 envs x 16 steps, 20-step episodes. Process 1 compiles every
program on every start (JAX 0.10.2 writes the persistent cache from process 0 only, and its
CPU cache key holds the process's own topology), so each two-process start costs a compile.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

RUN = ["--task", "Walker-v0", "--population", "6", "--budget", "10", "--elite-rate-high", "0",
       "--elite-rate-low", "0", "--method", "lamarck", "--ppo-updates", "3", "--ppo-envs", "2",
       "--ppo-steps", "16", "--episode-steps", "20", "--eval-interval", "2", "--seed", "3",
       "--no-progress"]
ROOT = Path(__file__).resolve().parents[2]
HEARTBEAT_S = 10
#: JAXVOX_SLOW_TESTS=1: the test of a killed process (its run also resumed by one process)
SLOW = os.environ.get("JAXVOX_SLOW_TESTS", "") == "1"
LOST_MARGIN_S = 30             # jaxvox.cluster.LOST_MARGIN_S: the stated bound past the heartbeat
# one worker runs this file: its tests share one uninterrupted reference run
pytestmark = pytest.mark.xdist_group("distributed")


def _env():
    return dict(os.environ)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def one_process(args, devices=2, module="jaxvox.evolve"):
    p = subprocess.run([sys.executable, "-m", module, *args, "--devices", str(devices)],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, f"{module} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    return p


class Procs:
    """Two `python -m jaxvox.evolve` (or `module`) processes of one run (process 1 may be
    given a fault point), their output in files."""

    def __init__(self, args, logs: Path, kill_at=None, module="jaxvox.evolve"):
        port = _free_port()
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.procs = []
        for i in range(2):
            # the fault from outside the product code (tests/faults.py)
            launch = [sys.executable, str(ROOT / "tests" / "faults.py"), "--kill-at", kill_at,
                      module] if kill_at and i == 1 else [sys.executable, "-m", module]
            cmd = [*launch, *args, "--devices", "1",
                   "--coordinator", f"localhost:{port}", "--num-processes", "2",
                   "--process-id", str(i), "--heartbeat-timeout", str(HEARTBEAT_S)]
            with open(logs / f"p{i}.out", "w") as out, open(logs / f"p{i}.err", "w") as err:
                self.procs.append(subprocess.Popen(
                    cmd, cwd=ROOT, env=_env(), stdout=out,
                    stderr=err, text=True))

    def wait(self, i, timeout=1200) -> int:
        try:
            return self.procs[i].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            raise AssertionError(f"process {i} still running after {timeout} s:\n"
                                 f"{self.out(i)}\n{self.err(i)}") from None

    def out(self, i) -> str:
        return (self.logs / f"p{i}.out").read_text()

    def err(self, i) -> str:
        return (self.logs / f"p{i}.err").read_text()

    def stop(self):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def two_processes(args, logs: Path, module="jaxvox.evolve"):
    ps = Procs(args, logs, module=module)
    try:
        rcs = [ps.wait(0), ps.wait(1)]
    finally:
        ps.stop()
    assert rcs == [0, 0], f"{rcs}\n{ps.out(0)}\n{ps.err(0)}\n{ps.out(1)}\n{ps.err(1)}"
    return ps


def folder_files(run: Path) -> dict[str, bytes]:
    """Every file of a run folder, by relative path: nothing in it carries a time stamp or a
    host name (the training checkpoint, which holds its training's wall time, is removed once
    its generation is written; summary.png's title is the folder's name, the same here)."""
    return {str(f.relative_to(run)): f.read_bytes() for f in sorted(run.rglob("*"))
            if f.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The run in one process with two devices, uninterrupted."""
    out = tmp_path_factory.mktemp("one") / "run"
    t = time.perf_counter()
    one_process(RUN + ["--out", str(out)])
    print(f"one process, 2 devices: {time.perf_counter() - t:.0f} s")
    return out


def test_two_processes_write_what_one_process_with_two_devices_writes(reference, tmp_path):
    """Byte for byte: config.json (nothing process-specific in it), fitness.csv, both
    generations' generation.json, every robot's body.npy, info.json, controller.msgpack and
    curve.csv, summary.png and best.gif. Process 1 writes and prints nothing."""
    out = tmp_path / "two" / "run"
    t = time.perf_counter()
    ps = two_processes(RUN + ["--out", str(out)], tmp_path / "logs")
    print(f"two processes, 1 device each: {time.perf_counter() - t:.0f} s")
    assert "training each generation split over 2 devices of 2 processes" in ps.out(0)
    assert "done: 10 robots trained in 2 generations" in ps.out(0)
    # only process 0 logs (gloo itself prints its connection line in every process)
    assert [ln for ln in ps.out(1).splitlines() if not ln.startswith("[Gloo]")] == [], ps.out(1)
    mine, ref = folder_files(out), folder_files(reference)
    assert sorted(mine) == sorted(ref)
    names = sorted(ref)
    assert "fitness.csv" in names and "best.gif" in names and "summary.png" in names
    assert sum(n.endswith("controller.msgpack") for n in names) == 10
    assert sum(n.endswith("curve.csv") for n in names) == 10
    assert not (out / "training.npz").exists()
    differ = [n for n in names if mine[n] != ref[n]]
    assert not differ, differ


@pytest.mark.skipif(not SLOW, reason="three two-process starts (process 1 compiles at each), "
                    "~5 min on 2 cores: set JAXVOX_SLOW_TESTS=1")
def test_a_killed_process_stops_the_other_and_the_run_resumes(reference, tmp_path):
    """Process 1 is killed (SIGKILL, the fault point after generation 1's checkpoint of update
    2 of 3): process 0 stops within the heartbeat timeout plus the stated margin, non-zero,
    naming process 1; what is in the folder is whole (generation 0, the checkpoint); two fresh
    processes resume it and end where the uninterrupted run ends, as does one process with two
    devices resuming a copy."""
    out = tmp_path / "run"
    ps = Procs(RUN + ["--out", str(out), "--checkpoint-minutes", "0"], tmp_path / "killed",
               kill_at="update-1-2")
    try:
        assert ps.wait(1) == -9, ps.err(1)                  # SIGKILL, as kill -9
        died = time.monotonic()
        rc = ps.wait(0, timeout=HEARTBEAT_S + LOST_MARGIN_S + 30)
        took = time.monotonic() - died
    finally:
        ps.stop()
    err = ps.err(0)
    print(f"process 0 stopped {took:.1f} s after process 1 was killed")
    assert rc == 3, (rc, ps.out(0), err)
    assert took < HEARTBEAT_S + LOST_MARGIN_S, took
    assert "lost contact with process 1" in err and "process 1 of 2 stopped" in err, err
    assert "--resume" in err and "Traceback" not in err
    # nothing half-written: generation 0 whole, generation 1 not begun on disk, the checkpoint
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*"))
    assert (out / "gen_00" / "generation.json").exists() and not (out / "gen_01").exists()
    with np.load(out / "training.npz") as ck:
        assert (int(ck["gen"]), int(ck["done"]), int(ck["devices"])) == (1, 2, 2)
    mine, ref = folder_files(out), folder_files(reference)
    for name, data in mine.items():
        if name.startswith("gen_00/") or name == "config.json":
            assert data == ref[name], name
    assert ref["fitness.csv"].startswith(mine["fitness.csv"])       # generation 0's row
    assert mine["fitness.csv"].count(b"\n") == 2
    # the same checkpoint resumed by one process with two devices
    alone = tmp_path / "alone" / "run"          # named "run" too: summary.png's title
    shutil.copytree(out, alone)
    p = one_process(["--resume", str(alone), "--no-progress"])
    assert "resuming generation 1's training after update 2 of 3" in p.stdout, p.stdout
    assert folder_files(alone) == folder_files(reference)
    ps = two_processes(["--resume", str(out), "--no-progress"], tmp_path / "resumed")
    assert "resuming generation 1's training after update 2 of 3" in ps.out(0), ps.out(0)
    assert folder_files(out) == folder_files(reference)


EXPERIMENT = ["--protocol", "tiny", "--no-progress", "--no-analysis"]


def test_an_experiment_over_two_processes_writes_what_one_process_writes(tmp_path):
    """`python -m jaxvox.experiment` (the tiny grid: Walker-v0, seed 0, the three arms side
    by side, generation 0 trained by the first arm and copied) over two processes with one
    device each against one process with two: every run folder byte for byte; the manifest
    holds the same runs, done; process 1 writes and prints nothing (its folder files are
    process 0's: no claim, heartbeat or log of its own)."""
    ref = tmp_path / "one" / "exp"
    t = time.perf_counter()
    one_process(EXPERIMENT + ["--out", str(ref)], module="jaxvox.experiment")
    print(f"one process, 2 devices: {time.perf_counter() - t:.0f} s")
    exp = tmp_path / "two" / "exp"
    t = time.perf_counter()
    ps = two_processes(EXPERIMENT + ["--out", str(exp)], tmp_path / "logs",
                       module="jaxvox.experiment")
    print(f"two processes, 1 device each: {time.perf_counter() - t:.0f} s")
    assert "training each generation split over 2 devices of 2 processes" in ps.out(0)
    assert "3 arms finished side by side" in ps.out(0) and "all 3 runs finished" in ps.out(0)
    assert [ln for ln in ps.out(1).splitlines() if not ln.startswith("[Gloo]")] == [], ps.out(1)
    assert sorted(f.name for f in exp.iterdir()) == sorted(f.name for f in ref.iterdir())
    runs = sorted(d.name for d in ref.iterdir() if d.is_dir())
    assert len(runs) == 3
    for name in runs:
        mine, theirs = folder_files(exp / name), folder_files(ref / name)
        assert sorted(mine) == sorted(theirs) and "best.gif" in mine, name
        differ = [n for n in theirs if mine[n] != theirs[n]]
        assert not differ, (name, differ)
    m = json.loads((exp / "experiment.json").read_text())
    assert [r["key"] for r in m["runs"]] == \
        [r["key"] for r in json.loads((ref / "experiment.json").read_text())["runs"]]
    assert all(r["status"] == "done" for r in m["runs"])
    assert not list(exp.glob("*.claim")) and not list(exp.glob("lockstep-*.npz"))


def _refused(args, *needles):
    p = subprocess.run([sys.executable, "-m", "jaxvox.evolve", *args], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr
    for n in needles:
        assert n in p.stderr, p.stderr


def test_bad_cluster_flags_are_refused_clearly(tmp_path):
    out = ["--out", str(tmp_path / "x")]
    _refused(["--process-id", "1"] + out, "--process-id needs --coordinator and --num-processes")
    _refused(["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "2"]
             + out, "process id must be in 0..1, got 2")
    _refused(["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"] + out,
             "HOST:PORT")
    _refused(["--coordinator", "localhost:1234", "--num-processes", "0", "--process-id", "0"]
             + out, "number of processes must be at least 1")
    _refused(["--distributed", "auto", "--process-id", "0"] + out, "does not go with --process-id")
    _refused(["--heartbeat-timeout", "5"] + out, "--heartbeat-timeout is for a run over several")
    _refused(["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "0",
              "--heartbeat-timeout", "0"] + out, "heartbeat timeout must be at least 1 s")
    _refused(["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "0"],
             "needs --out")
    env = {k for k in os.environ if k.startswith(("SLURM_", "OMPI_", "PMI_"))}
    if not env:                         # outside a cluster (the test does not run in one)
        _refused(["--distributed", "auto"] + out, "found no cluster to join", "Slurm")
    assert not (tmp_path / "x").exists()
