"""Same-process A/B of fast mode on one world: the lattice engine against the earlier path,
or against itself with its contact tests over the whole lattice.

    python benchmarks/path_ab.py --task Carrier-v0            # B = 64, medians of 7
    python benchmarks/path_ab.py --task Pusher-v0 --batch 256
    python benchmarks/path_ab.py --task Carrier-v0 --versus whole

Builds a batch of sampled bodies (seeded), walks it 10 random-action env steps into a contact
state, then compiles one env step (`sim.step`, vmapped) of the same batch twice: as built (the
lattice engine, `sim.compiler_options("fast", task)`) and either built with
`fast_engine="earlier"` (`--versus earlier`: the earlier fast path, XLA's default options)
or with `whole` below (`--versus whole`: contact tests over every slot and voxel, the same
options), and times them interleaved. Prints compile times, the largest position difference after the step, and the
median time per batched env step. Only ratios mean anything on a shared machine.
"""
from __future__ import annotations

import argparse
import time

import common  # noqa: E402,F401  (puts the repository on sys.path)


def whole(lat):
    """`lat` with its contact tests over the whole lattice (every slot and voxel), as before
    `contact_slots`, `contact_cells` and `robot_cells` existed: the same forces, for A/B
    timing (`--versus whole`). Batched or not; not for a world with
    pieces (their own test group would then count twice)."""
    if lat.piece_slots is not None:
        raise ValueError("whole(): the world has pieces (an object with pinned and free points)")
    import jax.numpy as jnp

    cs = lat.corner_slot                                       # (..., 4, HW)
    S = lat.slot_mask.shape[-1]
    hit = cs[..., :, None, :] == jnp.arange(S, dtype=cs.dtype)[:, None]   # (..., 4, S, HW)
    return lat.replace(not_corner=~jnp.any(hit, axis=-3), contact_slots=None,
                       contact_cells=None, robot_cells=None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="Carrier-v0")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--reps", type=int, default=7)
    p.add_argument("--versus", choices=("earlier", "whole"), default="earlier")
    a = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import sim
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS

    sim.enable_x64()
    task, B = TASKS[a.task], a.batch
    if not sim.on_lattice(task.world):
        raise SystemExit(f"{a.task} is not on the lattice engine")
    rng = np.random.default_rng(0)
    bodies = [sample_body(rng) for _ in range(min(B, 32))]
    stack = lambda ms: jax.tree.map(lambda *x: jnp.stack(x), *[ms[i % len(ms)] for i in range(B)])  # noqa: E731
    fast = dict(modes=("fast",))
    batch = stack([sim.build(task.world, b, task.robot_pos, **fast) for b in bodies])
    earlier = stack([sim.build(task.world, b, task.robot_pos, fast_engine="earlier", **fast)
                     for b in bodies])
    step = lambda opts: jax.jit(jax.vmap(sim.step), compiler_options=opts)   # noqa: E731
    warm = step(None)
    st = jax.vmap(sim.init)(batch)
    key = jax.random.key(0)
    for _ in range(10):
        key, k = jax.random.split(key)
        st, _ = warm(earlier, st, jax.random.uniform(k, (B, batch.action_capacity),
                                                     minval=0.6, maxval=1.6))
    act = jax.random.uniform(key, (B, batch.action_capacity), minval=0.6, maxval=1.6)
    progs = {}
    lat_opts = sim.compiler_options("fast", task.world)
    base = (("earlier path", earlier, None) if a.versus == "earlier"
            else ("whole lattice", batch.replace(lattice=whole(batch.lattice)), lat_opts))
    for name, m, opts in (base, ("lattice", batch, lat_opts)):
        t = time.perf_counter()
        progs[name] = (step(opts).lower(m, st, act).compile(), m)
        print(f"{name}: lower + compile {time.perf_counter() - t:.1f} s", flush=True)
    out = {n: jax.block_until_ready(f(m, st, act)) for n, (f, m) in progs.items()}
    d = np.abs(np.asarray(out["lattice"][0].pos) - np.asarray(out[base[0]][0].pos)).max()
    print(f"largest position difference after one env step: {d:.3g} m")
    times = {n: [] for n in progs}
    for _ in range(a.reps):
        for n, (f, m) in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(f(m, st, act))
            times[n].append(time.perf_counter() - t)
    med = {n: float(np.median(v)) * 1e3 for n, v in times.items()}
    for n, v in med.items():
        print(f"{n}: median {v:.1f} ms per batched env step (B = {B})")
    print(f"speed-up {med[base[0]] / med['lattice']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
