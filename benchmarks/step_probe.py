"""One env step from each recorded exact state: is a fast-mode difference rounding or a defect?

    python benchmarks/step_probe.py Traverser-v0 u_shape

For one body of the fidelity protocol (`oracle/fidelity.py`: evogym's recording, its
seeded actions, 100 steps) it prints fast mode's whole env step from each exact state against
exact mode's next state (voxel units), and at the worst step: the points that differ, 30 chained
single substeps of both modes (exact's compiled without its no-contraction guard and XLA
options: the same formulas rounded otherwise) and exact mode's env step from that state with every movable
coordinate moved by one ulp, beside the same at two quiet steps. A difference that exact mode
itself shows under a one-ulp change is evogym's sensitivity at a threshold (a contact that
starts or not), not a fast-mode defect.
"""
from __future__ import annotations

import sys

import common  # noqa: E402,F401  (puts the repository on sys.path)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import sim  # noqa: E402
from oracle import fidelity as F  # noqa: E402
from oracle import recorder  # noqa: E402


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        sys.exit(__doc__.split("\n\n")[1])
    task, name = argv
    ev = recorder.client()
    bodies = F.named_bodies(task, ev.sample_bodies(F.sample_seeds(task, 2)))
    names = [n for n, _ in bodies]
    if name not in names:
        sys.exit(f"body {name!r} is not one of {names}")
    k = names.index(name)
    body = bodies[k][1]
    res = F.record(ev, task, bodies)[k]
    m = F.model_of(task, body, res)
    acts = jnp.asarray(sim.pad_actions(m, F.actions(task, k, body))[:F.T_ROLL])
    exact_opts, fast_opts = sim.EXACT_COMPILER_OPTIONS, sim.compiler_options("fast", m)
    P_ex, states, _, _ = jax.jit(F.exact_program, compiler_options=exact_opts)(m, acts)
    one = jax.jit(F.fast_one_steps, compiler_options=fast_opts)(m, acts, states)
    P_ex, one = np.asarray(P_ex), np.asarray(one)
    keep = np.asarray(m.point_mask)
    mov = np.asarray(m.point_free)
    vox = lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b))[keep].max() / 0.1)  # noqa
    d = np.array([vox(one[t], P_ex[t + 1]) for t in range(len(one))])
    print(f"{task} {name}: {int(keep.sum())} points ({int(m.n_robot_points)} robot)")
    print("fast env step from each exact state vs exact's next (voxels):")
    print(np.array2string(d, precision=1, max_line_width=100))
    t = int(np.argmax(d))
    print(f"worst step {t}: {d[t]:.2e}; median {np.median(d):.1e}")
    idx = np.flatnonzero(keep)
    dd = np.abs(one[t] - P_ex[t + 1]).max(axis=1)[idx] / 0.1
    for o in np.argsort(-dd)[:4]:
        print(f"  evogym point {o}: {dd[o]:.2e}  exact {P_ex[t + 1][idx[o]] / 0.1}  "
              f"fast {one[t][idx[o]] / 0.1}")
    st = jax.tree.map(lambda x: x[t], states)
    goals = sim.actuator_goals(m, acts[t])
    fs = jax.jit(lambda s: sim.substep(m, s, goals, False), compiler_options=fast_opts)
    es = jax.jit(lambda s: sim.substep(m, s, goals, True))      # no guard, XLA defaults
    a = b = st
    for _ in range(sim.constants.SUBSTEPS):
        a, b = fs(a)[0], es(b)[0]
    print(f"30 chained substeps from step {t}'s state against exact mode's env step: fast "
          f"{vox(a.pos, P_ex[t + 1]):.2e}, exact without its guard {vox(b.pos, P_ex[t + 1]):.2e}")
    ex_step = jax.jit(lambda s, a: sim.step(m, s, a, "exact"), compiler_options=exact_opts)
    rng = np.random.default_rng(0)
    quiet = [q for q in (int(np.argmin(d)), (t + 25) % len(d)) if q != t]
    for q in [t] + quiet:
        s = jax.tree.map(lambda x: x[q], states)
        p = np.asarray(s.pos)
        up = rng.random(p.shape) < 0.5
        moved = np.where(up, np.nextafter(p, np.inf), np.nextafter(p, -np.inf))
        out = ex_step(s.replace(pos=jnp.asarray(np.where(mov[:, None], moved, p))), acts[q])
        print(f"exact env step from step {q}'s state moved by one ulp: "
              f"{vox(out[0].snap_pos, P_ex[q + 1]):.2e} (fast there: {d[q]:.2e})")


if __name__ == "__main__":
    main()
