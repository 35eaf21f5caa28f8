"""What the benchmark scripts share: the repository on sys.path, where results go, how they
are written.

Every script here runs as `python benchmarks/NAME.py`. Python puts benchmarks/ first on
sys.path, so `import common` finds this module; importing it makes the repository's packages
importable from a checkout (sim, jaxvox, and oracle, which runs evogym 2.0.0 side by
side). It imports nothing heavy, so a script can still configure JAX (device count, x64)
before importing it.
"""
from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def stamp() -> str:
    """The time as result files name it: 20261225-031500."""
    return time.strftime("%Y%m%d-%H%M%S")


def write_result(obj, name: str, out=None) -> Path:
    """Write `obj` as indented JSON to `out`, or to benchmarks/results/NAME.json; print the
    path and return it."""
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1) + "\n")
    print(f"wrote {path}")
    return path


#: what `lattice_without` can switch off in the lattice engine's substep: each contact kind
#: (robot self, robot point in a terrain cell, terrain vertex in a robot cell) and each
#: projection (edge lengths, RIGID), each by swapping its function in `sim.lattice`
LATTICE_STAGES = ("self", "terrain_points", "terrain_vertices", "edges", "rigid")


@contextlib.contextmanager
def lattice_without(off=()):
    """Within the block, `sim.lattice`'s substep runs without the stages `off` (a subset of
    LATTICE_STAGES), to measure what each costs (step_profile.py, precision_ab.py): a contact
    kind adds no force, a projection moves nothing. Compile inside the block, ahead of time
    (`jax.jit(f).lower(...).compile()`): JAX's trace caches are cleared on entry and exit, so
    a program traced inside never serves one outside, or the other way round."""
    import jax

    from sim import lattice as L

    bad = set(off) - set(LATTICE_STAGES)
    if bad:
        raise ValueError(f"unknown lattice stages {sorted(bad)}; known: {LATTICE_STAGES}")
    keep = lambda lat, X, Y, *a, **k: (X, Y)                      # noqa: E731
    swaps = {"self": ("_self_contacts", lambda lat, F, *a, **k: F),
             "terrain_points": ("_point_kind", lambda *a, **k: None),
             "terrain_vertices": ("_vertex_kind", lambda *a, **k: None),
             "edges": ("_project_edges", keep), "rigid": ("_project_rigid", keep)}
    saved = {swaps[s][0]: getattr(L, swaps[s][0]) for s in off}

    def fresh():
        L._core.cache_clear()
        jax.clear_caches()

    fresh()
    try:
        for s in off:
            setattr(L, *swaps[s])
        yield
    finally:
        for name, f in saved.items():
            setattr(L, name, f)
        fresh()
