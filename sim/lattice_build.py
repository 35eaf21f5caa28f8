"""Host side of fast mode's lattice engine: one body as data on its world's fixed lattice.

Every robot of an (H, W) capacity lives on the same vertex lattice: slot 0 of vertex (r, c)
holds the first point evogym creates there, slot 1 the second one (evogym keeps two points
where two voxels touch only at a corner). A voxel's springs are its six corner pairs (four
sides, two diagonals); a side shared by two voxels is kept once, by the voxel visited first.
Pinned terrain is a static grid of cells. What differs between bodies is masks, stiffness, rest
lengths, actuator owners and the permutation to evogym's point order: arrays, never shapes.
See docs/engine.md for the layout and the contact categories.
"""
from __future__ import annotations

import dataclasses
import hashlib

import jax.numpy as jnp
import numpy as np
from flax import struct

from . import constants as C
from .mesh import Mesh

# corners TL, TR, BL, BR: vertex offsets (row, col)
CORNERS = ((0, 0), (0, 1), (1, 0), (1, 1))
# spring families as corner pairs: top, bottom, left, right, diagonal TR-BL, diagonal TL-BR
FAMILIES = ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2), (0, 3))
# the cell sides in evogym's reference order (top, right, bottom, left), as oriented surface
# edges a -> b over the corners TL=0, TR=1, BL=2, BR=3 (clockwise around the voxel)
SIDES = ((0, 1), (1, 3), (3, 2), (2, 0))
# directions from a vertex: right, left, up (row - 1, y + 0.1), down
DIRS = ((0, 1), (0, -1), (-1, 0), (1, 0))
# cells around a vertex (TL, TR, BL, BR of it) and the two directions of their side edges at
# the vertex: the vertex is the cell's BR, BL, TR, TL corner
AROUND = ((-1, -1), (-1, 0), (0, -1), (0, 0))
AROUND_CORNER = (3, 2, 1, 0)
AROUND_DIRS = ((1, 2), (0, 2), (1, 3), (0, 3))


class Static:
    """Numpy arrays as one hashable static value (compile-time constants of a world)."""

    def __init__(self, **arrays):
        self.arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
        h = hashlib.sha256()
        for k in sorted(self.arrays):
            v = self.arrays[k]
            h.update(k.encode() + str(v.dtype).encode() + str(v.shape).encode() + v.tobytes())
        self._key = h.hexdigest()

    def __getattr__(self, name):
        try:
            return self.__dict__["arrays"][name]
        except KeyError:
            raise AttributeError(name) from None

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, Static) and other._key == self._key


@struct.dataclass
class Lattice:
    """One body on its world's lattice. S = 2 (H+1)(W+1) point slots, flat index
    slot * (H+1)(W+1) + row * (W+1) + col; voxels (H, W), row 0 = top. The robot's capacity
    takes the first columns; each free object of the world (a package, a beam) follows after
    an empty column (`free_layout`)."""
    block_point: jnp.ndarray     # (M,) int32 Model point of each block entry: the robot's Rp
    #                              points, then every free object's points (the same for all
    #                              bodies of a world); the engine moves these points only
    block_mask: jnp.ndarray      # (M,) bool the entry is a real point (not robot padding)
    point_of_slot: jnp.ndarray   # (S,) int32 block entry held by the slot, 0 if none
    slot_of_point: jnp.ndarray   # (M,) int32 slot of each block entry, 0 for padding
    slot_mask: jnp.ndarray       # (S,) bool real point
    slot_obj: jnp.ndarray        # (S,) int32 object of the slot's point: 0 robot, k free object k
    cell_obj: jnp.ndarray        # (H*W,) int32 object of each voxel (-1 empty)
    sel: jnp.ndarray             # (4, H, W) bool corner k (TL, TR, BL, BR) of the voxel is in slot 1
    corner_slot: jnp.ndarray     # (4, H*W) int32 flat slot of each voxel corner
    spring_edge: jnp.ndarray     # (6, H, W) int32 evogym spring index of each family member
    stiff: jnp.ndarray           # (6, H, W) float64 k, 0 where no spring
    rest: jnp.ndarray            # (6, H, W) float64 L0 (0.1 where no spring)
    spring_mask: jnp.ndarray     # (6, H, W) bool
    rigid: jnp.ndarray           # (H, W) bool RIGID voxel (Gauss-Seidel pass)
    gs_rest: jnp.ndarray         # (4, H, W) float64 L0 of the voxel's sides, top right bottom left
    surface: jnp.ndarray         # (H, W) bool surface cell (takes part in contacts)
    side_code: jnp.ndarray       # (H*W,) int32 bit s: side s (top right bottom left) is a surface edge
    point_code: jnp.ndarray      # (S,) int32 bits 0-3 direction d has a side edge, 4-7 the point is
    #                              that edge's a end, 8-11 cell AROUND[c] is a surface cell with
    #                              this point as its corner
    dir_slot: jnp.ndarray        # (4, S) int32 flat slot at the other end of direction d's edge
    not_corner: jnp.ndarray      # (Sa, Ca) bool the point of contact slot a is not one of the
    #                              four points of contact cell c
    n_surface: jnp.ndarray       # () int32 robot surface cells (the instability test's bound)
    pinned: jnp.ndarray          # (S,) bool the slot's point is pinned (a piece's corner on a
    #                              FIXED voxel): it never moves
    corner_gv: jnp.ndarray       # (4, H*W) int32 flat terrain vertex of a pinned piece corner,
    #                              -1 elsewhere
    not_corner_p: jnp.ndarray    # (Sp, Cp) bool `not_corner` over the pieces' slots and voxels
    #                              ((1, 1) where the world has no piece)
    terrain: Static = struct.field(pytree_node=False)   # pinned terrain grid (see _terrain)
    gs_cells: tuple = struct.field(pytree_node=False)   # voxels the RIGID pass visits, scan
    #                              order: the robot's capacity and the free objects' RIGID ones
    # the (A) test's slots and voxels: the robot's capacity and the free objects' (ascending;
    # None: all), and the instability test's voxels: the robot's capacity (None: all)
    contact_slots: tuple | None = struct.field(pytree_node=False)
    contact_cells: tuple | None = struct.field(pytree_node=False)
    robot_cells: tuple | None = struct.field(pytree_node=False)
    # the pieces of objects with pinned and free points (`pieces`): their slots and voxels
    # (None: no piece) and window tables (`_piece_tables`; None exactly when there is no piece)
    piece_slots: tuple | None = struct.field(pytree_node=False, default=None)
    piece_cells: tuple | None = struct.field(pytree_node=False, default=None)
    window: Static | None = struct.field(pytree_node=False, default=None)
    # the engine's length unit: this many per metre (1.0: metres, float64; 10.0: voxels,
    # float32, `sim.precision`)
    scale: float = struct.field(pytree_node=False, default=1.0)


def _fail(msg):
    return None, msg


FREE_CELLS = 40      # free objects on the lattice (no pinned point): at most this many voxels
FREE_OBJECTS = 2     # in all and this many objects (Traverser-v0's 27 blocks keep the earlier
#                      path)


def free_layout(robot_size, shapes):
    """Lattice size (H, W) and each free object's first column: the robot's capacity in
    columns 0..W_r-1, then each object (shape (h, w)) after one empty column, top rows."""
    H, W = robot_size
    cols = []
    for h, w in shapes:
        cols.append(W + 1)
        H, W = max(H, h), W + 1 + w
    return (H, W), cols


def pieces(mesh):
    """The free part of an object that has pinned points: its cells with a free corner, split
    into pieces that share no point. Per piece: (Mesh of the piece with local indices and its
    cells moved to its bounding box, the object's points, the object's edges) in scan order of
    the first cell. A piece keeps its pinned corners (its springs pull on them; they never
    move) and the springs of its cells only; the object's other cells are pinned terrain
    (`pinned_cells`)."""
    pinned = set(pinned_cells(mesh))
    cells = [c for i, c in enumerate(mesh.cells) if i not in pinned]
    parent = list(range(len(cells)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    owner = {}
    for i, c in enumerate(cells):
        for p in (c.tl, c.tr, c.bl, c.br):
            if p in owner:
                parent[root(i)] = root(owner[p])
            owner.setdefault(p, i)
    groups = {}
    for i in range(len(cells)):
        groups.setdefault(root(i), []).append(cells[i])
    surf_pos = {id(mesh.cells[i]) for i in mesh.surface}
    out = []
    for cs in groups.values():
        pts = sorted({p for c in cs for p in (c.tl, c.tr, c.bl, c.br)})
        local = {p: k for k, p in enumerate(pts)}
        corner_sets = [{c.tl, c.tr, c.bl, c.br} for c in cs]
        edges = [e for e in range(len(mesh.edge_a))
                 if any({int(mesh.edge_a[e]), int(mesh.edge_b[e])} <= q for q in corner_sets)]
        eloc = {e: k for k, e in enumerate(edges)}
        x0, y0 = min(c.x for c in cs), min(c.y for c in cs)
        moved = []
        for c in cs:
            m = dataclasses.replace(c, x=c.x - x0, y=c.y - y0, flags=list(c.flags))
            for f in ("tl", "tr", "bl", "br"):
                setattr(m, f, local[getattr(c, f)])
            for f in ("et", "eb", "el", "er"):
                setattr(m, f, eloc[getattr(c, f)])
            moved.append(m)
        ea, eb = np.asarray(edges, np.int64), np.asarray(pts)
        sub = Mesh(w=max(c.x for c in moved) + 1, h=max(c.y for c in moved) + 1,
                   points=mesh.points[eb], fixed=mesh.fixed[eb],
                   edge_a=np.asarray([local[int(mesh.edge_a[e])] for e in edges], np.int64),
                   edge_b=np.asarray([local[int(mesh.edge_b[e])] for e in edges], np.int64),
                   rest=mesh.rest[ea], stiff=mesh.stiff[ea], on_surface=mesh.on_surface[ea],
                   cells=moved, surface=[k for k, c in enumerate(cs) if id(c) in surf_pos])
        out.append((sub, eb, ea))
    return out


def pack(taken, shapes, col0, height):
    """First-fit places (row, col) for rectangles `shapes` ((h, w) voxels) at columns >= col0
    and rows < `height`, each one empty voxel away from the others and from `taken` ((row, col,
    h, w) rectangles), so that no two share a vertex. Columns first, then rows."""
    taken = list(taken)
    out = []
    for h, w in shapes:
        c = col0
        while True:
            r = next((r for r in range(height - h + 1)
                      if all(r >= r2 + h2 + 1 or r2 >= r + h + 1 or c >= c2 + w2 + 1
                             or c2 >= c + w + 1 for r2, c2, h2, w2 in taken)), None)
            if r is not None:
                break
            c += 1
        taken.append((r, c, h, w))
        out.append((r, c))
    return out


def combine(meshes, cols, rows=None):
    """Meshes (the robot's first) placed at columns `cols` (and rows `rows`, 0 by default) of
    one lattice -> one Mesh whose indices run over all of them in order (cells in each
    object's scan order)."""
    rows = rows or [0] * len(meshes)
    cells, points, fixed, ea, eb, rest, stiff, on_surface, surface = [], [], [], [], [], [], [], [], []
    for m, c0, r0 in zip(meshes, cols, rows):
        po, eo, co = len(points), len(ea), len(cells)
        for c in m.cells:
            moved = dataclasses.replace(c, x=c.x + c0, y=c.y + r0, flags=list(c.flags))
            for f in ("tl", "tr", "bl", "br"):
                setattr(moved, f, getattr(c, f) + po)
            for f in ("et", "eb", "el", "er"):
                setattr(moved, f, getattr(c, f) + eo)
            cells.append(moved)
        points += list(m.points)
        fixed += list(m.fixed)
        ea += list(np.asarray(m.edge_a) + po)
        eb += list(np.asarray(m.edge_b) + po)
        rest += list(m.rest)
        stiff += list(m.stiff)
        on_surface += list(m.on_surface)
        surface += [co + i for i in m.surface]
    arr = np.asarray
    return Mesh(w=0, h=0, points=arr(points).reshape(-1, 2), fixed=arr(fixed, bool),
                edge_a=arr(ea, np.int64), edge_b=arr(eb, np.int64), rest=arr(rest, float),
                stiff=arr(stiff, float), on_surface=arr(on_surface, bool), cells=cells,
                surface=surface)


WINDOW_COLS = 15    # vertex columns of the pieces' window around the robot (robot-piece contacts)
WINDOW_SLACK = 0.95  # a piece point may leave its rest column by this much (voxels; overflow beyond)


def body_lattice(robot_mesh, free, robot_size, rp_cap, parts=(), vertex=None, terrain=None):
    """Lattice arrays (`Lattice` fields but `terrain`) of a robot, the world's free objects and
    the pieces of its objects with pinned and free points, or (None, reason).
    `free`: (mesh, first Model point, Model spring of each mesh edge) per free object;
    `parts`: (piece mesh, its Model points, Model spring of each edge, lattice object >= 1) per
    piece (`pieces`); `vertex`: (gx, gy) world grid vertex per Model point of the pieces, and
    `terrain` the grid, for the pieces' window tables and their pinned corners."""
    size, cols = free_layout(robot_size, [(m.h, m.w) for m, _, _ in free])
    rows = [0] * (1 + len(free))
    if parts:
        Hr, Wr = robot_size
        height = max([size[0]] + [m.h for m, *_ in parts])
        taken = [(0, 0, Hr, Wr)] + [(0, c, m.h, m.w) for (m, _, _), c in zip(free, cols)]
        at = pack(taken, [(m.h, m.w) for m, *_ in parts], size[1] + 1, height)
        size = (height, max([size[1]] + [c + m.w for (m, *_), (_, c) in zip(parts, at)]))
        cols = cols + [c for _, c in at]
        rows = rows + [r for r, _ in at]
    meshes = [robot_mesh] + [m for m, _, _ in free] + [m for m, *_ in parts]
    whole = combine(meshes, [0] + cols, rows)
    arrays, why = mesh_lattice(whole, size)
    if arrays is None:
        return None, why
    # combined indices -> block entries and Model edges
    n_r = len(robot_mesh.points)
    block_point = list(range(rp_cap))
    block_of, edge_of = list(range(n_r)), list(range(len(robot_mesh.edge_a)))
    entries = [(m, np.arange(p0, p0 + len(m.points)), springs) for m, p0, springs in free]
    entries += [(m, np.asarray(pts), springs) for m, pts, springs, _ in parts]
    for m, pts, springs in entries:
        block_of += list(range(len(block_point), len(block_point) + len(m.points)))
        block_point += [int(q) for q in pts]
        edge_of += list(springs)
    block_of, edge_of = np.asarray(block_of), np.asarray(edge_of)
    own = arrays.pop("_slot_of")
    M = len(block_point)
    slot_of_point = np.zeros(M, np.int64)
    slot_of_point[block_of] = own
    block_mask = np.zeros(M, bool)
    block_mask[block_of] = True
    objs = list(range(1 + len(free))) + [o for *_, o in parts]
    obj_of = np.concatenate([np.full(len(m.points), k) for k, m in zip(objs, meshes)])
    S = arrays["slot_mask"].shape[0]
    slot_obj = np.zeros(S, np.int64)
    slot_obj[own] = obj_of
    pinned = np.zeros(S, bool)
    pinned[own] = whole.fixed
    H, W = size
    cell_obj = np.full(H * W, -1, np.int64)
    k_of_cell = np.concatenate([np.full(len(m.cells), k) for k, m in zip(objs, meshes)])
    for c, k in zip(whole.cells, k_of_cell):
        cell_obj[c.y * W + c.x] = k
    # the slots and voxels a body of this world can use (the robot's capacity, the free
    # objects' own): the (A) test runs on these only, the instability test on the robot's;
    # the pieces' go to a test of their own, and to the (B) and (C) tests
    Hr, Wr = robot_size
    robot_cells = tuple(r * W + c for r in range(Hr) for c in range(Wr))
    V = (H + 1) * (W + 1)
    n_free_pts = n_r + sum(len(m.points) for m, _, _ in free)
    n_free_cells = len(robot_mesh.cells) + sum(len(m.cells) for m, _, _ in free)
    slots = sorted({s * V + r * (W + 1) + c for s in (0, 1) for r in range(Hr + 1)
                    for c in range(Wr + 1)} | {int(s) for s in own[n_r:n_free_pts]})
    cells = sorted(set(robot_cells) | {c.y * W + c.x
                                       for c in whole.cells[len(robot_mesh.cells):n_free_cells]})
    p_slots = tuple(sorted(int(s) for s in own[n_free_pts:]))
    p_cells = tuple(sorted(c.y * W + c.x for c in whole.cells[n_free_cells:]))
    full = len(slots) == 2 * V and len(cells) == H * W
    nc = np.asarray(arrays["not_corner"])
    arrays["not_corner"] = jnp.asarray(nc[np.ix_(slots, cells)])
    # (1, 1) where there is no piece: a batched (0, 0) array could not be folded
    arrays["not_corner_p"] = jnp.asarray(nc[np.ix_(p_slots, p_cells)] if p_slots
                                         else np.zeros((1, 1), bool))
    i32 = lambda a: jnp.asarray(a, jnp.int32)
    mask = np.asarray(arrays["spring_mask"])
    window, corner_gv = None, np.full((4, H * W), -1, np.int64)
    if parts:
        window, corner_gv = _piece_tables(whole, own, n_free_pts, n_free_cells, block_point,
                                          len(block_point) - sum(len(m.points) for m, *_ in parts),
                                          vertex, terrain, W, H * W)
    arrays.update(
        contact_slots=None if full else tuple(slots), contact_cells=None if full else tuple(cells),
        robot_cells=None if len(robot_cells) == H * W else robot_cells,
        piece_slots=p_slots or None, piece_cells=p_cells or None, window=window,
        pinned=jnp.asarray(pinned), corner_gv=i32(corner_gv),
        point_of_slot=i32(np.where(np.asarray(arrays["slot_mask"]),
                                   block_of[np.asarray(arrays["point_of_slot"])], 0)),
        spring_edge=i32(np.where(mask, edge_of[np.asarray(arrays["spring_edge"])], 0)),
        n_surface=i32(len(robot_mesh.surface)),
        gs_cells=robot_cells
        + tuple(c.y * W + c.x for c in whole.cells[len(robot_mesh.cells):] if c.kind == C.RIGID),
        block_point=i32(block_point), block_mask=jnp.asarray(block_mask),
        slot_of_point=i32(slot_of_point), slot_obj=i32(slot_obj), cell_obj=i32(cell_obj))
    return arrays, None


def _piece_tables(whole, own, n_pts0, n_cells0, block_point, b0, vertex, terrain, W, HW):
    """The pieces' tables, as (`Static`, corner_gv):
      col_slots (columns, rows): per rest vertex column the slots of its piece points (-1 none);
      col_cells (columns - 1, rows): per rest cell column the lattice voxels of its piece cells;
      gx0: the first column's world grid x; piece_col: each piece slot's rest column (world
      grid x, in `piece_slots` order);
      vert_slot (terrain vertices,): the slot of the pinned piece point at a terrain vertex (-1
      none): evogym's contact forces on it act within RK4's stages;
      corner_gv (4, H*W): per lattice voxel corner, the flat terrain vertex of a pinned piece
      corner (-1 elsewhere): kind (C) skips a terrain vertex that is the cell's own point."""
    ox, oy = terrain.origin
    Vw = terrain.vert.shape[1]
    pts = range(n_pts0, len(whole.points))
    gv = {int(own[k]): vertex[block_point[b0 + k - n_pts0]] for k in pts}
    gxs = sorted({v[0] for v in gv.values()})
    gys = sorted({v[1] for v in gv.values()})
    gx0, ncol = gxs[0], gxs[-1] - gxs[0] + 1
    col_slots = np.full((ncol, len(gys)), -1, np.int64)
    for s_, (vx, vy) in gv.items():
        col_slots[vx - gx0, gys.index(vy)] = s_
    # a cell's world column is its BL corner's
    cell_rows = sorted({gv[int(own[c.bl])][1] for c in whole.cells[n_cells0:]})
    col_cells = np.full((max(ncol - 1, 1), len(cell_rows)), -1, np.int64)
    corner_gv = np.full((4, HW), -1, np.int64)
    vert_slot = np.full(terrain.vert.size, -1, np.int64)
    for k in pts:
        if whole.fixed[k]:
            vx, vy = gv[int(own[k])]
            vert_slot[(vy - oy) * Vw + (vx - ox)] = int(own[k])
    for c in whole.cells[n_cells0:]:
        vx, vy = gv[int(own[c.bl])]
        col_cells[vx - gx0, cell_rows.index(vy)] = c.y * W + c.x
        for k, p in enumerate((c.tl, c.tr, c.bl, c.br)):
            if whole.fixed[p]:
                qx, qy = gv[int(own[p])]
                corner_gv[k, c.y * W + c.x] = (qy - oy) * Vw + (qx - ox)
    piece_col = [gv[s_][0] for s_ in sorted(gv)]          # in `piece_slots` order
    return Static(col_slots=col_slots, col_cells=col_cells, gx0=np.array([gx0]),
                  vert_slot=vert_slot, piece_col=np.asarray(piece_col, np.float64)), corner_gv


def mesh_lattice(mesh, robot_size):
    """Lattice arrays of a mesh (`combine`'s) on a lattice of `robot_size` voxels, indices the
    mesh's own."""
    H, W = robot_size
    V = (H + 1) * (W + 1)
    cells = mesh.cells
    n_pts = len(mesh.points)
    vert = {}
    for c in cells:
        for k, (dr, dc) in enumerate(CORNERS):
            p = (c.tl, c.tr, c.bl, c.br)[k]
            vert.setdefault(p, (c.y + dr, c.x + dc))
    slot_of = np.zeros(n_pts, np.int64)
    at_vertex = {}
    for p in range(n_pts):
        at_vertex.setdefault(vert[p], []).append(p)
    for v, ps in at_vertex.items():
        if len(ps) > 2:
            return _fail(f"{len(ps)} points at lattice vertex {v} (custom connections)")
        for s, p in enumerate(ps):
            slot_of[p] = s * V + v[0] * (W + 1) + v[1]
    S = 2 * V
    point_of_slot = np.zeros(S, np.int64)
    slot_mask = np.zeros(S, bool)
    point_of_slot[slot_of] = np.arange(n_pts)
    slot_mask[slot_of] = True

    sel = np.zeros((4, H, W), bool)
    corner_slot = np.zeros((4, H * W), np.int64)
    for c in cells:
        for k, p in enumerate((c.tl, c.tr, c.bl, c.br)):
            sel[k, c.y, c.x] = slot_of[p] >= V
            corner_slot[k, c.y * W + c.x] = slot_of[p]
    for y in range(H):               # empty voxels: slot 0 of their corner vertices
        for x in range(W):
            if not any(c.y == y and c.x == x for c in cells):
                for k, (dr, dc) in enumerate(CORNERS):
                    corner_slot[k, y * W + x] = (y + dr) * (W + 1) + x + dc

    n_e = len(mesh.edge_a)
    pair_edge = {}
    for e in range(n_e):
        pair_edge.setdefault(frozenset((int(mesh.edge_a[e]), int(mesh.edge_b[e]))), []).append(e)
    if any(len(v) > 1 for v in pair_edge.values()):
        return _fail("two springs join the same two points")
    spring_edge = np.zeros((6, H, W), np.int64)
    spring_mask = np.zeros((6, H, W), bool)
    stiff = np.zeros((6, H, W))
    rest = np.full((6, H, W), C.CELL)
    taken = set()
    for c in cells:
        pts = (c.tl, c.tr, c.bl, c.br)
        for f, (i, j) in enumerate(FAMILIES):
            es = pair_edge.get(frozenset((pts[i], pts[j])))
            if es is None or es[0] in taken:
                continue
            e = es[0]
            taken.add(e)
            spring_edge[f, c.y, c.x] = e
            spring_mask[f, c.y, c.x] = True
            stiff[f, c.y, c.x] = mesh.stiff[e]
            rest[f, c.y, c.x] = mesh.rest[e]
    if len(taken) != n_e:
        return _fail("a spring is not a voxel side or diagonal")

    rigid = np.zeros((H, W), bool)
    gs_rest = np.full((4, H, W), C.CELL)
    surface = np.zeros((H, W), bool)
    side_code = np.zeros(H * W, np.int64)
    surf_cells = {id(cells[i]) for i in mesh.surface}
    for c in cells:
        rigid[c.y, c.x] = c.kind == C.RIGID
        sides = (c.et, c.er, c.eb, c.el)
        gs_rest[:, c.y, c.x] = [mesh.rest[e] for e in sides]
        if id(c) in surf_cells:
            surface[c.y, c.x] = True
            side_code[c.y * W + c.x] = sum(int(mesh.on_surface[e]) << s for s, e in enumerate(sides))

    # side edges seen from each point: direction, far slot, orientation
    point_code = np.zeros(S, np.int64)
    dir_slot = np.tile(np.arange(S), (4, 1))
    side_edges = set()
    for c in cells:
        side_edges.update((c.et, c.er, c.eb, c.el))
    for e in side_edges:
        a, b = int(mesh.edge_a[e]), int(mesh.edge_b[e])
        for p, q, p_is_a in ((a, b, 1), (b, a, 0)):
            dv = (vert[q][0] - vert[p][0], vert[q][1] - vert[p][1])
            d = DIRS.index(dv)
            sp = slot_of[p]
            if point_code[sp] >> d & 1:
                return _fail("two side edges leave a point in one direction")
            point_code[sp] |= (1 << d) | (p_is_a << (4 + d))
            dir_slot[d, sp] = slot_of[q]
    for c in cells:
        if id(c) not in surf_cells:
            continue
        for a_, (dr, dc) in enumerate(AROUND):
            k = AROUND_CORNER[a_]
            p = (c.tl, c.tr, c.bl, c.br)[k]
            point_code[slot_of[p]] |= 1 << (8 + a_)
            # the cell's two sides at p must be the point's edges in AROUND_DIRS
            for d in AROUND_DIRS[a_]:
                if not point_code[slot_of[p]] >> d & 1:
                    return _fail("a surface cell's side is missing at its corner")

    not_corner = np.ones((S, H * W), bool)
    for i in range(H * W):
        not_corner[corner_slot[:, i], i] = False

    i32 = lambda a: jnp.asarray(a, jnp.int32)
    return dict(point_of_slot=i32(point_of_slot), slot_mask=jnp.asarray(slot_mask),
                sel=jnp.asarray(sel), corner_slot=i32(corner_slot),
                spring_edge=i32(spring_edge), stiff=jnp.asarray(stiff), rest=jnp.asarray(rest),
                spring_mask=jnp.asarray(spring_mask), rigid=jnp.asarray(rigid),
                gs_rest=jnp.asarray(gs_rest), surface=jnp.asarray(surface),
                side_code=i32(side_code), point_code=i32(point_code), dir_slot=i32(dir_slot),
                not_corner=jnp.asarray(not_corner), n_surface=i32(len(mesh.surface)),
                _slot_of=slot_of), None


def pinned_cells(mesh):
    """Positions in `mesh.cells` of the cells whose four corners are pinned (all of a terrain
    object's; the FIXED part of an object that also has free points)."""
    f = mesh.fixed
    return [i for i, c in enumerate(mesh.cells) if f[c.tl] and f[c.tr] and f[c.bl] and f[c.br]]


def vertex_of_points(obj, mesh):
    """World grid vertex (gx, gy) of each point of an object's mesh."""
    h = obj.structure.shape[0]
    out = {}
    for c in mesh.cells:
        gx, gy = obj.pos[0] + c.x, obj.pos[1] + (h - 1 - c.y)
        for p, v in ((c.tl, (gx, gy + 1)), (c.tr, (gx + 1, gy + 1)), (c.bl, (gx, gy)),
                     (c.br, (gx + 1, gy))):
            out.setdefault(p, v)
    return out


def terrain_grid(objs, meshes, owners=None):
    """Static grid of the pinned terrain surface cells, or (None, reason). The cells of an
    object with free points take part only where all four corners are pinned; `owners[k]` is
    then the lattice object (>= 1) that holds the rest of object k (0: none), kept in the cell
    and vertex codes for the same-object weight.

    Cells are addressed by the world grid coordinates (gx, gy) of their bottom-left corner,
    shifted by (ox, oy) so that every index used at run time is inside the tables:
      xs (Gw + 1,), ys (Gh + 1,): the exact coordinates of the grid lines (from the points);
      cell (Gh, Gw) int: bit 0 a surface cell, bits 1-4 its sides top right bottom left are
      surface edges;
      vert (Gh + 1, Gw + 1) int: bits 0-3 the surface cells TL, TR, BL, BR of the vertex,
      bits 4-7 the vertex's point is the a end of its side edge in direction d;
      bits 5- of cell and 8- of vert: the owner (see `owners`).
    """
    owners = owners or [0] * len(objs)
    cells, pts, who = [], {}, {}
    for o, m, own in zip(objs, meshes, owners):
        h = o.structure.shape[0]
        surf = set(m.surface)
        for ci in pinned_cells(m):
            c = m.cells[ci]
            gx, gy = o.pos[0] + c.x, o.pos[1] + (h - 1 - c.y)
            for p, (vx, vy) in ((c.tl, (gx, gy + 1)), (c.tr, (gx + 1, gy + 1)),
                                (c.bl, (gx, gy)), (c.br, (gx + 1, gy))):
                pts.setdefault((vx, vy), set()).add(tuple(m.points[p]))
                who.setdefault((vx, vy), set()).add((o.name, own))
            if ci in surf:
                sides = (c.et, c.er, c.eb, c.el)
                cells.append((gx, gy, [bool(m.on_surface[e]) for e in sides], c, m, own))
    if any(len(w) > 1 and any(own for _, own in w) for w in who.values()):
        return _fail("a point of an object with free points meets another object's")
    if not cells:
        return _fail("no terrain")
    gxs = [v[0] for v in pts]
    gys = [v[1] for v in pts]
    pad = 4
    ox, oy = min(gxs) - pad, min(gys) - pad
    Gw, Gh = max(gxs) - ox + pad, max(gys) - oy + pad
    xs = (np.arange(Gw + 1) + ox) * C.CELL
    ys = (np.arange(Gh + 1) + oy) * C.CELL
    xbits, ybits = {}, {}
    for (vx, vy), ps in pts.items():
        for px, py in ps:
            if xbits.setdefault(vx, px) != px or ybits.setdefault(vy, py) != py:
                return _fail("terrain grid lines differ in their last bits between objects")
    for vx, px in xbits.items():
        xs[vx - ox] = px
    for vy, py in ybits.items():
        ys[vy - oy] = py
    cell = np.zeros((Gh, Gw), np.int64)
    vert = np.zeros((Gh + 1, Gw + 1), np.int64)
    for (vx, vy), w in who.items():
        vert[vy - oy, vx - ox] |= max(own for _, own in w) << 8
    for gx, gy, sides, c, m, own in cells:
        i, j = gy - oy, gx - ox
        if cell[i, j]:
            return _fail("two terrain surface cells at one grid cell")
        cell[i, j] = 1 | sum(int(s) << (1 + k) for k, s in enumerate(sides)) | own << 5
        # the cell is TL, TR, BL, BR of its vertices BR, BL, TR, TL
        for a_, (vi, vj) in enumerate(((i, j + 1), (i, j), (i + 1, j + 1), (i + 1, j))):
            vert[vi, vj] |= 1 << a_
        # orientation of the cell's sides, seen from each end vertex
        vtx = {c.tl: (i + 1, j), c.tr: (i + 1, j + 1), c.bl: (i, j), c.br: (i, j + 1)}
        for e in (c.et, c.er, c.eb, c.el):
            a, b = int(m.edge_a[e]), int(m.edge_b[e])
            va, vb = vtx[a], vtx[b]
            d = {(0, 1): 0, (0, -1): 1, (1, 0): 2, (-1, 0): 3}[(vb[0] - va[0], vb[1] - va[1])]
            vert[va] |= 1 << (4 + d)          # a -> b leaves va in direction d; b's side is 0
    return Static(xs=xs, ys=ys, cell=cell, vert=vert, origin=np.array([ox, oy])), None
