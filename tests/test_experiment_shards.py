"""python -m jaxvox.experiment --shard I/N: one grid folder shared by several processes.

The partition, bad --shard values, the manifest's locked merge, the claims (refusal, stale
takeover), the analysis run once, with the stand-in evolve of tests/test_experiment.py; two
shard processes started together on a new folder (the stand-in evolve, seconds); and, with
JAXVOX_SLOW_TESTS=1, two real shard processes against one plain process (fitness.csv files
byte-identical).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from jaxvox import evolve
from jaxvox import experiment as ex
from jaxvox import manifest as mf
from jaxvox import protocols
from jaxvox.codesign import runfolder as rf
from test_experiment import FakeEvolve, folder_files

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--protocol", "tiny", "--seeds", "0", "1", "--no-progress"]


def sessions_by_run(m: dict) -> dict[str, list]:
    return {r["folder"]: [s.get("shard") for s in r["sessions"]] for r in m["runs"]}


def test_units_are_dealt_out_by_grid_order():
    """Unit k (grid order: task, seed; then arm one by one) is shard k % N's: the shards'
    parts are disjoint and cover the grid, for every N."""
    p = protocols.customise(protocols.PROTOCOLS["tiny"], tasks=["Walker-v0", "Carrier-v0"], seeds=[0, 1, 2])
    specs = protocols.grid(p, list(protocols.ARMS))
    side = mf.units(specs, True)
    assert len(side) == 6 and all(len(u) == 3 for u in side)
    assert [(specs[u[0]].task, specs[u[0]].seed) for u in side] == \
        [(t, s) for t in ("Walker-v0", "Carrier-v0") for s in (0, 1, 2)]
    assert all({specs[k].arm for k in u} == set(protocols.ARMS) for u in side)
    assert mf.units(specs, False) == [[k] for k in range(18)]
    for lockstep in (True, False):
        us = mf.units(specs, lockstep)
        for n in (1, 2, 4, 7, 30):
            parts = [[k for j, u in enumerate(us) if mf.Shard(i, n, True).takes(j) for k in u]
                     for i in range(n)]
            assert sorted(k for part in parts for k in part) == list(range(18))
            assert parts[0] == [k for j, u in enumerate(us) if j % n == 0 for k in u]
    assert mf.Shard(1, 2, True).file(mf.HEARTBEAT) == "heartbeat-shard-1of2.json"
    assert mf.Shard(1, 2, True).file(mf.LOG) == "experiment-shard-1of2.log"
    assert mf.Shard().file(mf.HEARTBEAT) == mf.HEARTBEAT          # a plain run's names
    assert mf.Shard.from_tag("3/4") == mf.Shard(3, 4, True) and mf.Shard.from_tag(None) == \
        mf.Shard()


def test_bad_shard_values_are_named(capsys, tmp_path, monkeypatch):
    assert mf.parse_shard("0/2") == mf.Shard(0, 2, True)
    assert mf.parse_shard(None) == mf.Shard()
    for bad, says in (("2/2", "shard 2 of 2 does not exist"), ("-1/2", "does not exist"),
                      ("0/0", "0 shards"), ("a/2", "expected I/N"), ("1", "expected I/N"),
                      ("1/2/3", "expected I/N"), ("", "expected I/N")):
        with pytest.raises(mf.ShardError, match=says):
            mf.parse_shard(bad)
        assert ex.main([*TINY, "--out", str(tmp_path / "x"), f"--shard={bad}"]) == 2
        assert says in capsys.readouterr().err, bad
    assert not (tmp_path / "x").exists()                          # nothing made
    with pytest.raises(mf.ShardError, match="SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT"):
        mf.parse_shard("slurm", {"SLURM_ARRAY_TASK_ID": "1"})
    env = {"SLURM_ARRAY_TASK_ID": "2", "SLURM_ARRAY_TASK_COUNT": "4",
           "SLURM_ARRAY_TASK_MIN": "0"}
    assert mf.parse_shard("slurm", env) == mf.Shard(2, 4, True)
    assert mf.parse_shard("slurm", {**env, "SLURM_ARRAY_TASK_ID": "4",           # --array=1-4
                                    "SLURM_ARRAY_TASK_MIN": "1"}) == mf.Shard(3, 4, True)
    with pytest.raises(mf.ShardError, match="one range without steps"):
        mf.parse_shard("slurm", {**env, "SLURM_ARRAY_TASK_ID": "6"})          # --array=0-6:2
    with pytest.raises(mf.ShardError, match="not integers"):
        mf.parse_shard("slurm", {**env, "SLURM_ARRAY_TASK_ID": "x"})
    for k in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "SLURM_ARRAY_TASK_MIN"):
        monkeypatch.delenv(k, raising=False)
    assert ex.main([*TINY, "--dry-run", "--shard", "slurm"]) == 2
    assert "not set" in capsys.readouterr().err


def test_dry_run_prints_the_shards_runs(capsys):
    assert ex.main([*TINY, "--dry-run", "--shard", "1/2"]) == 0
    out = capsys.readouterr().out
    assert "shard 1/2 trains 3 of the 6 runs" in out
    assert [line.split(":")[0].strip() for line in out.splitlines()
            if line.startswith("  Walker-v0-")] == [f"Walker-v0-{a}-s1" for a in protocols.ARMS]
    assert ex.main([*TINY, "--dry-run", "--shard", "1/2", "--one-by-one"]) == 0
    out = capsys.readouterr().out
    assert [line.split(":")[0].strip() for line in out.splitlines()
            if line.startswith("  Walker-v0-")] == \
        ["Walker-v0-lamarck-s0", "Walker-v0-lamarck-cx-s1", "Walker-v0-baseline-s1"]


def test_shards_merge_their_records_under_the_lock(tmp_path):
    """Two shards (threads: flock works between open files of one process as between
    processes) each rewrite their own records many times: neither ever loses the other's."""
    exp = tmp_path / "exp"
    m = mf.new_manifest(protocols.customise(protocols.PROTOCOLS["tiny"], seeds=[0, 1]), list(protocols.ARMS), True,
                        [])
    mf.create_or_join(exp, m)
    errors, n_writes = [], 60

    def shard(i):
        try:
            book = mf.Book(exp, mf.read_manifest(exp), mf.Shard(i, 2, True))
            keys = [r["key"] for r in book.m["runs"] if r["seed"] == i]
            for n in range(1, n_writes + 1):
                for k in keys:
                    book.by_key[k]["robot_updates"] = n
                    book.by_key[k]["sessions"].append({"shard": f"{i}/2", "n": n})
                book.save(keys)
                with mf.locked(exp):
                    disk = mf.read_manifest(exp)
                mine = [r for r in disk["runs"] if r["key"] in keys]
                assert all(r["robot_updates"] == n and len(r["sessions"]) == n for r in mine)
        except BaseException as e:           # noqa: BLE001 (reported by the main thread)
            errors.append(e)

    threads = [threading.Thread(target=shard, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    disk = mf.read_manifest(exp)
    assert [r["robot_updates"] for r in disk["runs"]] == [n_writes] * 6
    for r in disk["runs"]:
        assert [s["n"] for s in r["sessions"]] == list(range(1, n_writes + 1))
        assert {s["shard"] for s in r["sessions"]} == {f"{r['seed']}/2"}
    assert not list(exp.glob(".experiment.json.*"))               # no temp file left


def test_shards_agree_on_a_new_manifest(tmp_path):
    """Shards starting at once on a new folder: one manifest, whoever wrote it; another
    experiment in the folder is refused."""
    exp = tmp_path / "exp"
    p = protocols.customise(protocols.PROTOCOLS["tiny"], seeds=[0, 1])
    mine = [mf.new_manifest(p, list(protocols.ARMS), True, ["--shard", f"{i}/4"]) for i in range(4)]
    got = [None] * 4
    threads = [threading.Thread(target=lambda i=i: got.__setitem__(
        i, mf.create_or_join(exp, mine[i]))) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    disk = mf.read_manifest(exp)
    assert all(g == disk for g in got) and disk in mine
    other = mf.new_manifest(p, ["baseline"], True, [])
    with pytest.raises(rf.RunFolderError, match="holds another experiment"):
        mf.create_or_join(exp, other)
    assert mf.read_manifest(exp) == disk


def test_the_analysis_runs_once_when_the_grid_is_complete(tmp_path, monkeypatch, capsys):
    """Shard 0 of 2 leaves the analysis to the grid's last shard; shard 1 finishes the grid
    and runs it; the runs of both are the ones a plain run makes; a shard cannot change the
    mode; a plain --resume analyses the finished grid again."""
    fake = FakeEvolve()
    monkeypatch.setattr(evolve, "main", fake)
    exp, plain = tmp_path / "exp", tmp_path / "plain"
    assert ex.main([*TINY, "--out", str(exp), "--one-by-one", "--shard", "0/2"]) == 0
    out = capsys.readouterr().out
    assert "shard 0/2: its part of the grid is done; 3 of the grid's 6 runs remain" in out
    assert not (exp / "analysis").exists()
    assert sorted(n for n, _ in fake.calls) == \
        sorted(["Walker-v0-lamarck-cx-s0", "Walker-v0-baseline-s0", "Walker-v0-lamarck-s1"])
    m = mf.read_manifest(exp)
    assert [r["status"] for r in m["runs"]] == ["done", "pending"] * 3
    assert ex.main(["--resume", str(exp), "--shard", "1/2", "--lockstep"]) == 2
    assert "drop --lockstep/--one-by-one" in capsys.readouterr().err
    assert ex.main(["--resume", str(exp), "--shard", "1/2"]) == 0
    out = capsys.readouterr().out
    assert "all 6 runs finished" in out and "analysis written to" in out
    assert (exp / "analysis" / "claims.md").exists()
    m = mf.read_manifest(exp)
    assert all(r["status"] == "done" for r in m["runs"])
    assert sessions_by_run(m) == {r["folder"]: [f"{k % 2}/2"] for k, r in enumerate(m["runs"])}
    assert all(s["host"] and s["pid"] == os.getpid() for r in m["runs"] for s in r["sessions"])
    assert not list(exp.glob("*" + mf.CLAIM))
    for f in ("heartbeat-shard-0of2.json", "heartbeat-shard-1of2.json",
              "experiment-shard-0of2.log", "experiment-shard-1of2.log"):
        assert (exp / f).exists(), f
    assert not (exp / mf.HEARTBEAT).exists() and not (exp / mf.LOG).exists()
    # the same grid in one plain process: the same folders
    assert ex.main([*TINY, "--out", str(plain), "--one-by-one", "--no-analysis"]) == 0
    for r in m["runs"]:
        assert folder_files(exp / r["folder"]) == folder_files(plain / r["folder"])
    # again, sharded: nothing to do, the analysis is not run twice
    stamp = (exp / "analysis" / "claims.md").stat().st_mtime_ns
    capsys.readouterr()
    assert ex.main(["--resume", str(exp), "--shard", "1/2"]) == 0
    assert "its part is done and so is the grid" in capsys.readouterr().out
    assert (exp / "analysis" / "claims.md").stat().st_mtime_ns == stamp
    assert ex.main(["--resume", str(exp)]) == 0                   # a plain run analyses
    assert "analysis written to" in capsys.readouterr().out


def _claim(exp: Path, folder: str, host: str, pid: int, age_s: float = 0.0) -> Path:
    path = exp / (folder + mf.CLAIM)
    path.write_text(json.dumps({"host": host, "pid": pid, "shard": "0/2",
                                "since": "2026-12-25T00:00:00+00:00", "t0": 0.0}))
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def test_a_claimed_run_is_refused_and_a_stale_claim_taken_over(tmp_path, monkeypatch, capsys):
    import socket
    fake = FakeEvolve()
    monkeypatch.setattr(evolve, "main", fake)
    exp = tmp_path / "exp"
    args = ["--protocol", "tiny", "--arms", "baseline", "--out", str(exp), "--no-progress",
            "--no-analysis", "--one-by-one"]
    exp.mkdir()
    run = "Walker-v0-baseline-s0"
    here = socket.gethostname()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        claim = _claim(exp, run, here, live.pid)
        before = claim.read_bytes()
        assert ex.main(args) == 2
        err = capsys.readouterr().err
        assert f"host {here} pid {live.pid} (shard 0/2" in err and "is being trained" in err
        assert fake.calls == [] and claim.read_bytes() == before and not (exp / run).exists()
        # another host's claim, touched a minute ago: its holder lives
        _claim(exp, run, "elsewhere", 1, age_s=60)
        assert ex.main(["--resume", str(exp), "--shard", "0/1"]) == 2
        assert "host elsewhere pid 1" in capsys.readouterr().err and fake.calls == []
    finally:
        live.kill()
        live.wait()                          # reaped: its pid is gone, not a zombie
    # this host, its process gone: taken over, with a note
    _claim(exp, run, here, live.pid)
    assert ex.main(["--resume", str(exp)]) == 0
    out = capsys.readouterr().out
    assert f"note: {run}: taking over the stale claim of host {here} pid {live.pid}" in out
    assert "its process is gone" in out and fake.calls == [(run, "new")]
    assert not (exp / (run + mf.CLAIM)).exists()                  # released when done
    # another host's claim untouched for longer than CLAIM_STALE_S: taken over
    m = mf.read_manifest(exp)
    m["runs"][0]["status"] = "running"       # as a kill after the run's last write leaves it
    rf.write_json(exp / mf.MANIFEST, m)
    _claim(exp, run, "elsewhere", 1, age_s=mf.CLAIM_STALE_S + 60)
    assert ex.main(["--resume", str(exp)]) == 0
    out = capsys.readouterr().out
    assert "taking over the stale claim of host elsewhere pid 1" in out
    assert "last touched it" in out and "finished, skipped" in out
    assert mf.read_manifest(exp)["runs"][0]["status"] == "done"
    # an unreadable claim is a crash's leftover
    (exp / (run + mf.CLAIM)).write_text("{")
    assert ex.main(["--resume", str(exp)]) == 0
    assert "it is unreadable" in capsys.readouterr().out
    assert not list(exp.glob("*" + mf.CLAIM))


def test_the_heartbeat_touches_the_claims_and_a_lost_claim_stops(tmp_path):
    exp = tmp_path
    claims = mf.Claims(exp, mf.Shard(0, 2, True))
    with mf.locked(exp):
        claims.take(["a", "b"])
    for f in ("a", "b"):
        os.utime(claims.path(f), (1.0, 1.0))
    heart = mf.Heartbeat(exp, every=0.05, name="hb.json", touch=claims.touch, shard="0/2")
    time.sleep(0.2)
    heart.stop()
    assert all(claims.path(f).stat().st_mtime > time.time() - 60 for f in ("a", "b"))
    assert json.loads((exp / "hb.json").read_text())["shard"] == "0/2"
    claims.check(["a", "b"])
    _claim(exp, "b", "elsewhere", 7)         # taken over by a process that thought us dead
    with pytest.raises(mf.ClaimError, match="no longer this process's.*host elsewhere pid 7"):
        claims.check(["a", "b"])
    with mf.locked(exp):
        claims.release(["a", "b"])
    assert not claims.path("a").exists() and claims.path("b").exists()   # theirs stays


def test_a_killed_shards_sessions_end_at_its_own_heartbeat(tmp_path):
    """A session of shard 1/2 is closed at heartbeat-shard-1of2.json's last beat, not at
    the plain run's or another shard's."""
    exp, t0 = tmp_path / "exp", 1_800_000_000.0
    (exp / "run").mkdir(parents=True)
    m = {"runs": [{"key": "k", "folder": "run", "sessions": [
        {"t0": t0, "end": None, "shard": "1/2"}, ]}]}
    rf.write_json(exp / mf.HEARTBEAT, {"start": t0 - 5, "alive": t0 + 999})
    rf.write_json(exp / "heartbeat-shard-0of2.json", {"start": t0 - 5, "alive": t0 + 888})
    rf.write_json(exp / "heartbeat-shard-1of2.json", {"start": t0 - 2, "alive": t0 + 77})
    mf.close_killed_sessions(m, exp, {"k"})
    s = m["runs"][0]["sessions"][0]
    assert s["killed"] and s["end_from"] == "heartbeat" and s["wall_s"] == 77
    # the beat read before this process's own heartbeat replaced the file
    s["end"] = None
    rf.write_json(exp / "heartbeat-shard-1of2.json", {"start": t0 + 500, "alive": t0 + 501})
    mf.close_killed_sessions(m, exp, {"k"}, {"heartbeat-shard-1of2.json":
                                              {"start": t0 - 2, "alive": t0 + 66}})
    assert s["wall_s"] == 66
    s["end"] = None
    mf.close_killed_sessions(m, exp, {"other"})                  # not this process's run
    assert s["end"] is None


_FAKE_SHARD = """
import sys, time
sys.path.insert(0, "tests")
from jaxvox import evolve, experiment as ex
from test_experiment import FakeEvolve
fake = FakeEvolve()
def slow(argv):
    time.sleep(0.5)                 # the shards' runs overlap in time
    return fake(argv)
evolve.main = slow
sys.exit(ex.main(sys.argv[1:]))
"""


def test_shard_processes_share_a_new_folder(tmp_path, monkeypatch):
    """Three shard processes started at once on a new folder (the stand-in evolve): every
    run trained once, by its shard, the analysis written once, no claim left; the folders
    are the ones one plain process makes."""
    exp, plain = tmp_path / "exp", tmp_path / "plain"
    args = [*TINY, "--out", str(exp), "--one-by-one"]
    procs = [subprocess.Popen([sys.executable, "-c", _FAKE_SHARD, *args, "--shard", f"{i}/3"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for i in range(3)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], outs
    assert sum("analysis written to" in o for o in outs) == 1, outs
    assert sum("runs remain, for the other shards" in o or "so is the grid" in o
               for o in outs) == 2, outs
    m = mf.read_manifest(exp)
    assert all(r["status"] == "done" for r in m["runs"])
    assert sessions_by_run(m) == {r["folder"]: [f"{k % 3}/3"] for k, r in enumerate(m["runs"])}
    assert len({s["pid"] for r in m["runs"] for s in r["sessions"]}) == 3
    assert not list(exp.glob("*" + mf.CLAIM)) and (exp / "analysis" / "claims.md").exists()
    monkeypatch.setattr(evolve, "main", FakeEvolve())
    assert ex.main([*TINY, "--out", str(plain), "--one-by-one", "--no-analysis"]) == 0
    for r in m["runs"]:
        assert folder_files(exp / r["folder"]) == folder_files(plain / r["folder"])


@pytest.mark.skipif(os.environ.get("JAXVOX_SLOW_TESTS") != "1",
                    reason="trains for real (three processes compile the tiny grid's PPO "
                           "programs: 608 s measured on the 2-core CPU, shared); set "
                           "JAXVOX_SLOW_TESTS=1")
@pytest.mark.xdist_group("experiment-real")
def test_two_real_shards_train_what_one_process_trains(tmp_path):
    """The tiny grid with two seeds (two units: a seed's three arms side by side), as shards
    0/2 and 1/2 started at once on a new folder, then as one plain process: each run trained
    by exactly one shard, the analysis once, fitness.csv byte for byte the plain run's."""
    exp, plain = tmp_path / "exp", tmp_path / "plain"
    env = dict(os.environ, JAXVOX_COMPILATION_CACHE=str(tmp_path / "xla"))
    cmd = [sys.executable, "-m", "jaxvox.experiment", *TINY, "--devices", "1"]
    procs = [subprocess.Popen([*cmd, "--out", str(exp), "--shard", f"{i}/2"], cwd=ROOT,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for i in range(2)]
    outs = [p.communicate(timeout=1500)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert sum("analysis written to" in o for o in outs) == 1, outs
    assert (exp / "analysis" / "claims.md").exists()
    m = mf.read_manifest(exp)
    assert all(r["status"] == "done" for r in m["runs"])
    assert sessions_by_run(m) == {r["folder"]: [f"{r['seed']}/2"] for r in m["runs"]}
    assert not list(exp.glob("*" + mf.CLAIM)) and not list(exp.glob("lockstep-*.npz"))
    p = subprocess.run([*cmd, "--out", str(plain), "--no-analysis"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stdout + p.stderr
    for r in m["runs"]:
        a, b = (exp / r["folder"] / rf.FITNESS), (plain / r["folder"] / rf.FITNESS)
        assert ex.trained(exp / r["folder"]) == 5
        assert a.read_bytes() == b.read_bytes(), r["folder"]
