"""Body + world -> padded `Model` (host side, NumPy, once per body)."""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import constants as C
from . import precision as P
from .bbtree import build_tree, leaf_paths
from .dynamics import EXACT_COMPILER_OPTIONS, MODES
from .exactmath import CONSTANT_VALUES
from .mesh import build_mesh
from .lattice_build import (FREE_CELLS, FREE_OBJECTS, Lattice, body_lattice, mesh_lattice, pieces,
                            terrain_grid, vertex_of_points)
from .types import Earlier, FastBlock, MeshTerms, Model, Window
from .world import World, check_robot, load_order, load_world, place_robot
from .x64 import require_x64

MAX_INCIDENCE = 8
SELF_RADIUS = 3          # cells: anchored objects only collide with themselves this close
WINDOW_MARGIN = 0.3      # metres of x drift allowed to anchored field cells


def robot_capacities(size):
    """Point and edge capacity of any fully connected robot within an (h, w) box."""
    h, w = size
    points = (h + 1) * (w + 1) + (h - 1) * (w - 1)   # <= 2 points per interior vertex
    edges = h * (w + 1) + w * (h + 1) + 2 * h * w
    return points, edges


@functools.lru_cache(maxsize=None)
def _world(name: str) -> World:
    return load_world(name)


_TERRAIN_CACHE: dict = {}


def _terrain_mesh(world, obj, n_p, n_e):
    key = ("mesh", id(world), obj.name, n_p, n_e)
    if key not in _TERRAIN_CACHE:
        _TERRAIN_CACHE[key] = build_mesh(obj.structure, obj.connections, obj.pos, n_p, n_e)
    return _TERRAIN_CACHE[key]


def _terrain_tree(world, obj, mesh):
    key = ("tree", id(world), obj.name, id(mesh))
    if key not in _TERRAIN_CACHE:
        _TERRAIN_CACHE[key] = build_tree(mesh)
    return _TERRAIN_CACHE[key]


def _objects(world, body, robot_pos, connections, robot_size):
    s, conns = check_robot(body, connections, robot_size)
    robot = place_robot(world, s, conns, robot_pos)
    return load_order(robot, world)


def _fast_blocks(pair_x, pair_y, pair_mask, cell_pts, cell_obj):
    """Static pairs regrouped per main cell for fast mode (one FastBlock per main object).

    evogym resolves every static pair (x, y) both ways: main x against ref y, then main y
    against ref x. Fast mode evaluates each distinct (main, ref) once and weights its force
    by how many valid pairs give it. Row and column layout depend on the pair list only (the
    same for every body of a world); the weights carry the body.
    """
    refs: dict = {}
    for q, (x, y) in enumerate(zip(pair_x.tolist(), pair_y.tolist())):
        for m, r in ((x, y), (y, x)):
            refs.setdefault(m, {}).setdefault(r, 0)
            refs[m][r] += int(pair_mask[q])
    blocks = []
    for obj in sorted({int(cell_obj[m]) for m in refs}):
        mains = sorted(m for m in refs if cell_obj[m] == obj)
        D = max(len(refs[m]) for m in mains)
        ref = np.zeros((len(mains), D), np.int64)
        w = np.zeros((len(mains), 4, D))
        for i, m in enumerate(mains):
            rs = sorted(refs[m])
            ref[i, :len(rs)] = rs
            ref[i, len(rs):] = rs[0]
            for j, r in enumerate(rs):
                shared = np.isin(cell_pts[m], cell_pts[r])          # (4,) corner is a ref point
                w[i, :, j] = np.where(shared, 0.0, refs[m][r])
        blocks.append(FastBlock(main=jnp.asarray(mains, jnp.int32), ref=jnp.asarray(ref, jnp.int32),
                                weight=jnp.asarray(w)))
    return tuple(blocks)


GS_NEAR = 16      # a side edge's two points meet <= 4 side edges each, listed <= twice


def _gs_neighbours(gs, spring_a, spring_b, G):
    """(G, GS_NEAR) for each Gauss-Seidel entry, the entries whose spring shares a point with
    its spring (itself included; padding repeats the entry): the only entries whose violation
    test a correction of this entry can change."""
    near = np.tile(np.arange(G)[:, None], (1, GS_NEAR))
    ends = [(int(spring_a[e]), int(spring_b[e])) for e in gs]
    for i, (a, b) in enumerate(ends):
        ks = [k for k, (c, d) in enumerate(ends) if {a, b} & {c, d}]
        if len(ks) > GS_NEAR:
            raise AssertionError(f"RIGID edge {i} meets {len(ks)} Gauss-Seidel entries")
        near[i, :len(ks)] = ks
    return near


def _world_lattice(world, objs, meshes):
    """The world's part of the lattice engine's terms: (the pinned terrain's grid, the indices
    of the free objects among `objs`, those of the objects with pinned and free points), or
    None. `objs`, `meshes`: the world's objects in load order. Free objects must have no pinned
    point and be few (`FREE_OBJECTS`, `FREE_CELLS`); an object with pinned and free points
    (BridgeWalker-v0's bridge) splits into pinned terrain and pieces (`lattice_build.pieces`),
    and is not combined with free objects; pinned ones must stay where they are
    (`World.relocatable`)."""
    pinned = [k for k, m in enumerate(meshes) if m.fixed.all()]
    mixed = [k for k, m in enumerate(meshes) if m.fixed.any() and not m.fixed.all()]
    free = [k for k in range(len(objs)) if k not in pinned and k not in mixed]
    if any(objs[k].name in world.relocatable for k in pinned + mixed):
        return None
    if len(free) > FREE_OBJECTS or sum(len(meshes[k].cells) for k in free) > FREE_CELLS:
        return None
    if mixed and free:
        return None
    terr = pinned + mixed
    owners = [0] * len(pinned) + [1 + len(free) + n for n in range(len(mixed))]
    key = ("grid", id(world), tuple((objs[k].name, objs[k].pos) for k in terr))
    if key not in _TERRAIN_CACHE:
        _TERRAIN_CACHE[key] = terrain_grid([objs[k] for k in terr], [meshes[k] for k in terr],
                                           owners)[0]
    grid = _TERRAIN_CACHE[key]
    return None if grid is None else (grid, free, mixed)


def on_lattice(world, robot_size=C.ROBOT_SIZE) -> bool:
    """Whether fast mode steps bodies of `world` (a name or a `World`) on the lattice engine
    (docs/engine.md). (A body whose custom connections put more than two points at a vertex
    still takes the earlier path: its `Model.lattice` is None, its `Model.earlier` built.)"""
    if isinstance(world, str):
        world = _world(world)
    key = ("on_lattice", id(world), tuple(robot_size))
    if key not in _TERRAIN_CACHE:
        n_p, n_e = robot_capacities(robot_size)
        objs, meshes = load_order(None, world), []
        for o in objs:
            meshes.append(_terrain_mesh(world, o, n_p, n_e))
            n_p, n_e = n_p + len(meshes[-1].points), n_e + len(meshes[-1].edge_a)
        w = _world_lattice(world, objs, meshes)
        parts = [] if w is None else [p for k in w[2] for p, _, _ in pieces(meshes[k])]
        _TERRAIN_CACHE[key] = w is not None and all(
            mesh_lattice(m, (m.h, m.w))[0] is not None
            for m in [meshes[k] for k in w[1]] + parts)
    return _TERRAIN_CACHE[key]


def compiler_options(mode: str, world) -> dict | None:
    """XLA options for a jitted program that steps `world` (a name, a `World`, or a built
    `Model`, batched or not) in `mode`. Exact mode always needs `EXACT_COMPILER_OPTIONS`. Fast
    mode takes them too where it runs the lattice engine, which is 1.2-1.4x faster with XLA's
    algebraic simplifier off (docs/engine.md); the earlier fast path keeps XLA's defaults
    (there, one contact decision on a point resting on an edge goes the other way without
    them, docs/engine.md)."""
    lattice = world.lattice is not None if isinstance(world, Model) else on_lattice(world)
    return _options(mode, lattice)


def _options(mode: str, lattice: bool) -> dict | None:
    return EXACT_COMPILER_OPTIONS if mode == "exact" or lattice else None


def _lattice(pl, sp, robot_size, rp_cap):
    """The body on fast mode's lattice, or None where the lattice engine does not apply
    (`_world_lattice`; a body with more than two points at a vertex)."""
    w = _world_lattice(pl.world, pl.objects[1:], pl.meshes[1:])
    if w is None:
        return None
    grid, free, mixed = w
    objs = []
    for k in free:
        k += 1
        e0, ne = pl.edge_offset[k], len(pl.meshes[k].edge_a)
        objs.append((pl.meshes[k], pl.point_offset[k],
                     [sp.spring_of_edge[e] for e in range(e0, e0 + ne)]))
    parts, vertex = [], {}
    for n, k in enumerate(mixed):
        k += 1
        p0, e0 = pl.point_offset[k], pl.edge_offset[k]
        for q, v in vertex_of_points(pl.objects[k], pl.meshes[k]).items():
            vertex[p0 + q] = v
        for m, pts, edges in pieces(pl.meshes[k]):
            parts.append((m, p0 + pts, [sp.spring_of_edge[e0 + e] for e in edges],
                          1 + len(free) + n))
    arrays, _ = body_lattice(pl.meshes[0], objs, robot_size, rp_cap, parts, vertex, grid)
    if arrays is None:
        return None
    return Lattice(terrain=grid, **arrays)


@dataclasses.dataclass(frozen=True)
class Placement:
    """A world's objects with one body placed in it, laid out as in `build`'s Model."""
    world: World
    objects: tuple             # WorldObject per object in load order, the robot first
    meshes: tuple              # its mesh per object (point indices local to the object)
    point_offset: tuple        # index of each object's first point in the padded Model
    edge_offset: tuple         # index of each object's first edge
    n_points: int              # points in the padded Model (the robot's capacity included)
    n_edges: int


def place(world, body, robot_pos, connections=None, robot_size=C.ROBOT_SIZE) -> Placement:
    """`body` (row 0 = top, codes 0..4) at grid cell `robot_pos` in `world` (a shipped world
    name or a `World`), with every object's mesh and offsets in the padded Model: the robot
    block first (padded to its capacity), then the other objects in load order."""
    if isinstance(world, str):
        world = _world(world)
    objs = _objects(world, body, robot_pos, connections, tuple(robot_size))
    if objs[0].name != "robot" or any(o.has_actuator for o in objs[1:]):
        raise ValueError("only the robot may contain actuator voxels")
    rp_cap, re_cap = robot_capacities(robot_size)
    meshes, p_off, e_off = [], [], []
    n_p, n_e = rp_cap, re_cap
    for k, o in enumerate(objs):
        if k == 0:
            m = build_mesh(o.structure, o.connections, o.pos, 0, 0)
            if len(m.points) > rp_cap or len(m.edge_a) > re_cap:
                raise ValueError(f"robot needs {len(m.points)} points / {len(m.edge_a)} edges, "
                                 f"more than the capacity {rp_cap} / {re_cap} of size {robot_size}")
            p_off.append(0)
            e_off.append(0)
        else:
            m = _terrain_mesh(world, o, n_p, n_e)
            p_off.append(n_p)
            e_off.append(n_e)
            n_p += len(m.points)
            n_e += len(m.edge_a)
        meshes.append(m)
    return Placement(world=world, objects=tuple(objs), meshes=tuple(meshes),
                     point_offset=tuple(p_off), edge_offset=tuple(e_off), n_points=n_p,
                     n_edges=n_e)


class _Padded(NamedTuple):
    """Every object's points and edges at its offsets in the padded Model."""
    pos0: np.ndarray          # (N, 2)
    fixed: np.ndarray         # (N,) pinned (padding counts as pinned)
    point_mask: np.ndarray    # (N,)
    edge_a: np.ndarray        # (E,) global point indices
    edge_b: np.ndarray
    rest: np.ndarray
    stiff: np.ndarray
    edge_mask: np.ndarray
    on_surface: np.ndarray


def _padded(pl):
    """Scatter each object's mesh into the padded point and edge arrays."""
    N, E = pl.n_points, pl.n_edges
    pad = _Padded(pos0=np.zeros((N, 2)), fixed=np.ones(N, dtype=bool),
                  point_mask=np.zeros(N, dtype=bool), edge_a=np.zeros(E, np.int64),
                  edge_b=np.ones(E, np.int64), rest=np.full(E, C.CELL), stiff=np.zeros(E),
                  edge_mask=np.zeros(E, dtype=bool), on_surface=np.zeros(E, dtype=bool))
    for m, po, eo in zip(pl.meshes, pl.point_offset, pl.edge_offset):
        n, ne = len(m.points), len(m.edge_a)
        pad.pos0[po:po + n] = m.points
        pad.fixed[po:po + n] = m.fixed
        pad.point_mask[po:po + n] = True
        pad.edge_a[eo:eo + ne] = m.edge_a + po
        pad.edge_b[eo:eo + ne] = m.edge_b + po
        pad.rest[eo:eo + ne] = m.rest
        pad.stiff[eo:eo + ne] = m.stiff
        pad.edge_mask[eo:eo + ne] = True
        pad.on_surface[eo:eo + ne] = m.on_surface
    return pad


def _integrated_points(pad, rp_cap):
    """Global indices of the points with RK4 state: the robot block, then free and ring points."""
    # Pinned terrain is not integrated: RK4 state covers the movable points (the robot block and
    # any free terrain points) plus "ring" points: pinned points sharing a spring with a movable
    # one. evogym zeroes only the final RK4 update of a pinned point, so inside a substep its
    # stage positions move (stage 3 and 4) and pull on its movable neighbours; a ring point's
    # stage 1-2 forces need its other pinned neighbours only at rest, hence they stay static.
    free = pad.point_mask & ~pad.fixed
    live = pad.edge_mask & (free[pad.edge_a] | free[pad.edge_b])
    ring = np.zeros(len(free), dtype=bool)
    ring[pad.edge_a[live]] = True
    ring[pad.edge_b[live]] = True
    ring &= pad.point_mask & pad.fixed
    others = np.flatnonzero(free | ring)
    return np.concatenate([np.arange(rp_cap), others[others >= rp_cap]])


class _Springs(NamedTuple):
    """The robot block's edges, then every other edge at an integrated point, as springs."""
    mov_idx: np.ndarray       # (Nm,) global index of local point i < Nm
    pins: list                # global index of local point Nm + j (static spring ends)
    spring_idx: np.ndarray    # (S,) edge of each spring
    spring_of_edge: dict      # edge -> spring
    spring_a: np.ndarray      # (S,) local indices
    spring_b: np.ndarray


def _springs(pad, rp_cap, re_cap):
    """Springs in edge order (robot block first) with local ends: [0, Nm) integrated, then pins."""
    mov_idx = _integrated_points(pad, rp_cap)
    edge_a, edge_b, edge_mask = pad.edge_a, pad.edge_b, pad.edge_mask
    integrated = np.zeros(len(pad.fixed), dtype=bool)
    integrated[mov_idx] = True
    live = edge_mask & (integrated[edge_a] | integrated[edge_b])
    spring_idx = np.concatenate([np.arange(re_cap), np.flatnonzero(live)[np.flatnonzero(live) >= re_cap]])
    local = {int(p): i for i, p in enumerate(mov_idx)}
    pins = sorted({int(p) for e in spring_idx if edge_mask[e] for p in (edge_a[e], edge_b[e])
                   if int(p) not in local})
    for j, p in enumerate(pins):
        local[p] = len(mov_idx) + j
    sa = np.array([local.get(int(edge_a[e]), 0) if edge_mask[e] else 0 for e in spring_idx], np.int64)
    sb = np.array([local.get(int(edge_b[e]), 1) if edge_mask[e] else 1 for e in spring_idx], np.int64)
    return _Springs(mov_idx=mov_idx, pins=pins, spring_idx=spring_idx,
                    spring_of_edge={int(e): i for i, e in enumerate(spring_idx)},
                    spring_a=sa, spring_b=sb)


def _incidence(sp, edge_mask):
    """Springs and signs at each integrated point: a-sides, then b-sides (docs/physics.md §3.3)."""
    Nm = len(sp.mov_idx)
    inc = [[] for _ in range(Nm)]
    for i, e in enumerate(sp.spring_idx):
        if edge_mask[e] and sp.spring_a[i] < Nm:
            inc[sp.spring_a[i]].append((i, -1.0))
    for i, e in enumerate(sp.spring_idx):
        if edge_mask[e] and sp.spring_b[i] < Nm:
            inc[sp.spring_b[i]].append((i, 1.0))
    inc_edge = np.zeros((Nm, MAX_INCIDENCE), np.int64)
    inc_sign = np.zeros((Nm, MAX_INCIDENCE))
    for p, lst in enumerate(inc):
        if len(lst) > MAX_INCIDENCE:
            raise ValueError(f"point {p} has {len(lst)} springs (at most {MAX_INCIDENCE} expected)")
        for j, (e, sgn) in enumerate(lst):
            inc_edge[p, j], inc_sign[p, j] = e, sgn
    return inc_edge, inc_sign


def _actuators(robot_mesh, sp):
    """Action slots owning each spring: the robot's actuator cells in scan order."""
    S = len(sp.spring_idx)
    act_slot = np.full((S, 2), -1, np.int64)
    act_count = np.zeros(S)
    n_act = 0
    for c in robot_mesh.cells:          # row-major, as the action vector (docs/physics.md §2.6)
        if c.kind in (C.H_ACT, C.V_ACT):
            for e in ((c.et, c.eb) if c.kind == C.H_ACT else (c.el, c.er)):
                e = sp.spring_of_edge[e]
                act_slot[e, int(act_count[e])] = n_act
                act_count[e] += 1
            n_act += 1
    return act_slot, act_count, n_act


def _rigid_sequence(pl, sp, rc_cap):
    """RIGID side-edge springs in Gauss-Seidel order, padded to the world's capacity."""
    # objects in load order, cells in scan order, top right bottom left (docs/physics.md §3.4).
    # (evogym applies it without a pinned test; no task has RIGID voxels touching FIXED.)
    gs = []
    for m, eo in zip(pl.meshes, pl.edge_offset):
        for c in m.cells:
            if c.kind == C.RIGID:
                gs += [sp.spring_of_edge[e + eo] for e in (c.et, c.er, c.eb, c.el)]
    G = 4 * rc_cap + sum(4 * sum(c.kind == C.RIGID for c in m.cells) for m in pl.meshes[1:])
    gs_edge = np.zeros(G, np.int64)
    gs_mask = np.zeros(G, dtype=bool)
    gs_edge[:len(gs)] = gs
    gs_mask[:len(gs)] = True
    return gs_edge, gs_mask, _gs_neighbours(gs, sp.spring_a, sp.spring_b, G)


class _Cells(NamedTuple):
    """Surface cells: the robot block by grid cell, then every other object's in tree order."""
    start: list               # first slot of each object
    count: list               # slots of each object (the robot: one per grid cell)
    pts: np.ndarray           # (C, 4) global corner points TL, TR, BR, BL
    edges: np.ndarray         # (C, 4) global side edges top, right, bottom, left
    mask: np.ndarray          # (C,)
    gxy: np.ndarray           # (C, 2)
    obj: np.ndarray           # (C,) object of each slot
    slot_of: list             # per object: index in mesh.cells -> slot


def _cells(pl, trees, rc_cap, rw):
    """Lay out every object's surface cells in the padded cell arrays."""
    count = [rc_cap] + [len(t.surface) for t in trees[1:]]
    start = [0]
    for n in count[:-1]:
        start.append(start[-1] + n)
    Ccap = sum(count)
    cells = _Cells(start=start, count=count, pts=np.zeros((Ccap, 4), np.int64),
                   edges=np.zeros((Ccap, 4), np.int64), mask=np.zeros(Ccap, dtype=bool),
                   gxy=np.zeros((Ccap, 2), np.int64), obj=np.zeros(Ccap, np.int64), slot_of=[])
    for k, (m, t, po, eo) in enumerate(zip(pl.meshes, trees, pl.point_offset, pl.edge_offset)):
        table = {}
        for j, ci in enumerate(t.surface):
            c = m.cells[ci]
            slot = c.y * rw + c.x if k == 0 else start[k] + j
            table[ci] = slot
            cells.pts[slot] = np.array([c.tl, c.tr, c.br, c.bl]) + po
            cells.edges[slot] = np.array([c.et, c.er, c.eb, c.el]) + eo
            cells.mask[slot] = True
            cells.gxy[slot] = (c.x, c.y)
        cells.obj[start[k]:start[k] + count[k]] = k
        cells.slot_of.append(table)
    return cells


class _Paths(NamedTuple):
    """Every object's tree in one node array, and each cell's path (docs/physics.md §4.2)."""
    node_child: np.ndarray    # (M, 2) global node ids, -1 for leaves
    node_cell: np.ndarray     # (M,) cell slot of a leaf, -1 otherwise
    cell_path: np.ndarray     # (C, D + 1)
    cell_bits: np.ndarray     # (C, D)
    cell_depth: np.ndarray    # (C,)
    depth_cap: list           # longest path per object (the robot's: any tree of its block)


def _paths(trees, cells, rc_cap):
    """Global tree nodes (the robot's padded to 2 * rc_cap - 1) and each cell's path."""
    n_nodes = [2 * rc_cap - 1] + [len(t.child) for t in trees[1:]]
    node_off = [0]
    for n in n_nodes[:-1]:
        node_off.append(node_off[-1] + n)
    M = sum(n_nodes)
    node_child = np.full((M, 2), -1, np.int64)
    node_cell = np.full(M, -1, np.int64)
    depth_cap = [max(rc_cap - 1, 1)] + [max((len(p[0]) - 1 for p in leaf_paths(t).values()),
                                             default=0) for t in trees[1:]]
    Ccap, D = len(cells.mask), max(depth_cap)
    cell_path = np.zeros((Ccap, D + 1), np.int64)
    cell_bits = np.zeros((Ccap, D), np.int64)
    cell_depth = np.zeros(Ccap, np.int64)
    for k, t in enumerate(trees):
        no, slot_of = node_off[k], cells.slot_of[k]
        for nd in range(len(t.child)):
            a, b = t.child[nd]
            if a >= 0:
                node_child[no + nd] = (a + no, b + no)
            else:
                node_cell[no + nd] = slot_of[t.leaf_cell[nd]]
        for leaf, (nodes, bits) in leaf_paths(t).items():
            slot = slot_of[t.leaf_cell[leaf]]
            d = len(bits)
            cell_path[slot, :d + 1] = np.asarray(nodes) + no
            cell_path[slot, d + 1:] = nodes[-1] + no
            cell_bits[slot, :d] = bits
            cell_depth[slot] = d
    return _Paths(node_child, node_cell, cell_path, cell_bits, cell_depth, depth_cap)


def _anchored(objs):
    """Per object: whether it has FIXED voxels."""
    return [bool((o.structure == C.FIXED).any()) for o in objs]


class _Pairs(NamedTuple):
    """Static candidate cell pairs (docs/physics.md §4.1), and windows for some object pairs."""
    pair_x: np.ndarray
    pair_y: np.ndarray
    pair_rank: np.ndarray
    pair_mask: np.ndarray
    robot_self: np.ndarray
    windows: list


def _pair_block(i, j, cells_i, cells_j, anchored, cell_movable, init_min):
    """The ordered cell pairs kept between objects i <= j (unless a window covers them)."""
    if i == j:
        X, Y = np.meshgrid(cells_i, cells_i, indexing="ij")
        keep = X != Y
        if i != 0:                         # the robot keeps every ordered pair of slots
            keep &= cell_movable[X] | cell_movable[Y]
            if anchored[i]:
                d = np.abs(init_min[X] - init_min[Y]).max(axis=-1)
                keep &= d <= SELF_RADIUS * C.CELL + 1e-9
    else:
        X, Y = np.meshgrid(cells_i, cells_j, indexing="ij")
        keep = np.ones(X.shape, dtype=bool)
        if anchored[i]:
            d = np.abs(init_min[X] - init_min[Y]).max(axis=-1)
            keep &= (d <= SELF_RADIUS * C.CELL + 1e-9) & (cell_movable[X] | cell_movable[Y])
    return X[keep], Y[keep]


def _window(drv, fld, rank, obj_cells, init_min, driver_size, robot_size):
    """The sliding window of anchored object `fld`'s cells around the other object `drv`."""
    rh, rw = robot_size
    fc = obj_cells[fld]
    order = np.argsort(init_min[fc, 0], kind="stable")
    fc, fx = fc[order], init_min[fc[order], 0]
    dc = obj_cells[drv]
    # the driver's own extent: a beam (BeamToppler-v0) outspans a 5x5 robot
    dsz = (rh, rw) if drv == 0 else driver_size
    span = (max(rw, rh, *dsz) + 4) * C.CELL + 2 * WINDOW_MARGIN
    size = int(max(np.sum((fx >= x0 - 1e-9) & (fx <= x0 + span)) for x0 in fx))
    return Window(field_cells=jnp.asarray(fc, jnp.int32), field_minx=jnp.asarray(fx),
                  driver_lo=int(dc[0]), driver_hi=int(dc[-1]) + 1, size=min(size, len(fc)),
                  driver_first=drv < fld, rank=rank, margin=WINDOW_MARGIN)


def _pairs(pl, pad, cells, robot_size):
    """Candidate pairs of the object pairs with a movable object; anchored-loose ones by window."""
    objs, n_obj = pl.objects, len(pl.objects)
    anchored = _anchored(objs)
    movable_obj = [bool((~m.fixed).any()) for m in pl.meshes]
    cell_movable = np.zeros(len(cells.mask), dtype=bool)
    cell_movable[cells.mask] = ~pad.fixed[cells.pts[cells.mask]].all(axis=1)
    init_min = np.zeros((len(cells.mask), 2))
    init_min[cells.mask] = pad.pos0[cells.pts[cells.mask]].min(axis=1)
    obj_cells = [np.arange(s, s + n) for s, n in zip(cells.start, cells.count)]
    px, py, prank, pself = [], [], [], []
    windows = []
    for i in range(n_obj):
        for j in range(i, n_obj):
            if not (movable_obj[i] or movable_obj[j]):
                continue
            rank = i * n_obj + j
            if i != j and anchored[i] != anchored[j]:
                drv, fld = (i, j) if not anchored[i] else (j, i)
                windows.append(_window(drv, fld, rank, obj_cells, init_min,
                                       objs[drv].structure.shape, robot_size))
                continue
            x, y = _pair_block(i, j, obj_cells[i], obj_cells[j], anchored, cell_movable, init_min)
            px.append(x)
            py.append(y)
            prank.append(np.full(len(x), rank))
            pself.append(np.full(len(x), i == 0 and j == 0))
    pair_x = np.concatenate(px) if px else np.zeros(0, np.int64)
    pair_y = np.concatenate(py) if py else np.zeros(0, np.int64)
    pair_rank = np.concatenate(prank) if prank else np.zeros(0, np.int64)
    pair_is_robot = np.concatenate(pself) if pself else np.zeros(0, dtype=bool)
    pair_mask = cells.mask[pair_x] & cells.mask[pair_y]
    gx, gy = cells.gxy[pair_x], cells.gxy[pair_y]
    neighbours = (np.abs(gx[:, 0] - gy[:, 0]) < 1.001) & (np.abs(gx[:, 1] - gy[:, 1]) < 1.001)
    robot_self = pair_is_robot & pair_mask & ~neighbours
    return _Pairs(pair_x, pair_y, pair_rank, pair_mask, robot_self, windows)


class _Capacities(NamedTuple):
    """The Model's static per-substep capacities (named as its fields)."""
    active_capacity: int
    contact_capacity: int
    fast_rows: int
    fast_per_row: int
    fast_contacts: int
    path_length: int


def _capacities(objs, cells, pairs, depth_cap, rc_cap):
    """How many overlapping pairs / contacts to keep per substep (never from the body: static)."""
    n_obj = len(objs)
    anchored = _anchored(objs)
    robot_cell = cells.obj == 0
    x, y = pairs.pair_x, pairs.pair_y
    terrain_pairs = int(np.sum(pairs.pair_mask & ~robot_cell[x] & ~robot_cell[y]))
    robot_groups = len(pairs.windows) + sum(1 for k in range(1, n_obj) if not anchored[k])
    active_cap = int(min(len(pairs.pair_x) + sum(rc_cap * w.size for w in pairs.windows),
                         8 * rc_cap + terrain_pairs + 4 * rc_cap * robot_groups + 64))
    # every corner of the robot and of each loose object (packages, Traverser-v0's 27 blocks)
    # can be inside some other cell at once
    loose_cells = sum(int(np.count_nonzero(objs[k].structure)) for k in range(1, n_obj)
                      if not anchored[k])
    contact_cap = 4 * (rc_cap + loose_cells) + 64
    # fast mode: main-cell corners inside some candidate box, and candidate boxes per corner
    fast_rows = 2 * rc_cap + 32 * max(robot_groups, 1)
    fast_per_row = 4
    # fast mode: corners inside their ref quad resolved per substep: 64 for the robot (far
    # more than it uses; every slot costs step time), plus the 4 corners of each loose cell
    fast_contacts = min(contact_cap, 64 + 4 * loose_cells)
    path_length = max(depth_cap[i] + depth_cap[j] for i in range(n_obj) for j in range(i, n_obj))
    if path_length > 62:
        raise ValueError("bounding-box trees too deep for the exact contact order")
    return _Capacities(active_capacity=active_cap, contact_capacity=contact_cap,
                       fast_rows=int(fast_rows), fast_per_row=fast_per_row,
                       fast_contacts=int(fast_contacts), path_length=int(path_length))


def _core(pl, trees, pad, sp, act, robot_size, mesh, earlier, lattice):
    """The Model: what every engine reads, and the engines' terms built for it."""
    rh, rw = robot_size
    rp_cap, re_cap = robot_capacities(robot_size)
    act_slot, act_count, n_act = act
    robot_mesh = pl.meshes[0]
    i32 = lambda a: jnp.asarray(a, jnp.int32)
    return Model(
        pos0=jnp.asarray(pad.pos0), point_mask=jnp.asarray(pad.point_mask),
        point_free=jnp.asarray(pad.point_mask & ~pad.fixed),
        rest=jnp.asarray(pad.rest[sp.spring_idx]), act_slot=i32(act_slot),
        act_count=jnp.asarray(act_count),
        n_robot_points=i32(len(robot_mesh.points)), n_robot_edges=i32(len(robot_mesh.edge_a)),
        n_actuators=i32(n_act), n_robot_surface=i32(len(trees[0].surface)),
        mesh=mesh, earlier=earlier, lattice=lattice,
        action_capacity=rh * rw, robot_point_capacity=rp_cap, robot_edge_capacity=re_cap,
        robot_size=(rh, rw),
        objects=tuple((o.name, po, len(m.points))
                      for o, po, m in zip(pl.objects[1:], pl.point_offset[1:], pl.meshes[1:])))


def _mesh(pl, pad, sp, inc, gs, cells, paths, pairs, caps):
    """The mesh engines' terms (exact mode and the earlier fast path) as device arrays."""
    (inc_edge, inc_sign), (gs_edge, gs_mask, gs_near) = inc, gs
    mov_idx, spring_idx = sp.mov_idx, sp.spring_idx
    i32 = lambda a: jnp.asarray(a, jnp.int32)
    return MeshTerms(
        mov_idx=i32(mov_idx), mov_mask=jnp.asarray(pad.point_mask[mov_idx] & ~pad.fixed[mov_idx]),
        pin_pos=jnp.asarray(pad.pos0[np.asarray(sp.pins, np.int64)].reshape(-1, 2)),
        edge_a=i32(pad.edge_a), edge_b=i32(pad.edge_b), on_surface=jnp.asarray(pad.on_surface),
        spring_a=i32(sp.spring_a), spring_b=i32(sp.spring_b),
        stiff=jnp.asarray(pad.stiff[spring_idx]),
        spring_mask=jnp.asarray(pad.edge_mask[spring_idx]),
        inc_edge=i32(inc_edge), inc_sign=jnp.asarray(inc_sign),
        gs_edge=i32(gs_edge), gs_mask=jnp.asarray(gs_mask), gs_near=i32(gs_near),
        cell_pts=i32(cells.pts), cell_edges=i32(cells.edges), cell_mask=jnp.asarray(cells.mask),
        cell_gxy=i32(cells.gxy),
        node_child=i32(paths.node_child), node_cell=i32(paths.node_cell),
        cell_path=i32(paths.cell_path), cell_bits=i32(paths.cell_bits),
        cell_depth=i32(paths.cell_depth),
        pair_x=i32(pairs.pair_x), pair_y=i32(pairs.pair_y), pair_rank=i32(pairs.pair_rank),
        pair_mask=jnp.asarray(pairs.pair_mask), robot_self=jnp.asarray(pairs.robot_self),
        windows=tuple(pairs.windows),
        six=jnp.full((len(mov_idx), 2), 6.0), dt=jnp.full((pl.n_points, 2), C.DT),
        k_friction=jnp.asarray(C.K_FRICTION), mu_d=jnp.asarray(C.MU_D),
        k_ground=jnp.asarray(C.K_GROUND), exact_consts=jnp.asarray(CONSTANT_VALUES),
        active_capacity=caps.active_capacity, contact_capacity=caps.contact_capacity,
        path_length=caps.path_length, tree_depth=int(max(paths.depth_cap)))


def _earlier(cells, pairs, caps):
    """The earlier fast path's terms."""
    return Earlier(blocks=_fast_blocks(pairs.pair_x, pairs.pair_y, pairs.pair_mask, cells.pts,
                                       cells.obj),
                   rows=caps.fast_rows, per_row=caps.fast_per_row, contacts=caps.fast_contacts)


def check_precision(precision: str, mode: str = "fast", world=None) -> None:
    """PrecisionError unless `world` (a name or a `World`; None: any) runs in `mode` at
    `precision`: float32 is fast mode's, on the lattice engine's worlds only."""
    P.check(precision)
    if precision == "float32" and mode == "exact":
        raise P.PrecisionError("exact mode computes in float64: float32 runs fast mode only")
    if precision == "float32" and world is not None and not on_lattice(world):
        name = world if isinstance(world, str) else "this world"
        raise P.PrecisionError(f"float32 runs on the lattice engine only, and {name} is off "
                               f"it (sim.on_lattice); use precision='float64'")


FAST_ENGINES = ("lattice", "earlier")


def build(world, body, robot_pos, connections=None, robot_size=C.ROBOT_SIZE,
          precision: str = "float64", modes=None, fast_engine: str | None = None) -> Model:
    """Padded Model of `body` (row 0 = top, codes 0..4) at grid cell `robot_pos` in `world`.

    `world` is a shipped world name (e.g. "Walker-v0") or a `World`. Two bodies of one world
    built alike always give Models of identical shapes, dtypes and static fields. `precision`:
    "float64" (evogym's, in metres; needs JAX's x64 mode) or "float32" (fast mode only, in
    voxels, with or without x64: `sim.precision`). `modes`: the modes (`MODES`) the model will
    be stepped in; it carries only their engines' terms (None: both in float64, fast in
    float32). `fast_engine`: fast mode's engine, "lattice" or "earlier" (None: the lattice
    wherever it applies, `on_lattice`), e.g. to compare the two on one world.
    """
    P.check(precision)
    modes = (MODES if precision == "float64" else ("fast",)) if modes is None else tuple(modes)
    if not modes or any(m not in MODES for m in modes):
        raise ValueError(f"modes must be a non-empty subset of {MODES}, got {modes!r}")
    if fast_engine not in (None,) + FAST_ENGINES:
        raise ValueError(f"fast_engine must be one of {FAST_ENGINES} or None, got {fast_engine!r}")
    for m in modes:
        check_precision(precision, m)
    if precision == "float32":
        with jax.enable_x64(True):
            m64 = _build(world, body, robot_pos, connections, robot_size, modes, fast_engine)
        return P.to_float32(m64)
    require_x64()
    return _build(world, body, robot_pos, connections, robot_size, modes, fast_engine)


def _build(world, body, robot_pos, connections, robot_size, modes, fast_engine) -> Model:
    pl = place(world, body, robot_pos, connections, robot_size)
    rp_cap, re_cap = robot_capacities(robot_size)
    rc_cap = robot_size[0] * robot_size[1]
    trees = [build_tree(m) if k == 0 else _terrain_tree(pl.world, o, m)
             for k, (o, m) in enumerate(zip(pl.objects, pl.meshes))]
    pad = _padded(pl)
    sp = _springs(pad, rp_cap, re_cap)
    act = _actuators(pl.meshes[0], sp)
    lattice = None
    if "fast" in modes and fast_engine != "earlier":
        lattice = _lattice(pl, sp, robot_size, rp_cap)
        if lattice is None and fast_engine == "lattice":
            raise ValueError("the lattice engine does not apply to this world or body "
                             "(sim.on_lattice); use fast_engine='earlier' or None")
    earlier_too = "fast" in modes and lattice is None
    mesh = earlier = None
    if "exact" in modes or earlier_too:
        inc = _incidence(sp, pad.edge_mask)
        gs = _rigid_sequence(pl, sp, rc_cap)
        cells = _cells(pl, trees, rc_cap, robot_size[1])
        paths = _paths(trees, cells, rc_cap)
        pairs = _pairs(pl, pad, cells, robot_size)
        caps = _capacities(pl.objects, cells, pairs, paths.depth_cap, rc_cap)
        mesh = _mesh(pl, pad, sp, inc, gs, cells, paths, pairs, caps)
        earlier = _earlier(cells, pairs, caps) if earlier_too else None
    return _core(pl, trees, pad, sp, act, robot_size, mesh, earlier, lattice)
