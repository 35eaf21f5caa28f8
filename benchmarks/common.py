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
#: projection (edge lengths, RIGID), each by swapping its function in the stage module whose
#: code looks it up at call time: stage -> (that module, the function's name there)
#: (tests/sim/test_lattice_stages.py checks that the module's code does look the name up)
LATTICE_SEAMS = {"self": ("sim.lattice_contacts", "_self_contacts"),
                 "terrain_points": ("sim.lattice_terrain", "_point_kind"),
                 "terrain_vertices": ("sim.lattice_terrain", "_vertex_kind"),
                 "edges": ("sim.lattice_dynamics", "_project_edges"),
                 "rigid": ("sim.lattice_dynamics", "_project_rigid")}
LATTICE_STAGES = tuple(LATTICE_SEAMS)


@contextlib.contextmanager
def lattice_without(off=()):
    """Within the block, the lattice engine's substep runs without the stages `off` (a subset
    of LATTICE_STAGES), to measure what each costs (step_profile.py, precision_ab.py): a contact
    kind adds no force, a projection moves nothing. Compile inside the block, ahead of time
    (`jax.jit(f).lower(...).compile()`): JAX's trace caches are cleared on entry and exit, so
    a program traced inside never serves one outside, or the other way round."""
    import importlib

    import jax

    from sim import lattice as L

    bad = set(off) - set(LATTICE_STAGES)
    if bad:
        raise ValueError(f"unknown lattice stages {sorted(bad)}; known: {LATTICE_STAGES}")
    keep = lambda lat, X, Y, *a, **k: (X, Y)                      # noqa: E731
    stand_in = {"self": lambda lat, F, *a, **k: F,
                "terrain_points": lambda *a, **k: None, "terrain_vertices": lambda *a, **k: None,
                "edges": keep, "rigid": keep}
    swaps = [(importlib.import_module(LATTICE_SEAMS[s][0]), LATTICE_SEAMS[s][1], stand_in[s])
             for s in off]
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in swaps]

    def fresh():
        L._core.cache_clear()
        jax.clear_caches()

    fresh()
    try:
        for swap in swaps:
            setattr(*swap)
        yield
    finally:
        for mod, name, f in saved:
            setattr(mod, name, f)
        fresh()
