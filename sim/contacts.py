"""Contact forces between surface cells (spec §4), evaluated at the start of every substep.

Broad phase: fixed candidate cell pairs (static lists plus an x-window over x-sorted terrain
cells), box overlap, compaction to `model.active_capacity` pairs. Narrow phase per pair, per
direction (main, ref) and per main corner: point-in-quad, the nearest crossed surface edge of
ref, the penalty, damping and friction forces. Fast mode sums the contributions with a scatter
add; exact mode sums them per point in the C++ bounding-box-tree traversal order.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from . import constants as C
from .exactmath import glibc_tanh
from .types import Model

# the two side edges (top, right, bottom, left = 0..3) of a cell that meet at each corner,
# corners in resolve order TL, TR, BR, BL
_MAIN_EDGES = jnp.array([[0, 3], [0, 1], [2, 1], [2, 3]], dtype=jnp.int32)


def cell_boxes(model: Model, pos: jax.Array) -> jax.Array:
    """(C, 4) min x, min y, max x, max y of every surface cell."""
    P = pos[model.cell_pts]                                  # (C, 4, 2)
    return jnp.concatenate([P.min(axis=1), P.max(axis=1)], axis=-1)


def overlap(A, B):
    return ((A[..., 0] <= B[..., 2]) & (A[..., 2] >= B[..., 0])
            & (A[..., 1] <= B[..., 3]) & (A[..., 3] >= B[..., 1]))


def candidate_pairs(model: Model, boxes: jax.Array):
    """All candidate cell pairs this substep: (x, y, rank, valid), and a window-overflow flag."""
    xs, ys, ranks, valid = [model.pair_x], [model.pair_y], [model.pair_rank], [model.pair_mask]
    overflow = jnp.bool_(False)
    for w in model.windows:
        d = jnp.arange(w.driver_lo, w.driver_hi, dtype=jnp.int32)
        dm = model.cell_mask[d]
        lo = jnp.min(jnp.where(dm, boxes[d, 0], jnp.inf)) - C.CELL - w.margin
        hi = jnp.max(jnp.where(dm, boxes[d, 2], -jnp.inf)) + w.margin
        F = w.field_cells.shape[0]
        start = jnp.clip(jnp.searchsorted(w.field_minx, lo), 0, F - w.size).astype(jnp.int32)
        win = lax.dynamic_slice(w.field_cells, (start,), (w.size,))
        nxt = jnp.minimum(start + w.size, F - 1)
        overflow |= (start + w.size < F) & (w.field_minx[nxt] <= hi)
        D, W = jnp.meshgrid(d, win, indexing="ij")
        X, Y = (D, W) if w.driver_first else (W, D)
        X, Y = X.reshape(-1), Y.reshape(-1)
        xs.append(X)
        ys.append(Y)
        ranks.append(jnp.full(X.shape, w.rank, jnp.int32))
        valid.append(model.cell_mask[X] & model.cell_mask[Y])
    return (jnp.concatenate(xs), jnp.concatenate(ys), jnp.concatenate(ranks),
            jnp.concatenate(valid), overflow)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _inside(P, p, quad):
    """Point-in-quad test of evogym (boundary counts), quad = (..., 4) points TL TR BR BL."""
    px, py = P[p, 0], P[p, 1]
    q = P[quad]                                              # (..., 4, 2)
    tlx, tly = q[..., 0, 0] - px, q[..., 0, 1] - py
    trx, try_ = q[..., 1, 0] - px, q[..., 1, 1] - py
    brx, bry = q[..., 2, 0] - px, q[..., 2, 1] - py
    blx, bly = q[..., 3, 0] - px, q[..., 3, 1] - py
    a = _cross(tlx, tly, trx, try_)
    b = _cross(trx, try_, brx, bry)
    c = _cross(brx, bry, tlx, tly)
    d = _cross(tlx, tly, blx, bly)
    e = _cross(blx, bly, brx, bry)
    first = (c * a >= 0.0) & (c * b >= 0.0)
    second = (c * d >= 0.0) & (c * e >= 0.0)
    return first | second


def _intersect(P, a1, b1, a2, b2):
    d1x, d1y = P[b1, 0] - P[a1, 0], P[b1, 1] - P[a1, 1]
    d2x, d2y = P[b2, 0] - P[a2, 0], P[b2, 1] - P[a2, 1]
    det = -d1x * d2y + d2x * d1y
    parallel = jnp.abs(det) < 0.0001
    safe = jnp.where(parallel, 1.0, det)
    xd, yd = P[a2, 0] - P[a1, 0], P[a2, 1] - P[a1, 1]
    t = (-d2y * xd + d2x * yd) / safe
    s = (-d1y * xd + d1x * yd) / safe
    return ~parallel & (0.0 <= t) & (t <= 1) & (0.0 <= s) & (s <= 1)


def _point_edge_distance(P, p, a, b):
    bx, by = P[b, 0] - P[a, 0], P[b, 1] - P[a, 1]
    L = jnp.sqrt(bx * bx + by * by)
    sx, sy = P[p, 0] - P[a, 0], P[p, 1] - P[a, 1]
    short = L < 0.000001
    return jnp.where(short, 1000.0, jnp.abs(bx * sy - sx * by) / jnp.where(short, 1.0, L))


def _normalized(x, y):
    n = jnp.sqrt(x * x + y * y)
    ok = n > 0
    safe = jnp.where(ok, n, 1.0)
    return jnp.where(ok, x / safe, x), jnp.where(ok, y / safe, y)


def inside_slots(model: Model, pos, x, y, ok):
    """Slots (pair, direction, corner) whose main corner lies inside the ref cell.

    Returns flat (8K,) arrays: inside flag, main cell, ref cell, corner, pair index, direction.
    """
    K = x.shape[0]
    d = jnp.broadcast_to(jnp.arange(2, dtype=jnp.int32)[None, :, None], (K, 2, 4))
    corner = jnp.broadcast_to(jnp.arange(4, dtype=jnp.int32)[None, None, :], (K, 2, 4))
    pair = jnp.broadcast_to(jnp.arange(K, dtype=jnp.int32)[:, None, None], (K, 2, 4))
    main = jnp.where(d == 0, x[pair], y[pair])
    ref = jnp.where(d == 0, y[pair], x[pair])
    p = model.cell_pts[main, corner]
    rpts = model.cell_pts[ref]                               # (K, 2, 4, 4)
    shared = jnp.any(rpts == p[..., None], axis=-1)
    inside = ok[pair] & ~shared & _inside(pos, p, rpts)
    f = lambda v: v.reshape(-1)
    return f(inside), f(main), f(ref), f(corner), f(pair), f(d)


def resolve_points(model: Model, pos, vel_true, main, ref, corner, ok, exact: bool):
    """evogym's resolve_point for each slot (main cell, ref cell, corner) (spec §4.4).

    Returns: active flag, the three points (p, a, b) and the two force terms each receives,
    in C++ order: p += tp1 then tp2; a += ta1 then ta2; b += tb1 then tb2.
    """
    P = pos
    p = model.cell_pts[main, corner]
    me = model.cell_edges[main][jnp.arange(main.shape[0])[:, None], _MAIN_EDGES[corner]]  # (S, 2)
    re = model.cell_edges[ref]                                # (S, 4) top right bottom left
    ea, eb = model.edge_a, model.edge_b
    hit = _intersect(P, ea[me][:, :, None], eb[me][:, :, None],
                     ea[re][:, None, :], eb[re][:, None, :])  # (S, 2, 4)
    cand = model.on_surface[re] & jnp.any(hit, axis=1)        # (S, 4)
    dist = _point_edge_distance(P, p[:, None], ea[re], eb[re])
    best = jnp.argmin(jnp.where(cand, dist, jnp.inf), axis=-1)     # first minimum wins
    active = ok & jnp.any(cand, axis=-1)
    rows = jnp.arange(main.shape[0])
    e, md = re[rows, best], dist[rows, best]
    a, b = ea[e], eb[e]

    nx, ny = _normalized(-(P[b, 1] - P[a, 1]), P[b, 0] - P[a, 0])
    fnx = nx * C.K_CONTACT * (C.BASE_OFFSET + md)
    fny = ny * C.K_CONTACT * (C.BASE_OFFSET + md)
    ux, uy = _normalized(nx, ny)
    vt = vel_true
    dp = ux * vt[p, 0] + uy * vt[p, 1]
    da = ux * vt[a, 0] + uy * vt[a, 1]
    db = ux * vt[b, 0] + uy * vt[b, 1]
    v1x, v1y = ux * -1 * dp * C.C_DAMP, uy * -1 * dp * C.C_DAMP
    v2x, v2y = ux * 1 * da * C.C_DAMP, uy * 1 * da * C.C_DAMP
    v3x, v3y = ux * 1 * db * C.C_DAMP, uy * 1 * db * C.C_DAMP
    tx, ty = -uy, ux
    proj = tx * vt[p, 0] + ty * vt[p, 1]
    fmag = jnp.sqrt(fnx * fnx + fny * fny)
    kf, mu = model.k_friction, model.mu_d
    flip = proj < 0
    proj = jnp.where(flip, proj * -1, proj)
    tx, ty = jnp.where(flip, tx * -1, tx), jnp.where(flip, ty * -1, ty)
    arg = proj / jnp.where(active, mu * fmag, 1.0)
    th = glibc_tanh(arg, model.exact_consts) if exact else jnp.tanh(arg)
    ffx = kf * tx * (-1) * mu * fmag * th
    ffy = kf * ty * (-1) * mu * fmag * th
    vec = lambda u, v: jnp.stack([u, v], axis=-1)
    tp1 = vec(fnx + v1x, fny + v1y)
    ta1 = -vec(fnx / 2 + v2x / 2, fny / 2 + v2y / 2)
    tb1 = -vec(fnx / 2 + v3x / 2, fny / 2 + v3y / 2)
    tp2 = vec(ffx, ffy)
    ta2 = -vec(ffx / 2, ffy / 2)
    return active, (p, a, b), (tp1, tp2, ta1, ta2, tb1, ta2)


def node_areas(model: Model, boxes: jax.Array) -> jax.Array:
    """(M,) area of every tree node's box, built bottom-up from the cell boxes."""
    leaf = model.node_child[:, 0] < 0
    nb = jnp.where(leaf[:, None], boxes[jnp.maximum(model.node_cell, 0)], 0.0)
    for _ in range(model.tree_depth):
        ca, cb = nb[jnp.maximum(model.node_child[:, 0], 0)], nb[jnp.maximum(model.node_child[:, 1], 0)]
        union = jnp.concatenate([jnp.minimum(ca[:, :2], cb[:, :2]),
                                 jnp.maximum(ca[:, 2:], cb[:, 2:])], axis=-1)
        nb = jnp.where(leaf[:, None], nb, union)
    return (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])


def traversal_keys(model: Model, area: jax.Array, x, y) -> jax.Array:
    """Position of the leaf pair (x, y) in evogym's depth-first traversal, as left-aligned
    child-choice bits (a lexicographic key): at a node pair, a leaf is never split, otherwise
    the node with the smaller area is kept and the other one split (spec §4.1)."""
    px, py = model.cell_path[x], model.cell_path[y]
    bx, by = model.cell_bits[x], model.cell_bits[y]
    lx, ly = model.cell_depth[x], model.cell_depth[y]
    D = model.cell_bits.shape[1]
    rows = jnp.arange(x.shape[0])

    def body(_, carry):
        ix, iy, key = carry
        X, Y = px[rows, ix], py[rows, iy]
        leaf_x, leaf_y = ix == lx, iy == ly
        done = leaf_x & leaf_y
        split_y = leaf_x | (~leaf_y & (area[X] < area[Y]))
        bit = jnp.where(split_y, by[rows, jnp.minimum(iy, D - 1)], bx[rows, jnp.minimum(ix, D - 1)])
        key = jnp.where(done, key, key * 2 + bit.astype(jnp.int64))
        ix = jnp.where(done | split_y, ix, ix + 1)
        iy = jnp.where(done | ~split_y, iy, iy + 1)
        return ix, iy, key

    zero = jnp.zeros(x.shape, jnp.int32)
    _, _, key = lax.fori_loop(0, model.path_length, body, (zero, zero, jnp.zeros(x.shape, jnp.int64)))
    return key << (model.path_length - (lx + ly)).astype(jnp.int64)


def contact_forces(model: Model, pos, vel_true, exact: bool):
    """Contact forces (N, 2), the robot self-overlap count and an overflow flag."""
    boxes = cell_boxes(model, pos)
    x, y, rank, valid, overflow = candidate_pairs(model, boxes)
    hit = valid & overlap(boxes[x], boxes[y])
    q = model.pair_x.shape[0]
    self_count = jnp.sum(hit[:q] & model.robot_self)
    K = model.active_capacity
    n_hit = jnp.sum(hit)
    (idx,) = jnp.nonzero(hit, size=K, fill_value=0)
    x, y, rank = x[idx], y[idx], rank[idx]
    inside, main, ref, corner, pair, d = inside_slots(model, pos, x, y, jnp.arange(K) < n_hit)
    Kc = model.contact_capacity
    n_in = jnp.sum(inside)
    overflow |= (n_hit > K) | (n_in > Kc)
    (sl,) = jnp.nonzero(inside, size=Kc, fill_value=0)
    ok = jnp.arange(Kc) < n_in
    main, ref, corner, pair, d = main[sl], ref[sl], corner[sl], pair[sl], d[sl]
    active, (p, a, b), (tp1, tp2, ta1, ta2, tb1, tb2) = resolve_points(
        model, pos, vel_true, main, ref, corner, ok, exact)
    N = pos.shape[0]
    if not exact:
        m = active[:, None]
        idx_all = jnp.concatenate([p, a, b])
        val = jnp.concatenate([jnp.where(m, tp1 + tp2, 0.0), jnp.where(m, ta1 + ta2, 0.0),
                               jnp.where(m, tb1 + tb2, 0.0)])
        return jnp.zeros((N, 2)).at[idx_all].add(val), self_count, overflow

    # exact: sum per point in the C++ traversal order of (object pair, leaf pair, direction, corner)
    key = traversal_keys(model, node_areas(model, boxes), x[pair], y[pair])
    order = jnp.lexsort((d * 4 + corner, key, rank[pair], ~active))
    p, a, b = p[order], a[order], b[order]
    tp1, tp2, ta1, ta2, tb1, tb2 = (t[order] for t in (tp1, tp2, ta1, ta2, tb1, tb2))

    def body(i, CF):
        CF = CF.at[p[i]].set((CF[p[i]] + tp1[i]) + tp2[i])
        CF = CF.at[a[i]].set((CF[a[i]] + ta1[i]) + ta2[i])
        return CF.at[b[i]].set((CF[b[i]] + tb1[i]) + tb2[i])

    return lax.fori_loop(0, jnp.sum(active), body, jnp.zeros((N, 2))), self_count, overflow
