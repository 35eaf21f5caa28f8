"""float32 fast mode against float64: the measurements of issue 34 (docs/engine.md, "float32"),
shared by tests/sim/test_float32.py and benchmarks/f32_fidelity.py.

1. One substep from float64 states (`substep_errors`): sampled bodies walked random-action env
   steps in float64; from a state, one substep in float64 (metres) and in float32 (voxels,
   back in metres); per quantity (positions, velocities, contact forces) the relative error
   max |dx| / max |x| over the movable points (oracle/fidelity.py's measure). Its
   yardstick is the problem's own sensitivity at float32's precision, the larger of (a) float64
   in voxel units (`sim.precision.to_voxels64`: the same formulas, roundings moved by float64
   ulps) times 2**29 (float32's epsilon over float64's) and (b) float64 from the float32 model
   and state (`widened`: what storing the world and the state in float32 moves, whatever the
   arithmetic; it decides where a point lies exactly on a boundary, as every robot does on the
   terrain at the start). A state passes within max(SUBSTEP_FLOOR,
   YARDSTICK x that).
2. Rollouts (`rollout_divergence`): float32 against float64 on one action sequence, against
   float32's own divergence when every action moves by one float32 ulp (and, reported beside
   it, when every start moves by one ulp: where actions cannot reach).

Bodies come from `sample_body` with a fixed seed: never picked.
"""
from __future__ import annotations

import functools

import numpy as np

PAPER_TASKS = ("Walker-v0", "BridgeWalker-v0", "BidirectionalWalker-v0", "Carrier-v0",
               "Carrier-v1", "ObstacleTraverser-v1", "Pusher-v0")


def models(task, bodies, seed):
    import sim
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS
    rng = np.random.default_rng(seed)
    bs = [sample_body(rng) for _ in range(bodies)]
    pos = TASKS[task].robot_pos
    return ([sim.build(task, b, pos) for b in bs],
            [sim.build(task, b, pos, precision="float32") for b in bs], bs)


@functools.lru_cache(maxsize=None)
def programs(task):
    """(vmapped env step, vmapped one substep -> (pos, vel, contact forces)) with the task's
    XLA options, jitted once per task and process (each compiles per precision)."""
    import jax

    import sim
    from sim import dynamics as D
    from sim import lattice as L

    def one(m, s, a):
        new, _ = D.substep(m, s, D.actuator_goals(m, a), False)
        return new.pos, new.vel, L.contact_forces(m, s)
    opts = sim.compiler_options("fast", task)
    return (jax.jit(jax.vmap(sim.step), compiler_options=opts),
            jax.jit(jax.vmap(one), compiler_options=opts))


def stack(ms):
    import jax
    import jax.numpy as jnp
    return jax.tree.map(lambda *x: jnp.stack(x), *ms)


def _rel(a, b, pts):
    """Per state: max |a - b| / max |b| over the points `pts` (oracle/fidelity.py's
    measure; 0 where both are equal, e.g. no contact in either)."""
    err = np.abs(a - b)[:, pts].max(axis=(1, 2))
    scale = np.abs(b)[:, pts].max(axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(err == 0, 0.0, err / scale)


EPS_RATIO = float(np.finfo(np.float32).eps / np.finfo(np.float64).eps)   # 2**29
SUBSTEP_FLOOR = 1e-5       # float32's level: a relative error below this always passes
YARDSTICK = 10.0           # ... or within this many times float64's own sensitivity, scaled


def widened(tree):
    """A float32 Model or State with every float32 value as float64 (the same values): what
    float32 stores, computed in float64."""
    import jax
    import jax.numpy as jnp

    from sim.lattice_build import Static
    f = lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x  # noqa: E731
    out = jax.tree.map(f, tree)
    lat = getattr(out, "lattice", None)
    if lat is None:
        return out
    wide = lambda st: None if st is None else Static(**{  # noqa: E731
        k: v.astype(np.float64) if v.dtype == np.float32 else v for k, v in st.arrays.items()})
    return out.replace(lattice=lat.replace(terrain=wide(lat.terrain), window=wide(lat.window)))


def substep_errors(task, bodies, warm, seed, every=1):
    """One substep in float32 and in float64 from float64 states (every `every`-th of `warm`
    random-action env steps of sampled bodies): per state and quantity (positions, velocities,
    contact forces; `_rel`) the relative error of float32 and, as its yardstick, that of
    float64 in voxel units (`sim.precision.to_voxels64`: the same arithmetic, roundings moved
        by float64 ulps) scaled by float32's larger epsilon (`EPS_RATIO`), and that of float64 from
    the float32 model and state (`widened`: what storing them in float32 moves, whatever the
    arithmetic; it decides where a point lies exactly on a boundary, as at the start)."""
    import jax
    import jax.numpy as jnp

    import sim
    from sim import precision as P
    m64, m32, _ = models(task, bodies, seed)
    b64, b32 = stack(m64), stack(m32)
    bv = stack([P.to_voxels64(m) for m in m64])
    bq = widened(b32)
    step, f = programs(task)
    mov = np.asarray(b64.point_free)                    # the movable points, per body
    st = jax.vmap(sim.init)(b64)
    rng = np.random.default_rng(seed + 1)
    names = ("positions", "velocities", "contact_forces")
    out = {"step": [], "contact": [], **{k: [] for k in names},
           **{f"{y}_{k}": [] for k in names for y in ("yardstick", "arith", "rounding")}}
    for t in range(warm):
        act = rng.uniform(0.6, 1.6, (bodies, b64.action_capacity)).astype(np.float32)
        if t % every == 0:
            a64 = jnp.asarray(act, jnp.float64)
            ref = [np.asarray(x) for x in f(b64, st, a64)]
            vox = [np.asarray(x) / P.VOXELS_PER_METRE
                   for x in f(bv, P.state_to_float32(st, np.float64), a64)]
            got = [np.asarray(x, np.float64) / P.VOXELS_PER_METRE
                   for x in f(b32, P.state_to_float32(st), jnp.asarray(act))]
            rnd = [np.asarray(x) / P.VOXELS_PER_METRE
                   for x in f(bq, widened(P.state_to_float32(st)), a64)]
            for k, r, g, v, q in zip(names, ref, got, vox, rnd):
                for i in range(bodies):
                    rel = lambda a: float(_rel(a[i:i + 1], r[i:i + 1], mov[i])[0])  # noqa: E731
                    out[k].append(rel(g))
                    out["arith_" + k].append(EPS_RATIO * rel(v))
                    out["rounding_" + k].append(rel(q))
                    out["yardstick_" + k].append(max(out["arith_" + k][-1], rel(q)))
            out["step"] += [t] * bodies
            out["contact"] += [bool(np.abs(ref[2][i]).max() > 0) for i in range(bodies)]
        st, _ = step(b64, st, jnp.asarray(act, jnp.float64))
    return out


def substep_fails(sub: dict) -> dict:
    """quantity -> states where float32's error exceeds max(SUBSTEP_FLOOR, YARDSTICK x the
    yardstick: the larger of the two sensitivities)."""
    fails = {}
    for k in ("positions", "velocities", "contact_forces"):
        bound = np.maximum(SUBSTEP_FLOOR, YARDSTICK * np.asarray(sub["yardstick_" + k]))
        fails[k] = [int(i) for i in np.flatnonzero(np.asarray(sub[k]) > bound)]
    return fails


N_NUDGED = 3               # float32 rollouts with every action moved by one float32 ulp
N_START_NUDGED = 2         # ... with every movable point's start moved by one float32 ulp
ROLL_FLOOR = 1e-9          # metres: a divergence below this always passes


def nudge(acts, seed):
    """Every entry moved by one float32 ulp, up or down at random (seeded)."""
    up = np.random.default_rng(seed).random(acts.shape) < 0.5
    return np.nextafter(acts, np.where(up, np.float32(np.inf), np.float32(-np.inf)))


def _nudge_start(model, seed):
    """The float32 model with its movable points' starts moved by one float32 ulp each."""
    import jax.numpy as jnp
    mov = np.asarray(model.point_free)
    p = np.asarray(model.pos0)
    return model.replace(pos0=jnp.asarray(np.where(mov[:, None], nudge(p, seed), p)))


def rollout_divergence(task, bodies, steps, seed, n_nudged=N_NUDGED,
                       n_start=N_START_NUDGED):
    """`steps` env steps of one float32 action sequence per body in float64 and float32, and
    in float32 with the actions nudged (`nudge`, `n_nudged` times) and from nudged starts
    (`_nudge_start`, `n_start` times; where actions never reach, e.g. a body that lies still or
    whose first contact decision differs, only these measure float32's own chaos): per body
    the largest point distance (metres, every real point, every step) of float32 from float64,
    and of the nudged float32 rollouts from the plain one (the largest of each kind). "fails":
    the bodies over max(YARDSTICK x the action-nudged distance, ROLL_FLOOR), the issue's
    yardstick; "fails_any": over max(YARDSTICK x either, ROLL_FLOOR)."""
    import jax
    import jax.numpy as jnp

    import sim
    from sim import precision as P
    m64, m32, _ = models(task, bodies, seed)
    b64, b32 = stack(m64), stack(m32)
    step, _ = programs(task)
    rng = np.random.default_rng(seed + 2)
    A = rng.uniform(0.6, 1.6, (steps, bodies, b64.action_capacity)).astype(np.float32)
    nudged = [nudge(A, seed + 10 + j) for j in range(n_nudged)]
    mask = np.asarray(b64.point_mask)
    dist = lambda a, b: np.max(np.where(mask, np.linalg.norm(a - b, axis=-1), 0.0), axis=1)
    s64 = jax.vmap(sim.init)(b64)
    starts = [stack([_nudge_start(m, (seed, i, j)) for i, m in enumerate(m32)])
              for j in range(n_start)]
    s32 = [jax.vmap(sim.init)(b32) for _ in range(1 + n_nudged)] + \
        [jax.vmap(sim.init)(b) for b in starts]
    runs = [b32] * (1 + n_nudged) + starts
    d64, dulp, dstart = np.zeros(bodies), np.zeros(bodies), np.zeros(bodies)
    finite = True
    for t in range(steps):
        s64, _ = step(b64, s64, jnp.asarray(A[t], jnp.float64))
        s32 = [step(m, s, jnp.asarray(a[t]))[0]
               for m, s, a in zip(runs, s32, [A] + nudged + [A] * n_start)]
        p64 = np.asarray(s64.snap_pos)
        p32 = [np.asarray(s.snap_pos, np.float64) / P.VOXELS_PER_METRE for s in s32]
        finite &= bool(np.all(np.isfinite(p32[0][mask])))
        d64 = np.maximum(d64, dist(p32[0], p64))
        for q in p32[1:1 + n_nudged]:
            dulp = np.maximum(dulp, dist(q, p32[0]))
        for q in p32[1 + n_nudged:]:
            dstart = np.maximum(dstart, dist(q, p32[0]))
    fails = np.flatnonzero(d64 > np.maximum(YARDSTICK * dulp, ROLL_FLOOR))
    fails_any = np.flatnonzero(d64 > np.maximum(YARDSTICK * np.maximum(dulp, dstart),
                                                ROLL_FLOOR))
    return {"steps": steps, "f32_vs_f64_m": [float(x) for x in d64],
            "f32_ulp_m": [float(x) for x in dulp], "f32_start_ulp_m": [float(x) for x in dstart],
            "fails": [int(i) for i in fails], "fails_any": [int(i) for i in fails_any],
            "finite": finite}


# --------------------------------------------------------------------------- behaviour

BEHAVIOUR_ALPHA = 0.01     # the two-sample test's level
BEHAVIOUR_SE = 2.0         # the mean difference may be this many standard errors


def episode_returns(task, bodies, seed, steps=None):
    """Episode returns of `bodies` sampled bodies of `task` under uniform random actions (one
    float32 sequence per body, the same in both precisions), float64 and float32: two (n,)
    arrays. `steps`: the episode's length (default: the task's)."""
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.rollout import rollouts
    from jaxvox.envs.tasks import TASKS
    rng = np.random.default_rng(seed)
    bs = [sample_body(rng) for _ in range(bodies)]
    T = steps or TASKS[task].max_episode_steps
    acts = [rng.uniform(0.6, 1.6, (T, int(np.isin(b, (3, 4)).sum()))).astype(np.float32)
            for b in bs]
    out = {}
    for prec in ("float64", "float32"):
        rs = rollouts(task, bs, acts, precision=prec)
        out[prec] = np.array([float(np.sum(np.asarray(r.rewards, np.float64))) for r in rs])
    return out["float64"], out["float32"]


def ks_2samp(a, b, resamples: int = 20_000, seed: int = 0) -> tuple[float, float]:
    """Two-sample Kolmogorov-Smirnov statistic of `a` and `b` and its permutation p-value."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    both = np.concatenate([a, b])
    grid = np.sort(both)

    def stat(x, y):
        fx = np.searchsorted(np.sort(x), grid, side="right") / len(x)
        fy = np.searchsorted(np.sort(y), grid, side="right") / len(y)
        return float(np.max(np.abs(fx - fy)))
    d = stat(a, b)
    rng = np.random.default_rng(seed)
    n = len(a)
    hits = sum(stat(p[:n], p[n:]) >= d - 1e-12
               for p in (rng.permutation(both) for _ in range(resamples)))
    return d, (hits + 1) / (resamples + 1)


def behaviour(r64, r32) -> dict:
    """The agreement of two return samples: KS statistic and permutation p, the mean
    difference against its two-sample standard error (and the paired one), and the verdict
    (p > BEHAVIOUR_ALPHA and |mean difference| <= BEHAVIOUR_SE standard errors)."""
    r64, r32 = np.asarray(r64), np.asarray(r32)
    n = len(r64)
    d, p = ks_2samp(r32, r64, resamples=5000)
    diff = float(r32.mean() - r64.mean())
    se = float(np.sqrt(r64.var(ddof=1) / n + r32.var(ddof=1) / n))
    se_paired = float(np.std(r32 - r64, ddof=1) / np.sqrt(n))
    return {"n": n, "mean_float64": float(r64.mean()), "mean_float32": float(r32.mean()),
            "mean_diff": diff, "se": se, "se_paired": se_paired, "ks": d, "ks_p": p,
            "agree": bool(p > BEHAVIOUR_ALPHA and abs(diff) <= BEHAVIOUR_SE * se)}
