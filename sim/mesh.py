"""Point masses, springs and surfaces of one object, built exactly as evogym does (docs/physics.md §2.3-§2.5).

Host side, plain Python/NumPy, once per object. Indices here are local to the object.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from . import constants as C

TOP, BOT, LEFT, RIGHT, TL, TR, BL, BR = range(8)


@dataclasses.dataclass
class Cell:
    gi: int                       # flat index in the top-first local grid
    x: int
    y: int                        # local row, 0 = top
    kind: int
    flags: list = dataclasses.field(default_factory=lambda: [False] * 8)
    tl: int = -1                  # corner point indices (local); -1 = unset
    tr: int = -1
    bl: int = -1
    br: int = -1
    et: int = -1                  # side edge indices (local)
    eb: int = -1
    el: int = -1
    er: int = -1


@dataclasses.dataclass
class Mesh:
    w: int
    h: int
    points: np.ndarray            # (n, 2) float64 metres, creation order
    fixed: np.ndarray             # (n,) bool
    edge_a: np.ndarray            # (m,) int, after surface orientation swaps
    edge_b: np.ndarray
    rest: np.ndarray              # (m,) float64 L0
    stiff: np.ndarray             # (m,) float64 k
    on_surface: np.ndarray        # (m,) bool
    cells: list                   # non-empty cells in scan order ("boxels")
    surface: list                 # positions in `cells` of the surface cells, scan order


def build_mesh(structure: np.ndarray, connections: np.ndarray, pos,
               point_offset: int = 0, edge_offset: int = 0) -> Mesh:
    """Mesh of one object; the offsets are the global counts of earlier objects."""
    s = np.asarray(structure)
    h, w = s.shape
    grid = [Cell(i, i % w, i // w, int(s.flat[i])) for i in range(h * w)]
    for i1, i2 in np.asarray(connections).reshape(-1, 2):
        i1, i2 = sorted((int(i1), int(i2)))
        if abs(i1 - i2) == 1 and w != 1:
            grid[i1].flags[RIGHT] = grid[i2].flags[LEFT] = True
        if abs(i1 - i2) == w:
            grid[i1].flags[BOT] = grid[i2].flags[TOP] = True

    sx, sy = pos[0] * C.CELL, pos[1] * C.CELL
    max_y = sy + h * C.CELL
    pts: list[tuple[float, float]] = []
    edges: list[list] = []        # [a, b, L0, k]

    def new_point(x, y):
        pts.append((x, y))
        return len(pts) - 1

    def new_edge(a, b, rest, k):
        edges.append([a, b, rest, k])
        return len(edges) - 1

    def at(x, y):
        return grid[y * w + x]

    # evogym marks "unset" with global index 0 (NULL): a source whose stored global index is 0
    # does not count. Only the robot's first point / edge can be global 0, and no later cell
    # can share it (docs/physics.md §2.3); the rule is kept anyway.
    def point_of(src, attr):
        if src is None:
            return -1
        v = getattr(src, attr)
        return v if v >= 0 and v + point_offset != 0 else -1

    def edge_of(src, attr):
        if src is None:
            return -1
        v = getattr(src, attr)
        return v if v >= 0 and v + edge_offset != 0 else -1

    for y in range(h):
        for x in range(w):
            c = at(x, y)
            if c.kind == C.EMPTY:
                continue
            f = c.flags
            top = at(x, y - 1) if f[TOP] else None
            bot = at(x, y + 1) if f[BOT] else None
            left = at(x - 1, y) if f[LEFT] else None
            right = at(x + 1, y) if f[RIGHT] else None
            tl = at(x - 1, y - 1) if (f[TOP] and top.flags[LEFT]) or (f[LEFT] and left.flags[TOP]) else None
            tr = at(x + 1, y - 1) if (f[TOP] and top.flags[RIGHT]) or (f[RIGHT] and right.flags[TOP]) else None
            bl = at(x - 1, y + 1) if (f[BOT] and bot.flags[LEFT]) or (f[LEFT] and left.flags[BOT]) else None
            br = at(x + 1, y + 1) if (f[BOT] and bot.flags[RIGHT]) or (f[RIGHT] and right.flags[BOT]) else None
            for flag, d in ((TL, tl), (TR, tr), (BL, bl), (BR, br)):
                if d is not None:
                    f[flag] = True
            # corners: every valid source is tried in order and a later one overrides
            for corner, sources, (px, py) in (
                    ("tl", ((top, "bl"), (left, "tr"), (tl, "br")), (x, y)),
                    ("tr", ((top, "br"), (right, "tl"), (tr, "bl")), (x + 1, y)),
                    ("bl", ((bot, "tl"), (left, "br"), (bl, "tr")), (x, y + 1)),
                    ("br", ((bot, "tr"), (right, "bl"), (br, "tl")), (x + 1, y + 1))):
                for src, attr in sources:
                    v = point_of(src, attr)
                    if v >= 0:
                        setattr(c, corner, v)
            for corner, (px, py) in (("tl", (x, y)), ("tr", (x + 1, y)),
                                     ("bl", (x, y + 1)), ("br", (x + 1, y + 1))):
                if getattr(c, corner) < 0:
                    setattr(c, corner, new_point(sx + px * C.CELL, max_y - py * C.CELL))
            # side edges: only top (from the cell above) and left (from the cell to the left)
            # can be shared; bottom and right neighbours are not built yet.
            e = edge_of(top, "eb")
            c.et = e if e >= 0 else new_edge(c.tl, c.tr, C.CELL, C.K_RIGID)
            c.eb = new_edge(c.bl, c.br, C.CELL, C.K_RIGID)
            e = edge_of(left, "er")
            c.el = e if e >= 0 else new_edge(c.tl, c.bl, C.CELL, C.K_RIGID)
            c.er = new_edge(c.tr, c.br, C.CELL, C.K_RIGID)

    cells = [c for c in grid if c.kind != C.EMPTY]
    for c in cells:
        if c.kind in (C.RIGID, C.FIXED):
            kd = C.K_RIGID_DIAG
        else:
            k = C.K_SOFT if c.kind == C.SOFT else C.K_ACT
            for e in (c.et, c.eb, c.el, c.er):
                edges[e][3] = k
            kd = C.K_SOFT_DIAG if c.kind == C.SOFT else C.K_ACT_DIAG
        new_edge(c.tr, c.bl, C.DIAG, kd)
        new_edge(c.tl, c.br, C.DIAG, kd)

    fixed = np.zeros(len(pts), dtype=bool)
    for c in cells:
        if c.kind == C.FIXED:
            fixed[[c.tl, c.tr, c.bl, c.br]] = True

    P = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    a = np.array([e[0] for e in edges], dtype=np.int64)
    b = np.array([e[1] for e in edges], dtype=np.int64)
    on_surface = np.zeros(len(edges), dtype=bool)
    outward = {TOP: (0.0, 1.0), BOT: (0.0, -1.0), LEFT: (-1.0, 0.0), RIGHT: (1.0, 0.0)}
    surface = []
    for ci, c in enumerate(cells):
        exposed = [(side, e) for side, e in ((TOP, c.et), (BOT, c.eb), (LEFT, c.el), (RIGHT, c.er))
                   if not c.flags[side]]
        if exposed:
            surface.append(ci)
        for side, e in exposed:
            on_surface[e] = True
            dx, dy = P[b[e]] - P[a[e]]
            ox, oy = outward[side]
            if ox * -dy + oy * dx < 0:
                a[e], b[e] = b[e], a[e]
    return Mesh(w=w, h=h, points=P, fixed=fixed, edge_a=a, edge_b=b,
                rest=np.array([e[2] for e in edges], dtype=np.float64),
                stiff=np.array([e[3] for e in edges], dtype=np.float64),
                on_surface=on_surface, cells=cells, surface=surface)

