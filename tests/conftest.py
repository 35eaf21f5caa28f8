"""Shared pytest fixtures, and one XLA compilation cache for the whole run."""
import os
import sys
import types
from functools import partial
from pathlib import Path

import pytest

_ROOT = Path(__file__).resolve().parent.parent
if str(_ROOT) not in sys.path:  # make `tests.reference` importable under plain `pytest` too
    sys.path.insert(0, str(_ROOT))

# Fast-mode programs take tens of seconds to compile on a 2-core CPU, and many tests compile the
# same one (same world, same shapes). JAX's persistent cache, set here through the environment
# before jax is imported, shares them between the xdist workers, later runs and the `python -m
# jaxvox...` subprocesses the tests start. The key covers the program, compiler options and JAX
# version, so a hit is the same executable. Set JAX_COMPILATION_CACHE_DIR="" to switch it off.
# (No size limit: JAX needs the `filelock` package for one, and without it turns the cache off.)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path.home() / ".cache" / "jaxvox" / "xla-cache-tests"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import jax  # noqa: E402  (after the cache settings above, which jax reads at import)

# the simulator computes in float64 (`import sim` leaves JAX's settings alone; sim.build
# refuses 32-bit mode): on for every test, before any array is created
jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def evogym():
    """The real evogym 2.0.0, run in its Python 3.10 side venv (created on first use).

    Exposes ``record(cases, cache_dir=None)``, ``sample_bodies(seeds, ...)`` (see
    ``tests/reference/recorder.py``) and ``python`` (the venv's interpreter).
    """
    from tests.reference import recorder
    from tests.reference.evogym_venv import ensure_venv

    python = ensure_venv()
    return types.SimpleNamespace(
        python=python,
        record=partial(recorder.record, python=python),
        sample_bodies=partial(recorder.sample_bodies, python=python),
    )
