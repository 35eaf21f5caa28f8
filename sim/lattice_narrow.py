"""Fast mode's narrow phase and record compaction, below every contact kind of the lattice
engine (`sim/lattice.py`).

Narrow phase: `_resolve`, evogym's resolve_point for a batch of contact records (a point
against a cell's sides: penalty, damping, friction), and `_inside`, its point-in-quad test.
Compaction: candidate flags packed into words (`_set_bits`), the k-th record of each env found
by counting bits (`_kth`), every env's records resolved in passes whose shape depends on the
backend (`_all_records`, passes as wide as `K_RECORDS`, `K_MORE`, `K_WIDEST`), and the
records' forces added back in their order (`_add_records`).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

from . import constants as C
from .lattice_base import _c
from .lattice_build import AROUND_DIRS, SIDES


# --------------------------------------------------------------------------- narrow phase

def _normalized(x, y):
    n = jnp.sqrt(x * x + y * y)
    ok = n > 0
    safe = jnp.where(ok, n, 1.0)
    return jnp.where(ok, x / safe, x), jnp.where(ok, y / safe, y)


def _inside(px, py, R):
    """evogym's point-in-quad test (boundary counts); R = (x, y) of corners TL, TR, BL, BR."""
    (tlx, tly), (trx, try_), (blx, bly), (brx, bry) = [(R[0][k] - px, R[1][k] - py)
                                                       for k in range(4)]
    cr = lambda ax, ay, bx, by: ax * by - ay * bx
    a, b, c = cr(tlx, tly, trx, try_), cr(trx, try_, brx, bry), cr(brx, bry, tlx, tly)
    d, e = cr(tlx, tly, blx, bly), cr(blx, bly, brx, bry)
    return ((c * a >= 0.0) & (c * b >= 0.0)) | ((c * d >= 0.0) & (c * e >= 0.0))


_SIDE_A = np.array([a for a, _ in SIDES])            # corner at each side's a end
_SIDE_B = np.array([b for _, b in SIDES])
_D1 = np.array([d for d, _ in AROUND_DIRS])           # the two side directions of each main
_D2 = np.array([d for _, d in AROUND_DIRS])           # cell around the point


def _bit(code, k):
    """Bits k (numpy array of bit positions, leading axis) of int codes (...) -> bool."""
    k = k.reshape(k.shape + (1,) * code.ndim)
    return (code[None] >> k) & 1 == 1


def _resolve(u, p, vp, q, code, R, RV, sides, weight, p_part=slice(None),
             ref_part=slice(None)):
    """evogym's resolve_point for a point p and every main cell around it, against one ref cell.

    Records are (K, B) arrays. p, vp: (x, y); q: far ends (qx, qy) of the point's side edges,
    (4 directions (DIRS), K, B) each; code: point bits (Lattice.point_code layout: a-end flags
    of the edges, main cells around the point); R, RV: (x, y) of the ref cell's corners TL, TR,
    BL, BR and their vel_true, (4, K, B) each; sides: bit s = ref side s (top right bottom left)
    is a surface edge; weight: how often evogym resolves the record (0 = not at all);
    u: the engine's `Units`.
    Returns the force on p (x, y) of the records `p_part` and on the ref corners
    ((4, k, B) x, y) of the records `ref_part` (slices of K), weighted; None for an empty part.
    """
    px, py = p
    qx, qy = q
    is_a = _bit(code, np.arange(4, 8))                                   # (4 dirs, K, B)
    a1x, a1y = jnp.where(is_a, px, qx), jnp.where(is_a, py, qy)
    b1x, b1y = jnp.where(is_a, qx, px), jnp.where(is_a, qy, py)
    ax, ay = R[0][_SIDE_A], R[1][_SIDE_A]                                # (4 sides, K, B)
    bx, by = R[0][_SIDE_B], R[1][_SIDE_B]
    # segment test of every direction against every side: (4 dirs, 4 sides, K, B); the range
    # tests 0 <= t, s <= 1 are done on numerators and det without dividing
    d1x, d1y = (b1x - a1x)[:, None], (b1y - a1y)[:, None]
    d2x, d2y = (bx - ax)[None], (by - ay)[None]
    det = -d1x * d2y + d2x * d1y
    xd, yd = ax[None] - a1x[:, None], ay[None] - a1y[:, None]
    nt = -d2y * xd + d2x * yd
    ns = -d1y * xd + d1x * yd
    sg = jnp.where(det < 0, _c(det, -1.0), _c(det, 1.0))
    nt, ns, ad = nt * sg, ns * sg, det * sg
    cross = (ad >= u.det_min) & (nt >= 0) & (nt <= ad) & (ns >= 0) & (ns <= ad)
    # distance of p to each side's line
    ex, ey = bx - ax, by - ay
    L = jnp.sqrt(ex * ex + ey * ey)
    short = L < u.short
    dist = jnp.where(short, 1000.0,
                     jnp.abs(ex * (py - ay) - (px - ax) * ey) / jnp.where(short, 1.0, L))
    # each main cell picks the nearest crossed surface side (first in side order on ties)
    main = _bit(code, np.arange(8, 12))[:, None]                         # (4 cells, 1, K, B)
    surf = _bit(sides, np.arange(4))[None]                               # (1, 4 sides, K, B)
    cand = main & surf & (cross[_D1] | cross[_D2])                       # (4 cells, 4 sides, ...)
    best = jnp.argmin(jnp.where(cand, dist[None], jnp.inf), axis=1)      # (4 cells, K, B)
    found = jnp.any(cand, axis=1)
    count = jnp.sum(jnp.where(found[:, None] & (best[:, None] == np.arange(4)[None, :, None, None]),
                              weight[None, None], 0.0), axis=0)         # (4 sides, K, B)
    # the contact of each side (evogym's penalty, damping and friction), weighted by count
    nx, ny = _normalized(-ey, ex)
    fnx = nx * C.K_CONTACT * (u.base_offset + dist)
    fny = ny * C.K_CONTACT * (u.base_offset + dist)
    ux, uy = _normalized(nx, ny)
    tx, ty = -uy, ux
    proj = tx * vp[0] + ty * vp[1]
    fmag = jnp.sqrt(fnx * fnx + fny * fny)
    flip = proj < 0
    proj = jnp.where(flip, -proj, proj)
    tx, ty = jnp.where(flip, -tx, tx), jnp.where(flip, -ty, ty)
    th = jnp.tanh(proj / jnp.where(count > 0, C.MU_D * fmag, 1.0))
    ffx = C.K_FRICTION * tx * (-1) * C.MU_D * fmag * th
    ffy = C.K_FRICTION * ty * (-1) * C.MU_D * fmag * th
    K = count.shape[1]
    fp, fr = None, None
    if range(K)[p_part]:
        c, nx_, ny_, ux_, uy_ = (a[:, p_part] for a in (count, fnx, fny, ux, uy))
        fx_, fy_ = ffx[:, p_part], ffy[:, p_part]
        dp = ux_ * vp[0][p_part] + uy_ * vp[1][p_part]
        fp = (jnp.sum(c * (nx_ + ux_ * -1 * dp * C.C_DAMP + fx_), axis=0),
              jnp.sum(c * (ny_ + uy_ * -1 * dp * C.C_DAMP + fy_), axis=0))
    if range(K)[ref_part]:
        c, nx_, ny_, ux_, uy_ = (a[:, ref_part] for a in (count, fnx, fny, ux, uy))
        fx_, fy_ = ffx[:, ref_part], ffy[:, ref_part]
        rvx, rvy = RV[0][:, ref_part], RV[1][:, ref_part]

        def end(k):          # terms of each side's end corners k (4 sides, k, B)
            dv = ux_ * rvx[k] + uy_ * rvy[k]
            return (-c * (nx_ / 2 + ux_ * dv * C.C_DAMP / 2 + fx_ / 2),
                    -c * (ny_ / 2 + uy_ * dv * C.C_DAMP / 2 + fy_ / 2))
        (gax, gay), (gbx, gby) = end(_SIDE_A), end(_SIDE_B)
        # corner c is the a end of side SIDE_OF_A[c] and the b end of side SIDE_OF_B[c]
        oa, ob = np.argsort(_SIDE_A), np.argsort(_SIDE_B)
        fr = (gax[oa] + gbx[ob], gay[oa] + gby[ob])
    return fp, fr


# --------------------------------------------------------------------------- compaction

K_RECORDS = 4   # contact records resolved per env and kind in the one pass every substep makes
#                 (Walker-v0, 64 sampled bodies, random actions: at most 3 robot-point-in-terrain
#                 and 4 terrain-vertex records per env, mean 0.2 each)
K_MORE = 8      # width of the first further pass, made only when an env of the batch has more
#                 than K_RECORDS; each further pass doubles it up to K_WIDEST, then passes of
#                 K_WIDEST cover every candidate (each pass under its own gate, their number
#                 static: no record is dropped and no loop depends on the data)
K_WIDEST = 64


def _set_bits(mask, word=64):
    """mask (S, B) -> its rows packed `word` (64 or 32) to a word: the words, their set-bit
    counts, the set bits in earlier words ((nw, B) each) and the number of set rows per
    column (B,)."""
    S, B = mask.shape
    ut = jnp.uint64 if word == 64 else jnp.uint32
    nw = -(-S // word)
    m = jnp.pad(mask, ((0, nw * word - S), (0, 0))).reshape(nw, word, B)
    bits = jnp.left_shift(ut(1), jnp.arange(word, dtype=ut))[None, :, None]
    words = jnp.sum(jnp.where(m, bits, ut(0)), axis=1, dtype=ut)                   # (nw, B)
    pc = lax.population_count(words).astype(jnp.int32)
    before = jnp.cumsum(pc, axis=0) - pc
    return words, pc, before, jnp.sum(pc, axis=0)


def _kth(packed, k, S):
    """Row of the k-th set bit of each column (k: (K, 1) int32) -> (K, B) indices (clamped to
    S - 1 where there is none) and whether it exists. Found by counting bits: a few (K, words)
    operations and a 6-step (5 for 32-bit words) search inside the word, no pass per record."""
    words, pc, before, total = packed
    nw = words.shape[0]
    word = 64 if words.dtype == jnp.uint64 else 32
    ut = jnp.uint64 if word == 64 else jnp.uint32
    w = jnp.sum((before + pc)[None] <= k[:, None], axis=1).astype(jnp.int32)   # (K, B)
    w = jnp.minimum(w, nw - 1)
    bits = jnp.take_along_axis(words, w, axis=0)
    r = k - jnp.take_along_axis(before, w, axis=0)                        # rank inside the word
    pos = jnp.zeros_like(w)
    for width in (32, 16, 8, 4, 2, 1)[word == 32:]:                      # r-th set bit of word
        low = (bits >> pos.astype(ut)) & ut((1 << width) - 1)
        c = lax.population_count(low).astype(jnp.int32)
        up = r >= c
        pos = jnp.where(up, pos + width, pos)
        r = jnp.where(up, r - c, r)
    return jnp.minimum(w * word + pos, S - 1), k < total[None]


def _all_records(total, cap, one_pass, F, accel):
    """Resolve every env's records (`one_pass(k, F)` resolves record numbers k (K, 1) of every
    env and adds their forces to F; total: (B,) records per env; cap: the candidates' static
    count, which no env exceeds). Records are added in their order, pass after pass, so both
    shapes give the same bits.

    CPU shape: one record per pass, as many passes as the batch's largest count (a loop whose
    trip count is the data's; most envs have no record, and a pass's cost grows with its width).
    Accelerator shape: records 0..K_RECORDS-1 in one pass, then, each gated on some env of the
    batch having more records than the passes before, passes of K_MORE, 2 K_MORE, ... records
    up to K_WIDEST, then passes of K_WIDEST: static trip counts, no loop that waits on the
    data, and a pass's width grows with the records there are (a candidate count of 18,096,
    BridgeWalker-v0's pieces, has 3 doubling passes, then up to 282 of K_WIDEST under one gate)."""
    if not accel:
        one = lambda n, F: one_pass(n + jnp.zeros((1, 1), jnp.int32), F)
        return lax.fori_loop(0, jnp.max(total), one, F)
    skip = lambda k, F: F
    records = lambda start, width: start + jnp.arange(width, dtype=jnp.int32)[:, None]
    F = one_pass(records(0, K_RECORDS), F)
    start, width = K_RECORDS, K_MORE
    while start < cap and width < K_WIDEST:       # gated passes of doubling width
        F = lax.cond(jnp.any(total > start), one_pass, skip, records(start, width), F)
        start, width = start + width, 2 * width
    if start >= cap:
        return F
    n_wide = -(-(cap - start) // K_WIDEST)

    def wide(F):        # the rest (an env with more records than all the passes above)
        def chunk(n, F):
            s = start + n * K_WIDEST
            return lax.cond(jnp.any(total > s), one_pass, skip, records(s, K_WIDEST), F)
        return lax.fori_loop(0, n_wide, chunk, F)

    return lax.cond(jnp.any(total > start), wide, lambda F: F, F)


def _take(a, idx):
    """a (S, B), idx (K, B) -> (K, B): per-column gather."""
    return jnp.take_along_axis(a, idx, axis=0)


def _take_rows(a, idx):
    """a (F, S, B), idx (K, B) -> (F, K, B): the same per-column gather for every feature."""
    return jnp.take_along_axis(a, jnp.broadcast_to(idx[None], (a.shape[0],) + idx.shape), axis=1)


def _add_records(F, groups, onehot=False):
    """F (FX, FY), (S, B) each, plus the records' forces, added record after record in their
    order (as one record per pass would add them): groups [(slots (G, K, B), fx, fy)], each
    force 0 where its record or row is unused. `onehot`: as a fixed-order sum of selects
    against every slot (no scatter: one fused kernel, deterministic on a GPU) instead of a
    scatter-add; the same additions in the same order."""
    rec = lambda i: jnp.swapaxes(jnp.concatenate([g[i] for g in groups]), 0, 1)   # (K, G, B)
    idx, fx, fy = (rec(i).reshape(-1, F[0].shape[-1]) for i in range(3))           # (K G, B)
    FX, FY = F
    if not onehot:
        cols = jnp.broadcast_to(jnp.arange(FX.shape[1])[None, :], idx.shape)
        return FX.at[idx, cols].add(fx), FY.at[idx, cols].add(fy)
    rows = jnp.arange(FX.shape[0], dtype=idx.dtype)[:, None]
    for r in range(idx.shape[0]):
        hit = idx[r][None] == rows
        FX, FY = FX + jnp.where(hit, fx[r][None], 0.0), FY + jnp.where(hit, fy[r][None], 0.0)
    return FX, FY
