"""Shared pytest fixtures."""
import sys
import types
from functools import partial
from pathlib import Path

import jax
import pytest

# the simulator computes in float64 (`import sim` leaves JAX's settings alone; sim.build
# refuses 32-bit mode): on for every test, before any array is created
jax.config.update("jax_enable_x64", True)

_ROOT = Path(__file__).resolve().parent.parent
if str(_ROOT) not in sys.path:  # make `tests.reference` importable under plain `pytest` too
    sys.path.insert(0, str(_ROOT))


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
