"""Fast mode's terrain contacts on the lattice engine (`sim/lattice.py`): (B) a robot or free
object point inside a pinned terrain cell and (C) a terrain surface vertex inside a robot or
free object cell, found on the terrain's grid tables and resolved in one narrow phase
(`_terrain_contacts`, under the near lists' gate: `_terrain_gated`). `_point_kind` and
`_vertex_kind` are the two kinds as `_terrain_contacts` looks them up (the profiling
benchmarks switch a kind off by swapping them here: `benchmarks/common.py`).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from .lattice_base import _c, _lookup, _merged, _rows, _word, units
from .lattice_narrow import (_add_records, _all_records, _inside, _kth, _resolve, _set_bits, _take,
                             _take_rows)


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
