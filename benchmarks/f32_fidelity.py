"""float32 fast mode against float64, measured by the yardsticks of issue 34 (docs/engine.md,
"float32"):

    python benchmarks/f32_fidelity.py --tasks Walker-v0 Carrier-v0 --bodies 8 --steps 100

1. One substep from float64 states: sampled bodies walked `--warm` random-action env steps in
   float64, then one substep in both precisions from that state (the float32 one converted to
   voxels); the relative error of positions, velocities and contact forces (norm over the
   body's points, float32's values back in metres).
2. Rollouts: `--steps` env steps of the same random actions in float64 and float32, and in
   float32 with every action moved by one float32 ulp (float32's own sensitivity); the largest
   point distance to float64 per body, against the largest distance the ulp change makes.

Bodies come from `sample_body` with a fixed seed: never picked. Writes
benchmarks/results/f32_fidelity-<date>.json.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PAPER_TASKS = ("Walker-v0", "BridgeWalker-v0", "BidirectionalWalker-v0", "Carrier-v0",
               "Carrier-v1", "ObstacleTraverser-v1", "Pusher-v0")


def _models(task, bodies, seed):
    import sim
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS
    rng = np.random.default_rng(seed)
    bs = [sample_body(rng) for _ in range(bodies)]
    pos = TASKS[task].robot_pos
    return ([sim.build(task, b, pos) for b in bs],
            [sim.build(task, b, pos, precision="float32") for b in bs], bs)


def _stack(ms):
    import jax
    import jax.numpy as jnp
    return jax.tree.map(lambda *x: jnp.stack(x), *ms)


def _rel(a, b, mask):
    """max over bodies of |a - b| / |b| over the body's real points (norms)."""
    d = np.linalg.norm(np.where(mask[..., None], a - b, 0.0), axis=(1, 2))
    n = np.linalg.norm(np.where(mask[..., None], b, 0.0), axis=(1, 2))
    return [float(x) for x in d / np.maximum(n, 1e-300)]


def substep_errors(task, bodies, warm, seed):
    import jax
    import jax.numpy as jnp

    import sim
    from sim import dynamics as D
    from sim import lattice as L
    from sim import precision as P
    m64, m32, _ = _models(task, bodies, seed)
    b64, b32 = _stack(m64), _stack(m32)
    opts = sim.compiler_options("fast", task)
    step = jax.jit(jax.vmap(sim.step), compiler_options=opts)
    st = jax.vmap(sim.init)(b64)
    rng = np.random.default_rng(seed + 1)
    for _ in range(warm):
        st, _ = step(b64, st, jnp.asarray(rng.uniform(0.6, 1.6, (bodies, b64.action_capacity))))
    act = rng.uniform(0.6, 1.6, (bodies, b64.action_capacity))
    st32 = jax.vmap(lambda s: s)(P.state_to_float32(st))

    def one(m, s, a):
        new, _ = D.substep(m, s, D.actuator_goals(m, a), False)
        return new.pos, new.vel, L.contact_forces(m, s)
    f = jax.jit(jax.vmap(one), compiler_options=opts)
    p64, v64, c64 = (np.asarray(x) for x in f(b64, st, jnp.asarray(act)))
    p32, v32, c32 = (np.asarray(x, np.float64) / P.VOXELS_PER_METRE
                     for x in f(b32, st32, jnp.asarray(act, jnp.float32)))
    mask = np.asarray(b64.point_mask)
    return {"positions": _rel(p32, p64, mask), "velocities": _rel(v32, v64, mask),
            "contact_forces": _rel(c32, c64, mask),
            "contact_force_norm": [float(x) for x in np.linalg.norm(c64, axis=(1, 2))]}


def rollout_divergence(task, bodies, steps, seed):
    import jax
    import jax.numpy as jnp

    import sim
    from sim import precision as P
    m64, m32, _ = _models(task, bodies, seed)
    b64, b32 = _stack(m64), _stack(m32)
    opts = sim.compiler_options("fast", task)
    step = jax.jit(jax.vmap(sim.step), compiler_options=opts)
    rng = np.random.default_rng(seed + 2)
    A = rng.uniform(0.6, 1.6, (steps, bodies, b64.action_capacity)).astype(np.float32)
    A_ulp = np.nextafter(A, np.float32(2.0))
    s64, s32, s32u = jax.vmap(sim.init)(b64), jax.vmap(sim.init)(b32), jax.vmap(sim.init)(b32)
    for t in range(steps):
        s64, _ = step(b64, s64, jnp.asarray(A[t], jnp.float64))
        s32, _ = step(b32, s32, jnp.asarray(A[t]))
        s32u, _ = step(b32, s32u, jnp.asarray(A_ulp[t]))
    mask = np.asarray(b64.point_mask)
    p64 = np.asarray(s64.pos)
    p32 = np.asarray(s32.pos, np.float64) / P.VOXELS_PER_METRE
    p32u = np.asarray(s32u.pos, np.float64) / P.VOXELS_PER_METRE
    dist = lambda a, b: np.max(np.where(mask, np.linalg.norm(a - b, axis=-1), 0.0), axis=1)
    return {"steps": steps, "f32_vs_f64_m": [float(x) for x in dist(p32, p64)],
            "f32_ulp_m": [float(x) for x in dist(p32u, p32)],
            "finite": bool(np.all(np.isfinite(p32[mask])))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    p.add_argument("--bodies", type=int, default=8)
    p.add_argument("--warm", type=int, default=20, help="float64 env steps before the substep")
    p.add_argument("--steps", type=int, default=100, help="env steps of the rollouts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    ns = p.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    res = {"what": "float32 fast mode against float64 (benchmarks/f32_fidelity.py)",
           "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "args": vars(ns), "tasks": {}}
    for task in ns.tasks:
        sub = substep_errors(task, ns.bodies, ns.warm, ns.seed)
        roll = rollout_divergence(task, ns.bodies, ns.steps, ns.seed)
        res["tasks"][task] = {"substep": sub, "rollout": roll}
        ratio = np.asarray(roll["f32_vs_f64_m"]) / np.maximum(roll["f32_ulp_m"], 1e-12)
        print(f"{task}: one substep, max relative error positions "
              f"{max(sub['positions']):.2e}, velocities {max(sub['velocities']):.2e}, contact "
              f"forces {max(sub['contact_forces']):.2e}; {ns.steps} steps: float32 vs float64 "
              f"median {np.median(roll['f32_vs_f64_m']):.2e} m (max "
              f"{max(roll['f32_vs_f64_m']):.2e}), float32 1-ulp median "
              f"{np.median(roll['f32_ulp_m']):.2e} m (max {max(roll['f32_ulp_m']):.2e}), "
              f"ratio median {np.median(ratio):.2f}", flush=True)
    out = Path(ns.out) if ns.out else ROOT / "benchmarks" / "results" / \
        f"f32_fidelity-{dt.datetime.now():%Y%m%d-%H%M%S}.json"
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
