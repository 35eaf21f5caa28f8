"""Contact forces between surface cells (docs/physics.md §4), evaluated at the start of every substep.

Broad phase: fixed candidate cell pairs (static lists plus an x-window over x-sorted terrain
cells), box overlap, compaction to `model.mesh.active_capacity` pairs. Narrow phase per pair, per
direction (main, ref) and per main corner: point-in-quad, the nearest crossed surface edge of
ref, the penalty, damping and friction forces. Fast mode sums the contributions with a scatter
add; exact mode sums them per point in the C++ bounding-box-tree traversal order.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import constants as C
from .exactmath import glibc_tanh
from .types import Model

# the two side edges (top, right, bottom, left = 0..3) of a cell that meet at each corner,
# corners in resolve order TL, TR, BR, BL
_MAIN_EDGES = np.array([[0, 3], [0, 1], [2, 1], [2, 3]], dtype=np.int32)


def cell_boxes(model: Model, pos: jax.Array) -> jax.Array:
    """(C, 4) min x, min y, max x, max y of every surface cell."""
    P = pos[model.mesh.cell_pts]                                  # (C, 4, 2)
    return jnp.concatenate([P.min(axis=1), P.max(axis=1)], axis=-1)


def overlap(A, B):
    return ((A[..., 0] <= B[..., 2]) & (A[..., 2] >= B[..., 0])
            & (A[..., 1] <= B[..., 3]) & (A[..., 3] >= B[..., 1]))


def candidate_pairs(model: Model, boxes: jax.Array):
    """All candidate cell pairs this substep: (x, y, rank, valid), and a window-overflow flag."""
    mesh = model.mesh
    xs, ys, ranks, valid = [mesh.pair_x], [mesh.pair_y], [mesh.pair_rank], [mesh.pair_mask]
    overflow = jnp.bool_(False)
    for w in model.mesh.windows:
        d = jnp.arange(w.driver_lo, w.driver_hi, dtype=jnp.int32)
        dm = model.mesh.cell_mask[d]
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
        valid.append(model.mesh.cell_mask[X] & model.mesh.cell_mask[Y])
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
    p = model.mesh.cell_pts[main, corner]
    rpts = model.mesh.cell_pts[ref]                               # (K, 2, 4, 4)
    shared = jnp.any(rpts == p[..., None], axis=-1)
    inside = ok[pair] & ~shared & _inside(pos, p, rpts)
    f = lambda v: v.reshape(-1)
    return f(inside), f(main), f(ref), f(corner), f(pair), f(d)


def resolve_points(model: Model, pos, vel_true, main, ref, corner, ok, exact: bool):
    """evogym's resolve_point for each slot (main cell, ref cell, corner) (docs/physics.md §4.1).

    Returns: active flag, the three points (p, a, b) and the two force terms each receives,
    in C++ order: p += tp1 then tp2; a += ta1 then ta2; b += tb1 then tb2.
    """
    P = pos
    p = model.mesh.cell_pts[main, corner]
    me = model.mesh.cell_edges[main][jnp.arange(main.shape[0])[:, None],
                                     jnp.asarray(_MAIN_EDGES)[corner]]          # (S, 2)
    re = model.mesh.cell_edges[ref]                                # (S, 4) top right bottom left
    ea, eb = model.mesh.edge_a, model.mesh.edge_b
    hit = _intersect(P, ea[me][:, :, None], eb[me][:, :, None],
                     ea[re][:, None, :], eb[re][:, None, :])  # (S, 2, 4)
    cand = model.mesh.on_surface[re] & jnp.any(hit, axis=1)        # (S, 4)
    dist = _point_edge_distance(P, p[:, None], ea[re], eb[re])
    best = jnp.argmin(jnp.where(cand, dist, jnp.inf), axis=-1)     # first minimum wins
    active = ok & jnp.any(cand, axis=-1)
    rows = jnp.arange(main.shape[0])
    e, md = re[rows, best], dist[rows, best]
    a, b = ea[e], eb[e]

    terms = _contact_terms(model, P[a], P[b], md, vel_true[p], vel_true[a], vel_true[b],
                           active, exact)
    return active, (p, a, b), terms


def _contact_terms(model: Model, Pa, Pb, md, vp, va, vb, active, exact: bool):
    """Penalty, damping and friction terms of one resolved contact: point p against the ref
    edge a -> b at distance md; Pa, Pb, vp, va, vb are (S, 2). Returns (tp1, tp2, ta1, ta2,
    tb1, tb2), each (S, 2)."""
    nx, ny = _normalized(-(Pb[:, 1] - Pa[:, 1]), Pb[:, 0] - Pa[:, 0])
    fnx = nx * C.K_CONTACT * (C.BASE_OFFSET + md)
    fny = ny * C.K_CONTACT * (C.BASE_OFFSET + md)
    ux, uy = _normalized(nx, ny)
    dp = ux * vp[:, 0] + uy * vp[:, 1]
    da = ux * va[:, 0] + uy * va[:, 1]
    db = ux * vb[:, 0] + uy * vb[:, 1]
    v1x, v1y = ux * -1 * dp * C.C_DAMP, uy * -1 * dp * C.C_DAMP
    v2x, v2y = ux * 1 * da * C.C_DAMP, uy * 1 * da * C.C_DAMP
    v3x, v3y = ux * 1 * db * C.C_DAMP, uy * 1 * db * C.C_DAMP
    tx, ty = -uy, ux
    proj = tx * vp[:, 0] + ty * vp[:, 1]
    fmag = jnp.sqrt(fnx * fnx + fny * fny)
    kf, mu = model.mesh.k_friction, model.mesh.mu_d
    flip = proj < 0
    proj = jnp.where(flip, proj * -1, proj)
    tx, ty = jnp.where(flip, tx * -1, tx), jnp.where(flip, ty * -1, ty)
    arg = proj / jnp.where(active, mu * fmag, 1.0)
    th = glibc_tanh(arg, model.mesh.exact_consts) if exact else jnp.tanh(arg)
    ffx = kf * tx * (-1) * mu * fmag * th
    ffy = kf * ty * (-1) * mu * fmag * th
    vec = lambda u, v: jnp.stack([u, v], axis=-1)
    tp1 = vec(fnx + v1x, fny + v1y)
    ta1 = -vec(fnx / 2 + v2x / 2, fny / 2 + v2y / 2)
    tb1 = -vec(fnx / 2 + v3x / 2, fny / 2 + v3y / 2)
    tp2 = vec(ffx, ffy)
    ta2 = -vec(ffx / 2, ffy / 2)
    return tp1, tp2, ta1, ta2, tb1, ta2


def node_areas(model: Model, boxes: jax.Array) -> jax.Array:
    """(M,) area of every tree node's box, built bottom-up from the cell boxes."""
    leaf = model.mesh.node_child[:, 0] < 0
    nb = jnp.where(leaf[:, None], boxes[jnp.maximum(model.mesh.node_cell, 0)], 0.0)
    for _ in range(model.mesh.tree_depth):
        child = model.mesh.node_child
        ca, cb = nb[jnp.maximum(child[:, 0], 0)], nb[jnp.maximum(child[:, 1], 0)]
        union = jnp.concatenate([jnp.minimum(ca[:, :2], cb[:, :2]),
                                 jnp.maximum(ca[:, 2:], cb[:, 2:])], axis=-1)
        nb = jnp.where(leaf[:, None], nb, union)
    return (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])


def traversal_keys(model: Model, area: jax.Array, x, y) -> jax.Array:
    """Position of the leaf pair (x, y) in evogym's depth-first traversal, as left-aligned
    child-choice bits (a lexicographic key): at a node pair, a leaf is never split, otherwise
    the node with the smaller area is kept and the other one split (docs/physics.md §4.2)."""
    px, py = model.mesh.cell_path[x], model.mesh.cell_path[y]
    bx, by = model.mesh.cell_bits[x], model.mesh.cell_bits[y]
    lx, ly = model.mesh.cell_depth[x], model.mesh.cell_depth[y]
    D = model.mesh.cell_bits.shape[1]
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
    _, _, key = lax.fori_loop(0, model.mesh.path_length, body,
                              (zero, zero, jnp.zeros(x.shape, jnp.int64)))
    return key << (model.mesh.path_length - (lx + ly)).astype(jnp.int64)


def contact_forces(model: Model, pos, vel_true):
    """Exact mode's contact forces (N, 2), the robot self-overlap count and an overflow flag."""
    boxes = cell_boxes(model, pos)
    x, y, rank, valid, overflow = candidate_pairs(model, boxes)
    hit = valid & overlap(boxes[x], boxes[y])
    q = model.mesh.pair_x.shape[0]
    self_count = jnp.sum(hit[:q] & model.mesh.robot_self)
    K = model.mesh.active_capacity
    n_hit = jnp.sum(hit)
    (idx,) = jnp.nonzero(hit, size=K, fill_value=0)
    x, y, rank = x[idx], y[idx], rank[idx]
    inside, main, ref, corner, pair, d = inside_slots(model, pos, x, y, jnp.arange(K) < n_hit)
    Kc = model.mesh.contact_capacity
    n_in = jnp.sum(inside)
    overflow |= (n_hit > K) | (n_in > Kc)
    (sl,) = jnp.nonzero(inside, size=Kc, fill_value=0)
    ok = jnp.arange(Kc) < n_in
    main, ref, corner, pair, d = main[sl], ref[sl], corner[sl], pair[sl], d[sl]
    active, (p, a, b), (tp1, tp2, ta1, ta2, tb1, tb2) = resolve_points(
        model, pos, vel_true, main, ref, corner, ok, True)
    N = pos.shape[0]
    # sum per point in the C++ traversal order of (object pair, leaf pair, direction, corner)
    key = traversal_keys(model, node_areas(model, boxes), x[pair], y[pair])
    order = jnp.lexsort((d * 4 + corner, key, rank[pair], ~active))
    p, a, b = p[order], a[order], b[order]
    tp1, tp2, ta1, ta2, tb1, tb2 = (t[order] for t in (tp1, tp2, ta1, ta2, tb1, tb2))

    def body(i, CF):
        CF = CF.at[p[i]].set((CF[p[i]] + tp1[i]) + tp2[i])
        CF = CF.at[a[i]].set((CF[a[i]] + ta1[i]) + ta2[i])
        return CF.at[b[i]].set((CF[b[i]] + tb1[i]) + tb2[i])

    return lax.fori_loop(0, jnp.sum(active), body, jnp.zeros((N, 2))), self_count, overflow


# --------------------------------------------------------------------------- fast mode
#
# Fast mode finds the same (main cell, corner, ref cell) contacts without compacting long pair
# lists (nonzero/cumsum over thousands of slots per substep is what XLA's CPU backend does
# worst under vmap). A main corner inside the ref quad is inside the ref cell's box, so:
# 1. every candidate (main corner, ref) is tested point-in-box, as dense (rows, D) blocks: the
#    static pairs regrouped per main cell (`model.earlier.blocks`), and per x-window the driver
#    cells against the window cells and back;
# 2. the first `model.earlier.rows` corner rows with any hit are kept (top_k on a short vector),
#    and in each the first `model.earlier.per_row` ref cells;
# 3. those slots get the exact point-in-quad test and evogym's resolve_point; the forces are
#    scatter-added, weighted by how often evogym resolves that (main, corner, ref).
# Measured (2 shared CPU cores): a structure-of-arrays rewrite of resolve_point was slower,
# because XLA fuses the whole contact computation into the scatter's update operand.


def _first(mask, k):
    """Indices of up to k True entries along the last axis (order irrelevant) and validity."""
    n = mask.shape[-1]
    score = jnp.where(mask, jnp.arange(n, 0, -1, dtype=jnp.float32), 0.0)
    val, idx = lax.top_k(score, k)
    return idx.astype(jnp.int32), val > 0


def _window_cells(model: Model, w, box):
    """The x-window of field cells for driver cells [driver_lo, driver_hi), the driver cells'
    mask, and overflow (as `candidate_pairs`); box is (4, C)."""
    dm = model.mesh.cell_mask[w.driver_lo:w.driver_hi]
    lo = jnp.min(jnp.where(dm, box[0, w.driver_lo:w.driver_hi], jnp.inf)) - C.CELL - w.margin
    hi = jnp.max(jnp.where(dm, box[2, w.driver_lo:w.driver_hi], -jnp.inf)) + w.margin
    F = w.field_cells.shape[0]
    start = jnp.clip(jnp.searchsorted(w.field_minx, lo), 0, F - w.size).astype(jnp.int32)
    win = lax.dynamic_slice(w.field_cells, (start,), (w.size,))
    nxt = jnp.minimum(start + w.size, F - 1)
    return win, dm, (start + w.size < F) & (w.field_minx[nxt] <= hi)


def fast_slots(model: Model, X, Y, box):
    """Candidate contact slots: (main, corner, ref, weight, ok) of shape (S,), and overflow.

    X, Y: (4, C) corner coordinates of every cell; box: (4, C) min x, min y, max x, max y.
    Arrays keep the long axis last (structure of arrays): XLA's CPU loops vectorise over it.
    """
    def block(main, ref_cols, hit_extra):
        """main (R,), ref_cols (R, D) or (D,) -> (R*4,) corner rows and (R*4, D) hits."""
        r = ref_cols if ref_cols.ndim == 2 else ref_cols[None, :]
        lo_x, lo_y, hi_x, hi_y = (box[i][r][:, None, :] for i in range(4))   # (R|1, 1, D)
        px, py = X[:, main].T[:, :, None], Y[:, main].T[:, :, None]          # (R, 4, 1)
        hit = (px >= lo_x) & (px <= hi_x) & (py >= lo_y) & (py <= hi_y) & hit_extra
        n = main.shape[0]
        return hit.reshape(n * 4, hit.shape[-1])

    rows = []                                   # (main, corner, ref, weight, hit) per block
    for b in model.earlier.blocks:
        R, D = b.ref.shape
        hit = block(b.main, b.ref, b.weight > 0)
        rows.append((jnp.repeat(b.main, 4), jnp.tile(jnp.arange(4, dtype=jnp.int32), R),
                     jnp.repeat(b.ref, 4, axis=0), b.weight.reshape(R * 4, D), hit))
    overflow = jnp.bool_(False)
    for w in model.mesh.windows:
        win, dm, over = _window_cells(model, w, box)
        overflow |= over
        wm = model.mesh.cell_mask[win]
        d = jnp.arange(w.driver_lo, w.driver_hi, dtype=jnp.int32)
        for main, ref, mm, rm in ((d, win, dm, wm), (win, d, wm, dm)):
            n, m = main.shape[0], ref.shape[0]
            hit = block(main, ref, mm[:, None, None] & rm[None, None, :])
            rows.append((jnp.repeat(main, 4), jnp.tile(jnp.arange(4, dtype=jnp.int32), n),
                         jnp.broadcast_to(ref, (n * 4, m)), jnp.ones((n * 4, m)), hit))
    # a corner row packs its candidates into one 64-bit word: wider rows (long windows, e.g.
    # Climber-v2's) are split into chunks of at most 64 columns, each a row of its own
    split = []
    for m_, c_, r_, w_, h_ in rows:
        D = r_.shape[1]
        for j in range(0, D, 64):
            split.append((m_, c_, r_[:, j:j + 64], w_[:, j:j + 64], h_[:, j:j + 64]))
    rows = split
    Dm = max(r[2].shape[1] for r in rows)
    pad = lambda a, v: jnp.pad(a, ((0, 0), (0, Dm - a.shape[1])), constant_values=v)
    main = jnp.concatenate([r[0] for r in rows])
    corner = jnp.concatenate([r[1] for r in rows])
    ref = jnp.concatenate([pad(r[2], 0) for r in rows])
    weight = jnp.concatenate([pad(r[3], 0.0) for r in rows])
    # each corner row's hits as the bits of one word
    bits = jnp.concatenate([_pack(r[4]) for r in rows])
    row_hit = bits != 0
    K1 = min(model.earlier.rows, main.shape[0])
    sel, sel_ok = _first(row_hit, K1)
    overflow |= jnp.sum(row_hit) > K1
    word = jnp.where(sel_ok, bits[sel], jnp.uint64(0))
    Rk = min(model.earlier.per_row, Dm)
    overflow |= jnp.any(lax.population_count(word) > Rk)
    cols, oks = [], []
    for _ in range(Rk):
        low = word & (~word + jnp.uint64(1))               # lowest set bit
        oks.append(word != 0)
        cols.append((jnp.uint64(63) - lax.clz(low)).astype(jnp.int32) % 64)
        word = word & ~low
    cols, ok = jnp.stack(cols), jnp.stack(oks)             # (Rk, K1)
    rows_sel = jnp.broadcast_to(sel[None, :], cols.shape)
    ref, weight = ref[rows_sel, cols], weight[rows_sel, cols]
    main = main[rows_sel]
    corner = corner[rows_sel]
    f = lambda v: v.reshape(-1)
    return f(main), f(corner), f(ref), f(weight), f(ok), overflow


def _pack(hit):
    """(R, D) bool -> (R,) uint64 with bit j set where hit[:, j] (D <= 64)."""
    D = hit.shape[1]
    w = jnp.left_shift(jnp.uint64(1), jnp.arange(D, dtype=jnp.uint64))
    return jnp.sum(jnp.where(hit, w, jnp.uint64(0)), axis=1, dtype=jnp.uint64)


def contact_forces_fast(model: Model, pos, vel_true):
    """Fast mode's contact forces (N, 2), robot self-overlap count and overflow flag."""
    cp = model.mesh.cell_pts.T                                      # (4, C)
    X, Y = pos[:, 0][cp], pos[:, 1][cp]
    box = jnp.stack([X.min(axis=0), Y.min(axis=0), X.max(axis=0), Y.max(axis=0)])  # (4, C)
    main, corner, ref, weight, ok, overflow = fast_slots(model, X, Y, box)
    p = model.mesh.cell_pts[main, corner]
    inside = ok & _inside(pos, p, model.mesh.cell_pts[ref])
    # few candidate slots hold a corner inside its ref quad (Walker-v0: <= 9 of 328 seen):
    # resolve only the first `earlier.contacts` of them (overflow flagged beyond)
    K2 = min(model.earlier.contacts, inside.shape[0])
    if K2 < inside.shape[0]:
        overflow |= jnp.sum(inside) > K2
        keep, inside = _first(inside, K2)
        main, corner, ref, weight = main[keep], corner[keep], ref[keep], weight[keep]
    active, (p, a, b), (tp1, tp2, ta1, ta2, tb1, tb2) = resolve_points(
        model, pos, vel_true, main, ref, corner, inside, False)
    # a select, not a product by a zero weight: an inactive slot's terms may be NaN (a NaN
    # body) and NaN * 0 would carry them into the points it names
    wt = lambda t: jnp.where(active, t * weight, 0.0)                         # noqa: E731
    idx_all = jnp.concatenate([p, a, b])
    # one scatter per coordinate: with an (S, 2) operand XLA's CPU loop runs the fused contact
    # arithmetic element by element over the minor axis of 2 (measured: ~40% slower)
    CF = jnp.stack([jnp.zeros(pos.shape[0]).at[idx_all].add(jnp.concatenate(
        [wt(tp1[:, k] + tp2[:, k]), wt(ta1[:, k] + ta2[:, k]),
         wt(tb1[:, k] + tb2[:, k])])) for k in (0, 1)], axis=-1)
    nr = model.robot_size[0] * model.robot_size[1]
    nr = nr * (nr - 1)
    px, py = model.mesh.pair_x[:nr], model.mesh.pair_y[:nr]
    bx, by = box[:, px], box[:, py]
    hit = (bx[0] <= by[2]) & (bx[2] >= by[0]) & (bx[1] <= by[3]) & (bx[3] >= by[1])
    self_count = jnp.sum(hit & model.mesh.robot_self[:nr])
    return CF, self_count, overflow

