"""float32 fast mode (sim.precision; docs/engine.md, "float32"): it runs without x64, its
compiled program holds no float64 instruction in either lattice shape (the accelerator shape
in a fresh process without x64, the CPU shape in this one, with x64), and it stays within
float32's own sensitivity of float64 (oracle/precision.py has the yardsticks).

Bodies are sampled with a fixed seed, never picked. CI measures Walker-v0 (terrain only);
`benchmarks/f32_fidelity.py` measures the 7 paper tasks (`--behaviour`: all 32's returns).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sim
from sim import precision as P
from oracle import precision as R

ROOT = Path(__file__).resolve().parents[2]
TASK = "Walker-v0"

# a fresh process with x64 off (JAX's default): build, compile, read the program, step
_NO_X64 = r"""
import json, sys
import numpy as np
import jax, jax.numpy as jnp
assert not jax.config.jax_enable_x64
from sim import xla_cache; xla_cache.enable()   # the suite's cache (tests/conftest.py)
import sim
from jaxvox.codesign.structure import sample_body
from jaxvox.envs.tasks import TASKS
task = sys.argv[1]
rng = np.random.default_rng(3)
ms = [sim.build(task, sample_body(rng), TASKS[task].robot_pos, precision="float32")
      for _ in range(2)]
try:
    sim.build(task, sample_body(rng), TASKS[task].robot_pos)
    f64_error = None
except sim.X64Error as e:
    f64_error = type(e).__name__
b = jax.tree.map(lambda *x: jnp.stack(x), *ms)
s = jax.vmap(sim.init)(b)
a = jnp.full((2, b.action_capacity), 1.3)
step = jax.jit(jax.vmap(sim.step))
text = step.lower(b, s, a).compile().as_text()
for t in range(5):
    s, bad = step(b, s, a + 0.1 * (t % 2))
pos = np.asarray(s.pos)
mask = np.asarray(b.point_mask)
dtypes = sorted({str(x.dtype) for x in jax.tree.leaves(s)} | {str(x.dtype) for x in jax.tree.leaves(b)})
print(json.dumps({"f64_ops": text.count("f64"), "dtypes": dtypes, "pos": pos[mask].tolist(),
                  "finite": bool(np.isfinite(pos[mask]).all()), "bad": np.asarray(bad).tolist(),
                  "f64_error": f64_error}))
"""


@pytest.fixture(scope="module")
def no_x64_run():
    """The accelerator shape's float32 run (what a GPU or TPU compiles) in a fresh process
    without x64; the CPU shape's program is read in-process (test_rollouts_...)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    env["JAXVOX_LATTICE_SHAPE"] = "accelerator"
    r = subprocess.run([sys.executable, "-c", _NO_X64, TASK], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_float32_runs_without_x64_and_holds_no_float64(no_x64_run):
    r = no_x64_run
    assert r["f64_ops"] == 0
    assert set(r["dtypes"]) <= {"float32", "int32", "bool"}, r["dtypes"]
    assert r["finite"] and not any(r["bad"])
    assert r["f64_error"] == "X64Error"        # float64 still asks for x64, as before


def test_float32_build_errors():
    body = np.array([[3, 3, 3], [3, 0, 3], [3, 0, 3]])
    with pytest.raises(P.PrecisionError, match="precision must be one of"):
        sim.build("Walker-v0", body, (1, 1), precision="float16")
    with pytest.raises(P.PrecisionError, match="off the lattice"):
        sim.build("Catcher-v0", body, (1, 1), precision="float32")
    m = sim.build("Walker-v0", body, (1, 1), precision="float32")
    with pytest.raises(ValueError, match="exact mode computes in float64"):
        sim.step(m, sim.init(m), jnp.ones(m.action_capacity), mode="exact")
    assert P.of(m) == "float32" and P.length_scale(m) == P.VOXELS_PER_METRE
    m64 = sim.build("Walker-v0", body, (1, 1))
    # lengths in voxels: the float32 model's start is the float64 one x 10, rounded once
    np.testing.assert_array_equal(np.asarray(m.pos0),
                                  (np.asarray(m64.pos0) * 10).astype(np.float32))


@pytest.fixture(scope="module")
def substeps():
    return R.substep_errors(TASK, bodies=4, warm=24, seed=0, every=4)


@pytest.mark.xdist_group("float32-fidelity")
def test_one_substep_within_float32_level(substeps):
    """From 24 float64 states of 4 sampled bodies (some in ground contact), one float32 substep
    stays within max(1e-5, 10 x the problem's sensitivity at float32's precision) in positions,
    velocities and contact forces."""
    assert sum(substeps["contact"]) >= 4
    fails = R.substep_fails(substeps)
    for k, idx in fails.items():
        detail = [(substeps["step"][i], substeps[k][i], substeps["yardstick_" + k][i])
                  for i in idx]
        assert not idx, f"{k}: (step, error, yardstick) {detail}"
    # away from the boundary decisions float32 is at its level in absolute terms, too
    arith = np.asarray(substeps["rounding_positions"]) < 1e-6
    assert np.asarray(substeps["positions"])[arith].max() <= 1e-6


@pytest.mark.xdist_group("float32-fidelity")
def test_rollouts_within_float32_chaos(substeps):
    """50 env steps of 4 sampled bodies: float32 leaves float64 by no more than 10 x what one
    float32 ulp of the actions or of the start moves float32 itself."""
    r = R.rollout_divergence(TASK, bodies=4, steps=50, seed=0)
    # the program just run, read: with x64 on (this process) it holds no float64 instruction
    m32 = R.stack(R.models(TASK, 4, 0)[1])
    s32 = jax.vmap(sim.init)(m32)
    text = R.programs(TASK)[0].lower(m32, s32, jnp.ones((4, m32.action_capacity), jnp.float32)) \
        .compile().as_text()
    assert text.count("f64") == 0
    print("float32 vs float64 (m):", r["f32_vs_f64_m"], "action-nudged:", r["f32_ulp_m"],
          "start-nudged:", r["f32_start_ulp_m"], "over the action bound:", r["fails"])
    assert r["finite"]
    assert not r["fails_any"], r


@pytest.mark.xdist_group("float32-behaviour")
def test_episode_returns_agree():
    """64 sampled bodies under random actions, whole episodes: float32's returns are drawn from
    float64's distribution (two-sample KS at 1%) and their mean is within 2 standard errors."""
    r64, r32 = R.episode_returns(TASK, 64, seed=0)
    b = R.behaviour(r64, r32)
    print(b)
    assert np.all(np.isfinite(r32))
    assert b["agree"], b
