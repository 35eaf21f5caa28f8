"""The README's Python examples run, in order, as written (exact mode swapped for fast mode,
whose programs compile in seconds: exact mode has its own tests)."""
import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_examples_run():
    code = blocks()
    assert len(code) == 2 and "sim.rollout(" in code[0] and "jaxvox.make(" in code[1]
    ns: dict = {}
    for block in code:
        exec(compile(block.replace('mode="exact"', 'mode="fast"'), str(README), "exec"), ns)
    body, T = ns["body"], len(ns["actions"])
    assert 1 < ns["r"].observations.shape[0] <= T + 1        # jaxvox.rollout's, the last line
    assert np.isfinite(ns["r"].rewards).all()
    assert len(ns["many"]) == 2 and not bool(ns["unstable"])
    assert ns["obs"].shape == (ns["env"].obs_size,)
    assert ns["g"].unwrapped.body.shape == body.shape
    assert ns["vec"].num_envs == 64
