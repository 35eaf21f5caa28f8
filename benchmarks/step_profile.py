"""Where fast mode's time goes: one env step (30 substeps) with stages switched off.

Worlds on the lattice engine (`model.lattice`, e.g. Walker-v0, BridgeWalker-v0, Carrier-v0)
are profiled through `sim.lattice.advance` with stages switched off from here
(`common.lattice_without`): each contact kind (robot self, robot point in terrain, terrain
vertex in robot), both projections, and springs + RK4 alone.
Worlds on the earlier fast path (Traverser-v0, Catcher-v0, ...) are profiled as below.

    python benchmarks/step_profile.py                       # Walker-v0, batches 16,64,256
    python benchmarks/step_profile.py --task Carrier-v0 --batch-sizes 64

For a batch of different bodies (jaxvox's sampler, seeded) in a warmed-up state, times the
vmapped, jitted 30-substep scan of `sim` fast mode on one device as it is, and with the
contacts, the RIGID Gauss-Seidel pass, the edge-length (Jacobi) pass, or all three replaced by
nothing; the variants are timed in turn, round after round, and each row is a median.
Differences to the full step estimate each stage's share (stages interact a little: e.g.
without contacts fewer RIGID edges are violated). Also counts, per body, the RIGID edges
violated at the warmed-up state (the Gauss-Seidel loop runs once per violated edge of the
worst body in the batch). Writes benchmarks/results/step_profile-<task>-<stamp>.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import common  # noqa: E402  (the repository on sys.path)
ROBOT_POS = {"Walker-v0": (1, 1), "BridgeWalker-v0": (2, 5), "ObstacleTraverser-v1": (2, 4),
             "Carrier-v0": (1, 1)}
VARIANTS = {"full": {}, "no_contacts": {"contacts": False}, "no_rigid": {"rigid": False},
            "no_edges": {"edges": False},
            "springs_rk4_only": {"contacts": False, "rigid": False, "edges": False}}


LATTICE_VARIANTS = {"full": (), "no_self": ("self",), "no_terrain_points": ("terrain_points",),
                    "no_terrain_vertices": ("terrain_vertices",),
                    "no_contacts": ("self", "terrain_points", "terrain_vertices"),
                    "no_edges": ("edges",), "no_rigid": ("rigid",),
                    "springs_rk4_only": common.LATTICE_STAGES}


def make_lattice_step(off=()):
    """A function (batch, state, goals) -> the compiled step with stages `off` switched off."""
    import jax

    import sim
    from sim import constants as C
    from sim import lattice as L

    def run(model, state, goals):
        return L.advance(model, state, goals, C.SUBSTEPS)[0]

    # the lattice engine's programs compile with XLA's algebraic simplifier off
    f = jax.jit(jax.vmap(run), compiler_options=sim.EXACT_COMPILER_OPTIONS)

    def compile_(*args):
        with common.lattice_without(off):
            return f.lower(*args).compile()
    return compile_


def make_step(contacts=True, rigid=True, edges=True):
    import jax
    import jax.numpy as jnp
    from jax import lax

    from sim import constants as C
    from sim import contacts as CT
    from sim import dynamics as D

    def sub(model, state, goals):
        if contacts:
            CF = CT.contact_forces_fast(model, state.pos, state.vel_true)[0]
        else:
            CF = jnp.zeros_like(state.pos)
        mi = model.mesh.mov_idx
        Pm, Vm = state.pos[mi], state.vel[mi]
        _, _, d = D._edge_vectors(model, D._local(model, Pm))
        rest_eq = d + (goals - d) * C.ACT_RATE
        Pm, Vm = D._rk4(model, Pm, Vm, rest_eq, CF[mi], False)
        if edges:
            Pm = D._project_edges(model, Pm, False)
        if rigid:
            Pm = D._project_rigid(model, Pm)
        pos, vel = state.pos.at[mi].set(Pm), state.vel.at[mi].set(Vm)
        return state.replace(pos=pos, vel=vel, pos_last=pos,
                             vel_true=(pos - state.pos_last) / model.mesh.dt)

    def run(model, state, goals):
        return lax.scan(lambda c, _: (sub(model, c, goals), None), state, None,
                        length=C.SUBSTEPS)[0]

    f = jax.jit(jax.vmap(run))
    return lambda *args: f.lower(*args).compile()


def main(argv=None) -> int:
    import sim
    sim.enable_x64()                   # the simulator computes in float64
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="Walker-v0", choices=sorted(ROBOT_POS))
    p.add_argument("--batch-sizes", default="16,64,256")
    p.add_argument("--repeats", type=int, default=7, help="rounds over the variants")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--note", default="")
    a = p.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import sim
    from sim import dynamics as D
    from jaxvox.codesign.structure import sample_body

    rng = np.random.default_rng(a.seed)
    models = [sim.build(a.task, sample_body(rng), ROBOT_POS[a.task]) for _ in range(64)]

    def warm(m):
        s = sim.init(m)
        for _ in range(3):
            s, _ = sim.step(m, s, jnp.full(m.action_capacity, 1.3))
        return s

    out = {"benchmark": "step_profile", "task": a.task, "device": str(jax.devices()[0]),
           "backend": jax.default_backend(), "jax_version": jax.__version__,
           "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
           "time": time.strftime("%Y-%m-%d %H:%M:%S"), "loadavg_before": os.getloadavg(),
           "note": a.note, "batches": {}}
    on_lattice = models[0].lattice is not None
    out["engine"] = "lattice" if on_lattice else "earlier fast path"
    if on_lattice:
        steps = {k: make_lattice_step(off) for k, off in LATTICE_VARIANTS.items()}
    else:
        steps = {k: make_step(**kw) for k, kw in VARIANTS.items()}
    for B in [int(b) for b in a.batch_sizes.split(",")]:
        batch = jax.tree.map(lambda *x: jnp.stack(x), *[models[i % 64] for i in range(B)])
        st = jax.jit(jax.vmap(warm))(batch)
        goals = jax.vmap(D.actuator_goals)(batch, jnp.full((B, batch.action_capacity), 1.3))
        act = jax.vmap(lambda m, s: D._rigid_terms(m, D._local(m, s.pos[m.mesh.mov_idx]),
                                                  jnp.arange(m.mesh.gs_edge.shape[0]))[0])(batch, st)
        row = {"violated_rigid_edges_per_body": np.asarray(act.sum(-1)).tolist()}
        compiled = {}
        for name, f in steps.items():
            t = time.perf_counter()
            compiled[name] = f(batch, st, goals)
            jax.block_until_ready(compiled[name](batch, st, goals))
            row[name] = {"compile_s": time.perf_counter() - t}
        # the variants in turn, round after round (this machine's speed drifts): medians
        times = {name: [] for name in compiled}
        for _ in range(a.repeats):
            for name, f in compiled.items():
                t = time.perf_counter()
                jax.block_until_ready(f(batch, st, goals))
                times[name].append(time.perf_counter() - t)
        for name in compiled:
            dt = float(np.median(times[name]))
            row[name].update(ms_per_env_step=dt * 1e3, env_steps_per_s=B / dt)
            print(f"{a.task} B={B:<5} {name:17s} {dt * 1e3:9.1f} ms per batched env step  "
                  f"{B / dt:9.1f} env steps/s", flush=True)
        full = row["full"]["ms_per_env_step"]
        parts = (("contacts", "no_contacts"), ("rigid_projection", "no_rigid"),
                 ("edge_projection", "no_edges"))
        if on_lattice:
            parts += (("self_contacts", "no_self"), ("terrain_points", "no_terrain_points"),
                      ("terrain_vertices", "no_terrain_vertices"))
        shares = {k: 1 - row[v]["ms_per_env_step"] / full for k, v in parts}
        shares["springs_rk4"] = row["springs_rk4_only"]["ms_per_env_step"] / full
        row["share_estimate"] = shares
        print("  shares of the full step: " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()),
              flush=True)
        out["batches"][str(B)] = row
    path = common.RESULTS / f"step_profile-{a.task}-{time.strftime('%Y%m%d-%H%M%S')}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
