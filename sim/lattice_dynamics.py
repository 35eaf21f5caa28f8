"""Fast mode's dynamics on the lattice engine (`sim/lattice.py`): the spring forces, drag,
gravity and ground (`_slope`), RK4 over the slots (`_rk4`), the edge-length projection
(`_project_edges`) and evogym's Gauss-Seidel RIGID pass (`_project_rigid`, in waves of voxels
that share no vertex), and one substep (`_substep`: contacts, RK4, projections, instability).
`_substep` looks up `_project_edges` and `_project_rigid` here at call time (the profiling
benchmarks switch a projection off by swapping it in this module: `benchmarks/common.py`).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import constants as C
from .lattice_base import _corners, _family_to_corners, _springs, _to_vertices, units
from .lattice_build import CORNERS, SIDES
from .lattice_contacts import _contacts


class Slots(NamedTuple):
    """The substep loop's state on the lattice slots: positions, velocities and vel_true (S, B)
    each (`Lattice.point_of_slot`; 0 on unused slots), and per env (B,) whether it went
    unstable (then frozen) and whether a contact list overflowed."""
    x: jax.Array
    y: jax.Array
    vx: jax.Array
    vy: jax.Array
    vtx: jax.Array
    vty: jax.Array
    unstable: jax.Array
    overflow: jax.Array


def _spring_forces(lat, X4, Y4, rest_eq, H, W):
    cx, cy = _corners(X4, lat.sel, H, W), _corners(Y4, lat.sel, H, W)
    qx, qy = _springs(cx, cy)
    d = jnp.sqrt(qx * qx + qy * qy)
    safe = jnp.where(lat.spring_mask, d, 1.0)
    # a slot pair without a spring adds nothing, also where its ends are NaN (the empty column
    # between the robot and a free object joins two objects: NaN must not cross it)
    s = ((d - rest_eq) * lat.stiff) / safe
    m = lat.spring_mask
    fx = _to_vertices(_family_to_corners(jnp.where(m, qx * s, 0.0)), lat.sel, H, W)
    fy = _to_vertices(_family_to_corners(jnp.where(m, qy * s, 0.0)), lat.sel, H, W)
    return fx, fy


def _lengths(lat, X4, Y4, H, W):
    cx, cy = _corners(X4, lat.sel, H, W), _corners(Y4, lat.sel, H, W)
    qx, qy = _springs(cx, cy)
    return qx, qy, jnp.sqrt(qx * qx + qy * qy)


def _gate(accel, pred, fn, skip, *args):
    """`fn(*args)` where `pred` holds, else `skip(*args)` (the same values where `fn` would
    change nothing). CPU shape: a `cond` that skips the work; accelerator shape: `fn` always,
    in line with its neighbours (a branch taken in nearly every substep of a large batch only
    splits the program's kernels)."""
    if accel:
        return fn(*args)
    return lax.cond(pred, fn, skip, *args)


def _slope(lat, X4, Y4, VX4, VY4, rest_eq, CFX, CFY, H, W, accel=False):
    fx, fy = _spring_forces(lat, X4, Y4, rest_eq, H, W)
    fx = fx + VX4 * (-C.DRAG) + CFX
    u = units(lat.scale)
    fy = fy + VY4 * (-C.DRAG) + (-u.gravity) + CFY

    def ground(fx, fy):
        below = Y4 < 0
        Ng = jnp.where(below, Y4, 0.0) * -C.K_GROUND
        ft = jnp.tanh((VX4 * Ng) * u.ground_mu)
        return fx + (-10 * C.MU_D) * (Ng * jnp.where(below, ft, 0.0)), fy + Ng

    # over real points only: the padding slots fall under gravity inside RK4's stages (their
    # update is dropped), which made the test pass in every substep; on a real point above
    # the ground the branch adds exactly zero, so skipping it changes no bit
    real = lat.slot_mask.reshape(Y4.shape)
    return _gate(accel, jnp.any((Y4 < 0) & real), ground, lambda a, b: (a, b), fx, fy)


def _project_edges(lat, X4, Y4, H, W, accel=False):
    qx, qy, d = _lengths(lat, X4, Y4, H, W)
    L0 = lat.rest
    safe = jnp.where(lat.spring_mask, d, 1.0)
    r = d / L0
    over = (d - L0 * C.EDGE_HI) / (safe * 2)
    under = (d - L0 * C.EDGE_LO) / (safe * 2)
    is_over, is_under = lat.spring_mask & (r > C.EDGE_HI), lat.spring_mask & (r < C.EDGE_LO)

    def correct(XY):
        k = jnp.where(is_over, over, 0.0) + jnp.where(is_under, under, 0.0)
        use = is_over | is_under          # evogym's correction of a NaN spring is zero, too
        cx = _to_vertices(_family_to_corners(jnp.where(use, qx * k * C.EDGE_GAIN, 0.0)),
                          lat.sel, H, W)
        cy = _to_vertices(_family_to_corners(jnp.where(use, qy * k * C.EDGE_GAIN, 0.0)),
                          lat.sel, H, W)
        if lat.window is not None:               # evogym moves no pinned point here
            keep = lat.pinned.reshape(cx.shape)
            cx, cy = jnp.where(keep, 0.0, cx), jnp.where(keep, 0.0, cy)
        return XY[0] + cx, XY[1] + cy

    # the correction is zero unless a spring of the batch is outside its range (a NaN spring
    # runs it too, for simplicity; it adds nothing there)
    off = lat.spring_mask & ~((r <= C.EDGE_HI) & (r >= C.EDGE_LO))
    return _gate(accel, jnp.any(off), correct, lambda XY: XY, (X4, Y4))


def _rigid_violated(d, L):
    r = d / L
    return ~(r < C.RIGID_HI) | ~(r > C.RIGID_LO)


@functools.lru_cache(maxsize=None)
def _gs_waves(cells, H, W):
    """The RIGID pass's voxels `cells` (flat, scan order) in waves: voxel (r, c) goes to wave
    c + 2 r. A voxel shares a point only with its 8 neighbours, and the ones before it in scan
    order ((r, c-1) and the three above) are in earlier waves, the ones after it in later
    waves, so the waves in order give the scan order's result; the voxels of one wave share no
    vertex. Per wave: the voxels' (y, x) and their corners' flat slots (slot 0 and 1 of the
    corner vertices TL, TR, BL, BR), as numpy arrays."""
    V = (H + 1) * (W + 1)
    waves = {}
    for v in cells:
        r, c = divmod(v, W)
        waves.setdefault(c + 2 * r, []).append((r, c))
    out = []
    for t in sorted(waves):
        rc = np.asarray(waves[t])
        vert = np.stack([(rc[:, 0] + dr) * (W + 1) + rc[:, 1] + dc for dr, dc in CORNERS])
        out.append((rc[:, 0], rc[:, 1], vert, vert + V))      # (n,), (n,), (4, n), (4, n)
    return tuple(out)


def _rigid_tables(lat, H, W):
    """Per wave of the RIGID pass (`_gs_waves`): its voxels' corner slot choice (4, n, B),
    RIGID flag (n, B) and side rest lengths (4, n, B). They hold for the whole env step, so
    `_run` gathers them once, outside the substep loop."""
    return tuple((lat.sel[:, r, c], lat.rigid[r, c], lat.gs_rest[:, r, c])
                 for r, c, _, _ in _gs_waves(lat.gs_cells, H, W))


def _project_rigid(lat, X4, Y4, H, W, tables=None, accel=False):
    """evogym's Gauss-Seidel pass over RIGID voxels in scan order (top, right, bottom, left),
    run only when some RIGID side of the batch is outside +-3 % (otherwise it changes nothing).
    It visits `lat.gs_cells` only (objects share no point, so their order does not matter),
    a wave of voxels that share no vertex at a time (`_gs_waves`): the same operations on the
    same values as the voxel-by-voxel loop, in far fewer (vectorised) steps. Written so that
    XLA's CPU backend makes few kernels of it (about 160 for a 5 x 5 capacity, 549 before):
    x and y in one array, each side's three quotients in one division, each side's update one
    single-output operation, and the wave tables (`tables`, from `_rigid_tables`) gathered
    once per env step."""
    # the check, over the columns the pass visits only (the robot's, a RIGID package's)
    cols = sorted({v % W for v in lat.gs_cells})
    c0, c1 = cols[0], cols[-1] + 1
    Wg = c1 - c0
    sel_g = lat.sel[:, :, c0:c1]
    cx, cy = (_corners(A[:, :, c0:c1 + 1], sel_g, H, Wg) for A in (X4, Y4))
    bad = False
    for s, (a, b) in enumerate(SIDES):
        qx, qy = cx[a] - cx[b], cy[a] - cy[b]
        bad = bad | (lat.rigid[:, c0:c1] & _rigid_violated(jnp.sqrt(qx * qx + qy * qy),
                                                           lat.gs_rest[s][:, c0:c1]))
    B = X4.shape[-1]
    S = 2 * (H + 1) * (W + 1)

    def run(XY):
        # x and y as one (2, S, B) array: one gather and one scatter per wave
        P = jnp.stack([A.reshape(S, B) for A in XY])
        waves = _gs_waves(lat.gs_cells, H, W)
        end = np.arange(4)[:, None, None, None]                          # corner of pts
        for (r, c, s0, s1), (sel, rig, L) in zip(waves, tables or _rigid_tables(lat, H, W)):
            n = len(r)
            rows = np.concatenate([s0.reshape(-1), s1.reshape(-1)])       # (8 n,)
            old = P[:, rows].reshape(2, 2, 4, n, B)                       # (xy, slot, corner, ..)
            # the corners (4, xy, n, B) as one array; each side's update writes all of it
            # (where its ends are), so every step is one single-output operation
            pts = jnp.where(sel[:, None], jnp.moveaxis(old[:, 1], 1, 0),
                            jnp.moveaxis(old[:, 0], 1, 0))
            for s, (a, b) in enumerate(SIDES):
                q = pts[a] - pts[b]
                d = jnp.sqrt(q[0] * q[0] + q[1] * q[1])
                # the three quotients as one operation (XLA keeps each divide with a
                # broadcasting consumer in a kernel of its own)
                rr, over, under = (jnp.stack([d, d - L[s] * C.RIGID_HI, d - L[s] * C.RIGID_LO])
                                   / jnp.stack([L[s], d * 2, d * 2]))
                use_o, use_u = ~(rr < C.RIGID_HI) & rig, ~(rr > C.RIGID_LO) & rig
                k = (jnp.where(use_o, q * over, 0.0) + jnp.where(use_u, q * under, 0.0)) * C.RIGID_GAIN
                pts = jnp.where(end == a, pts - k[None], jnp.where(end == b, pts + k[None], pts))
            p = jnp.moveaxis(pts, 0, 1)                                   # (xy, 4, n, B)
            new = jnp.concatenate([jnp.where(sel[None], old[:, 0], p),
                                   jnp.where(sel[None], p, old[:, 1])], axis=1)  # (xy, 8, n, B)
            P = P.at[:, rows].set(new.reshape(2, 8 * n, B))
        return P[0].reshape(X4.shape), P[1].reshape(Y4.shape)

    return _gate(accel, jnp.any(bad), run, lambda XY: XY, (X4, Y4))


_RK4_C = (0.0, 0.5, 0.5, 1.0)     # where each stage evaluates (fraction of the previous one)
_RK4_W = (1.0, 2.0, 2.0, 1.0)     # its weight in the sum


def _rk4(lat, X4, Y4, VX4, VY4, rest_eq, CFX, CFY, H, W, accel=False):
    """Classic RK4 over the slots: stage i evaluates at (X + k_{i-1} c_i, V + a_{i-1} c_i) and
    adds w_i (k_i, a_i); the sum is ((k1 + 2 k2) + 2 k3) + k4, as in exact mode. Padding slots
    keep their values. CPU shape: a 4-stage loop (one slope evaluation in the program, a small
    program); accelerator shape: the four stages in line, so that XLA can fuse across them."""
    h = C.DT
    cs, ws = jnp.asarray(_RK4_C, X4.dtype), jnp.asarray(_RK4_W, X4.dtype)

    def stage(i, c):
        kx, ky, ax, ay, sx, sy, svx, svy = c
        ci = cs[i]
        ux, uy = VX4 + ax * ci, VY4 + ay * ci
        nkx, nky = ux * h, uy * h
        fx, fy = _slope(lat, X4 + kx * ci, Y4 + ky * ci, ux, uy, rest_eq, CFX, CFY, H, W, accel)
        nax, nay = fx * h, fy * h
        w = ws[i]
        return (nkx, nky, nax, nay, sx + nkx * w, sy + nky * w, svx + nax * w, svy + nay * w)

    z = jnp.zeros_like(X4)
    if accel:
        out = (z,) * 8
        for i in range(4):
            out = stage(i, out)
    else:
        out = lax.fori_loop(0, 4, stage, (z,) * 8)
    m = lat.slot_mask.reshape(X4.shape)
    if lat.window is not None:                   # pinned points never move
        m = m & ~lat.pinned.reshape(X4.shape)
    upd = lambda a, acc: jnp.where(m, a + acc / 6.0, a)
    return upd(X4, out[4]), upd(Y4, out[5]), upd(VX4, out[6]), upd(VY4, out[7])


def _substep(lat, s: Slots, goals, H, W, near=None, rigid_tables=None, accel=False) -> Slots:
    """One substep in evogym's order: contact forces, RK4, the edge and RIGID projections, the
    instability test. An env that went unstable keeps its state."""
    S, B = s.x.shape
    shape4 = (2, H + 1, W + 1, B)
    CFX, CFY, self_count, over = _contacts(lat, s.x, s.y, s.vtx, s.vty, H, W, near, accel)
    X4, Y4 = s.x.reshape(shape4), s.y.reshape(shape4)
    VX4, VY4 = s.vx.reshape(shape4), s.vy.reshape(shape4)
    CFX, CFY = CFX.reshape(shape4), CFY.reshape(shape4)
    _, _, d = _lengths(lat, X4, Y4, H, W)
    rest_eq = d + (goals - d) * C.ACT_RATE
    NX, NY, NVX, NVY = _rk4(lat, X4, Y4, VX4, VY4, rest_eq, CFX, CFY, H, W, accel)
    m = lat.slot_mask.reshape(shape4)
    PX, PY = _project_edges(lat, NX, NY, H, W, accel)
    PX, PY = _project_rigid(lat, PX, PY, H, W, rigid_tables, accel)
    PX, PY = jnp.where(m, PX, NX), jnp.where(m, PY, NY)
    flat = lambda a: a.reshape(S, B)
    PX, PY, NVX, NVY = flat(PX), flat(PY), flat(NVX), flat(NVY)
    now_bad = self_count > lat.n_surface
    keep = lambda old, new: jnp.where(s.unstable, old, new)
    return Slots(keep(s.x, PX), keep(s.y, PY), keep(s.vx, NVX), keep(s.vy, NVY),
                 keep(s.vtx, (PX - s.x) / C.DT), keep(s.vty, (PY - s.y) / C.DT),
                 s.unstable | now_bad, s.overflow | (over & ~s.unstable))
