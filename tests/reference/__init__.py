"""What the tests share with the benchmarks: evogym 2.0.0 run side by side (recorder,
evogym_venv), the fidelity and precision yardsticks, and `benchmark`, which loads a script of
benchmarks/ as a module."""
import importlib.util
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def benchmark(name: str):
    """benchmarks/NAME.py as a module (its shared `common` importable, as when it runs)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.append(str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", BENCHMARKS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
