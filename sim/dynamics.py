"""One environment step of evogym: 30 substeps of contacts, RK4, projection (docs/physics.md §3).

Pure functions of (model, state[, action]); callers jit at the top. `mode="exact"` reproduces
evogym's bits on an x86-64 CPU when compiled with `EXACT_COMPILER_OPTIONS` (no FMA contraction).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from . import constants as C
from . import lattice
from .batching import batched_like, false_like
from .contacts import contact_forces, contact_forces_fast
from .exactmath import glibc_tanh, no_contraction, runtime_zero
from .stability import unstable as _unstable
from .types import Model, State

# XLA reassociates literal products and rewrites divisions (algsimp), and LLVM contracts
# a*b+c into FMAs, also inside fused kernels at optimisation level 0 (that was the "fusion"
# bit change); evogym does neither (docs/physics.md §6). Exact mode therefore keeps algsimp off and
# makes every product opaque to contraction itself (`exactmath.no_contraction`, applied by
# `step`), so fusion and the default optimisation level stay on. Code outside `step` that
# must be exact under these options (e.g. observations) needs `no_contraction` too.
EXACT_COMPILER_OPTIONS = {"xla_disable_hlo_passes": "algsimp"}
MODES = ("fast", "exact")


def init(model: Model) -> State:
    """The state right after loading (evogym's history[0]); batched wherever the model is."""
    p = model.pos0
    z, t, o = batched_like((jnp.zeros_like(p), jnp.zeros((), jnp.int32), jnp.zeros((), bool)),
                           false_like(p))
    return State(pos=p, vel=z, pos_last=p, vel_true=z, snap_pos=p, snap_vel=z, time=t, overflow=o)


def actuator_goals(model: Model, action: jax.Array) -> jax.Array:
    """(S,) target rest lengths: mean of the owning actuators' actions times L0 (docs/physics.md §2.6)."""
    a = jnp.clip(action, C.ACTION_LOW, C.ACTION_HIGH)
    a = jnp.where(jnp.abs(a) < 1e-8, 0.0, a)
    first = a[jnp.maximum(model.act_slot[:, 0], 0)]
    second = a[jnp.maximum(model.act_slot[:, 1], 0)]
    total = jnp.where(model.act_count >= 2, first + second, first)
    cnt = jnp.where(model.act_count > 0, model.act_count, 1.0)
    return jnp.where(model.act_count > 0, total * (model.rest / cnt), model.rest)


def _edge_vectors(model: Model, L):
    """Spring vectors a - b and lengths from local positions L = [movable; pinned ends]."""
    qx = L[model.mesh.spring_a, 0] - L[model.mesh.spring_b, 0]
    qy = L[model.mesh.spring_a, 1] - L[model.mesh.spring_b, 1]
    return qx, qy, jnp.sqrt(qx * qx + qy * qy)


def _local(model: Model, Pm):
    return jnp.concatenate([Pm, model.mesh.pin_pos], axis=0)


def _ordered_point_sum(model: Model, start, fx, fy):
    """start[p] + sum_j sign_j * f[inc_j] in the C++ per-point order (a-sides, then b-sides)."""
    acc = start
    for j in range(model.mesh.inc_edge.shape[1]):
        e, s = model.mesh.inc_edge[:, j], model.mesh.inc_sign[:, j]
        upd = jnp.stack([acc[:, 0] + s * fx[e], acc[:, 1] + s * fy[e]], axis=-1)
        acc = jnp.where((s != 0)[:, None], upd, acc)
    return acc


def _scatter_point_sum(model: Model, start, fx, fy):
    """start[p] + sum over springs (+f at the b end, -f at the a end), any order (fast mode):
    one scatter-add per coordinate instead of `_ordered_point_sum`'s chain of selects."""
    n = start.shape[0] + model.mesh.pin_pos.shape[0]
    ends = jnp.concatenate([model.mesh.spring_a, model.mesh.spring_b])
    out = [jnp.zeros(n).at[ends].add(jnp.concatenate([-f, f]))[:start.shape[0]] for f in (fx, fy)]
    return start + jnp.stack(out, axis=-1)


def _point_sum(exact: bool):
    """Per-point spring sum: evogym's order in exact mode, one scatter per coordinate in fast."""
    return _ordered_point_sum if exact else _scatter_point_sum


def _ground_tanh(model: Model, arg, below):
    # no task's terrain reaches y < 0: skip the exact tanh unless a point is below the plane
    return lax.cond(jnp.any(below), lambda v: glibc_tanh(v, model.mesh.exact_consts),
                    jnp.zeros_like, arg)


def _slope(model: Model, P, V, rest_eq, CF, exact):
    qx, qy, d = _edge_vectors(model, _local(model, P))
    safe = jnp.where(model.mesh.spring_mask, d, 1.0)
    s = ((d - rest_eq) * model.mesh.stiff) / safe
    force = _point_sum(exact)(model, jnp.zeros_like(P), qx * s, qy * s)
    force = force + V * (-C.DRAG)
    fy = force[:, 1] + (-C.GRAVITY)
    fx = force[:, 0]
    fx, fy = fx + CF[:, 0], fy + CF[:, 1]
    below = P[:, 1] < 0
    Ng = jnp.where(below, P[:, 1], 0.0) * -model.mesh.k_ground
    fy = fy + Ng
    arg = (V[:, 0] * Ng) * model.mesh.mu_d
    ft = _ground_tanh(model, arg, below) if exact else jnp.tanh(arg)
    fx = fx + (-10 * C.MU_D) * (Ng * jnp.where(below, ft, 0.0))
    return jnp.stack([fx, fy], axis=-1)


def _rk4(model: Model, pos, vel, rest_eq, CF, exact):
    h = C.DT
    f = lambda P, V: _slope(model, P, V, rest_eq, CF, exact)
    k1p, k1v = vel * h, f(pos, vel) * h
    k2p, k2v = (vel + k1v * 0.5) * h, f(pos + k1p * 0.5, vel + k1v * 0.5) * h
    k3p, k3v = (vel + k2v * 0.5) * h, f(pos + k2p * 0.5, vel + k2v * 0.5) * h
    k4p, k4v = (vel + k3v) * h, f(pos + k3p, vel + k3v) * h
    Tp = (((k1p + 2 * k2p) + 2 * k3p) + k4p) / model.mesh.six
    Tv = (((k1v + 2 * k2v) + 2 * k3v) + k4v) / model.mesh.six
    m = model.mesh.mov_mask[:, None]
    return jnp.where(m, pos + Tp, pos), jnp.where(m, vel + Tv, vel)


def _project_edges(model: Model, pos, exact: bool):
    """Jacobi pass: every edge outside +-25 % of L0 pulls its free ends back (docs/physics.md §3.4)."""
    qx, qy, d = _edge_vectors(model, _local(model, pos))
    L0 = model.rest
    safe = jnp.where(model.mesh.spring_mask, d, 1.0)
    r = d / L0
    over = (d - L0 * C.EDGE_HI) / (safe * 2)
    under = (d - L0 * C.EDGE_LO) / (safe * 2)
    real = model.mesh.spring_mask
    is_over, is_under = real & (r > C.EDGE_HI), real & (r < C.EDGE_LO)
    cx = (jnp.where(is_over, qx * over, 0.0) + jnp.where(is_under, qx * under, 0.0)) * C.EDGE_GAIN
    cy = (jnp.where(is_over, qy * over, 0.0) + jnp.where(is_under, qy * under, 0.0)) * C.EDGE_GAIN
    new = _point_sum(exact)(model, pos, cx, cy)
    return jnp.where(model.mesh.mov_mask[:, None], new, pos)


def _rigid_terms(model: Model, pos, e):
    """Violation test and correction of Gauss-Seidel entries `e` (any shape) at `pos`."""
    spring = model.mesh.gs_edge[e]
    a, b = model.mesh.spring_a[spring], model.mesh.spring_b[spring]
    qx, qy = pos[a, 0] - pos[b, 0], pos[a, 1] - pos[b, 1]
    d = jnp.sqrt(qx * qx + qy * qy)
    L = model.rest[spring]
    r = d / L
    mask = model.mesh.gs_mask[e]
    safe = jnp.where(mask, d, 1.0)
    over = (d - L * C.RIGID_HI) / (safe * 2)
    under = (d - L * C.RIGID_LO) / (safe * 2)
    use_o, use_u = ~(r < C.RIGID_HI), ~(r > C.RIGID_LO)
    cx = (jnp.where(use_o, qx * over, 0.0) + jnp.where(use_u, qx * under, 0.0)) * C.RIGID_GAIN
    cy = (jnp.where(use_o, qy * over, 0.0) + jnp.where(use_u, qy * under, 0.0)) * C.RIGID_GAIN
    return mask & (use_o | use_u), a, b, cx, cy


def _project_rigid(model: Model, pos):
    """Gauss-Seidel pass over RIGID side edges (docs/physics.md §3.4). Edges inside +-3 % change nothing,
    so the loop jumps from one violated edge to the next, in sequence order. The violation
    flags are computed once; a correction moves two points, so afterwards only the entries
    sharing a point with it (`gs_near`) are tested again: each flag is always the one the
    sequential pass would see, at a fraction of re-testing every edge."""
    G = model.mesh.gs_edge.shape[0]
    idx = jnp.arange(G)

    def cond(carry):
        return carry[0] < G

    def body(carry):
        t, pos, act = carry
        j = jnp.argmax(act & (idx >= t))
        any_ = act[j] & (j >= t)
        _, a, b, cx, cy = _rigid_terms(model, pos, j)
        c = jnp.stack([cx, cy])
        pos = jnp.where(any_, pos.at[a].add(-c).at[b].add(c), pos)
        near = model.mesh.gs_near[j]
        act = act.at[near].set(_rigid_terms(model, pos, near)[0])
        return jnp.where(any_, j + 1, G), pos, act

    L = _local(model, pos)
    act = _rigid_terms(model, L, idx)[0]
    L = lax.while_loop(cond, body, (jnp.zeros((), idx.dtype), L, act))[1]
    return jnp.where(model.mesh.mov_mask[:, None], L[: pos.shape[0]], pos)


def engine(model: Model, mode: str) -> str:
    """The engine that steps `model` in `mode` (`MODES`): "exact" (exact mode, on the model's
    `mesh`), "lattice" (fast mode where the model has its lattice) or "earlier" (fast mode on
    the earlier path: `mesh` and `earlier`). ValueError naming the missing terms when the model
    was built without them (`sim.build(..., modes=)`)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    name = "exact" if mode == "exact" else "lattice" if model.lattice is not None else "earlier"
    needs = {"exact": ("mesh",), "earlier": ("mesh", "earlier"), "lattice": ("lattice",)}[name]
    missing = [n for n in needs if getattr(model, n) is None]
    if missing:
        raise ValueError(f"this model was built without the terms of {mode} mode "
                         f"({', '.join(missing)} missing): build it with "
                         f"sim.build(..., modes=(..., {mode!r}))")
    return name


def substep(model: Model, state: State, goals: jax.Array, exact: bool):
    """One substep of dt = 1e-4 s. Returns the new state and evogym's instability flag."""
    if engine(model, "exact" if exact else "fast") == "lattice":
        return _lattice_substeps(model, state, goals, 1)
    return _mesh_substep(model, state, goals, exact)


def _mesh_substep(model: Model, state: State, goals: jax.Array, exact: bool):
    """One substep of the mesh engines: exact mode's contacts or the earlier fast path's."""
    if exact:
        CF, self_count, overflow = contact_forces(model, state.pos, state.vel_true)
    else:
        CF, self_count, overflow = contact_forces_fast(model, state.pos, state.vel_true)
    mi = model.mesh.mov_idx
    Pm, Vm = state.pos[mi], state.vel[mi]
    _, _, d = _edge_vectors(model, _local(model, Pm))
    rest_eq = d + (goals - d) * C.ACT_RATE
    Pm, Vm = _rk4(model, Pm, Vm, rest_eq, CF[mi], exact)
    Pm = _project_edges(model, Pm, exact)
    Pm = _project_rigid(model, Pm)
    pos, vel = state.pos.at[mi].set(Pm), state.vel.at[mi].set(Vm)
    vel_true = (pos - state.pos_last) / model.mesh.dt
    unstable = _unstable(model, state.pos, self_count)      # boxes of the substep's start
    new = state.replace(pos=pos, vel=vel, pos_last=pos, vel_true=vel_true,
                        overflow=state.overflow | overflow)
    return new, unstable


def step(model: Model, state: State, action: jax.Array, mode: str = "fast"):
    """One env step (30 substeps) -> (state, unstable).

    `action` has length `model.action_capacity`: evogym's action order first, padding ignored;
    values are clipped to [0.6, 1.6]. If a substep reports the self-collision instability the
    remaining substeps are skipped and the visible snapshot (`snap_pos`, `snap_vel`, `time`)
    keeps the previous step, as evogym does.
    """
    f32 = model.pos0.dtype == jnp.float32
    if f32 and mode == "exact":
        raise ValueError("exact mode computes in float64: build the model with "
                         "precision='float64' (a float32 model runs in fast mode only)")
    name = engine(model, mode)
    if name == "exact":
        return no_contraction(_step_exact, lambda m, s, a: runtime_zero(m.mesh.exact_consts))(
            model, state, action)
    if f32:
        action = jnp.asarray(action, jnp.float32)      # no float64 in a float32 program
    goals = actuator_goals(model, action)
    if name == "lattice":
        state, unstable = _lattice_substeps(model, state, goals, C.SUBSTEPS)
        return _snapshot(state, unstable), unstable
    return _mesh_step(model, state, goals, False)


def _lattice_substeps(model: Model, state: State, goals, n: int):
    """`n` substeps of the lattice engine (fast mode), stopping at an unstable one."""
    pos, vel, vel_true, unstable, overflow = lattice.advance(model, state, goals, n)
    new = state.replace(pos=pos, vel=vel, pos_last=pos, vel_true=vel_true,
                        overflow=state.overflow | overflow)
    return new, unstable


def _step_exact(model, state, action):
    return _mesh_step(model, state, actuator_goals(model, action), True)


def _mesh_step(model: Model, state: State, goals, exact: bool):
    """30 substeps of a mesh engine, the rest skipped after an unstable one."""
    def one(carry, _):
        st, bad = carry
        new, now_bad = lax.cond(bad, lambda s: (s, jnp.bool_(False)),
                                lambda s: _mesh_substep(model, s, goals, exact), st)
        return (new, bad | now_bad), None

    (state, unstable), _ = lax.scan(one, (state, false_like(state.pos)), None,
                                    length=C.SUBSTEPS)
    return _snapshot(state, unstable), unstable


def _snapshot(state: State, unstable):
    """evogym saves the step's snapshot and advances its clock only when it was stable."""
    return state.replace(
        snap_pos=jnp.where(unstable, state.snap_pos, state.pos),
        snap_vel=jnp.where(unstable, state.snap_vel, state.vel),
        time=jnp.where(unstable, state.time, state.time + 1))


def contact_forces_at(model: Model, state: State, mode: str = "fast") -> jax.Array:
    """(N, 2) contact forces the next substep would apply from `state` (evogym point order)."""
    name = engine(model, mode)
    if name == "exact":
        return no_contraction(lambda m, s: contact_forces(m, s.pos, s.vel_true)[0],
                              lambda m, s: runtime_zero(m.mesh.exact_consts))(model, state)
    if name == "lattice":
        return lattice.contact_forces(model, state)
    return contact_forces_fast(model, state.pos, state.vel_true)[0]
