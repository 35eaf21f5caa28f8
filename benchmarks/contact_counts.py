"""How many contact records of each kind fast mode's lattice engine finds per env.

    python benchmarks/contact_counts.py                     # Walker-v0, 64 bodies, 45 steps
    python benchmarks/contact_counts.py --task ObstacleTraverser-v1 --steps 90
    python benchmarks/contact_counts.py --task BridgeWalker-v0 --batch 1024

Rolls a batch of sampled bodies forward with random actions and, every third env step,
counts the candidate records of the robot-point-in-terrain-cell and terrain-vertex-in-robot-cell
kinds (the numbers the engine's record passes work through: `K_RECORDS` per env in the
accelerator shape's first pass). Prints the mean,
99th percentile and largest count per env, the batch's largest on average, and how often an
env (and a batch) has more than `K_RECORDS`: how often the accelerator shape's gated passes run.
Self contact is counted for the robot's group (a world with pieces has window records too).
"""
from __future__ import annotations

import argparse
import sys

import common  # noqa: E402,F401  (puts the repository on sys.path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=45)
    a = p.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import sim
    from sim import lattice as L
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS

    rng = np.random.default_rng(0)
    B = a.batch
    models = [sim.build(a.task, sample_body(rng), TASKS[a.task].robot_pos) for _ in range(B)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *models)
    lat = jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), batch.lattice)   # batch on the minor axis
    H, W = lat.sel.shape[1:3]
    blk = np.asarray(models[0].lattice.block_point)          # the points the engine moves

    @jax.jit
    def counts(state):
        to_lat = lambda A: jnp.where(lat.slot_mask, jnp.take_along_axis(A.T, lat.point_of_slot, 0), 0.0)
        X, Y = to_lat(state.pos[:, blk, 0]), to_lat(state.pos[:, blk, 1])
        has_main = (lat.point_code >> 8) != 0
        mask_p, _ = L._terrain_point_candidates(lat, X, Y, has_main)
        box = L._boxes(L._cell_corners(lat, X, H, W), L._cell_corners(lat, Y, H, W))
        surf = lat.surface.reshape(H * W, -1)
        mask_v, _, _ = L._terrain_vertex_candidates(lat, *box, surf, H, W)
        mask_a = L._self_hits(lat, X, Y, box, surf, has_main)
        return mask_p.sum(0), mask_v.sum(0), mask_a.sum((0, 1))

    step = jax.jit(jax.vmap(sim.step))
    st = jax.vmap(sim.init)(batch)
    key = jax.random.key(0)
    rec = {"robot point in terrain cell": [], "terrain vertex in robot cell": [],
           "robot group self contact (box test)": []}
    for t in range(a.steps):
        key, k = jax.random.split(key)
        st, _ = step(batch, st, jax.random.uniform(k, (B, batch.action_capacity), minval=0.6,
                                                   maxval=1.6))
        if t % 3 == 0:
            for v, c in zip(rec.values(), counts(st)):
                v.append(np.asarray(c))
    for name, v in rec.items():
        v = np.stack(v)
        print(f"{a.task} {name}: mean {v.mean():.2f} per env, p99 {np.percentile(v, 99):.0f}, "
              f"max {v.max()}, the batch's largest {v.max(1).mean():.2f} on average; "
              f"above K_RECORDS = {L.K_RECORDS}: {100 * np.mean(v > L.K_RECORDS):.3f} % of envs, "
              f"{100 * np.mean(v.max(1) > L.K_RECORDS):.1f} % of states of the batch")
    return 0


if __name__ == "__main__":
    sys.exit(main())
