"""Fast mode's contact stage on the lattice engine (`sim/lattice.py`): a substep's contact
forces and self-overlap count (`_contacts`: the self contacts of `lattice_self`, then the
terrain contacts of `lattice_terrain`, each dense or over its near lists), and the margin tests
and near lists made at the start of a block of substeps (`_self_near`). `_contacts` looks up
`_self_contacts` here at call time (the profiling benchmarks switch self contacts off by
swapping it in this module: `benchmarks/common.py`).
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
from jax import lax

from .lattice_base import (NEAR_BOXES, NEAR_CELLS, NEAR_PAIRS, NEAR_POINTS, _lookup, _n, _word,
                           units)
from .lattice_build import Lattice
from .lattice_narrow import _take, _take_rows
from .lattice_self import (Near, NearLists, _boxes, _cell_corners, _group, _listed_count,
                           _listed_part,
                           _moved_little, _near_list, _overlap_count, _overlaps, _pair_mask,
                           _robot, _self_contacts, _self_hits, _window)
from .lattice_terrain import (_bc_slots, _terrain_gated, _terrain_point_candidates,
                              _terrain_vertex_near)


def _self_near(lat, X, Y, H, W):
    """At the start of a block of substeps (`NEAR_EVERY`): could any env of the batch have an
    (A) candidate or an overlapping pair of the instability test within SELF_MARGIN? If not,
    and no point moves more than half the margin, no substep of the block can have one (a box
    grows by at most the half margin, the point moves at most as much). Also the lists
    (`NearLists`) of the robot group's pairs, the instability test's box pairs, the (B) test's
    slots and the (C) test's voxels within the margin, for the substeps to test only those:
    the block's `Near`, with X, Y as its start."""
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
        return Near(X, Y, hit | ov, lists)
    # the pieces' own (A) test is gated on its own (robot-piece pairs use the window)
    return Near(X, Y, jnp.stack([hit | ov, jnp.any(_self_hits(lat, X, Y, box, surf, has_main,
                                                              margin, True))]), lists)


def _contacts(lat: Lattice, X, Y, VX, VY, H, W, near=None, accel=False):
    """Contact forces on the robot slots (S, B) x and y, self-overlap count and overflow (B,).
    `near`: the block's `Near` (`_self_near`), to skip or shorten the dense tests. `accel`:
    the accelerator shape (`SHAPES`)."""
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
    pairs, boxes = (None, None) if near is None else near.lists[:2]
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
            branch = jnp.where(~moved_little(None) | (near.gate & ~pairs.fits), 2,
                               jnp.where(near.gate, 1, 0))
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
                m0, count = lax.cond(near.gate[0] | ~moved, robot_group,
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
            FX, FY = lax.cond(near.gate[1] | ~moved_little(lat.piece_slots), piece_group,
                              lambda F: F, (FX, FY))

    gate = None if near is None else (near.lists, moved_little(_bc_slots(lat)))
    FX, FY, wide = _terrain_gated(lat, (FX, FY), gate, X, Y, has_main, box, surf, H, W,
                                  record_point, record_cell, cell_group, accel)
    overflow |= wide
    return FX, FY, self_count, overflow
