"""Fast mode's lattice engine: the substep loop on the capacity lattice, batch on the minor axis.

    state, unstable = lattice.step(model, state, action)     # one env, or vmapped

`step` reads and writes `State` in evogym's point order; inside, a batch of bodies is a set of
(..., B) arrays on the lattice of `lattice_build` and every spring, projection and corner test
is a static slice of it. Under `jax.vmap` the batch axis is folded into that minor axis
(`jax.custom_batching.custom_vmap`), also through nested vmaps. Contacts use per-env records
compacted to fixed capacities (overflow flagged). The physics is evogym's (docs/engine.md);
only the summation order and tanh differ from exact mode.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_batching import custom_vmap

from . import constants as C
from .lattice_build import AROUND_DIRS, CORNERS, FAMILIES, SIDES, Lattice

K_SELF, K_POINT, K_VERTEX = 8, 16, 16     # contact records per env (robot self, robot point
#                                           in terrain cell, terrain vertex in robot cell)


# --------------------------------------------------------------------------- lattice helpers

def _corners(A, sel, H, W):
    """(2 S-planes as (2, H+1, W+1, B)) -> the four corner arrays (H, W, B) of every voxel."""
    out = []
    for k, (dr, dc) in enumerate(CORNERS):
        out.append(jnp.where(sel[k], A[1, dr:dr + H, dc:dc + W], A[0, dr:dr + H, dc:dc + W]))
    return out


def _to_vertices(F, sel, H, W):
    """Four corner arrays (H, W, B) -> their sum per vertex slot, (2, H+1, W+1, B)."""
    tot = 0.0
    for k, (dr, dc) in enumerate(CORNERS):
        pad = ((dr, 1 - dr), (dc, 1 - dc), (0, 0))
        zero = jnp.zeros_like(F[k])
        tot = tot + jnp.stack([jnp.pad(jnp.where(sel[k], zero, F[k]), pad),
                               jnp.pad(jnp.where(sel[k], F[k], zero), pad)])
    return tot


def _springs(cx, cy):
    """Spring vectors a - b of the six families: (6, H, W, B) each."""
    qx = jnp.stack([cx[a] - cx[b] for a, b in FAMILIES])
    qy = jnp.stack([cy[a] - cy[b] for a, b in FAMILIES])
    return qx, qy


def _family_to_corners(fx):
    """(6, H, W, B) spring terms f (a gets -f, b gets +f) -> four corner sums."""
    acc = [0.0] * 4
    for f, (a, b) in enumerate(FAMILIES):
        acc[a] = acc[a] - fx[f]
        acc[b] = acc[b] + fx[f]
    return acc


# --------------------------------------------------------------------------- narrow phase

def _intersect(a1x, a1y, b1x, b1y, a2x, a2y, b2x, b2y):
    d1x, d1y = b1x - a1x, b1y - a1y
    d2x, d2y = b2x - a2x, b2y - a2y
    det = -d1x * d2y + d2x * d1y
    parallel = jnp.abs(det) < 0.0001
    safe = jnp.where(parallel, 1.0, det)
    xd, yd = a2x - a1x, a2y - a1y
    t = (-d2y * xd + d2x * yd) / safe
    s = (-d1y * xd + d1x * yd) / safe
    return ~parallel & (0.0 <= t) & (t <= 1) & (0.0 <= s) & (s <= 1)


def _normalized(x, y):
    n = jnp.sqrt(x * x + y * y)
    ok = n > 0
    safe = jnp.where(ok, n, 1.0)
    return jnp.where(ok, x / safe, x), jnp.where(ok, y / safe, y)


def _inside(px, py, R):
    """evogym's point-in-quad test (boundary counts); R = corners TL, TR, BL, BR (x, y)."""
    (tlx, tly), (trx, try_), (blx, bly), (brx, bry) = [(x - px, y - py) for x, y in R]
    cr = lambda ax, ay, bx, by: ax * by - ay * bx
    a, b, c = cr(tlx, tly, trx, try_), cr(trx, try_, brx, bry), cr(brx, bry, tlx, tly)
    d, e = cr(tlx, tly, blx, bly), cr(blx, bly, brx, bry)
    return ((c * a >= 0.0) & (c * b >= 0.0)) | ((c * d >= 0.0) & (c * e >= 0.0))


def _resolve(p, vp, q, code, R, RV, sides, weight, need_p=True, need_ref=True):
    """evogym's resolve_point for a point p and every main cell around it, against one ref cell.

    p, vp: (x, y) arrays; q: 4 far ends (x, y) of the point's side edges in DIRS order; code:
    point bits (lattice_build.Lattice.point_code layout: edges, a-end flags, main cells);
    R, RV: the ref cell's corners TL, TR, BL, BR and their vel_true; sides: bit s = side s
    (top right bottom left) is a surface edge; weight: how often evogym resolves the record.
    Returns the force on p and on the ref corners (4 pairs), all weighted.
    """
    px, py = p
    cross = {}
    for d in range(4):
        qx, qy = q[d]
        is_a = (code >> (4 + d)) & 1 == 1
        a1x, a1y = jnp.where(is_a, px, qx), jnp.where(is_a, py, qy)
        b1x, b1y = jnp.where(is_a, qx, px), jnp.where(is_a, qy, py)
        for s, (i, j) in enumerate(SIDES):
            cross[d, s] = _intersect(a1x, a1y, b1x, b1y, R[i][0], R[i][1], R[j][0], R[j][1])
    dist = []
    for s, (i, j) in enumerate(SIDES):
        bx, by = R[j][0] - R[i][0], R[j][1] - R[i][1]
        L = jnp.sqrt(bx * bx + by * by)
        sx, sy = px - R[i][0], py - R[i][1]
        short = L < 0.000001
        dist.append(jnp.where(short, 1000.0, jnp.abs(bx * sy - sx * by) / jnp.where(short, 1.0, L)))
    count = [0.0] * 4
    for c, (d1, d2) in enumerate(AROUND_DIRS):
        main = (code >> (8 + c)) & 1 == 1
        cand = [main & ((sides >> s) & 1 == 1) & (cross[d1, s] | cross[d2, s]) for s in range(4)]
        best = jnp.zeros(main.shape, jnp.int32)
        bd = jnp.where(cand[0], dist[0], jnp.inf)
        for s in range(1, 4):
            better = cand[s] & (dist[s] < bd)
            best = jnp.where(better, s, best)
            bd = jnp.where(better, dist[s], bd)
        found = cand[0] | cand[1] | cand[2] | cand[3]
        for s in range(4):
            count[s] = count[s] + jnp.where(found & (best == s), weight, 0.0)
    fp = (0.0, 0.0)
    fr = [(0.0, 0.0)] * 4
    for s, (i, j) in enumerate(SIDES):
        (ax, ay), (bx, by) = R[i], R[j]
        nx, ny = _normalized(-(by - ay), bx - ax)
        md = dist[s]
        fnx = nx * C.K_CONTACT * (C.BASE_OFFSET + md)
        fny = ny * C.K_CONTACT * (C.BASE_OFFSET + md)
        ux, uy = _normalized(nx, ny)
        dp = ux * vp[0] + uy * vp[1]
        tx, ty = -uy, ux
        proj = tx * vp[0] + ty * vp[1]
        fmag = jnp.sqrt(fnx * fnx + fny * fny)
        flip = proj < 0
        proj = jnp.where(flip, -proj, proj)
        tx, ty = jnp.where(flip, -tx, tx), jnp.where(flip, -ty, ty)
        on = count[s] > 0
        if need_p or need_ref:
            th = jnp.tanh(proj / jnp.where(on, C.MU_D * fmag, 1.0))
            ffx = C.K_FRICTION * tx * (-1) * C.MU_D * fmag * th
            ffy = C.K_FRICTION * ty * (-1) * C.MU_D * fmag * th
        w = count[s]
        if need_p:
            fp = (fp[0] + w * (fnx + ux * -1 * dp * C.C_DAMP + ffx),
                  fp[1] + w * (fny + uy * -1 * dp * C.C_DAMP + ffy))
        if need_ref:
            for k in (i, j):
                dv = ux * RV[k][0] + uy * RV[k][1]
                gx = -(fnx / 2 + ux * dv * C.C_DAMP / 2 + ffx / 2)
                gy = -(fny / 2 + uy * dv * C.C_DAMP / 2 + ffy / 2)
                fr[k] = (fr[k][0] + w * gx, fr[k][1] + w * gy)
    return fp, fr


# --------------------------------------------------------------------------- compaction

def _compact(mask, K):
    """mask (S, B) -> up to K row indices per column (K, B), their validity, and overflow (B,).

    Rows are packed 64 to a word and taken lowest bit first: about 2S + 6K operations per
    column instead of a cumulative sum and K passes over S."""
    S, B = mask.shape
    nw = -(-S // 64)
    m = jnp.pad(mask, ((0, nw * 64 - S), (0, 0))).reshape(nw, 64, B)
    bits = jnp.left_shift(jnp.uint64(1), jnp.arange(64, dtype=jnp.uint64))[None, :, None]
    words = jnp.sum(jnp.where(m, bits, jnp.uint64(0)), axis=1, dtype=jnp.uint64)   # (nw, B)
    count = jnp.sum(lax.population_count(words).astype(jnp.int32), axis=0)
    rows = jnp.arange(nw, dtype=jnp.int32)[:, None]
    idx, ok = [], []
    for _ in range(K):
        w = jnp.argmax(words != 0, axis=0).astype(jnp.int32)          # first non-empty word
        wd = jnp.take_along_axis(words, w[None], axis=0)[0]
        low = wd & (~wd + jnp.uint64(1))
        j = (jnp.uint64(63) - lax.clz(low)).astype(jnp.int32) & 63
        ok.append(wd != 0)
        idx.append(jnp.minimum(w * 64 + j, S - 1))
        words = jnp.where(rows == w[None], words & ~low, words)
    return jnp.stack(idx), jnp.stack(ok), count > K


def _take(a, idx):
    """a (S, B), idx (K, B) -> (K, B): per-column gather."""
    return jnp.take_along_axis(a, idx, axis=0)


def _scatter_add(acc, idx, val):
    """acc (S, B) += val (K, B) at rows idx (K, B) of each column."""
    cols = jnp.broadcast_to(jnp.arange(acc.shape[1])[None, :], idx.shape)
    return acc.at[idx, cols].add(val)


# --------------------------------------------------------------------------- contacts

def _contacts(lat: Lattice, X, Y, VX, VY, H, W):
    """Contact forces on the robot slots (S, B) x and y, self-overlap count and overflow (B,)."""
    S, B = X.shape
    T = lat.terrain
    sel = lat.sel
    X4, Y4 = X.reshape(2, H + 1, W + 1, B), Y.reshape(2, H + 1, W + 1, B)
    cx, cy = _corners(X4, sel, H, W), _corners(Y4, sel, H, W)
    cvx = _corners(VX.reshape(X4.shape), sel, H, W)
    cvy = _corners(VY.reshape(X4.shape), sel, H, W)
    flat = lambda a: a.reshape(H * W, B)
    Cx, Cy = jnp.stack([flat(a) for a in cx]), jnp.stack([flat(a) for a in cy])    # (4, HW, B)
    Cvx, Cvy = jnp.stack([flat(a) for a in cvx]), jnp.stack([flat(a) for a in cvy])
    minx, maxx = Cx.min(axis=0), Cx.max(axis=0)                                       # (HW, B)
    miny, maxy = Cy.min(axis=0), Cy.max(axis=0)
    surf = lat.surface.reshape(H * W, B)
    code = lat.point_code
    has_main = (code >> 8) != 0                                                       # (S, B)
    FX, FY = jnp.zeros_like(X), jnp.zeros_like(Y)
    overflow = jnp.zeros((B,), bool)

    # robot self-overlap count (evogym's instability test): non-neighbour surface cell pairs
    ii, jj = _far_pairs(H, W)
    ov = ((minx[ii] <= maxx[jj]) & (maxx[ii] >= minx[jj]) & (miny[ii] <= maxy[jj])
          & (maxy[ii] >= miny[jj]) & surf[ii] & surf[jj])
    self_count = 2 * jnp.sum(ov, axis=0)

    def record_point(j):
        """Gathered data of robot point slots j (K, B): position, vel_true, far ends, code."""
        p = (_take(X, j), _take(Y, j))
        vp = (_take(VX, j), _take(VY, j))
        ds = [_take(lat.dir_slot[d], j) for d in range(4)]
        q = [(_take(X, s), _take(Y, s)) for s in ds]
        return p, vp, q, _take(code, j)

    def record_cell(i):
        """Corners and corner vel_true of robot cells i (K, B), in TL TR BL BR order."""
        R = [(_take(Cx[k], i), _take(Cy[k], i)) for k in range(4)]
        RV = [(_take(Cvx[k], i), _take(Cvy[k], i)) for k in range(4)]
        return R, RV

    def scatter_cell(FX, FY, i, fr, ok):
        for k in range(4):
            s = _take(lat.corner_slot[k], i)
            FX = _scatter_add(FX, s, jnp.where(ok, fr[k][0], 0.0))
            FY = _scatter_add(FY, s, jnp.where(ok, fr[k][1], 0.0))
        return FX, FY

    # (A) a robot point inside another robot cell (evogym resolves it twice: weight 2)
    hit = ((X[:, None] >= minx[None]) & (X[:, None] <= maxx[None]) & (Y[:, None] >= miny[None])
           & (Y[:, None] <= maxy[None]) & lat.not_corner & surf[None] & has_main[:, None]
           & lat.slot_mask[:, None])                                                  # (S, HW, B)

    def self_contacts(FX, FY):
        idx, ok, over = _compact(hit.reshape(S * H * W, B), K_SELF)
        j, i = idx // (H * W), idx % (H * W)
        p, vp, q, pc = record_point(j)
        R, RV = record_cell(i)
        ok = ok & _inside(p[0], p[1], R)
        fp, fr = _resolve(p, vp, q, pc, R, RV, _take(lat.side_code, i), jnp.where(ok, 2.0, 0.0))
        FX = _scatter_add(FX, j, jnp.where(ok, fp[0], 0.0))
        FY = _scatter_add(FY, j, jnp.where(ok, fp[1], 0.0))
        FX, FY = scatter_cell(FX, FY, i, fr, ok)
        return FX, FY, over

    FX, FY, over = lax.cond(jnp.any(hit), self_contacts, lambda a, b: (a, b, overflow), FX, FY)
    overflow |= over

    # (B) a robot point inside a pinned terrain cell (the terrain's forces are dropped)
    ox, oy = T.origin
    Gh, Gw = T.cell.shape
    xs, ys = jnp.asarray(T.xs), jnp.asarray(T.ys)
    cell_tab = jnp.asarray(T.cell.reshape(-1))
    vx = jnp.clip(jnp.floor(X / C.CELL + 0.5).astype(jnp.int32) - ox, 1, Gw - 1)     # nearest vertex
    vy = jnp.clip(jnp.floor(Y / C.CELL + 0.5).astype(jnp.int32) - oy, 1, Gh - 1)
    cands = []
    for dj, di in ((-1, -1), (0, -1), (-1, 0), (0, 0)):
        gx, gy = vx + dj, vy + di
        cc = cell_tab[gy * Gw + gx]
        x0, x1, y0, y1 = xs[gx], xs[gx + 1], ys[gy], ys[gy + 1]
        inb = ((cc & 1) == 1) & (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        cands.append((inb & has_main & lat.slot_mask, x0, x1, y0, y1, cc >> 1))
    tmask = jnp.concatenate([c[0] for c in cands])                                    # (4S, B)
    idx, ok, over = _compact(tmask, K_POINT)
    overflow |= over
    j = idx % S
    pick = lambda k: _take(jnp.concatenate([c[k] for c in cands]), idx)
    x0, x1, y0, y1, sides = pick(1), pick(2), pick(3), pick(4), pick(5)
    p, vp, q, pc = record_point(j)
    R = [(x0, y1), (x1, y1), (x0, y0), (x1, y0)]
    zero = jnp.zeros_like(x0)
    fp, _ = _resolve(p, vp, q, pc, R, [(zero, zero)] * 4, sides, jnp.where(ok, 1.0, 0.0),
                     need_ref=False)
    FX = _scatter_add(FX, j, jnp.where(ok, fp[0], 0.0))
    FY = _scatter_add(FY, j, jnp.where(ok, fp[1], 0.0))

    # (C) a terrain vertex inside a robot cell (forces on the robot cell's side)
    vert_tab = jnp.asarray(T.vert.reshape(-1))
    Vw = Gw + 1
    ux0 = jnp.clip(jnp.ceil(minx / C.CELL - 1e-6).astype(jnp.int32) - ox, 1, Gw - 2)
    uy0 = jnp.clip(jnp.ceil(miny / C.CELL - 1e-6).astype(jnp.int32) - oy, 1, Gh - 2)
    span = 2 * C.CELL - 1e-6      # a box this wide or wider could hold a third grid line
    overflow |= jnp.any(surf & ((maxx - minx >= span) | (maxy - miny >= span)), axis=0)
    vc, vpos = [], []
    for di in (0, 1):
        for dj in (0, 1):
            gx, gy = ux0 + dj, uy0 + di
            v = vert_tab[gy * Vw + gx]
            px, py = xs[gx], ys[gy]
            inb = (px >= minx) & (px <= maxx) & (py >= miny) & (py <= maxy)
            vc.append(jnp.where(inb & surf & ((v & 15) != 0), v, 0))
            vpos.append((gx, gy))
    vmask = jnp.concatenate([v != 0 for v in vc])                                     # (4HW, B)
    idx, ok, over = _compact(vmask, K_VERTEX)
    overflow |= over
    i = idx % (H * W)
    gx = _take(jnp.concatenate([g for g, _ in vpos]), idx)
    gy = _take(jnp.concatenate([g for _, g in vpos]), idx)
    vcode = _take(jnp.concatenate(vc), idx)
    R, RV = record_cell(i)
    p = (xs[gx], ys[gy])
    ok = ok & _inside(p[0], p[1], R)
    q = [(xs[gx + 1], ys[gy]), (xs[gx - 1], ys[gy]), (xs[gx], ys[gy + 1]), (xs[gx], ys[gy - 1])]
    # terrain vertex code -> point code layout: a-end flags to bits 4-7, cells to bits 8-11
    pcode = ((vcode >> 4) & 15) << 4 | (vcode & 15) << 8
    zero = jnp.zeros_like(p[0])
    _, fr = _resolve(p, (zero, zero), q, pcode, R, RV, _take(lat.side_code, i),
                     jnp.where(ok, 1.0, 0.0), need_p=False)
    FX, FY = scatter_cell(FX, FY, i, fr, ok)
    return FX, FY, self_count, overflow


@functools.lru_cache(maxsize=None)
def _far_pairs(H, W):
    """Unordered pairs of voxels that are not grid neighbours (instability test)."""
    ii, jj = [], []
    for a in range(H * W):
        for b in range(a + 1, H * W):
            if abs(a // W - b // W) > 1 or abs(a % W - b % W) > 1:
                ii.append(a)
                jj.append(b)
    return np.asarray(ii), np.asarray(jj)


# --------------------------------------------------------------------------- dynamics

def _spring_forces(lat, X4, Y4, rest_eq, H, W):
    cx, cy = _corners(X4, lat.sel, H, W), _corners(Y4, lat.sel, H, W)
    qx, qy = _springs(cx, cy)
    d = jnp.sqrt(qx * qx + qy * qy)
    safe = jnp.where(lat.spring_mask, d, 1.0)
    s = ((d - rest_eq) * lat.stiff) / safe
    fx = _to_vertices(_family_to_corners(qx * s), lat.sel, H, W)
    fy = _to_vertices(_family_to_corners(qy * s), lat.sel, H, W)
    return fx, fy


def _lengths(lat, X4, Y4, H, W):
    cx, cy = _corners(X4, lat.sel, H, W), _corners(Y4, lat.sel, H, W)
    qx, qy = _springs(cx, cy)
    return qx, qy, jnp.sqrt(qx * qx + qy * qy)


def _slope(lat, X4, Y4, VX4, VY4, rest_eq, CFX, CFY, H, W):
    fx, fy = _spring_forces(lat, X4, Y4, rest_eq, H, W)
    fx = fx + VX4 * (-C.DRAG) + CFX
    fy = fy + VY4 * (-C.DRAG) + (-C.GRAVITY) + CFY

    def ground(fx, fy):
        below = Y4 < 0
        Ng = jnp.where(below, Y4, 0.0) * -C.K_GROUND
        ft = jnp.tanh((VX4 * Ng) * C.MU_D)
        return fx + (-10 * C.MU_D) * (Ng * jnp.where(below, ft, 0.0)), fy + Ng

    return lax.cond(jnp.any(Y4 < 0), ground, lambda a, b: (a, b), fx, fy)


def _project_edges(lat, X4, Y4, H, W):
    qx, qy, d = _lengths(lat, X4, Y4, H, W)
    L0 = lat.rest
    safe = jnp.where(lat.spring_mask, d, 1.0)
    r = d / L0
    over = (d - L0 * C.EDGE_HI) / (safe * 2)
    under = (d - L0 * C.EDGE_LO) / (safe * 2)
    is_over, is_under = lat.spring_mask & (r > C.EDGE_HI), lat.spring_mask & (r < C.EDGE_LO)
    k = jnp.where(is_over, over, 0.0) + jnp.where(is_under, under, 0.0)
    cx = _to_vertices(_family_to_corners(qx * k * C.EDGE_GAIN), lat.sel, H, W)
    cy = _to_vertices(_family_to_corners(qy * k * C.EDGE_GAIN), lat.sel, H, W)
    return X4 + cx, Y4 + cy


def _rigid_violated(d, L):
    r = d / L
    return ~(r < C.RIGID_HI) | ~(r > C.RIGID_LO)


def _project_rigid(lat, X4, Y4, H, W):
    """evogym's Gauss-Seidel pass over RIGID voxels in scan order (top, right, bottom, left),
    run only when some RIGID side of the batch is outside +-3 % (otherwise it changes nothing)."""
    cx, cy = _corners(X4, lat.sel, H, W), _corners(Y4, lat.sel, H, W)
    bad = False
    for s, (a, b) in enumerate(SIDES):
        qx, qy = cx[a] - cx[b], cy[a] - cy[b]
        bad = bad | (lat.rigid & _rigid_violated(jnp.sqrt(qx * qx + qy * qy), lat.gs_rest[s]))
    B = X4.shape[-1]

    def one_voxel(v, XY):
        X4, Y4 = XY
        r, c = v // W, v % W
        blk = [lax.dynamic_slice(A, (0, r, c, 0), (2, 2, 2, B)) for A in (X4, Y4)]
        sel = lax.dynamic_slice(lat.sel, (0, r, c, 0), (4, 1, 1, B))[:, 0, 0]
        rig = lax.dynamic_slice(lat.rigid, (r, c, 0), (1, 1, B))[0, 0]
        L = lax.dynamic_slice(lat.gs_rest, (0, r, c, 0), (4, 1, 1, B))[:, 0, 0]
        pts = [[jnp.where(sel[k], A[1, dr, dc], A[0, dr, dc]) for k, (dr, dc) in enumerate(CORNERS)]
               for A in blk]
        for s, (a, b) in enumerate(SIDES):
            qx, qy = pts[0][a] - pts[0][b], pts[1][a] - pts[1][b]
            d = jnp.sqrt(qx * qx + qy * qy)
            rr = d / L[s]
            over = (d - L[s] * C.RIGID_HI) / (d * 2)
            under = (d - L[s] * C.RIGID_LO) / (d * 2)
            use_o, use_u = ~(rr < C.RIGID_HI) & rig, ~(rr > C.RIGID_LO) & rig
            kx = (jnp.where(use_o, qx * over, 0.0) + jnp.where(use_u, qx * under, 0.0)) * C.RIGID_GAIN
            ky = (jnp.where(use_o, qy * over, 0.0) + jnp.where(use_u, qy * under, 0.0)) * C.RIGID_GAIN
            pts[0][a], pts[0][b] = pts[0][a] - kx, pts[0][b] + kx
            pts[1][a], pts[1][b] = pts[1][a] - ky, pts[1][b] + ky
        out = []
        for A, P in zip(blk, pts):
            for k, (dr, dc) in enumerate(CORNERS):
                A = A.at[1, dr, dc].set(jnp.where(sel[k], P[k], A[1, dr, dc]))
                A = A.at[0, dr, dc].set(jnp.where(sel[k], A[0, dr, dc], P[k]))
            out.append(A)
        return (lax.dynamic_update_slice(X4, out[0], (0, r, c, 0)),
                lax.dynamic_update_slice(Y4, out[1], (0, r, c, 0)))

    run = lambda XY: lax.fori_loop(0, H * W, one_voxel, XY)
    return lax.cond(jnp.any(bad), run, lambda XY: XY, (X4, Y4))


def _substep(lat, carry, goals, H, W):
    X, Y, VX, VY, VTX, VTY, bad, overflow = carry
    S, B = X.shape
    shape4 = (2, H + 1, W + 1, B)
    CFX, CFY, self_count, over = _contacts(lat, X, Y, VTX, VTY, H, W)
    X4, Y4 = X.reshape(shape4), Y.reshape(shape4)
    VX4, VY4 = VX.reshape(shape4), VY.reshape(shape4)
    CFX, CFY = CFX.reshape(shape4), CFY.reshape(shape4)
    _, _, d = _lengths(lat, X4, Y4, H, W)
    rest_eq = d + (goals - d) * C.ACT_RATE
    h = C.DT
    f = lambda P, Q, U, V: _slope(lat, P, Q, U, V, rest_eq, CFX, CFY, H, W)
    k1x, k1y = VX4 * h, VY4 * h
    a1x, a1y = f(X4, Y4, VX4, VY4)
    a1x, a1y = a1x * h, a1y * h
    k2x, k2y = (VX4 + a1x * 0.5) * h, (VY4 + a1y * 0.5) * h
    a2x, a2y = f(X4 + k1x * 0.5, Y4 + k1y * 0.5, VX4 + a1x * 0.5, VY4 + a1y * 0.5)
    a2x, a2y = a2x * h, a2y * h
    k3x, k3y = (VX4 + a2x * 0.5) * h, (VY4 + a2y * 0.5) * h
    a3x, a3y = f(X4 + k2x * 0.5, Y4 + k2y * 0.5, VX4 + a2x * 0.5, VY4 + a2y * 0.5)
    a3x, a3y = a3x * h, a3y * h
    k4x, k4y = (VX4 + a3x) * h, (VY4 + a3y) * h
    a4x, a4y = f(X4 + k3x, Y4 + k3y, VX4 + a3x, VY4 + a3y)
    a4x, a4y = a4x * h, a4y * h
    m = lat.slot_mask.reshape(shape4)
    upd = lambda z, k1, k2, k3, k4: jnp.where(m, z + (((k1 + 2 * k2) + 2 * k3) + k4) / 6.0, z)
    NX, NY = upd(X4, k1x, k2x, k3x, k4x), upd(Y4, k1y, k2y, k3y, k4y)
    NVX, NVY = upd(VX4, a1x, a2x, a3x, a4x), upd(VY4, a1y, a2y, a3y, a4y)
    PX, PY = _project_edges(lat, NX, NY, H, W)
    PX, PY = jnp.where(m, PX, NX), jnp.where(m, PY, NY)
    PX, PY = _project_rigid(lat, PX, PY, H, W)
    PX, PY = jnp.where(m, PX, NX), jnp.where(m, PY, NY)
    flat = lambda a: a.reshape(S, B)
    PX, PY, NVX, NVY = flat(PX), flat(PY), flat(NVX), flat(NVY)
    now_bad = self_count > lat.n_surface
    keep = lambda old, new: jnp.where(bad, old, new)
    out = (keep(X, PX), keep(Y, PY), keep(VX, NVX), keep(VY, NVY),
           keep(VTX, (PX - X) / C.DT), keep(VTY, (PY - Y) / C.DT))
    return out + (bad | now_bad, overflow | (over & ~bad))


def _run(lat: Lattice, P, V, VT, goals, n_sub):
    """The batched core: robot blocks P, V, VT (Rp, 2, B) in evogym order, goals (6, H, W, B)
    -> new P, V, VT, unstable (B,), overflow (B,)."""
    H, W = lat.sel.shape[1:3]
    B = P.shape[-1]
    valid = lat.slot_mask
    to_lat = lambda A: jnp.where(valid, _take(A, lat.point_of_slot), 0.0)
    X, Y, VX, VY = to_lat(P[:, 0]), to_lat(P[:, 1]), to_lat(V[:, 0]), to_lat(V[:, 1])
    VTX, VTY = to_lat(VT[:, 0]), to_lat(VT[:, 1])
    carry = (X, Y, VX, VY, VTX, VTY, jnp.zeros((B,), bool), jnp.zeros((B,), bool))
    body = lambda c, _: (_substep(lat, c, goals, H, W), None)
    carry, _ = lax.scan(body, carry, None, length=n_sub)
    X, Y, VX, VY, VTX, VTY, bad, overflow = carry
    Rp = P.shape[0]
    real = jnp.arange(Rp)[:, None] < jnp.sum(valid, axis=0)[None, :]
    back = lambda A, old: jnp.where(real, _take(A, lat.slot_of_point), old)
    newP = jnp.stack([back(X, P[:, 0]), back(Y, P[:, 1])], axis=1)
    newV = jnp.stack([back(VX, V[:, 0]), back(VY, V[:, 1])], axis=1)
    newVT = jnp.stack([back(VTX, VT[:, 0]), back(VTY, VT[:, 1])], axis=1)
    return newP, newV, newVT, bad, overflow


def _fold(x, batched, n):
    """A vmapped argument (n, ..., B) -> (..., B * n) (unbatched ones are broadcast first)."""
    if not batched:
        x = jnp.broadcast_to(x, (n,) + x.shape)
    x = jnp.moveaxis(x, 0, -1)
    return x.reshape(x.shape[:-2] + (-1,))


def _unfold(y, n):
    y = y.reshape(y.shape[:-1] + (-1, n))
    return jnp.moveaxis(y, -1, 0)


@functools.lru_cache(maxsize=None)
def _core(n_sub: int):
    @custom_vmap
    def core(lat, P, V, VT, goals):
        return _run(lat, P, V, VT, goals, n_sub)

    @core.def_vmap
    def _core_vmap(axis_size, in_batched, lat, P, V, VT, goals):
        args = (lat, P, V, VT, goals)
        folded = jax.tree.map(lambda x, b: _fold(x, b, axis_size), args, tuple(in_batched))
        out = core(*folded)
        return jax.tree.map(lambda y: _unfold(y, axis_size), out), jax.tree.map(lambda _: True, out)

    return core


def lattice_goals(model, goals):
    """Actuator targets in the Model's spring order (S_springs,) -> lattice layout (6, H, W)."""
    lat = model.lattice
    return jnp.where(lat.spring_mask, goals[lat.spring_edge], lat.rest)


def advance(model, state, goals, n_sub):
    """`n_sub` substeps from `state` (goals in spring order) -> (pos, vel, vel_true, unstable,
    overflow) of the whole point set in evogym's order."""
    Rp = model.robot_point_capacity
    ex = lambda a: a[:Rp, :, None]
    lat = jax.tree.map(lambda a: a[..., None], model.lattice)
    P, V, VT, bad, over = _core(n_sub)(lat, ex(state.pos), ex(state.vel), ex(state.vel_true),
                                       lattice_goals(model, goals)[..., None])
    put = lambda full, blk: full.at[:Rp].set(blk[..., 0])
    return put(state.pos, P), put(state.vel, V), put(state.vel_true, VT), bad[0], over[0]


def contact_forces(model, state):
    """(N, 2) fast mode's contact forces from `state` (zero on pinned terrain points)."""
    lat = model.lattice
    H, W = lat.sel.shape[1:]
    Rp = model.robot_point_capacity
    valid = lat.slot_mask[:, None]
    to_lat = lambda A: jnp.where(valid, A[lat.point_of_slot][:, None], 0.0)
    X, Y = to_lat(state.pos[:Rp, 0]), to_lat(state.pos[:Rp, 1])
    VX, VY = to_lat(state.vel_true[:Rp, 0]), to_lat(state.vel_true[:Rp, 1])
    lat1 = jax.tree.map(lambda a: a[..., None], lat)
    FX, FY, _, _ = _contacts(lat1, X, Y, VX, VY, H, W)
    n = model.n_robot_points
    real = jnp.arange(Rp) < n
    f = jnp.stack([FX[lat.slot_of_point, 0], FY[lat.slot_of_point, 0]], axis=-1)
    return jnp.zeros_like(state.pos).at[:Rp].set(jnp.where(real[:, None], f, 0.0))
