"""How much a trained robot's fitness owes to last bits: its evaluation episode from starts
moved by one ulp.

    python benchmarks/fitness_noise.py --run benchmarks/results/codesign/carrier-ga-cpu/Carrier-v0-lamarck-s0

For the `--robots` fittest trained robots of a run folder: the fitness recorded in training,
and the return of the same deterministic evaluation episode (`ppo.evaluate`, the saved
controller and observation statistics, training's batched program) from `--nudges` starts in
which every movable point's initial coordinates move by one float64 ulp, up or down at random
(seeded). The spread of those returns is the fitness's noise from the task's chaos: a
difference between two robots (or two arms' best robots) below it is not one the evaluation
can tell. Writes benchmarks/results/fitness_noise-STAMP.json.
"""
from __future__ import annotations

import argparse

import common


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True)
    p.add_argument("--robots", type=int, default=8)
    p.add_argument("--nudges", type=int, default=8)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)

    import functools
    from pathlib import Path

    import jax
    import jax.numpy as jnp
    import numpy as np

    import sim
    from jaxvox.codesign import runfolder as rf
    from jaxvox.codesign.config import EvolveConfig
    from jaxvox.codesign.trainer import controller_templates
    from jaxvox.report import load_robots, ranked
    from jaxvox.rl import policy as pol
    from jaxvox.rl import ppo
    from oracle.fidelity import nudge_start

    sim.enable_x64()
    run = Path(a.run)
    cfg = EvolveConfig.from_json(rf.read_json(run / rf.CONFIG), run / rf.CONFIG)
    if cfg.precision != "float64":
        raise SystemExit("one float64 ulp: a float64 run only")
    su = ppo.setup(cfg.ppo_config())
    ev = jax.jit(jax.vmap(functools.partial(ppo.evaluate, su)),
                 compiler_options=su.compiler_options)
    _, _, info = load_robots(run)
    out = {"run": str(run), "nudges": a.nudges, "time": common.stamp(), "robots": []}
    key = jax.random.key(0)
    for g, s in ranked(info)[:a.robots]:
        fit, body = info[(g, s)]["fitness"], np.asarray(info[(g, s)]["body"], np.int64)
        params, stats = rf.load_controller(run, g, s, *controller_templates(cfg, body))
        ep = su.eval_env.params(body)
        eps = [ep] + [ep.replace(model=nudge_start(ep.model, k)) for k in range(a.nudges)]
        stack = lambda *xs: jnp.stack(xs)  # noqa: E731
        B = len(eps)
        args = [jax.tree.map(lambda x: jnp.stack([x] * B), t)
                for t in (params, stats)] + [jax.tree.map(stack, *eps),
                                             jax.tree.map(lambda x: jnp.stack([x] * B),
                                                          pol.body_layout(su.eval_env, body))]
        rets = np.asarray(ev(*args, jnp.stack([key] * B)))
        row = {"gen": g, "id": s, "fitness": fit, "unnudged": float(rets[0]),
               "nudged": rets[1:].tolist(), "nudged_std": float(rets[1:].std(ddof=1)),
               "nudged_min": float(rets[1:].min()), "nudged_max": float(rets[1:].max())}
        out["robots"].append(row)
        print(f"gen {g} id {s}: fitness {fit:.4f}, again {rets[0]:.4f}; one-ulp starts: mean "
              f"{rets[1:].mean():.4f}, sd {row['nudged_std']:.4f}, range "
              f"[{row['nudged_min']:.4f}, {row['nudged_max']:.4f}]", flush=True)
    sds = [r["nudged_std"] for r in out["robots"]]
    out["median_sd"] = float(np.median(sds))
    print(f"median sd of a robot's return over one-ulp starts: {out['median_sd']:.4f}")
    common.write_result(out, f"fitness_noise-{out['time']}", a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
