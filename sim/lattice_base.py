"""What every stage of fast mode's lattice engine (`sim/lattice.py`) shares: the self-contact
margin and the sizes of the near lists (the record passes' widths, `K_RECORDS` and on, are
`lattice_narrow`'s, which alone reads them), the engine's length units (`units`: metres in
float64, voxels in float32), dtype helpers, the lattice's corner and spring helpers
(`lattice_build`'s layout) and lookups in its static index tables. It imports no other stage:
the bottom of the engine's modules.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from . import constants as C
from . import lattice_build
from .lattice_build import CORNERS, FAMILIES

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


# --------------------------------------------------------------------------- static index tables

def _rows(a, idx):
    """Rows `idx` (a static tuple; None: all) of a."""
    return a if idx is None else a[np.asarray(idx)]


def _merged(a, b):
    """Two static index tables as one ascending tuple (b None: a)."""
    return a if b is None else tuple(sorted(set(a) | set(b)))


def _lookup(table, i):
    """Entries i of a static index table (None: the identity)."""
    return i if table is None else jnp.asarray(table, jnp.int32)[i]


def _n(table, n):
    """Entries of a static index table over n rows (None: all n)."""
    return n if table is None else len(table)
