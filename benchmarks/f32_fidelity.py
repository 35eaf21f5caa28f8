"""float32 fast mode against float64 on the paper tasks (issue 34; docs/engine.md, "float32"):

    python benchmarks/f32_fidelity.py --tasks Walker-v0 Carrier-v0 --bodies 8 --steps 100

1. One substep from float64 states (every `--every`-th of `--warm` random-action env steps):
   the relative error of float32's positions, velocities and contact forces, against the
   problem's own sensitivity at float32's precision.
2. Rollouts: `--steps` env steps in float64 and float32, against float32's own divergence when
   every action (and, beside it, every start) moves by one float32 ulp.
3. `--behaviour N`: whole episodes of N sampled bodies under random actions in both
   precisions; their returns' two-sample KS test (1%) and mean difference (2 standard errors).
   `--behaviour-only` skips 1 and 2 (e.g. `--tasks all --behaviour 64 --behaviour-only`: every
   lattice task).

The measurements and their yardsticks are oracle/precision.py's. Bodies come from
`sample_body` with a fixed seed: never picked. Writes
benchmarks/results/f32_fidelity-<date>.json.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np

from common import ROOT  # noqa: E402  (the repository on sys.path)

from oracle import precision as R  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(R.PAPER_TASKS))
    p.add_argument("--bodies", type=int, default=8)
    p.add_argument("--warm", type=int, default=40, help="float64 env steps the substep states "
                   "come from")
    p.add_argument("--every", type=int, default=4, help="a substep from every n-th of them")
    p.add_argument("--steps", type=int, default=100, help="env steps of the rollouts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--behaviour", type=int, default=0, metavar="N",
                   help="also compare episode returns of N sampled bodies (0: no)")
    p.add_argument("--behaviour-only", action="store_true", help="only the returns")
    p.add_argument("--out", default=None)
    ns = p.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    if ns.tasks == ["all"]:
        import sim
        from jaxvox.envs.tasks import TASK_NAMES, TASKS
        ns.tasks = [t for t in TASK_NAMES if sim.on_lattice(TASKS[t].world)]
    res = {"what": "float32 fast mode against float64 (benchmarks/f32_fidelity.py)",
           "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "args": vars(ns), "tasks": {}}
    out = Path(ns.out) if ns.out else ROOT / "benchmarks" / "results" / \
        f"f32_fidelity-{dt.datetime.now():%Y%m%d-%H%M%S}.json"
    for task in ns.tasks:
        res["tasks"][task] = {}
        if ns.behaviour:
            r64, r32 = R.episode_returns(task, ns.behaviour, ns.seed)
            b = R.behaviour(r64, r32)
            res["tasks"][task]["behaviour"] = {**b, "float64": r64.tolist(),
                                               "float32": r32.tolist()}
            print(f"{task}: returns of {ns.behaviour} bodies, float64 mean {b['mean_float64']:.4f}"
                  f", float32 {b['mean_float32']:.4f} (difference {b['mean_diff']:+.4f}, "
                  f"{abs(b['mean_diff']) / max(b['se'], 1e-300):.2f} SE; paired SE "
                  f"{b['se_paired']:.4f}); KS {b['ks']:.3f}, p = {b['ks_p']:.3f}: "
                  f"{'agree' if b['agree'] else 'DIFFER'}", flush=True)
            out.write_text(json.dumps(res, indent=1) + "\n")        # each task as it ends
        if ns.behaviour_only:
            continue
        sub = R.substep_errors(task, ns.bodies, ns.warm, ns.seed, ns.every)
        roll = R.rollout_divergence(task, ns.bodies, ns.steps, ns.seed)
        res["tasks"][task].update(substep=sub, rollout=roll)
        out.write_text(json.dumps(res, indent=1) + "\n")
        ratio = np.asarray(roll["f32_vs_f64_m"]) / np.maximum(roll["f32_ulp_m"], 1e-12)
        q = {k: max(sub[k]) for k in sub if k not in ("step", "contact")}
        res["tasks"][task]["substep_fails"] = R.substep_fails(sub)
        print(f"{task}: one substep from {len(sub['contact'])} states ("
              f"{sum(sub['contact'])} in contact), largest relative error, float32 (yardstick: "
              f"float64 in voxels x 2^29 or on float32's values): positions {q['positions']:.2e} "
              f"({q['yardstick_positions']:.2e}), velocities {q['velocities']:.2e} "
              f"({q['yardstick_velocities']:.2e}), contact forces {q['contact_forces']:.2e} "
              f"({q['yardstick_contact_forces']:.2e}); states over the bound: "
              f"{ {k: len(v) for k, v in res['tasks'][task]['substep_fails'].items()} }", flush=True)
        print(f"{task}: {ns.steps} steps, float32 vs float64 median "
              f"{np.median(roll['f32_vs_f64_m']):.2e} m (max {max(roll['f32_vs_f64_m']):.2e}), "
              f"float32 nudged by one ulp median {np.median(roll['f32_ulp_m']):.2e} m (max "
              f"{max(roll['f32_ulp_m']):.2e}); ratio median {np.median(ratio):.2f}, max "
              f"{max(ratio):.2f}; bodies over the bound: {len(roll['fails'])} of {ns.bodies} (with "
              f"start nudges, max {max(roll['f32_start_ulp_m']):.2e} m: "
              f"{len(roll['fails_any'])})", flush=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
