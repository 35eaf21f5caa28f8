"""What the benchmark scripts share: the repository on sys.path, where results go, how they
are written.

Every script here runs as `python benchmarks/NAME.py`. Python puts benchmarks/ first on
sys.path, so `import common` finds this module; importing it makes the repository's packages
importable from a checkout (sim, jaxvox, and tests.reference, which runs evogym 2.0.0 side by
side). It imports nothing heavy, so a script can still configure JAX (device count, x64)
before importing it.
"""
from __future__ import annotations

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
