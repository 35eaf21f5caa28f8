"""Chaos-aware fidelity of fast mode against exact mode and evogym 2.0.0 (issue 16).

Shared by ``tests/test_fast_fidelity.py`` (the 7 paper tasks, CI) and ``benchmarks/fidelity.py``
(all 32 tasks). Per task, one set of bodies, each under its own seeded uniform random actions
for ``T_ROLL`` env steps, and two measurements:

* **one substep from recorded exact states.** The exact-mode rollout of each body (exact mode is
  evogym's bits: checked at every step, ``exact_div``) keeps its state before every env step
  t = 0 .. T_ROLL - 1. From each such state one substep runs in fast mode and in exact mode
  (``sim.substep`` on ``sim.actuator_goals`` of step t's action; the exact one is the first
  substep of the rollout's step t itself, run as ``sim.step`` runs it: under
  ``sim.EXACT_COMPILER_OPTIONS`` and ``sim.exactmath.no_contraction``), and the contact forces
  that substep applies are taken in both modes (``sim.dynamics.contact_forces_at``). Errors are
  relative to the largest magnitude of the quantity in that state (``substep_errors``).
* **whole rollouts against evogym's chaos.** Fast mode's largest divergence from evogym over the
  rollout (every point, voxel units) against the largest divergence from evogym of
  ``N_NUDGED`` exact-mode rollouts whose every action entry is moved by one ulp
  (``np.nextafter`` towards a random side per entry, seeded): evogym's own sensitivity to its
  last bits. Fast mode passes within ``YARDSTICK`` times that, or within ``FLOOR``.

Bodies are chosen by a fixed rule, never by outcome: the first k evogym-sampled bodies of seeds
``SAMPLE_SEED0 + 10 * ALL_TASKS.index(task) + j`` (evogym's ``sample_robot((5, 5))``), then the
edge shapes ``EDGE_NAMES``. evogym runs at simulator level (``task_level=False``:
``set_action`` + ``sim.step``; no task logic, no termination; a rollout stops only at evogym's
instability, after which every rollout here keeps its last snapshot, as evogym does).

Two programs per task: every exact rollout (unperturbed and nudged, all bodies) in one vmapped
call, then every fast rollout together with the fast substeps from the exact states.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import jaxvox
import sim
import sim.constants
import sim.dynamics
import sim.exactmath
from sim.batching import false_like
from oracle import cases as C
from oracle.recorder import episode_params

T_ROLL = 100                           # env steps per rollout
N_NUDGED = 3                           # exact rollouts with every action moved by one ulp
YARDSTICK = 10.0                       # fast may diverge this many times the nudged ones
FLOOR = 1e-9                           # ... or this much (voxel units), whichever is larger
SUBSTEP_RTOL = 1e-12                   # one substep, relative to the quantity's scale
SAMPLE_SEED0 = 9000
ACTION_SEED0 = 31000
# the edge shapes of the fidelity cases (oracle/cases.py): corner-only contact with a
# hole, self-contact between arms, a single column, a ring around a 3x3 hole
EDGE_NAMES = ("corner_touch", "u_shape", "one_column", "ring")
# Traverser-v0's 1x1 block has no connection and evogym hands its loader an uninitialised array
# (tests/test_tasks_all.py): each of its cases is recorded in a fresh process
ONE_PER_PROCESS = ("Traverser-v0",)
SHAPES = {**C.EDGE_BODIES, "ring": C.RING}
_KEY = jax.random.PRNGKey(0)


# --- cases -------------------------------------------------------------------------------------

def sample_seeds(task: str, k: int) -> list[int]:
    """The first k sampler seeds of `task` (fixed rule; the same for CI and the slow run)."""
    base = SAMPLE_SEED0 + 10 * C.ALL_TASKS.index(task)
    return list(range(base, base + k))


def body_names(task: str, k: int, edges=EDGE_NAMES) -> list[str]:
    """The names of `named_bodies`, known without evogym (for test ids)."""
    return [f"sampled_{s}" for s in sample_seeds(task, k)] + list(edges)


def named_bodies(task: str, sampled, edges=EDGE_NAMES) -> list[tuple[str, np.ndarray]]:
    """[(name, body)]: evogym's sampled bodies of `task`'s first seeds, then the edge shapes."""
    bodies = [np.asarray(b) for b in sampled] + [SHAPES[e] for e in edges]
    return list(zip(body_names(task, len(sampled), edges), bodies))


def actions(task: str, k: int, body) -> np.ndarray:
    """(T_ROLL, n_act) uniform random actions of body k of `task` (seeded)."""
    seed = ACTION_SEED0 + 100 * C.ALL_TASKS.index(task) + k
    return C.random_actions(C.n_actuators(body), T_ROLL, seed)


def nudge(acts: np.ndarray, seed) -> np.ndarray:
    """Every entry moved by one ulp, up or down at random (seeded)."""
    up = np.random.default_rng(seed).random(acts.shape) < 0.5
    return np.nextafter(acts, np.where(up, np.inf, -np.inf))


def record(evogym, task: str, bodies) -> list[dict]:
    """evogym's simulator-level rollouts of `bodies` [(name, body)] under `actions`."""
    cases = [dict(task=task, body=b, actions=actions(task, k, b), task_level=False)
             for k, (_, b) in enumerate(bodies)]
    if task in ONE_PER_PROCESS:
        return [evogym.record([c])[0] for c in cases]
    return evogym.record(cases)


def model_of(task: str, body, res) -> sim.Model:
    """The padded simulator model of evogym's episode (the task's world and start cell), for
    both modes."""
    env = jaxvox.make(task)
    params = env.params(body, modes=sim.MODES, **episode_params(task, res))
    return env.model(params, env.reset(_KEY, params)[1].task)


# --- programs (one compile per world and mode) ---------------------------------------------------

def _env_step_exact(model, state, action):
    """One exact env step as `sim.step` runs it (30 substeps of `sim.substep`, skipped after an
    unstable one; the snapshot kept at the last stable step), also returning the state after
    its first substep: so that a recorded exact state and exact mode's substep from it come
    out of the rollout itself (no second copy of the exact substep to compile). Checked
    against evogym bit for bit at every step (`exact_div`)."""
    goals = sim.actuator_goals(model, action)

    def one(carry, _):
        st, bad = carry
        new, now_bad = lax.cond(bad, lambda s: (s, jnp.bool_(False)),
                                lambda s: sim.substep(model, s, goals, True), st)
        return (new, bad | now_bad), (new.pos, new.vel, now_bad)

    (new, bad), (P, V, B) = lax.scan(one, (state, false_like(state.pos)), None,
                                     length=sim.constants.SUBSTEPS)
    new = new.replace(snap_pos=jnp.where(bad, state.snap_pos, new.pos),
                      snap_vel=jnp.where(bad, state.snap_vel, new.vel),
                      time=jnp.where(bad, state.time, state.time + 1))
    return new, bad, (P[0], V[0], B[0])


_exact_env_step = sim.exactmath.no_contraction(
    _env_step_exact, lambda m, s, a: sim.exactmath.runtime_zero(m.mesh.exact_consts))


def exact_program(model, acts):
    """acts (T_ROLL, A) -> snapshots (T_ROLL + 1, N, 2), the state before every step, exact
    mode's first substep from it (pos, vel, unstable), the contact forces it applies, and the
    overflow flag. After an unstable step the state stays where evogym stops."""
    def step(carry, a):
        st, dead = carry
        cf = sim.dynamics.contact_forces_at(model, st, "exact")
        new, bad, first = _exact_env_step(model, st, a)
        new = jax.tree.map(lambda x, y: jnp.where(dead, x, y), st, new)
        return (new, dead | bad), (new.snap_pos, st, first + (cf,))

    s0 = sim.init(model)
    # the carry starts batched (sim.batching.false_like): one batching pass
    (last, _), (P, states, sub) = lax.scan(step, (s0, false_like(s0.pos)), acts)
    return jnp.concatenate([s0.snap_pos[None], P]), states, sub, last.overflow


def _fast_substep(model, state, action):
    new, bad = sim.substep(model, state, sim.actuator_goals(model, action), False)
    return new.pos, new.vel, bad, sim.dynamics.contact_forces_at(model, state, "fast")


def _fast_program(model, acts, states):
    """acts (T_ROLL, A), exact `states` before each step -> fast snapshots (T_ROLL + 1, N, 2),
    fast mode's substep from each exact state (pos, vel, unstable, contact forces), overflow."""
    def step(carry, a):
        st, dead = carry
        new, bad = sim.step(model, st, a, "fast")
        new = jax.tree.map(lambda x, y: jnp.where(dead, x, y), st, new)
        return (new, dead | bad), new.snap_pos

    s0 = sim.init(model)
    (last, _), P = lax.scan(step, (s0, false_like(s0.pos)), acts)
    sub = jax.vmap(_fast_substep, in_axes=(None, 0, 0))(model, states, acts)
    return jnp.concatenate([s0.snap_pos[None], P]), sub, last.overflow


def fast_one_steps(model, acts, states):
    """Fast mode's whole env step (30 substeps) from each exact state: (T_ROLL, N, 2)."""
    return jax.vmap(lambda s, a: sim.step(model, s, a, "fast")[0].snap_pos)(states, acts)


_EXACT = jax.jit(jax.vmap(exact_program), compiler_options=sim.EXACT_COMPILER_OPTIONS)
def _fast(models):
    """Fast mode as users run it: with the models' XLA options (`sim.compiler_options`)."""
    return jax.jit(jax.vmap(_fast_program),
                   compiler_options=sim.compiler_options("fast", models[0]))


def _fast_one(models):
    """`fast_one_steps` for every body, compiled as `_fast` is."""
    return jax.jit(jax.vmap(fast_one_steps),
                   compiler_options=sim.compiler_options("fast", models[0]))


_COMPILED: dict = {}


def forget_programs() -> None:
    """Drop every compiled program (ours and JAX's caches): a process that measures many tasks
    would otherwise keep each task's programs, and their memory maps, to its end."""
    _COMPILED.clear()
    jax.clear_caches()


def _timed(name, fn, *args, seconds):
    """fn(*args), compiled once per argument shapes; adds the compile and run times (process
    CPU seconds, all threads) to `seconds`."""
    leaves, tree = jax.tree.flatten(args)
    key = (name, str(tree), tuple((x.shape, str(x.dtype)) for x in leaves))
    t0 = time.process_time()
    if key not in _COMPILED:
        _COMPILED[key] = fn.lower(*args).compile()
    t1 = time.process_time()
    out = jax.block_until_ready(_COMPILED[key](*args))
    seconds[name + "_compile"] = round(t1 - t0, 1)
    seconds[name + "_run"] = round(time.process_time() - t1, 1)
    return out


def _stack(trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def _voxels(model, P):
    """(..., N, 2) metres -> (..., 2, n) voxel units in evogym's point order."""
    keep = np.asarray(model.point_mask)
    return np.swapaxes(np.asarray(P)[..., keep, :], -1, -2) / 0.1


def _evogym_path(res) -> np.ndarray:
    """evogym's (T_ROLL + 1, 2, n) positions; after an unstable stop the last snapshot stays."""
    P = res["pos"]
    return np.concatenate([P, np.repeat(P[-1:], T_ROLL + 1 - len(P), 0)])


# --- the measurement ---------------------------------------------------------------------------

def _step_div(model, one, P_exact, res) -> float:
    """Largest |fast env step from exact state t - exact state t + 1| (voxel units, every point)
    over the steps before evogym's unstable stop, if any."""
    T = T_ROLL if res["unstable_step"] < 0 else int(res["unstable_step"])
    if T == 0:
        return 0.0
    return float(np.abs(_voxels(model, one[:T]) - _voxels(model, P_exact[1:T + 1])).max())


def substep_errors(model, fast, exact) -> dict:
    """Relative errors of fast mode's substep against exact mode's, one per state.

    pos: max |dpos| / max |pos| over the movable points (metres); vel: max |dvel| / max |vel|
    over them (after the substep); force: max |dF| / max |F| of the contact forces over every
    point (no contact in both: 0; a force where exact mode has none: inf). Also whether the two
    modes agree on the substep's unstable flag in every state."""
    mov = np.asarray(model.point_free)
    fp, fv, fbad, fcf = (np.asarray(x) for x in fast)
    ep, ev, ebad, ecf = (np.asarray(x) for x in exact)

    def rel(a, b, pts):
        err = np.abs(a - b)[:, pts].max(axis=(1, 2))
        scale = np.abs(b)[:, pts].max(axis=(1, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(err == 0, 0.0, err / scale)

    return {"pos": rel(fp, ep, mov), "vel": rel(fv, ev, mov), "force": rel(fcf, ecf, mov),
            "force_scale": np.abs(ecf)[:, mov].max(axis=(1, 2)),
            "unstable_equal": bool(np.array_equal(fbad, ebad))}


def nudge_start(model, seed):
    """The model with its movable points' initial positions moved by one ulp each (random side,
    seeded): exact mode from there shows evogym's sensitivity to its state's last bits, also
    where the actions cannot reach (a loose object the robot never touches)."""
    mov = np.asarray(model.point_free)
    p = np.asarray(model.pos0)
    moved = nudge(p, seed)
    return model.replace(pos0=jnp.asarray(np.where(mov[:, None], moved, p)))


def measure(task: str, bodies, results, n_nudged: int = N_NUDGED, n_state_nudged: int = 0,
            seconds=None, one_step: bool = False) -> list[dict]:
    """Both measurements for every body of one task: `bodies` [(name, body)], `results`
    evogym's recordings of them (`record`). Two programs: every exact rollout of the task in one
    vmapped call (per body the unperturbed one, `n_nudged` with nudged actions and
    `n_state_nudged` from nudged initial positions, reported only), then every fast rollout
    with the fast substeps from the unperturbed exact states. One row per body; the programs'
    compile and run CPU seconds go into the dict `seconds` if given. `one_step`: also a third
    program, fast mode's whole env step from each exact state, against exact mode's next state
    (`step_div`: rounding only, unless a contact is missed inside the step)."""
    seconds = {} if seconds is None else seconds
    models = [model_of(task, b, r) for (_, b), r in zip(bodies, results)]
    acts = [sim.pad_actions(m, actions(task, k, b))[:T_ROLL]
            for k, ((_, b), m) in enumerate(zip(bodies, models))]
    ti, R = C.ALL_TASKS.index(task), 1 + n_nudged + n_state_nudged
    ex_models, ex_acts = [], []
    for k, (m, a) in enumerate(zip(models, acts)):
        n = int(m.n_actuators)
        for j in range(R):
            b = a.copy()
            if 1 <= j <= n_nudged:
                b[:, :n] = nudge(a[:, :n], (ti, k, j))
            ex_acts.append(b)
            ex_models.append(nudge_start(m, (ti, k, j, 1)) if j > n_nudged else m)
    P_ex, states, sub_ex, of_ex = _timed("exact", _EXACT, _stack(ex_models),
                                         jnp.asarray(np.stack(ex_acts)), seconds=seconds)
    states = jax.tree.map(lambda x: x[::R], states)          # the unperturbed rollouts
    P_fa, sub_fa, of_fa = jax.device_get(_timed("fast", _fast(models), _stack(models),
                                                jnp.asarray(np.stack(acts)), states,
                                                seconds=seconds))
    P_one = None if not one_step else jax.device_get(
        _timed("fast_one_step", _fast_one(models), _stack(models), jnp.asarray(np.stack(acts)),
               states, seconds=seconds))
    P_ex, states, sub_ex, of_ex = jax.device_get((P_ex, states, sub_ex, of_ex))
    rows = []
    for k, ((name, _), m, res) in enumerate(zip(bodies, models, results)):
        ref = _evogym_path(res)
        div = [np.abs(_voxels(m, P_ex[R * k + j]) - ref).max() for j in range(R)]
        dfast = np.abs(_voxels(m, P_fa[k]) - ref).reshape(T_ROLL + 1, -1).max(1)
        nr = int(m.n_robot_points)                  # evogym lists the robot's points first
        robot = lambda P: np.abs(_voxels(m, P)[..., :nr] - ref[..., :nr]).max()  # noqa: E731
        nudged = max(div[1:1 + n_nudged])
        bound = max(YARDSTICK * nudged, FLOOR)
        errs = substep_errors(m, [x[k] for x in sub_fa], [x[R * k] for x in sub_ex])
        over = np.flatnonzero(dfast > bound)
        rows.append({
            "task": task, "body": name, "steps": T_ROLL, "nudged_runs": n_nudged,
            "evogym_unstable_step": int(res["unstable_step"]),
            "overflow": bool(of_fa[k] or of_ex[R * k:R * k + R].any()),
            "exact_div": float(div[0]),                 # 0.0: exact mode is evogym's bits
            "nudged_div": float(nudged), "fast_div": float(dfast.max()),
            "state_nudged_div": float(max(div[1 + n_nudged:])) if n_state_nudged else None,
            "ratio": float(dfast.max() / nudged) if nudged > 0 else float("inf"),
            "bound": bound, "passes": bool(dfast.max() <= bound),
            "first_step_over": int(over[0]) if len(over) else None,
            "fast_div_at_50": float(dfast[:51].max()),
            # the robot's own points alone (the rest: packages, blocks, beams, bridges)
            "fast_div_robot": float(robot(P_fa[k])),
            "nudged_div_robot": float(max(robot(P_ex[R * k + j]) for j in range(1, 1 + n_nudged))),
            "step_div": None if P_one is None else _step_div(m, P_one[k], P_ex[R * k], res),
            "substep_pos": float(errs["pos"].max()), "substep_vel": float(errs["vel"].max()),
            "substep_force": float(errs["force"].max()),
            "substep_worst_step": {q: int(np.argmax(errs[q])) for q in ("pos", "vel", "force")},
            "contact_states": int((errs["force_scale"] > 0).sum()),
            "substep_unstable_equal": errs["unstable_equal"],
        })
    return rows


def row_text(r: dict) -> str:
    state = "" if r["state_nudged_div"] is None else f" (state-nudged {r['state_nudged_div']:.2e})"
    return (f"{r['task']:<22} {r['body']:<14} fast {r['fast_div']:.2e}  "
            f"nudged {r['nudged_div']:.2e}{state}"
            f"  ratio {r['ratio']:.3g}  {'ok ' if r['passes'] else 'OVER'}  substep rel: pos "
            f"{r['substep_pos']:.1e} vel {r['substep_vel']:.1e} force {r['substep_force']:.1e}"
            f"  (contacts in {r['contact_states']}/{r['steps']} states)"
            + (f"  robot alone: fast {r['fast_div_robot']:.2e} nudged {r['nudged_div_robot']:.2e}"
               if "fast_div_robot" in r else "")
            + (f"  one env step {r['step_div']:.1e}" if r.get("step_div") is not None else ""))
