"""Fast mode's self contacts on the lattice engine (`sim/lattice.py`): (A) a point inside a cell
of the robot, a free object or a piece that it is not a corner of (`_self_hits`, the pieces'
window around the robot: `_window`, the records: `_self_contacts`), evogym's instability test
(the robot's self-overlap count, `_overlap_count`), and the near lists (`NearLists`) that let
a block of substeps test only the pairs, slots and voxels within the margin.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import stability
from .lattice_base import (NEAR_PAIRS, WINDOW_COLS, WINDOW_SLACK, _c, _corners, _lookup, _n, _rows,
                           _word, units)
from .lattice_narrow import _add_records, _all_records, _inside, _kth, _resolve, _set_bits, _take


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


def _cell_corners(lat, A, H, W):
    """Slot values A (S, B) -> the four corners of every robot cell, (4 TL TR BL BR, HW, B)."""
    B = A.shape[-1]
    return jnp.stack([a.reshape(H * W, B)
                      for a in _corners(A.reshape(2, H + 1, W + 1, B), lat.sel, H, W)])


def _boxes(Cx, Cy):
    """Bounding boxes (minx, maxx, miny, maxy), (HW, B) each, of the robot cells' corners."""
    return Cx.min(axis=0), Cx.max(axis=0), Cy.min(axis=0), Cy.max(axis=0)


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


class Near(NamedTuple):
    """What the start of a block of substeps knows (`lattice_contacts._self_near`)."""
    x0: jax.Array       # positions of the slots (S, B) at the block's start
    y0: jax.Array
    gate: jax.Array     # could an env have an (A) candidate or an instability-test pair within
    #                     the margin: () bool; with pieces (2,): the robot's group, the pieces'
    lists: NearLists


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
    d = jnp.maximum(jnp.abs(X - near.x0), jnp.abs(Y - near.y0))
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


@functools.lru_cache(maxsize=None)
def _far_pairs(cells, W):
    """(n, n) bool: the unordered pairs a < b of the voxels `cells` (a tuple of flat indices on
    a lattice W voxels wide) that are not grid neighbours (instability test)."""
    a, b = np.asarray(cells)[:, None], np.asarray(cells)[None]
    return (a < b) & ((np.abs(a // W - b // W) > 1) | (np.abs(a % W - b % W) > 1))
