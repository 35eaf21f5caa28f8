"""`python -m sim check`: replay golden evogym 2.0.0 trajectories on this machine.

Exact mode is bit-identical to evogym only under conditions this package cannot see from the
outside (XLA's compiler flags, the emulated glibc tanh, an x86-64 CPU), so this replays a few
trajectories recorded with the real evogym 2.0.0 (`sim/golden/*.npz`, written by
`oracle/make_golden.py`; one case feeds NaN actions from step 60) in both modes and
compares every stored snapshot: positions and velocities of the moving points, and the step
at which evogym found its instability. Exact mode must match every bit; fast mode may differ
by at most `FAST_LIMIT` voxels in position. The exit status is 0 when both hold, 1 otherwise.
"""
from __future__ import annotations

import dataclasses
import json
import platform
import time
from importlib import resources

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from . import trajectory
from .build import build

FAST_LIMIT = 1e-6                 # voxels: largest position difference fast mode may show
TESTED_JAX = ("0.10.2",)          # jax versions under which the test suite and this check pass
NAN_CODE = 255


def decode_actions(codes) -> np.ndarray:
    """Golden action codes (uint8) -> actions: 0.6 + k / 250 for k in 0..250, NaN for 255."""
    codes = np.asarray(codes)
    a = 0.6 + codes.astype(np.float64) / 250.0
    return np.where(codes == NAN_CODE, np.nan, a)


@dataclasses.dataclass
class Golden:
    world: str
    names: list
    bodies: list
    robot_pos: tuple
    actions: list          # (T, n_act) per case
    steps: list            # stored snapshot indices per case
    points: list           # stored point indices (evogym order) per case
    pos: list              # (S, 2, P) voxels per case
    vel: list
    unstable_step: list    # -1: never


def load_golden() -> list[Golden]:
    out = []
    folder = resources.files("sim").joinpath("golden")
    for f in sorted(folder.iterdir(), key=lambda p: p.name):
        if not f.name.endswith(".npz"):
            continue
        with f.open("rb") as fh, np.load(fh, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        meta = json.loads(str(a.pop("meta")))
        n = len(meta["cases"])
        get = lambda key: [a[f"case{i}_{key}"] for i in range(n)]   # noqa: E731
        out.append(Golden(
            world=meta["world"], names=[c["name"] for c in meta["cases"]],
            bodies=[b.astype(np.int64) for b in get("body")],
            robot_pos=tuple(meta["cases"][0]["robot_pos"]),
            actions=[decode_actions(c) for c in get("codes")], steps=get("steps"),
            points=get("points"), pos=get("pos"), vel=get("vel"),
            unstable_step=[c["unstable_step"] for c in meta["cases"]]))
    return out


def replay(g: Golden, mode: str) -> list:
    """`trajectory.Rollout` of every case of `g` in `mode`, in one vmapped call (NaN actions
    pass: `sim.rollout` refuses them, evogym does not)."""
    models = [build(g.world, b, g.robot_pos) for b in g.bodies]
    T = max(len(a) for a in g.actions)
    acts = []
    for m, a in zip(models, g.actions):
        pad = np.ones((T, m.action_capacity))
        pad[:len(a), :a.shape[1]] = a
        acts.append(pad)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *models)
    run = trajectory._program(mode, models[0].lattice is not None, True)
    out = jax.device_get(run(batch, jnp.asarray(np.stack(acts))))
    return [trajectory._unpad(m, *(o[i] for o in out)) for i, m in enumerate(models)]


def compare(g: Golden, rolls) -> dict:
    """Largest |difference| of positions / velocities over the stored snapshots (NaN where
    evogym has NaN counts as equal), and the cases whose stop step or NaN pattern differ."""
    dp = dv = 0.0
    bad = []
    for name, r, steps, pts, P, V, u in zip(g.names, rolls, g.steps, g.points, g.pos, g.vel,
                                            g.unstable_step):
        stop = int(np.argmax(r.unstable)) if r.unstable.any() else -1
        if stop != u or len(r.positions) <= steps[-1]:
            bad.append(f"{name}: unstable at step {stop}, evogym at {u}")
            continue
        mp, mv = r.positions[steps][:, :, pts], r.velocities[steps][:, :, pts]
        if not (np.array_equal(np.isnan(mp), np.isnan(P)) and np.array_equal(np.isnan(mv), np.isnan(V))):
            bad.append(f"{name}: NaN where evogym has none or the reverse")
            continue
        fin_p, fin_v = ~np.isnan(P), ~np.isnan(V)
        dp = max(dp, float(np.max(np.abs(mp[fin_p] - P[fin_p]), initial=0.0)))
        dv = max(dv, float(np.max(np.abs(mv[fin_v] - V[fin_v]), initial=0.0)))
    return dict(pos=dp, vel=dv, bad=bad)


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def environment() -> list[str]:
    lines = [f"JAX {jax.__version__} (jaxlib {jaxlib.__version__}), {platform.machine()}, "
             f"{_cpu_name()}, Python {platform.python_version()}"]
    if jax.__version__ not in TESTED_JAX:
        lines.append(f"warning: JAX {jax.__version__} is not a tested version "
                     f"({', '.join(TESTED_JAX)}); exact mode may not be bit-identical")
    if platform.machine() not in ("x86_64", "AMD64"):
        lines.append("warning: exact mode's bit-identity is tested on x86-64 CPUs only")
    return lines


def run(modes=("exact", "fast"), out=print) -> int:
    """The check; returns the exit status (0: exact mode bit-identical and fast mode within
    FAST_LIMIT)."""
    goldens = load_golden()
    n = sum(len(g.names) for g in goldens)
    out(f"sim check: {n} golden evogym 2.0.0 trajectories "
        f"({', '.join(g.world for g in goldens)}), replayed on the CPU")
    for line in environment():
        out(line)
    ok = True
    with jax.default_device(jax.devices("cpu")[0]):
        for mode in modes:
            for g in goldens:
                t0 = time.perf_counter()
                c = compare(g, replay(g, mode))
                wall = time.perf_counter() - t0
                head = f"{mode:5s} {g.world:11s} {len(g.names)} cases"
                if c["bad"]:
                    ok = False
                    out(f"{head}: FAILED: {'; '.join(c['bad'])} ({wall:.0f} s)")
                    continue
                diff = (f"largest difference {c['pos']:.3g} voxels (positions), "
                        f"{c['vel']:.3g} voxels/s (velocities)")
                if mode == "exact":
                    same = c["pos"] == 0.0 and c["vel"] == 0.0
                    ok &= same
                    msg = "bit-identical" if same else f"NOT bit-identical: {diff}"
                else:
                    within = c["pos"] <= FAST_LIMIT
                    ok &= within
                    msg = diff + ("" if within else f": over the {FAST_LIMIT:g} limit")
                out(f"{head}: {msg} ({wall:.0f} s, compile included)")
    out("OK" if ok else "FAILED: see the README, section 'When `python -m sim check` fails'")
    return 0 if ok else 1
