"""What a float32 fast mode would gain and cost: the lattice engine run on float32 copies of a
batch, against float64, in one process.

    python benchmarks/f32_probe.py --task BridgeWalker-v0 --batch 40        # speed
    python benchmarks/f32_probe.py --task Walker-v0 --batch 16 --drift 100  # and divergence

The engine has no float32 mode: the probe builds float64 models, casts every float64 leaf to
float32 (int64 to int32), switches JAX to 32-bit and traces the same engine again, so the
float32 program is the engine as it is, in single precision (no part of it was tuned for
that). Speed: one env step of the batch (`sim.lattice.advance`, 30 substeps), both programs
timed interleaved from the same warmed state (`lattice_ab.warm_batch`). `--drift T`: T env
steps of sampled bodies under the same random actions in float32, in float64, and in float64
with every action moved by one ulp (evogym's own sensitivity, the yardstick of
docs/engine.md); prints the largest point distance per body and the robots' centre-of-mass
x after T steps. Answers issue 16's optional float32 variant: measured, not built.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

import common  # noqa: E402,F401  (puts the repository on sys.path)


def _to32(tree):
    import jax

    def cast(x):
        if not hasattr(x, "dtype"):
            return x
        x = np.asarray(x)
        if x.dtype == np.float64:
            return x.astype(np.float32)
        if x.dtype == np.int64:
            return x.astype(np.int32)
        return x
    return jax.tree.map(cast, tree)


def speed(task: str, B: int, repeats: int) -> dict:
    import jax

    from lattice_ab import warm_batch
    from sim import constants as C
    from sim import lattice as L
    batch, st, goals, opts = warm_batch(task, B)
    args64 = (batch, st, goals)        # device arrays: they stay float64 in 32-bit mode
    args32 = _to32(args64)
    progs = {}
    for name, args in (("float64", args64), ("float32", args32)):
        jax.config.update("jax_enable_x64", name == "float64")
        f = jax.jit(jax.vmap(lambda m, s, g: L.advance(m, s, g, C.SUBSTEPS)[0]),
                    compiler_options=opts)
        progs[name] = (f.lower(*args).compile(), args)
        jax.block_until_ready(progs[name][0](*args))
    times = {k: [] for k in progs}
    for _ in range(repeats):
        for k, (c, args) in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(c(*args))
            times[k].append(time.perf_counter() - t)
    jax.config.update("jax_enable_x64", True)
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k, m in med.items():
        print(f"{task} B={B} {k}: {m * 1e3:.1f} ms per batched env step")
    print(f"float32 speed-up: {med['float64'] / med['float32']:.2f}x")
    return med


def drift(task: str, B: int, T: int) -> None:
    import jax

    import sim
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS
    rng = np.random.default_rng(1)
    models = [sim.build(task, sample_body(rng), TASKS[task].robot_pos) for _ in range(B)]
    batch = jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *models)
    st = jax.tree.map(np.asarray, jax.vmap(sim.init)(batch))
    acts = rng.uniform(0.6, 1.6, (T, B, models[0].action_capacity))
    ulp = np.nextafter(acts, acts + rng.choice([-1.0, 1.0], acts.shape))
    opts = sim.compiler_options("fast", task)

    def roll(batch, st, acts):
        step = jax.jit(jax.vmap(lambda m, s, a: sim.step(m, s, a, mode="fast")),
                       compiler_options=opts)
        out = []
        for t in range(T):
            st, _ = step(batch, st, acts[t])
            out.append(np.asarray(st.pos, np.float64))
        return np.stack(out)

    p64, pu = roll(batch, st, acts), roll(batch, st, ulp)
    jax.config.update("jax_enable_x64", False)
    p32 = roll(*_to32((batch, st)), acts.astype(np.float32))
    jax.config.update("jax_enable_x64", True)
    real = np.asarray(batch.point_mask)[None, :, :, None]
    nr = np.asarray(batch.n_robot_points)
    for name, p in (("one ulp of the actions, float64", pu), ("float32", p32)):
        d = (np.abs(p - p64) * real).reshape(T, B, -1).max(-1)
        print(f"{name}: largest |dpos| (m) per body, median / max over {B} bodies, after "
              + ", ".join(f"{t} steps {np.median(d[t - 1]):.2e} / {d[t - 1].max():.2e}"
                          for t in sorted({1, min(10, T), T})))
    com = lambda p: np.array([p[-1, b, :nr[b], 0].mean() for b in range(B)])  # noqa: E731
    start = np.array([p64[0, b, :nr[b], 0].mean() for b in range(B)])
    print(f"robot centre-of-mass x moved (float64, m): median {np.median(np.abs(com(p64) - start)):.3f}")
    print(f"float32 - float64 centre-of-mass x after {T} steps (m): median "
          f"{np.median(np.abs(com(p32) - com(p64))):.3f}, max {np.abs(com(p32) - com(p64)).max():.3f}")
    print(f"one ulp - float64 centre-of-mass x after {T} steps (m): max "
          f"{np.abs(com(pu) - com(p64)).max():.2e}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="BridgeWalker-v0")
    p.add_argument("--batch", type=int, default=40)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--drift", type=int, default=0, metavar="T",
                   help="also roll T env steps of min(batch, 16) bodies and compare the "
                        "trajectories")
    a = p.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    speed(a.task, a.batch, a.repeats)
    if a.drift:
        drift(a.task, min(a.batch, 16), a.drift)
    return 0


if __name__ == "__main__":
    sys.exit(main())
