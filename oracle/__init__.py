"""evogym 2.0.0 side by side, what the tests and the benchmarks check jaxvox against: the
recorder (`recorder`, which runs `record_evogym.py` in evogym's own Python 3.10 venv,
`evogym_venv`), the fidelity cases and yardsticks (`cases`, `fidelity`, `precision`) and the
golden trajectories of `python -m sim check` (`make_golden`). Not part of the installed
packages: the project's own code never imports evogym, and neither does this package outside
the recorder's subprocess."""
