"""Locate or build the side virtual environment that runs the real evogym 2.0.0 simulator.

evogym 2.0.0 ships a Linux wheel for CPython 3.10 only, while this project runs on Python 3.11+
with numpy 2. The reference recordings are therefore made in a separate Python 3.10 venv with
``pip install evogym==2.0.0 "numpy<2"``. This module (stdlib only, imported by the main Python)
finds or creates it:

* location: ``$JAXVOX_EVOGYM_VENV``, else ``~/.cache/jaxvox/evogym-venv``;
* base interpreter: ``$JAXVOX_PY310`` (path to a Python 3.10 executable), else the newest
  ``$(pyenv root)/versions/3.10.*/bin/python``, else ``python3.10`` on ``PATH``;
* a lock file ``<venv>.lock`` (``fcntl.flock``) serialises creation between parallel pytest
  workers;
* a marker file ``<venv>/.jaxvox-evogym-ok`` is written only after the install has been verified
  by importing evogym and stepping a Walker-v0 env, so an interrupted build is detected and
  rebuilt. An existing venv without the marker is verified first and adopted if it passes.

Usage::

    from oracle.evogym_venv import ensure_venv
    python_exe = ensure_venv()   # pathlib.Path of <venv>/bin/python
"""
from __future__ import annotations

import fcntl
import glob
import os
import shutil
import subprocess
import sys
from pathlib import Path

EVOGYM_REQUIREMENTS = ("evogym==2.0.0", "numpy<2")
MARKER_NAME = ".jaxvox-evogym-ok"
MARKER_CONTENT = "evogym==2.0.0 numpy<2 v1\n"
PIP_TIMEOUT_S = 1800

# Run inside the candidate venv: must exit 0 and print OK for the venv to count as complete.
_VERIFY_SNIPPET = r"""
import importlib.metadata as md
import warnings
warnings.filterwarnings("ignore")
import numpy as np
assert md.version("evogym") == "2.0.0", md.version("evogym")
assert int(np.__version__.split(".")[0]) < 2, np.__version__
import gymnasium as gym
import evogym.envs  # registers the tasks
from evogym import sample_robot
env = gym.make("Walker-v0", body=np.full((2, 2), 3.0), disable_env_checker=True)
env.reset()
env.step(np.ones(4))
env.close()
print("OK")
"""


def venv_dir() -> Path:
    """Directory of the evogym venv (not necessarily existing yet)."""
    env = os.environ.get("JAXVOX_EVOGYM_VENV")
    if env:
        return Path(env).expanduser().absolute()
    return Path.home() / ".cache" / "jaxvox" / "evogym-venv"


def venv_python(venv: Path | None = None) -> Path:
    venv = venv_dir() if venv is None else venv
    return venv / "bin" / "python"


def _python_version(exe: str) -> tuple[int, int] | None:
    try:
        out = subprocess.run(
            [exe, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
            capture_output=True, text=True, timeout=60,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    try:
        major, minor = out.stdout.strip().split(".")
        return int(major), int(minor)
    except ValueError:
        return None


def _pyenv_roots() -> list[str]:
    roots = []
    pyenv = shutil.which("pyenv")
    if pyenv:
        try:
            out = subprocess.run([pyenv, "root"], capture_output=True, text=True, timeout=60)
            if out.returncode == 0 and out.stdout.strip():
                roots.append(out.stdout.strip())
        except (OSError, subprocess.TimeoutExpired):
            pass
    for r in (os.environ.get("PYENV_ROOT"), str(Path.home() / ".pyenv")):
        if r and r not in roots:
            roots.append(r)
    return roots


def _version_key(path: str) -> tuple:
    # .../versions/3.10.13/bin/python -> (3, 10, 13); non-numeric parts sort first
    name = Path(path).parent.parent.name
    key = []
    for part in name.split("."):
        key.append(int(part) if part.isdigit() else -1)
    return tuple(key)


def find_python310() -> str:
    """Path of a Python 3.10 interpreter, or RuntimeError explaining what was tried."""
    tried = []
    env = os.environ.get("JAXVOX_PY310")
    if env:
        v = _python_version(env)
        if v == (3, 10):
            return env
        raise RuntimeError(
            f"JAXVOX_PY310={env!r} is not a working Python 3.10 interpreter "
            f"(it reported version {v}). Point it at a python3.10 executable or unset it."
        )
    for root in _pyenv_roots():
        cands = sorted(glob.glob(os.path.join(root, "versions", "3.10.*", "bin", "python")),
                       key=_version_key, reverse=True)
        if not cands:
            tried.append(f"{root}/versions/3.10.*/bin/python (none)")
        for c in cands:
            if _python_version(c) == (3, 10):
                return c
            tried.append(f"{c} (not runnable as 3.10)")
    exe = shutil.which("python3.10")
    if exe and _python_version(exe) == (3, 10):
        return exe
    tried.append("python3.10 on PATH (" + ("not runnable" if exe else "not found") + ")")
    raise RuntimeError(
        "No Python 3.10 interpreter found; it is needed for the evogym==2.0.0 reference "
        "simulator (its only Linux wheel is for CPython 3.10). Tried:\n  "
        + "\n  ".join(tried)
        + "\nFix: install one (e.g. `pyenv install 3.10`, or `apt-get install python3.10 "
        "python3.10-venv`), or set JAXVOX_PY310=/path/to/python3.10, or point "
        "JAXVOX_EVOGYM_VENV at an existing venv that has evogym==2.0.0 and numpy<2."
    )


def _verify(python: Path) -> tuple[bool, str]:
    if not python.exists():
        return False, f"{python} does not exist"
    try:
        out = subprocess.run([str(python), "-c", _VERIFY_SNIPPET], capture_output=True,
                             text=True, timeout=300, cwd=str(python.parent))
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, repr(e)
    ok = out.returncode == 0 and out.stdout.strip().endswith("OK")
    return ok, (out.stdout + out.stderr)[-4000:]


def _run(cmd: list[str], what: str, timeout: float) -> None:
    print(f"[jaxvox] {what}: {' '.join(cmd)}", file=sys.stderr, flush=True)
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"{what} timed out after {timeout} s: {cmd}") from e
    if out.returncode != 0:
        raise RuntimeError(
            f"{what} failed (exit {out.returncode}): {cmd}\n--- stdout ---\n{out.stdout[-4000:]}"
            f"\n--- stderr ---\n{out.stderr[-4000:]}"
        )


def _is_complete(venv: Path) -> bool:
    marker = venv / MARKER_NAME
    try:
        return marker.read_text() == MARKER_CONTENT and venv_python(venv).exists()
    except OSError:
        return False


def _build(venv: Path) -> None:
    python = venv_python(venv)
    if venv.exists():
        ok, _ = _verify(python)
        if ok:  # e.g. a venv made by hand or by an older version of this module
            (venv / MARKER_NAME).write_text(MARKER_CONTENT)
            return
        if any(venv.iterdir()) and not (venv / "pyvenv.cfg").exists():
            raise RuntimeError(
                f"{venv} exists but is not a virtual environment (no pyvenv.cfg); refusing to "
                "delete it. Remove it or set JAXVOX_EVOGYM_VENV to another path."
            )
        print(f"[jaxvox] removing incomplete evogym venv {venv}", file=sys.stderr, flush=True)
        shutil.rmtree(venv)
    base = find_python310()
    _run([base, "-m", "venv", str(venv)], "creating the evogym venv", 600)
    _run([str(python), "-m", "pip", "install", "--disable-pip-version-check", "-q",
          *EVOGYM_REQUIREMENTS], "installing evogym into the venv", PIP_TIMEOUT_S)
    ok, log = _verify(python)
    if not ok:
        raise RuntimeError(f"evogym venv {venv} was installed but does not work:\n{log}")
    (venv / MARKER_NAME).write_text(MARKER_CONTENT)


def ensure_venv() -> Path:
    """Return the python executable of the evogym venv, creating the venv if needed."""
    venv = venv_dir()
    if _is_complete(venv):
        return venv_python(venv)
    venv.parent.mkdir(parents=True, exist_ok=True)
    lock_path = venv.parent / (venv.name + ".lock")
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # blocks while another worker builds it
        try:
            if not _is_complete(venv):
                _build(venv)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return venv_python(venv)


if __name__ == "__main__":
    print(ensure_venv())
