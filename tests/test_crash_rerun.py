"""The suite's answer to a worker crash (tests/conftest.py): run the test again, alone.

Each case runs a small pytest session under xdist in a subprocess, with this suite's own
conftest, where one test kills its worker with SIGSEGV.
"""
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

_CONFTEST = (Path(__file__).parent / "conftest.py").read_text()

_TESTS = '''
import os, signal
from pathlib import Path
import pytest

FLAG = Path(__file__).with_name("crashed-once")

@pytest.mark.xdist_group("grouped")
def test_crashes_{when}():
    if {always} or not FLAG.exists():
        FLAG.touch()
        os.kill(os.getpid(), signal.SIGSEGV)

@pytest.mark.xdist_group("grouped")
def test_plain():
    assert 1 + 1 == 2
'''


def _session(pytester, always):
    pytester.makeconftest(_CONFTEST)
    pytester.makeini("[pytest]\nmarkers =\n    xdist_group(name): xdist's group\n")
    pytester.makepyfile(test_crashy=_TESTS.format(when="always" if always else "once",
                                                  always=always))
    return pytester.runpytest_subprocess("-p", "xdist", "-n", "2", "--dist", "loadgroup")


def test_a_grouped_test_that_crashed_once_passes_when_run_again(pytester):
    result = _session(pytester, always=False)
    out = result.stdout.str()
    assert "crashed: test_crashy.py::test_crashes_once\n" in out + "\n", out
    assert "rerun passed" in out, out
    assert result.ret == 0, out


def test_a_test_that_crashes_every_time_fails_the_session(pytester):
    result = _session(pytester, always=True)
    out = result.stdout.str()
    assert "crashed: test_crashy.py::test_crashes_always" in out, out
    assert "rerun failed" in out, out
    assert result.ret != 0, out
