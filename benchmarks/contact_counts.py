"""How many contact records of each kind fast mode's lattice engine finds per env.

    python benchmarks/contact_counts.py                     # Walker-v0, 64 bodies, 45 steps
    python benchmarks/contact_counts.py --task ObstacleTraverser-v1 --steps 90
    python benchmarks/contact_counts.py --task BridgeWalker-v0 --batch 1024
    python benchmarks/contact_counts.py --task Carrier-v0 --reset-substeps 40   # after a reset

Rolls a batch of sampled bodies forward with random actions and, every third env step,
counts the candidate records of the robot-point-in-terrain-cell and terrain-vertex-in-robot-cell
kinds (the numbers the engine's record passes work through: `K_RECORDS` per env in the
accelerator shape's first pass). Prints the mean,
99th percentile and largest count per env, the batch's largest on average, and how often an
env (and a batch) has more than `K_RECORDS`: how often the accelerator shape's gated passes run.
Self contact is counted for the robot's group (a world with pieces has window records too).

    python benchmarks/contact_counts.py --run benchmarks/results/codesign/carrier-ga-cpu/Carrier-v0-lamarck-s0

With `--run`, the states are those of PPO-trained robots instead: the `--robots` fittest
trained robots of the run folder, each replayed in its evaluation episode (as `best.gif`:
`jaxvox.viz.replay.robot_episode`), counted every third env step; the figures are then per
state of a trained robot, and "of a batch of B" is 1 - (1 - p)^B for the per-state rate p
(the robots of a PPO batch taken as independent). It also sizes the first pass: for each width
K of `--sizes`, the share of states above K and how often a batch of 64, 4096 or 65536 such
robots would open a gated pass (where no state is above K, the rule of three's 95 % bound:
these few robots cannot show rarer events); the counts go to results/contact_counts-*.json.
"""
from __future__ import annotations

import argparse
import sys

import common  # noqa: E402  (puts the repository on sys.path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=45)
    p.add_argument("--run", default=None, help="a run folder: count on its trained robots")
    p.add_argument("--robots", type=int, default=8, help="with --run: its fittest robots")
    p.add_argument("--batch-of", type=int, default=64, help="with --run: B of the batch rate")
    p.add_argument("--reset-substeps", type=int, default=0, metavar="N",
                   help="count at each of the first N substeps after the reset instead "
                        "(sampled bodies, the actuators at rest)")
    p.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8, 12, 16],
                   help="with --run: first-pass widths K to size (`K_RECORDS` candidates)")
    a = p.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import sim
    from sim import lattice_narrow as LN
    from sim import lattice_self as LS
    from sim import lattice_terrain as LT
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS

    @jax.jit
    def counts(lat, blk, pos):
        """Records of each kind per env: `lat` (batch on the minor axis), pos (B, N, 2)."""
        H, W = lat.sel.shape[1:3]
        to_lat = lambda A: jnp.where(lat.slot_mask, jnp.take_along_axis(A.T, lat.point_of_slot, 0), 0.0)  # noqa: E731
        X, Y = to_lat(pos[:, blk, 0]), to_lat(pos[:, blk, 1])
        has_main = (lat.point_code >> 8) != 0
        mask_p, _ = LT._terrain_point_candidates(lat, X, Y, has_main)
        box = LS._boxes(LS._cell_corners(lat, X, H, W), LS._cell_corners(lat, Y, H, W))
        surf = lat.surface.reshape(H * W, -1)
        mask_v, _, _ = LT._terrain_vertex_candidates(lat, *box, surf, H, W)
        mask_a = LS._self_hits(lat, X, Y, box, surf, has_main)
        return mask_p.sum(0), mask_v.sum(0), mask_a.sum((0, 1))

    minor = lambda batch: jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), batch.lattice)  # noqa: E731
    stack = lambda ms: jax.tree.map(lambda *x: jnp.stack(x), *ms)  # noqa: E731
    rec = {"robot point in terrain cell": [], "terrain vertex in robot cell": [],
           "robot group self contact (box test)": []}
    if a.run is not None:
        return _trained(a, rec, counts, minor, stack, LN.K_RECORDS)
    rng = np.random.default_rng(0)
    B = a.batch
    models = [sim.build(a.task, sample_body(rng), TASKS[a.task].robot_pos, modes=("fast",))
              for _ in range(B)]
    batch = stack(models)
    lat = minor(batch)                                       # batch on the minor axis
    blk = models[0].lattice.block_point                      # the points the engine moves
    step = jax.jit(jax.vmap(sim.step), compiler_options=sim.compiler_options("fast", a.task))
    st = jax.vmap(sim.init)(batch)
    if a.reset_substeps:
        return _after_reset(a, batch, st, lat, blk, counts, rec, LN.K_RECORDS)
    key = jax.random.key(0)
    for t in range(a.steps):
        key, k = jax.random.split(key)
        st, _ = step(batch, st, jax.random.uniform(k, (B, batch.action_capacity), minval=0.6,
                                                   maxval=1.6))
        if t % 3 == 0:
            for v, c in zip(rec.values(), counts(lat, blk, st.pos)):
                v.append(np.asarray(c))
    for name, v in rec.items():
        v = np.stack(v)
        print(f"{a.task} {name}: mean {v.mean():.2f} per env, p99 {np.percentile(v, 99):.0f}, "
              f"max {v.max()}, the batch's largest {v.max(1).mean():.2f} on average; "
              f"above K_RECORDS = {LN.K_RECORDS}: {100 * np.mean(v > LN.K_RECORDS):.3f} % of envs, "
              f"{100 * np.mean(v.max(1) > LN.K_RECORDS):.1f} % of states of the batch")
    return 0


def _after_reset(a, batch, st, lat, blk, counts, rec, K):
    """The counts at each of the first substeps after the reset (actuators at rest)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import sim

    goals = jax.vmap(sim.actuator_goals)(batch, jnp.ones((a.batch, batch.action_capacity)))
    sub = jax.jit(jax.vmap(lambda m, s, g: sim.substep(m, s, g, False)[0]),
                  compiler_options=sim.compiler_options("fast", a.task))
    for _ in range(a.reset_substeps):
        for v, c in zip(rec.values(), counts(lat, blk, st.pos)):
            v.append(np.asarray(c))
        st = sub(batch, st, goals)
    for name, v in rec.items():
        v = np.stack(v)                                       # (substeps, B)
        above = np.mean(v > K, axis=1)
        last = int(np.nonzero(above)[0].max()) if above.any() else None
        print(f"{a.task} {name}, the first {a.reset_substeps} substeps after the reset of "
              f"{a.batch} sampled bodies: max per substep {v.max(1).tolist()}; envs above "
              f"K_RECORDS = {K}: {[round(100 * float(x), 1) for x in above]} %; last substep "
              f"above: {last}")
    return 0


def _trained(a, rec, counts, minor, stack, K):
    """The counts over the evaluation episodes of a run's fittest trained robots."""
    from pathlib import Path

    import jax.numpy as jnp
    import numpy as np

    import sim
    from jaxvox.envs.tasks import TASKS
    from jaxvox.report import load_robots, ranked
    from jaxvox.viz import replay

    run = Path(a.run)
    _, _, info = load_robots(run)
    robots = ranked(info)[:a.robots]
    per_robot = {n: [] for n in rec}
    at_start = {n: [] for n in rec}                           # the state before the first step
    for g, slot in robots:
        f = info[(g, slot)]["fitness"]
        pos, ret, task, body = replay.robot_episode(run, g, slot)
        m = sim.build(task, body, TASKS[task].robot_pos, modes=("fast",))
        pos = pos[::3]                                        # every third env step
        lat = minor(stack([m] * len(pos)))                    # one env per recorded state
        out = counts(lat, m.lattice.block_point, jnp.asarray(pos))
        for (n, v), c in zip(rec.items(), out):
            v.append(np.asarray(c))
            per_robot[n].append(float(np.mean(np.asarray(c) > K)))
            at_start[n].append(int(np.asarray(c)[0]))
        print(f"gen {g} id {slot}: fitness {f:.3f}, replayed return {ret:.3f}, "
              f"{len(pos)} states", flush=True)
    for name, v in rec.items():
        v = np.concatenate(v)
        p = float(np.mean(v > K))
        print(f"{run.name} {name}: mean {v.mean():.2f} per state, p99 {np.percentile(v, 99):.0f}, "
              f"max {v.max()}; above K_RECORDS = {K}: {100 * p:.3f} % of the states of "
              f"{len(robots)} trained robots (per robot: "
              f"{', '.join(f'{100 * q:.1f}' for q in per_robot[name])} %), so in "
              f"{100 * (1 - (1 - p) ** a.batch_of):.1f} % of a batch of {a.batch_of}'s states")
        later = np.concatenate([c[1:] for c in rec[name]])         # rec: per robot
        print(f"  at the episodes' start (the reset state): {at_start[name]}; after it: max "
              f"{later.max()}, above {K} in {int(np.sum(later > K))} of {len(later)} states")
    sizing = {}
    for name, v in rec.items():
        v = np.concatenate(v)
        sizing[name] = {"histogram": np.bincount(v).tolist(), "widths": {}}
        for k in a.sizes:
            n_above = int(np.sum(v > k))
            # none seen: the rate is only bounded, by the rule of three (95 %: 3 / states)
            q = n_above / len(v) if n_above else 3.0 / len(v)
            batch = {B: 1 - (1 - q) ** B for B in (64, 4096, 65536)}
            sizing[name]["widths"][k] = {"above": n_above, "states": len(v),
                                         "rate_or_bound": q, "batch_opens": batch}
            bound = "" if n_above else " at most (none seen: 95 % bound)"
            print(f"  {name}, first pass of {k}: above it in {n_above} of {len(v)} states; a "
                  f"batch opens a gated pass{bound} in " + ", ".join(
                      f"{100 * b:.1f} % (B = {B})" for B, b in batch.items()))
    common.write_result({"benchmark": "contact_counts", "run": str(run), "robots":
                         [list(r) for r in robots], "K_RECORDS": K, "sizing": sizing,
                         "at_start": at_start},
                        f"contact_counts-{run.name}-{common.stamp()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
