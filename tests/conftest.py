"""Shared pytest fixtures, and one XLA compilation cache for the whole run."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

_ROOT = Path(__file__).resolve().parent.parent
if str(_ROOT) not in sys.path:  # make `oracle` importable under plain `pytest` too
    sys.path.insert(0, str(_ROOT))

# Fast-mode programs take tens of seconds to compile on a 2-core CPU, and many tests compile the
# same one (same world, same shapes). jaxvox's shared compilation cache (sim.xla_cache: whole
# entries or none, checked on reading, one folder per kind of host) keeps them for the xdist
# workers, later runs and the `python -m jaxvox...` subprocesses the tests start (they read
# $JAXVOX_COMPILATION_CACHE). The key covers the program, compiler options and JAX version, so
# a hit is the same executable. Set JAXVOX_COMPILATION_CACHE=0 to switch it off.
os.environ.setdefault("JAXVOX_COMPILATION_CACHE",
                      str(Path.home() / ".cache" / "jaxvox" / "xla-cache-tests"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import jax  # noqa: E402  (after the settings above, which jax reads at import)

from sim import xla_cache  # noqa: E402

xla_cache.enable()

# the simulator computes in float64 (`import sim` leaves JAX's settings alone; sim.build
# refuses 32-bit mode): on for every test, before any array is created
jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def evogym():
    """The real evogym 2.0.0, run in its Python 3.10 side venv (created on first use).

    Exposes ``record(cases, cache_dir=None)``, ``sample_bodies(seeds, ...)`` (see
    ``oracle/recorder.py``) and ``python`` (the venv's interpreter).
    """
    from oracle import recorder

    return recorder.client()


# --------------------------------------------------------------------------- worker crashes
# Five times (three full local runs, the last on 2026-12-17 in test_fast_mode_matches_evogym
# [Carrier-v0], and CI at stops 23 and 25) an xdist worker died of a segmentation
# fault inside XLA's native code while JAX compiled a program and serialized it for the
# persistent cache (`compilation_cache.put_executable_and_time`), in a different test each
# time; each of those tests passes when run again. A sixth (2026-12-24, a local full run) was
# an abort while *reading* an entry (`compilation_cache.get_executable_and_time`, in
# test_train_together_gives_each_run_its_own_bits), on a machine whose test cache was written
# by an earlier session's runs. Those ran on JAX's own cache; since 2026-12-25 the suite uses
# sim.xla_cache (whole entries, checked on reading, one folder per kind of host), which closes
# the two faults found in JAX's (docs/cluster.md, "The compilation cache") but not a fault
# inside XLA's serialisation of a fresh executable: a seventh crash (2026-12-25, a full run on
# sim.xla_cache) was an abort inside `executable.serialize()`, before any file is touched. So
# this rerun stays. xdist reports
# such a test as failed with no assertion behind it. So a test that crashed its worker is run
# once more, alone, in a fresh process at the end of the session; the session passes only if
# every failure was such a crash and every one of them passes there. Assertion failures are
# never run again. The crash, its trace and the rerun's outcome are printed in the summary.
_RUN = {"crashed": [], "failed": set(), "rerun": None}


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    _RUN["crashed"].append(crashitem)


def pytest_runtest_logreport(report):
    if report.failed:
        _RUN["failed"].add(report.nodeid)


def _plain(nodeid):
    # under `--dist loadgroup` xdist names a grouped test "path::name@group"; the rerun, without
    # xdist, knows it as "path::name" (CI at stop 25 failed on exactly that: "not found")
    return re.sub(r"@[^@\[\]:/]+$", "", nodeid)


def pytest_sessionfinish(session, exitstatus):
    crashed = sorted({_plain(nodeid) for nodeid in _RUN["crashed"]})
    failed = {_plain(nodeid) for nodeid in _RUN["failed"]}
    if not crashed or exitstatus != pytest.ExitCode.TESTS_FAILED or failed != set(crashed):
        return
    cmd = [sys.executable, "-m", "pytest", "-p", "no:xdist", "-o", "addopts=", "-q", *crashed]
    proc = subprocess.run(cmd, cwd=session.config.rootpath, capture_output=True, text=True)
    _RUN["rerun"] = (crashed, proc.returncode, proc.stdout[-3000:] + proc.stderr[-2000:])
    if proc.returncode == 0:
        session.exitstatus = pytest.ExitCode.OK


def pytest_terminal_summary(terminalreporter):
    if _RUN["rerun"] is None:
        return
    crashed, rc, tail = _RUN["rerun"]
    tr = terminalreporter
    tr.section("tests that crashed their worker, run again alone in a fresh process")
    for nodeid in crashed:
        tr.line(f"crashed: {nodeid}")
    tr.line(tail)
    tr.line("rerun " + ("passed: the session passes (the crash is reported above)" if rc == 0
                        else f"failed (exit {rc}): the session fails"))
