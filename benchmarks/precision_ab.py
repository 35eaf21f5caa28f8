"""float64 against float32 fast mode, the whole env step and springs + RK4 alone, A/B in one
process (issue 34):

    python benchmarks/precision_ab.py --task Walker-v0 --batch 256

One device, sampled bodies (seed 0) warmed up 10 env steps; for each precision the lattice
engine's 30 substeps (`sim.lattice.advance`) as they are ("full") and with the contacts and
both projections off ("springs_rk4"), compiled with the task's options. The four programs run
in turn, round after round (`--rounds`, 3 calls each); each row is the median ms per env step.
Writes benchmarks/results/precision_ab-<task>-B<batch>-<stamp>.json.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import common  # noqa: E402  (the repository on sys.path)
VARIANTS = {"full": (), "springs_rk4": common.LATTICE_STAGES}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--rounds", type=int, default=7)
    ns = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    import sim
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS
    from sim import constants as C
    from sim import dynamics as D
    from sim import lattice as L
    rng = np.random.default_rng(0)
    bodies = [sample_body(rng) for _ in range(ns.batch)]
    opts = sim.compiler_options("fast", ns.task)
    progs = {}
    for prec in ("float64", "float32"):
        ms = [sim.build(ns.task, b, TASKS[ns.task].robot_pos, precision=prec) for b in bodies]
        m = jax.tree.map(lambda *x: jnp.stack(x), *ms)
        st = jax.vmap(sim.init)(m)
        a = jnp.full((ns.batch, m.action_capacity), 1.2, m.pos0.dtype)
        step = jax.jit(jax.vmap(sim.step), compiler_options=opts)
        for t in range(10):
            st, _ = step(m, st, a * (1 + 0.1 * (t % 3)))
        goals = jax.vmap(D.actuator_goals)(m, a)
        for name, off in VARIANTS.items():
            with common.lattice_without(off):        # the stages off, compiled ahead of time
                f = jax.jit(jax.vmap(lambda mm, ss, gg: L.advance(mm, ss, gg, C.SUBSTEPS)[0]),
                            compiler_options=opts).lower(m, st, goals).compile()
            jax.block_until_ready(f(m, st, goals))
            progs[(prec, name)] = (f, m, st, goals)
    times = {k: [] for k in progs}
    for _ in range(ns.rounds):
        for k, (f, m, st, g) in progs.items():
            t = time.perf_counter()
            for _ in range(3):
                jax.block_until_ready(f(m, st, g))
            times[k].append((time.perf_counter() - t) / 3 * 1000)
    out = {"task": ns.task, "batch": ns.batch, "rounds": ns.rounds, "device": str(jax.devices()[0]),
           "jax_version": jax.__version__, "loadavg": os.getloadavg(),
           "date": time.strftime("%Y-%m-%d %H:%M:%S"), "ms_per_env_step": {}}
    for name in VARIANTS:
        a, b = np.median(times[("float64", name)]), np.median(times[("float32", name)])
        out["ms_per_env_step"][name] = {"float64": a, "float32": b, "speedup": a / b}
        print(f"{ns.task} B={ns.batch} {name:12s} float64 {a:8.2f} ms  float32 {b:8.2f} ms  "
              f"float32 speed-up {a / b:.2f}x", flush=True)
    common.write_result(out, f"precision_ab-{ns.task}-B{ns.batch}-{common.stamp()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
