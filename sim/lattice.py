"""Fast mode's lattice engine: the substep loop on the capacity lattice, batch on the minor axis.

    pos, vel, vel_true, unstable, overflow = lattice.advance(model, state, goals, n_sub)

`advance` reads and writes `State` in evogym's point order; inside, a batch of bodies is a set
of (..., B) arrays on the lattice of `lattice_build` and every spring, projection and corner
test is a static slice of it. Under `jax.vmap` the batch axis is folded into that minor axis
(`jax.custom_batching.custom_vmap`), also through nested vmaps. Contacts are per-env records,
resolved in passes whose shape depends on the backend (`SHAPES`: a CPU shape and an
accelerator shape without loops that wait on the data). The physics is evogym's
(docs/engine.md); only the summation order and tanh differ from exact mode.
"""
from __future__ import annotations

import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_batching import custom_vmap

from . import constants as C
from . import lattice_build, stability
from .lattice_build import AROUND_DIRS, CORNERS, FAMILIES, SIDES, Lattice

WINDOW_COLS, WINDOW_SLACK = lattice_build.WINDOW_COLS, lattice_build.WINDOW_SLACK
SELF_MARGIN = 0.3 * C.CELL     # candidates are looked for once per NEAR_EVERY substeps within this
#                                margin (a point moves about 0.006 m in an env step when walking)
NEAR_PAIRS = 24     # (A) pairs of the robot's group kept per env from a block's start
#                     (Walker-v0, 64 sampled bodies, 30 random steps: pairs within SELF_MARGIN
#                     0-19 per env, mean 1.4, 99th percentile 10; more in an env: dense test)
NEAR_BOXES = 16     # box pairs of the instability test kept per env the same way (Walker-v0, as
#                     above: 0-10 pairs within SELF_MARGIN per env, mean 0.37, 99th pct. 6)
NEAR_POINTS = 16    # (B) slots kept per env the same way: points within SELF_MARGIN of a pinned
#                     terrain cell at a block's start (64 sampled bodies x 60 random steps:
#                     at most 6 per env on Walker-v0, 8 on BridgeWalker-v0, 9 on Carrier-v0)
NEAR_CELLS = 16     # (C) voxels kept per env the same way: boxes within SELF_MARGIN of a surface
#                     vertex of the terrain
NEAR_EVERY = 10     # substeps between two margin tests (`_self_near`), 3 per env step: within a
#                     whole env step some point of a batch of 20 BridgeWalker-v0 envs moved more
#                     than half the margin in 56 of 60 random-action steps, so the dense tests ran
K_RECORDS = 4   # contact records resolved per env and kind in the one pass every substep makes
#                 (Walker-v0, 64 sampled bodies, random actions: at most 3 robot-point-in-terrain
#                 and 4 terrain-vertex records per env, mean 0.2 each)
K_MORE = 8      # width of the first further pass, made only when an env of the batch has more
#                 than K_RECORDS; each further pass doubles it up to K_WIDEST, then passes of
#                 K_WIDEST cover every candidate (each pass under its own gate, their number
#                 static: no record is dropped and no loop depends on the data)
K_WIDEST = 64
# the program's two shapes (docs/engine.md, "On an accelerator"): the same physics and the same
# bits, one made for XLA's CPU backend, one for a GPU or TPU (no loop that waits on the data,
# no scatter, no gate that a large batch always opens)
SHAPES = ("cpu", "accelerator")
SHAPE_ENV = "JAXVOX_LATTICE_SHAPE"      # overrides the backend's shape, e.g. to read the
#                                        accelerator program on a CPU (benchmarks/gpu_shape.py)


class Units(NamedTuple):
    """The engine's lengths in its length unit (`Lattice.scale` units per metre: 1 for
    float64 models in metres, 10 for float32 models in voxels, docs/engine.md "float32")."""
    cell: float            # voxel edge
    margin: float          # SELF_MARGIN
    base_offset: float     # contact penalty offset
    gravity: float         # acceleration
    det_min: float         # smallest segment-test determinant (an area)
    short: float           # a side shorter than this has no line
    ground_mu: float       # friction coefficient inside the ground's tanh (its argument is
    #                        velocity x force: length squared)
    grid_tol: float        # slack of a grid-line index (cell units), and of the widest box
    #                        (`span_tol`, a length) that two grid lines cover: equal in cells, and
    #                        above float32's rounding in a world 100 voxels wide
    span_tol: float


@functools.lru_cache(maxsize=None)
def units(scale: float) -> Units:
    """The engine's lengths for `scale` length units per metre; at 1.0 evogym's constants
    exactly (the same literals, so the float64 program is unchanged)."""
    s = scale
    tol = 1e-6 if s == 1.0 else 1e-4
    return Units(cell=C.CELL * s, margin=SELF_MARGIN * s, base_offset=C.BASE_OFFSET * s,
                 gravity=C.GRAVITY * s, det_min=0.0001 * s * s, short=0.000001 * s,
                 ground_mu=C.MU_D / (s * s), grid_tol=tol,
                 span_tol=1e-6 if s == 1.0 else tol * C.CELL * s)


def _c(like, v: float):
    """The constant v for arrays of `like`'s dtype: the Python float on float64 (the program
    stays as it was), a float32 scalar on float32 (an array made of Python scalars alone, as in
    `where(c, 2.0, 1.0)`, would be float64 under x64)."""
    return v if like.dtype == jnp.float64 else like.dtype.type(v)


def _word(lat) -> int:
    """Bits per word of the record masks: 64 on a float64 lattice, 32 on a float32 one (no
    64-bit integer where JAX runs without x64, nor on a TPU)."""
    return 64 if lat.stiff.dtype == jnp.float64 else 32


def default_shape() -> str:
    """The shape for the default backend: "cpu" on a CPU, "accelerator" on a GPU or TPU, or
    `$JAXVOX_LATTICE_SHAPE`."""
    shape = os.environ.get(SHAPE_ENV) or ("cpu" if jax.default_backend() == "cpu"
                                          else "accelerator")
    if shape not in SHAPES:
        raise ValueError(f"${SHAPE_ENV} must be one of {SHAPES}, got {shape!r}")
    return shape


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


# --------------------------------------------------------------------------- contacts

def _rows(a, idx):
    """Rows `idx` (a static tuple; None: all) of a."""
    return a if idx is None else a[np.asarray(idx)]


def _group(lat, pieces=False):
    """The (A) test's slots, voxels and not-corner table: the robot's and free objects'
    (`contact_slots`, `contact_cells`) or the pieces' (`piece_slots`, `piece_cells`)."""
    if pieces:
        return lat.piece_slots, lat.piece_cells, lat.not_corner_p
    return lat.contact_slots, lat.contact_cells, lat.not_corner


def _self_hits(lat, X, Y, box, surf, has_main, pad=0.0, pieces=False):
    """(A) candidates: the point of slot a inside the box of surface cell c (grown by `pad` on
    every side) that it is not a corner of, over a group (`_group`): (Sa, Ca, B)."""
    slots, cells, not_corner = _group(lat, pieces)
    X, Y, has_main, real = (_rows(a, slots) for a in (X, Y, has_main, lat.slot_mask))
    minx, maxx, miny, maxy, surf = (_rows(a, cells) for a in (*box, surf))
    return ((X[:, None] >= minx[None] - pad) & (X[:, None] <= maxx[None] + pad)
            & (Y[:, None] >= miny[None] - pad) & (Y[:, None] <= maxy[None] + pad)
            & not_corner & surf[None] & has_main[:, None] & real[:, None])


def _merged(a, b):
    """Two static index tables as one ascending tuple (b None: a)."""
    return a if b is None else tuple(sorted(set(a) | set(b)))


def _window(lat, X, Y, box, surf, has_main):
    """Robot-piece (A) candidates in a window of the pieces' rest columns around the robot:
    robot point a in window cell c ((Sa, Wc, B)), window point q in robot cell r ((Wq, Ca,
    B)), the window's slots (Wq, B) and voxels (Wc, B) (-1 none), and the envs whose robot or
    piece points left what the window covers (overflow). A piece cell at rest column c keeps
    within WINDOW_SLACK of its columns, so only columns near the robot's x-range can touch it."""
    T = lat.window
    col_slots, col_cells = jnp.asarray(T.col_slots), jnp.asarray(T.col_cells)
    gx0 = int(T.gx0[0])
    ncv, ncc = col_slots.shape[0], col_cells.shape[0]
    Kc = min(WINDOW_COLS - 1, ncc)
    Kv = min(Kc + 1, ncv)
    slots, cells, _ = _group(lat)
    real = _rows(lat.slot_mask, slots)
    Xr = _rows(X, slots)
    cell = units(lat.scale).cell
    xmin = jnp.min(jnp.where(real, Xr, jnp.inf), axis=0) / cell
    xmax = jnp.max(jnp.where(real, Xr, -jnp.inf), axis=0) / cell
    w0 = jnp.clip(jnp.floor(xmin).astype(jnp.int32) - 2 - gx0, 0, ncc - Kc)          # (B,)
    right = jnp.minimum(jnp.floor(xmax + WINDOW_SLACK).astype(jnp.int32) - gx0, ncc - 1)
    over = (w0 + Kc <= right) | jnp.isnan(xmin) | jnp.isnan(xmax)
    # every piece point within WINDOW_SLACK of its rest column
    dx = jnp.abs(_rows(X, lat.piece_slots) / cell - jnp.asarray(T.piece_col)[:, None])
    over |= ~jnp.all(dx <= WINDOW_SLACK, axis=0)
    B = X.shape[-1]
    flat = lambda t: jnp.transpose(t, (0, 2, 1)).reshape(-1, B)        # (K, B, R) -> (K R, B)
    ws = flat(col_slots[w0[None] + jnp.arange(Kv)[:, None]])                           # (Wq, B)
    wc = flat(col_cells[w0[None] + jnp.arange(Kc)[:, None]])                           # (Wc, B)
    sok, cok = ws >= 0, wc >= 0
    ws, wc = jnp.maximum(ws, 0), jnp.maximum(wc, 0)
    minx, maxx, miny, maxy = (_take(b, wc) for b in box)
    c_surf = _take(surf, wc) & cok
    Xa, Ya, a_main = (_rows(a, slots) for a in (X, Y, has_main))
    hit_a = ((Xa[:, None] >= minx[None]) & (Xa[:, None] <= maxx[None])
             & (Ya[:, None] >= miny[None]) & (Ya[:, None] <= maxy[None])
             & c_surf[None] & (a_main & real)[:, None])
    Xq, Yq, q_main = _take(X, ws), _take(Y, ws), _take(has_main, ws) & sok
    rminx, rmaxx, rminy, rmaxy, r_surf = (_rows(a, cells) for a in (*box, surf))
    hit_q = ((Xq[:, None] >= rminx[None]) & (Xq[:, None] <= rmaxx[None])
             & (Yq[:, None] >= rminy[None]) & (Yq[:, None] <= rmaxy[None])
             & r_surf[None] & q_main[:, None])
    return hit_a, hit_q, ws, wc, over


def _lookup(table, i):
    """Entries i of a static index table (None: the identity)."""
    return i if table is None else jnp.asarray(table, jnp.int32)[i]


def _n(table, n):
    """Entries of a static index table over n rows (None: all n)."""
    return n if table is None else len(table)


def _cell_corners(lat, A, H, W):
    """Slot values A (S, B) -> the four corners of every robot cell, (4 TL TR BL BR, HW, B)."""
    B = A.shape[-1]
    return jnp.stack([a.reshape(H * W, B)
                      for a in _corners(A.reshape(2, H + 1, W + 1, B), lat.sel, H, W)])


def _boxes(Cx, Cy):
    """Bounding boxes (minx, maxx, miny, maxy), (HW, B) each, of the robot cells' corners."""
    return Cx.min(axis=0), Cx.max(axis=0), Cy.min(axis=0), Cy.max(axis=0)


def _self_near(lat, X, Y, H, W):
    """At the start of a block of substeps (`NEAR_EVERY`): could any env of the batch have an
    (A) candidate or an overlapping pair of the instability test within SELF_MARGIN? If not,
    and no point moves more than half the margin, no substep of the block can have one (a box
    grows by at most the half margin, the point moves at most as much). Also the lists
    (`NearLists`) of the robot group's pairs, the instability test's box pairs, the (B) test's
    slots and the (C) test's voxels within the margin, for the substeps to test only those."""
    B = X.shape[-1]
    surf = lat.surface.reshape(H * W, B)
    has_main = (lat.point_code >> 8) != 0
    box = _boxes(_cell_corners(lat, X, H, W), _cell_corners(lat, Y, H, W))
    margin = units(lat.scale).margin
    flags = _self_hits(lat, X, Y, box, surf, has_main, margin).reshape(-1, B)
    hit = jnp.any(flags)
    ovf = _overlaps(_robot(lat, box), _pair_mask(lat, surf, H, W), margin)
    ov = jnp.any(ovf)
    near_b = _terrain_point_candidates(lat, X, Y, has_main, margin)[0]
    near_b = functools.reduce(jnp.logical_or, jnp.split(near_b, 4))          # (Sa, B)
    wd = _word(lat)
    lists = NearLists(_near_list(flags, NEAR_PAIRS, wd),
                      _near_list(ovf.reshape(-1, B), NEAR_BOXES, wd),
                      _near_list(near_b, NEAR_POINTS, wd),
                      _near_list(_terrain_vertex_near(lat, box, surf, H, W), NEAR_CELLS, wd))
    if lat.window is None:
        return hit | ov, lists
    # the pieces' own (A) test is gated on its own (robot-piece pairs use the window)
    return jnp.stack([hit | ov, jnp.any(_self_hits(lat, X, Y, box, surf, has_main, margin,
                                                   True))]), lists


class NearList(NamedTuple):
    idx: jax.Array      # (K, B) flat indices of the first K set rows of each column, ascending
    #                     (the last row where none)
    ok: jax.Array       # (K, B) the entry exists
    fits: jax.Array     # () every column's set rows fit in K


class NearLists(NamedTuple):
    pairs: NearList     # (A) pairs of the robot's group (`_self_hits` flat order)
    boxes: NearList     # box pairs of the instability test (over the robot capacity's voxels)
    points: NearList    # (B) slots (positions in `_bc_slots`)
    cells: NearList     # (C) voxels (positions in `_bc_cells`)


def _near_list(flags, K=NEAR_PAIRS, word=64):
    """Candidate flags (n, B) -> their `NearList` of K entries per column."""
    packed = _set_bits(flags, word)
    idx, ok = _kth(packed, jnp.arange(K, dtype=jnp.int32)[:, None], flags.shape[0])
    return NearList(idx, ok, jnp.all(packed[3] <= K))


def _robot(lat, box):
    """The robot capacity's voxels (`lat.robot_cells`) of per-voxel arrays (HW, B)."""
    return tuple(_rows(a, lat.robot_cells) for a in box)


def _pair_mask(lat, surf, H, W):
    """(Cr, Cr, B) the pairs of the instability test among the robot capacity's voxels: robot
    surface cells that are not neighbours."""
    rob, = _robot(lat, (surf & (lat.cell_obj == 0),))
    cells = tuple(range(H * W)) if lat.robot_cells is None else lat.robot_cells
    return jnp.asarray(_far_pairs(cells, W))[..., None] & rob[:, None] & rob[None]


def _overlaps(box, pair, pad=0.0):
    """(HW, HW, B) boxes of the pair overlap (touching counts) when the first is grown by pad."""
    minx, maxx, miny, maxy = box
    return ((minx[:, None] - pad <= maxx[None]) & (maxx[:, None] + pad >= minx[None])
            & (miny[:, None] - pad <= maxy[None]) & (maxy[:, None] + pad >= miny[None]) & pair)


def _overlap_count(lat, box, surf, H, W):
    """Robot self-overlap count (evogym's instability test) from the cell boxes (HW, B) each:
    non-neighbour surface cell pairs, dense over the robot capacity's (Cr, Cr) pairs with a
    static mask (cheaper than gathering them)."""
    pair = _pair_mask(lat, surf, H, W)
    box = _robot(lat, box)
    ov = _overlaps(box, pair)
    nan = functools.reduce(jnp.logical_or, [jnp.isnan(b) for b in box])              # (Cr, B)
    nan_ov = stability.nan_pairs(nan[:, None], nan[None], pair).sum(axis=0)  # NaN: overlap all
    return 2 * (jnp.sum(ov, axis=(0, 1)) + nan_ov).astype(jnp.int32)


def _moved_little(lat, near, X, Y, slots):
    """No real point of the slots `slots` (a static table; None: all) has moved more than
    half the self-contact margin since the block's start (false where NaN)."""
    d = jnp.maximum(jnp.abs(X - near[0]), jnp.abs(Y - near[1]))
    return jnp.all(_rows(jnp.where(lat.slot_mask, d <= 0.45 * units(lat.scale).margin, True), slots))


def _listed_part(lat, pairs, X, Y, box, H, W):
    """(A) flags (K, B) of the listed pairs (`_near_list`) and their records. The pairs are
    ascending and the dense test's flags are false elsewhere within the block, so the
    records come in the dense test's order."""
    idx, ok = pairs.idx, pairs.ok
    minx, maxx, miny, maxy = box
    slots, cells, _ = _group(lat)
    nc = _n(cells, H * W)
    j, i = _lookup(slots, idx // nc), _lookup(cells, idx % nc)                    # (K, B)
    x, y = _take(X, j), _take(Y, j)
    flags = (ok & (x >= _take(minx, i)) & (x <= _take(maxx, i))
             & (y >= _take(miny, i)) & (y <= _take(maxy, i)))
    return flags, lambda r: (_take(j, r), _take(i, r))


def _listed_count(lat, boxes, box, H, W):
    """The instability count over the listed box pairs (flat over the robot capacity's
    voxels): only they can overlap within the block. No NaN here (a NaN point runs the
    dense tests)."""
    ov_idx, ov_ok = boxes.idx, boxes.ok
    Cr = _n(lat.robot_cells, H * W)
    a, b = ov_idx // Cr, ov_idx % Cr
    bx0, bx1, by0, by1 = _robot(lat, box)
    ov = (ov_ok & (_take(bx0, a) <= _take(bx1, b)) & (_take(bx1, a) >= _take(bx0, b))
          & (_take(by0, a) <= _take(by1, b)) & (_take(by1, a) >= _take(by0, b)))
    return 2 * jnp.sum(ov, axis=0).astype(jnp.int32)


def _contacts(lat: Lattice, X, Y, VX, VY, H, W, near=None, accel=False):
    """Contact forces on the robot slots (S, B) x and y, self-overlap count and overflow (B,).
    `near`: (X, Y at the block's start, then `_self_near`'s gate and `NearLists`), to skip
    or shorten the dense tests. `accel`: the accelerator shape (`SHAPES`)."""
    S, B = X.shape
    Cx, Cy, Cvx, Cvy = (_cell_corners(lat, A, H, W) for A in (X, Y, VX, VY))     # (4, HW, B)
    box = minx, maxx, miny, maxy = _boxes(Cx, Cy)                                    # (HW, B)
    surf = lat.surface.reshape(H * W, B)
    code = lat.point_code
    has_main = (code >> 8) != 0                                                       # (S, B)
    FX, FY, overflow = jnp.zeros_like(X), jnp.zeros_like(Y), jnp.zeros((B,), bool)
    overlap_count = lambda: _overlap_count(lat, box, surf, H, W)

    def record_point(j):
        """Gathered data of robot point slots j (K, B): position, vel_true, far ends, code."""
        x, y, vx_, vy_ = _take_rows(jnp.stack([X, Y, VX, VY]), j)
        far = _take_rows(lat.dir_slot, j)                                 # (4, K, B)
        K = j.shape[0]
        qx = _take(X, far.reshape(4 * K, B)).reshape(4, K, B)
        qy = _take(Y, far.reshape(4 * K, B)).reshape(4, K, B)
        return (x, y), (vx_, vy_), (qx, qy), _take(code, j)

    def record_cell(i):
        """Corners and corner vel_true of robot cells i (K, B), (4, K, B) each, TL TR BL BR."""
        g = _take_rows(jnp.concatenate([Cx, Cy, Cvx, Cvy]), i)
        return (g[0:4], g[4:8]), (g[8:12], g[12:16])

    def cell_group(i, fr, ok):
        """The records' forces on the corners of robot cells i (K, B): an `_add_records` group."""
        z = lambda f: jnp.where(ok, f, 0.0)
        return _take_rows(lat.corner_slot, i), z(fr[0]), z(fr[1])

    def self_contacts(F, parts):         # (A): `_self_contacts`
        return _self_contacts(lat, F, parts, record_point, record_cell, cell_group, accel)

    def group_hits(pieces=False):
        return _self_hits(lat, X, Y, box, surf, has_main, pieces=pieces).reshape(-1, B)

    def group_records(pieces=False):
        slots, cells, _ = _group(lat, pieces)
        return lambda idx: (_lookup(slots, idx // _n(cells, H * W)),
                            _lookup(cells, idx % _n(cells, H * W)))

    moved_little = lambda slots: _moved_little(lat, near, X, Y, slots)
    pairs, boxes = (None, None) if near is None else near[3][:2]     # `NearLists`
    listed_part = lambda: _listed_part(lat, pairs, X, Y, box, H, W)
    listed_count = lambda: _listed_count(lat, boxes, box, H, W)

    if lat.window is None:
        def dense(F):
            F = self_contacts(F, [(group_hits(), group_records())])
            return F + (overlap_count(),)

        def listed(F):
            F = self_contacts(F, [listed_part()])
            return F + (lax.cond(boxes.fits, listed_count, overlap_count),)

        if near is None:
            FX, FY, self_count = dense((FX, FY))
        else:
            # the dense tests run only if a point of the batch has moved more than half the
            # margin since the block's start (or is NaN: NaN boxes overlap every box), or
            # if an env's pairs within the margin outnumber NEAR_PAIRS; if no env had a pair
            # within it, nothing runs; otherwise the listed pairs are tested
            skip = lambda F: F + (jnp.zeros((B,), jnp.int32),)
            branch = jnp.where(~moved_little(None) | (near[2] & ~pairs.fits), 2,
                               jnp.where(near[2], 1, 0))
            FX, FY, self_count = lax.switch(branch, [skip, listed, dense], (FX, FY))
    else:
        # the robot's group and the pieces' are gated apart; robot-piece pairs come from the
        # pieces' window around the robot (`_window`), after the robot group's records
        def robot_group():
            return group_hits(), overlap_count()

        def piece_group(F):     # its own record loop: its flags are many and seldom set
            return self_contacts(F, [(group_hits(True), group_records(True))])

        hit_a, hit_q, ws, wc, wide = _window(lat, X, Y, box, surf, has_main)
        overflow |= wide
        nwc, nca = hit_a.shape[1], hit_q.shape[1]
        wparts = [(hit_a.reshape(-1, B),
                   lambda idx: (_lookup(lat.contact_slots, idx // nwc), _take(wc, idx % nwc))),
                  (hit_q.reshape(-1, B),
                   lambda idx: (_take(ws, idx // nca), _lookup(lat.contact_cells, idx % nca)))]

        def with_robot(F, m0, count):
            F = self_contacts(F, [(m0, group_records())] + wparts)
            return F + (count,)

        if near is None:
            FX, FY, self_count = with_robot((FX, FY), *robot_group())
        else:
            n0 = _n(lat.contact_slots, S) * _n(lat.contact_cells, H * W)
            moved = moved_little(lat.contact_slots)

            def dense(F):
                m0, count = lax.cond(near[2][0] | ~moved, robot_group,
                                     lambda: (jnp.zeros((n0, B), bool), jnp.zeros((B,), jnp.int32)))
                return with_robot(F, m0, count)

            def listed(F):      # the robot group's listed pairs, then the window's
                part = listed_part()
                F = self_contacts(F, [part] + wparts)
                return F + (listed_count(),)

            FX, FY, self_count = lax.cond(moved & pairs.fits & boxes.fits, listed, dense,
                                          (FX, FY))
        if near is None:
            FX, FY = piece_group((FX, FY))
        else:
            FX, FY = lax.cond(near[2][1] | ~moved_little(lat.piece_slots), piece_group,
                              lambda F: F, (FX, FY))

    gate = None if near is None else (near[3], moved_little(_bc_slots(lat)))
    FX, FY, wide = _terrain_gated(lat, (FX, FY), gate, X, Y, has_main, box, surf, H, W,
                                  record_point, record_cell, cell_group, accel)
    overflow |= wide
    return FX, FY, self_count, overflow


def _self_contacts(lat, F, parts, record_point, record_cell, cell_group, accel):
    """(A)'s records -> forces F (x, y) plus theirs: a point inside a cell of the robot, a free
    object or a piece that it is not a corner of (evogym resolves a same-object pair in both
    traversal orders: weight 2; a pair of two objects once). Candidates come in parts: (flags
    (n, B), their (slot, cell) records)."""
    masks = [m for m, _ in parts]
    flags = masks[0] if len(masks) == 1 else jnp.concatenate(masks)
    n_hit = flags.shape[0]
    packed = _set_bits(flags, _word(lat))

    def self_pass(k, F):
        idx, ok = _kth(packed, k, n_hit)
        if len(parts) == 1:
            j, i = parts[0][1](idx)
        else:
            off = 0
            for m, decode in parts:
                jk, ik = decode(jnp.clip(idx - off, 0, m.shape[0] - 1))
                j, i = (jk, ik) if off == 0 else (jnp.where(idx >= off, jk, j),
                                                  jnp.where(idx >= off, ik, i))
                off += m.shape[0]
        p, vp, q, pc = record_point(j)
        R, RV = record_cell(i)
        ok = ok & _inside(p[0], p[1], R)
        same = _take(lat.slot_obj, j) == _take(lat.cell_obj, i)
        fp, fr = _resolve(units(lat.scale), p, vp, q, pc, R, RV, _take(lat.side_code, i),
                          jnp.where(ok, jnp.where(same, _c(lat.stiff, 2.0),
                                                  _c(lat.stiff, 1.0)), _c(lat.stiff, 0.0)))
        z = lambda f: jnp.where(ok, f, 0.0)[None]
        return _add_records(F, [(j[None], z(fp[0]), z(fp[1])), cell_group(i, fr, ok)],
                            accel)

    return _all_records(packed[3], n_hit, self_pass, F, accel)


def _terrain_gated(lat, F, near, *args):
    """`_terrain_contacts` over the (B) slots and (C) voxels listed at the block's start
    (`near`: its `NearLists` and whether no point has moved half the margin since) while
    every env's fit in their lists, over all of them otherwise (or without `near`)."""
    run = lambda listed: lambda F: _terrain_contacts(lat, F, *args, listed)
    if near is None:
        return run(None)(F)
    lists, moved = near
    use = lists.points.fits & lists.cells.fits & moved
    return lax.cond(use, run((lists.points, lists.cells)), run(None), F)


def _terrain_contacts(lat, F, X, Y, has_main, box, surf, H, W, record_point, record_cell,
                      cell_group, accel, listed=None):
    """(B) and (C): one narrow phase over both kinds' records, (B)'s first -> forces F (x, y)
    plus theirs, and the envs with a cell box too wide for (C) (overflow). `listed`: the
    `NearList`s of the only slots that can be inside a terrain cell and of the only voxels that
    can hold a terrain vertex, or None (all)."""
    lp, lv = (None, None) if listed is None else listed
    S, B = X.shape
    FX, FY = F
    wide = jnp.zeros((B,), bool)
    cand_p = _point_kind(lat, X, Y, has_main, lp)
    cand_v = _vertex_kind(lat, box, surf, H, W, lv)
    on_p, on_v = cand_p is not None, cand_v is not None
    if on_p or on_v:
        if on_p:
            mask_p, feat_p = cand_p
            packed_p = _set_bits(mask_p, _word(lat))
        if on_v:
            mask_v, feat_v, wide = cand_v
            packed_v = _set_bits(mask_v, _word(lat))
        totals = ([packed_p[3]] if on_p else []) + ([packed_v[3]] if on_v else [])
        caps = ([mask_p.shape[0]] if on_p else []) + ([mask_v.shape[0]] if on_v else [])

        def terrain_pass(k, F):
            recs = []
            if on_p:
                idx, ok = _kth(packed_p, k, mask_p.shape[0])
                recs.append(_terrain_point_records(lat, idx, ok, feat_p, record_point, lp))
            if on_v:
                idx, ok = _kth(packed_v, k, mask_v.shape[0])
                recs.append(_terrain_vertex_records(lat, idx, ok, feat_v, record_cell, lv))
            cat = lambda *a: jnp.concatenate(a, axis=-2)
            fields = ("p", "vp", "q", "code", "R", "RV", "sides", "weight")
            args = [jax.tree.map(cat, *[r[f] for r in recs]) for f in fields]
            kp = k.shape[0] if on_p else 0
            # with pieces, a terrain vertex may be a pinned piece point: its force counts too
            to_vertex = on_v and lat.window is not None
            fp, fr = _resolve(units(lat.scale), *args,
                              p_part=slice(0, None if to_vertex else kp),
                              ref_part=slice(0 if lat.window is not None else kp, None))
            # each record's forces in one pass's order: (B)'s pinned cell corners, its point,
            # (C)'s cell corners, (C)'s pinned vertex
            groups = []
            if lat.window is not None:
                if on_p:            # (B)'s terrain cell corners that are pinned piece points
                    cs, ok = recs[0]["cslots"], recs[0]["ok"]
                    use = (cs >= 0) & ok[None]
                    groups.append((jnp.maximum(cs, 0), jnp.where(use, fr[0][:, :kp], 0.0),
                                   jnp.where(use, fr[1][:, :kp], 0.0)))
                fr = (fr[0][:, kp:], fr[1][:, kp:])
            if on_p:
                j, ok = recs[0]["j"], recs[0]["ok"]
                groups.append((j[None], jnp.where(ok, fp[0][:kp], 0.0)[None],
                               jnp.where(ok, fp[1][:kp], 0.0)[None]))
            if on_v:
                groups.append(cell_group(recs[-1]["i"], fr, recs[-1]["ok"]))
            if to_vertex:
                vs, ok = recs[-1]["vslot"], recs[-1]["ok"] & (recs[-1]["vslot"] >= 0)
                groups.append((jnp.maximum(vs, 0)[None], jnp.where(ok, fp[0][kp:], 0.0)[None],
                               jnp.where(ok, fp[1][kp:], 0.0)[None]))
            return _add_records(F, groups, accel)

        FX, FY = _all_records(functools.reduce(jnp.maximum, totals), max(caps), terrain_pass,
                              (FX, FY), accel)
    return FX, FY, wide


# the two kinds of terrain contact as `_terrain_contacts` takes them; a kind whose candidates
# are None has none (benchmarks/step_profile.py measures each kind's share by swapping these)
def _point_kind(lat, X, Y, has_main, listed):
    return _terrain_point_candidates(lat, X, Y, has_main, listed=listed)


def _vertex_kind(lat, box, surf, H, W, listed):
    return _terrain_vertex_candidates(lat, *box, surf, H, W, listed)


def _terrain_point_candidates(lat, X, Y, has_main, pad=0.0, listed=None):
    """(B) a point of a contact slot inside a pinned terrain cell (grown by `pad`): candidate
    flags (4 n, B) over the 2 x 2 cells around each point's nearest grid vertex, and their
    cells' bounds and side codes. The n slots: the (B) test's (`_bc_slots`), or the ones of
    `listed` (a `NearList` over them) in its order. For pad < CELL / 2 the 2 x 2 cells are all
    the cells within pad of the point."""
    slots = _bc_slots(lat)
    real = lat.slot_mask
    if lat.window is not None:
        real = real & ~lat.pinned                    # nothing on a pinned point or the terrain
    if listed is None:
        X, Y, has_main, real = (_rows(a, slots) for a in (X, Y, has_main, real))
    else:
        j = _lookup(slots, listed.idx)
        X, Y, has_main, real = _take(X, j), _take(Y, j), _take(has_main, j), _take(real, j)
        real = real & listed.ok
    T = lat.terrain
    ox, oy = T.origin
    Gh, Gw = T.cell.shape
    xs, ys = jnp.asarray(T.xs), jnp.asarray(T.ys)
    cell_tab = jnp.asarray(T.cell.reshape(-1))
    cell = units(lat.scale).cell
    vx = jnp.clip(jnp.floor(X / cell + 0.5).astype(jnp.int32) - ox, 1, Gw - 1)      # nearest vertex
    vy = jnp.clip(jnp.floor(Y / cell + 0.5).astype(jnp.int32) - oy, 1, Gh - 1)
    gxs = (xs[vx - 1], xs[vx], xs[vx + 1])
    gys = (ys[vy - 1], ys[vy], ys[vy + 1])
    cands, feats = [], []
    for dj, di in ((-1, -1), (0, -1), (-1, 0), (0, 0)):
        cc = cell_tab[(vy + di) * Gw + vx + dj]
        x0, x1, y0, y1 = gxs[1 + dj], gxs[2 + dj], gys[1 + di], gys[2 + di]
        if pad:
            inb = (X >= x0 - pad) & (X <= x1 + pad) & (Y >= y0 - pad) & (Y <= y1 + pad)
        else:
            inb = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        inb = inb & ((cc & 1) == 1)
        cands.append(inb & has_main & real)
        f = [x0, x1, y0, y1, (cc >> 1).astype(x0.dtype)]
        if lat.window is not None:                # the cell's BL grid vertex (flat)
            f.append(((vy + di) * (Gw + 1) + vx + dj).astype(x0.dtype))
        feats.append(jnp.stack(f))
    return jnp.concatenate(cands), jnp.concatenate(feats, axis=1)


def _bc_slots(lat):
    """The (B) test's slots: the (A) groups' together."""
    return _merged(lat.contact_slots, lat.piece_slots)


def _bc_cells(lat):
    """The (C) test's voxels: the (A) groups' together."""
    return _merged(lat.contact_cells, lat.piece_cells)


def _same_object(lat, owner, obj):
    """Weight of a terrain contact: 2 where the terrain cell or vertex belongs to the object
    of the lattice point or cell (an object with pinned and free points: evogym resolves a
    same-object pair in both orders), 1 elsewhere."""
    if lat.window is None:
        return _c(lat.stiff, 1.0)
    return jnp.where((owner != 0) & (owner == obj), _c(lat.stiff, 2.0), _c(lat.stiff, 1.0))


def _terrain_point_records(lat, idx, ok, feats, record_point, listed=None):
    """`_resolve`'s arguments for candidates idx (K, B) of (B) (the terrain's forces are
    dropped), with the point slots `j` and validity. `listed`: as for the candidates."""
    slots = _bc_slots(lat)
    n = feats.shape[1] // 4
    pos = idx % n if listed is None else _take(listed.idx, idx % n)
    j = _lookup(slots, pos)
    x0, x1, y0, y1, sides, *bl = _take_rows(feats, idx)
    p, vp, q, pc = record_point(j)
    R = (jnp.stack([x0, x1, x0, x1]), jnp.stack([y1, y1, y0, y0]))
    zero = jnp.zeros_like(R[0])
    sides = sides.astype(jnp.int32)
    w = _same_object(lat, sides >> 4, _take(lat.slot_obj, j))
    cslots = None
    if bl:      # the cell's corners TL TR BL BR where they are pinned piece points (-1: none)
        v = bl[0].astype(jnp.int32)
        Vw = lat.terrain.vert.shape[1]
        cslots = jnp.asarray(lat.window.vert_slot, jnp.int32)[jnp.stack([v + Vw, v + Vw + 1, v,
                                                                         v + 1])]
    return dict(p=p, vp=vp, q=q, code=pc, R=R, RV=(zero, zero), sides=sides,
                weight=jnp.where(ok, w, _c(lat.stiff, 0.0)), j=j, ok=ok, cslots=cslots)


def _own_corners(lat, cells, H, W):
    """Per corner TL TR BL BR, the flat terrain grid vertex of the (C) test's voxels' pinned
    corners ((Cc, B) each, -1: not pinned), or None on a world without pieces."""
    if lat.window is None:
        return None
    return [_rows(g, cells) for g in lat.corner_gv.reshape(4, H * W, -1)]


def _not_own(flags, own, v):
    """flags where grid vertex v is none of the voxel's own pinned corners (evogym skips a
    cell's own points)."""
    if own is None:
        return flags
    return functools.reduce(jnp.logical_and, [o != v for o in own], flags)


def _terrain_vertex_near(lat, box, surf, H, W):
    """(Cc, B): voxels of the (C) test whose box grown by SELF_MARGIN holds a surface vertex of
    the terrain that is not one of the voxel's own pinned corners (3 x 3 grid vertices from the
    grown box's low corner: a box at most 2 cells wide, grown, spans at most 3 grid lines;
    wider ones are flagged as overflow anyway)."""
    cells = _bc_cells(lat)
    minx, maxx, miny, maxy, surf = (_rows(a, cells) for a in (*box, surf))
    own = _own_corners(lat, cells, H, W)
    u = units(lat.scale)
    pad = u.margin
    T = lat.terrain
    ox, oy = T.origin
    Gh, Gw = T.cell.shape
    xs, ys = jnp.asarray(T.xs), jnp.asarray(T.ys)
    vert_tab = jnp.asarray(T.vert.reshape(-1))
    gx0 = jnp.ceil((minx - pad) / u.cell - u.grid_tol).astype(jnp.int32) - ox
    gy0 = jnp.ceil((miny - pad) / u.cell - u.grid_tol).astype(jnp.int32) - oy
    hit = jnp.zeros_like(surf)
    for di in range(3):
        for dj in range(3):
            gx, gy = jnp.clip(gx0 + dj, 1, Gw - 1), jnp.clip(gy0 + di, 1, Gh - 1)
            px, py = xs[gx], ys[gy]
            v = gy * (Gw + 1) + gx
            h = ((px >= minx - pad) & (px <= maxx + pad) & (py >= miny - pad)
                 & (py <= maxy + pad) & ((vert_tab[v] & 15) != 0))
            hit |= _not_own(h, own, v)
    return hit & surf


def _terrain_vertex_candidates(lat, minx, maxx, miny, maxy, surf, H, W, listed=None):
    """(C) a terrain vertex inside a contact cell: candidate flags (4 Ca, B) over the 2 x 2
    grid vertices at the low corner of each surface cell's box, their grid indices and codes,
    and the envs with a box wide enough to hold a third grid line (flagged as overflow)."""
    cells = _bc_cells(lat)
    minx, maxx, miny, maxy, surf = (_rows(a, cells) for a in (minx, maxx, miny, maxy, surf))
    u = units(lat.scale)
    cell = u.cell
    span = 2 * cell - u.span_tol  # a box this wide or wider could hold a third grid line
    wide = jnp.any(surf & ((maxx - minx >= span) | (maxy - miny >= span)), axis=0)
    own = _own_corners(lat, cells, H, W)
    if listed is not None:        # the listed voxels only, in the list's (ascending) order
        minx, maxx, miny, maxy = (_take(a, listed.idx) for a in (minx, maxx, miny, maxy))
        surf = _take(surf, listed.idx) & listed.ok
        if own is not None:
            own = [_take(o, listed.idx) for o in own]
    T = lat.terrain
    ox, oy = T.origin
    Gh, Gw = T.cell.shape
    xs, ys = jnp.asarray(T.xs), jnp.asarray(T.ys)
    vert_tab = jnp.asarray(T.vert.reshape(-1))
    Vw = Gw + 1
    ux0 = jnp.clip(jnp.ceil(minx / cell - u.grid_tol).astype(jnp.int32) - ox, 1, Gw - 2)
    uy0 = jnp.clip(jnp.ceil(miny / cell - u.grid_tol).astype(jnp.int32) - oy, 1, Gh - 2)
    # a pinned corner of a piece cell (`own`) is that terrain vertex's point: evogym skips a
    # cell's own points
    vmask, vfeat = [], []
    for di in (0, 1):
        for dj in (0, 1):
            gx, gy = ux0 + dj, uy0 + di
            v = vert_tab[gy * Vw + gx]
            px, py = xs[gx], ys[gy]
            inb = (px >= minx) & (px <= maxx) & (py >= miny) & (py <= maxy)
            inb = _not_own(inb, own, gy * Vw + gx)
            vmask.append(inb & surf & ((v & 15) != 0))
            vfeat.append(jnp.stack([gx, gy, v]))
    return jnp.concatenate(vmask), jnp.concatenate(vfeat, axis=1), wide


def _terrain_vertex_records(lat, idx, ok, feats, record_cell, listed=None):
    """`_resolve`'s arguments for candidates idx (K, B) of (C) (forces on the robot cell's
    sides), with the cells `i` and validity. `listed`: as for the candidates."""
    T = lat.terrain
    xs, ys = jnp.asarray(T.xs), jnp.asarray(T.ys)
    cells = _bc_cells(lat)
    n = feats.shape[1] // 4
    i = _lookup(cells, idx % n if listed is None else _take(listed.idx, idx % n))
    gx, gy, vcode = _take_rows(feats, idx)
    R, RV = record_cell(i)
    p = (xs[gx], ys[gy])
    ok = ok & _inside(p[0], p[1], R)
    q = (jnp.stack([xs[gx + 1], xs[gx - 1], xs[gx], xs[gx]]),
         jnp.stack([ys[gy], ys[gy], ys[gy + 1], ys[gy - 1]]))
    # terrain vertex code -> point code layout: a-end flags to bits 4-7, cells to bits 8-11
    pcode = ((vcode >> 4) & 15) << 4 | (vcode & 15) << 8
    zero = jnp.zeros_like(p[0])
    w = _same_object(lat, vcode >> 8, _take(lat.cell_obj, i))
    # the vertex's point where it is a pinned piece point (-1: terrain only, force dropped)
    vslot = (None if lat.window is None
             else jnp.asarray(lat.window.vert_slot, jnp.int32)[gy * (T.vert.shape[1]) + gx])
    return dict(p=p, vp=(zero, zero), q=q, code=pcode, R=R, RV=RV, sides=_take(lat.side_code, i),
                weight=jnp.where(ok, w, _c(lat.stiff, 0.0)), i=i, ok=ok, vslot=vslot)


@functools.lru_cache(maxsize=None)
def _far_pairs(cells, W):
    """(n, n) bool: the unordered pairs a < b of the voxels `cells` (a tuple of flat indices on
    a lattice W voxels wide) that are not grid neighbours (instability test)."""
    a, b = np.asarray(cells)[:, None], np.asarray(cells)[None]
    return (a < b) & ((np.abs(a // W - b // W) > 1) | (np.abs(a % W - b % W) > 1))


# --------------------------------------------------------------------------- dynamics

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


def _substep(lat, carry, goals, H, W, near=None, rigid_tables=None, accel=False):
    X, Y, VX, VY, VTX, VTY, bad, overflow = carry
    S, B = X.shape
    shape4 = (2, H + 1, W + 1, B)
    CFX, CFY, self_count, over = _contacts(lat, X, Y, VTX, VTY, H, W, near, accel)
    X4, Y4 = X.reshape(shape4), Y.reshape(shape4)
    VX4, VY4 = VX.reshape(shape4), VY.reshape(shape4)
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
    keep = lambda old, new: jnp.where(bad, old, new)
    out = (keep(X, PX), keep(Y, PY), keep(VX, NVX), keep(VY, NVY),
           keep(VTX, (PX - X) / C.DT), keep(VTY, (PY - Y) / C.DT))
    return out + (bad | now_bad, overflow | (over & ~bad))


def _run(lat: Lattice, P, V, VT, goals, n_sub, shape):
    """The batched core: blocks P, V, VT (M, 2, B) of the moving points (`Lattice.block_point`),
    goals (6, H, W, B) -> new P, V, VT, unstable (B,), overflow (B,)."""
    accel = shape == "accelerator"
    H, W = lat.sel.shape[1:3]
    B = P.shape[-1]
    valid = lat.slot_mask
    to_lat = lambda A: jnp.where(valid, _take(A, lat.point_of_slot), 0.0)
    X, Y, VX, VY = to_lat(P[:, 0]), to_lat(P[:, 1]), to_lat(V[:, 0]), to_lat(V[:, 1])
    VTX, VTY = to_lat(VT[:, 0]), to_lat(VT[:, 1])
    carry = (X, Y, VX, VY, VTX, VTY, jnp.zeros((B,), bool), jnp.zeros((B,), bool))
    tables = _rigid_tables(lat, H, W)

    def block(carry, n):
        """n substeps with the margin tests and lists (`_self_near`) made at their start."""
        near = (carry[0], carry[1]) + _self_near(lat, carry[0], carry[1], H, W)
        body = lambda c, _: (_substep(lat, c, goals, H, W, near, tables, accel), None)
        return lax.scan(body, carry, None, length=n)[0]

    blocks, rest = divmod(n_sub, NEAR_EVERY)
    if blocks:
        carry = lax.scan(lambda c, _: (block(c, NEAR_EVERY), None), carry, None,
                         length=blocks)[0]
    if rest:
        carry = block(carry, rest)
    X, Y, VX, VY, VTX, VTY, bad, overflow = carry
    back = lambda A, old: jnp.where(lat.block_mask, _take(A, lat.slot_of_point), old)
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


# `_run` under jit only so that JAX traces it once per shape: custom_vmap traces the core at
# every vmap level it passes (an env step under PPO's vmaps over envs and bodies: three times)
# and a program holds several env steps (rollout, evaluation), so many of these traces repeat
# one already made; a repeated shape is a cache hit here (docs/engine.md, "Tracing"). XLA
# inlines the call: the compiled program computes the same bits.
_run_jit = jax.jit(_run, static_argnums=(5, 6))


@functools.lru_cache(maxsize=None)
def _core(n_sub: int, shape: str):
    @custom_vmap
    def core(lat, P, V, VT, goals):
        return _run_jit(lat, P, V, VT, goals, n_sub, shape)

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


def advance(model, state, goals, n_sub, shape=None):
    """`n_sub` substeps from `state` (goals in spring order) -> (pos, vel, vel_true, unstable,
    overflow) of the whole point set in evogym's order. `shape`: the program's shape (`SHAPES`;
    None: `default_shape()`)."""
    shape = default_shape() if shape is None else shape
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    idx = model.lattice.block_point
    ex = lambda a: a[idx][..., None]
    lat = jax.tree.map(lambda a: a[..., None], model.lattice)
    P, V, VT, bad, over = _core(n_sub, shape)(lat, ex(state.pos), ex(state.vel),
                                                      ex(state.vel_true),
                                                      lattice_goals(model, goals)[..., None])
    put = lambda full, blk: full.at[idx].set(blk[..., 0])
    return put(state.pos, P), put(state.vel, V), put(state.vel_true, VT), bad[0], over[0]


def one_env(model, state):
    """One env on the lattice as a batch of one: its `Lattice` with a minor batch axis and the
    slot arrays X, Y (positions) and VX, VY (vel_true), (S, 1) each, 0 on unused slots."""
    lat = model.lattice
    slot = lat.block_point[lat.point_of_slot]             # the point of each slot
    to_lat = lambda A: jnp.where(lat.slot_mask, A[slot], 0.0)[:, None]
    XY = (to_lat(state.pos[:, 0]), to_lat(state.pos[:, 1]),
          to_lat(state.vel_true[:, 0]), to_lat(state.vel_true[:, 1]))
    return jax.tree.map(lambda a: a[..., None], lat), XY


def contact_forces(model, state):
    """(N, 2) fast mode's contact forces from `state` (zero on pinned terrain points)."""
    lat = model.lattice
    H, W = lat.sel.shape[1:]
    lat1, (X, Y, VX, VY) = one_env(model, state)
    FX, FY, _, _ = _contacts(lat1, X, Y, VX, VY, H, W)
    f = jnp.stack([FX[lat.slot_of_point, 0], FY[lat.slot_of_point, 0]], axis=-1)
    f = jnp.where(lat.block_mask[:, None], f, 0.0)
    return jnp.zeros_like(state.pos).at[lat.block_point].set(f)
