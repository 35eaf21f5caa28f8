"""Whole non-robot objects of a built `Model` moved to other grid cells, without a rebuild.

Some evogym tasks place objects at random in every episode (Catcher-v0 shifts its package and
pegs). Moving an object changes its initial point positions and, because evogym breaks ties of
the bounding-box tree's greedy merge by the bits of the coordinates (docs/physics.md §2.5), possibly its
tree; nothing else of the padded Model depends on where it sits (its shapes, springs, candidate
pairs and window sizes are translation invariant). `relocation(model, worlds, names)`
tabulates, host side and once, the rows of `pos0` and of the tree arrays of the objects `names`
for each variant world; `relocate(model, table, v)` (pure, jit-able, `v` a traced index) swaps
variant v's rows in and recomputes the windows' sorted initial min x of the moved fields. A
`Model` relocated to variant v equals `build(worlds[v], ...)` of the same body array for array
(tested in tests/envs/test_tasks_all.py).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .bbtree import build_tree, leaf_paths
from .mesh import build_mesh
from .types import Model


@struct.dataclass
class Relocation:
    point_idx: jax.Array       # (P,) int32 rows of pos0 of the moved objects
    pos: jax.Array             # (V, P, 2) float64 their initial positions per variant
    node_idx: jax.Array        # (K,) int32 tree nodes of the moved objects
    node_child: jax.Array      # (V, K, 2) int32
    node_cell: jax.Array       # (V, K) int32
    cell_idx: jax.Array        # (L,) int32 surface-cell slots of the moved objects
    cell_path: jax.Array       # (V, L, D + 1) int32
    cell_bits: jax.Array       # (V, L, D) int32
    cell_depth: jax.Array      # (V, L) int32
    windows: tuple = struct.field(pytree_node=False)   # windows whose field moves


def _object_rows(model: Model, obj, start: int, count: int):
    """One object's rows (positions, tree nodes, cell paths) as `build` lays them out."""
    cell_pts = np.asarray(model.mesh.cell_pts)
    mask = np.asarray(model.mesh.cell_mask)
    node_cell = np.asarray(model.mesh.node_cell)
    mesh = build_mesh(obj.structure, obj.connections, obj.pos, start, start)
    if len(mesh.points) != count:
        raise ValueError(f"object {obj.name!r} has {len(mesh.points)} points, model {count}")
    tree = build_tree(mesh)
    mine = np.flatnonzero(mask & (cell_pts[:, 0] >= start) & (cell_pts[:, 0] < start + count))
    cell_off = int(mine.min())
    slot = {ci: cell_off + j for j, ci in enumerate(tree.surface)}
    for ci, s in slot.items():
        c = mesh.cells[ci]
        if not np.array_equal(cell_pts[s], np.array([c.tl, c.tr, c.br, c.bl]) + start):
            raise ValueError(f"object {obj.name!r}: surface cells not where build put them")
    node_off = int(np.flatnonzero(np.isin(node_cell, mine)).min())
    K = len(tree.child)
    child = np.full((K, 2), -1, np.int64)
    ncell = np.full(K, -1, np.int64)
    for nd in range(K):
        a, b = tree.child[nd]
        if a >= 0:
            child[nd] = (a + node_off, b + node_off)
        else:
            ncell[nd] = slot[tree.leaf_cell[nd]]
    D = model.mesh.tree_depth
    cells = sorted(slot.values())
    path = np.zeros((len(cells), D + 1), np.int64)
    bits = np.zeros((len(cells), D), np.int64)
    depth = np.zeros(len(cells), np.int64)
    row = {s: i for i, s in enumerate(cells)}
    for leaf, (nodes, bb) in leaf_paths(tree).items():
        i = row[slot[tree.leaf_cell[leaf]]]
        d = len(bb)
        path[i, :d + 1] = np.asarray(nodes) + node_off
        path[i, d + 1:] = nodes[-1] + node_off
        bits[i, :d] = bb
        depth[i] = d
    return (np.arange(start, start + count), np.asarray(mesh.points),
            np.arange(node_off, node_off + K), child, ncell,
            np.asarray(cells), path, bits, depth)


def relocation(model: Model, worlds, names) -> Relocation:
    """The rows of the objects `names` (non-robot, as in `model.objects`) in each of `worlds`."""
    where = {n: (s, c) for n, s, c in model.objects}
    variants = []
    for w in worlds:
        objs = {o.name: o for o in w.objects}
        parts = [_object_rows(model, objs[n], *where[n]) for n in names]
        variants.append([np.concatenate([p[k] for p in parts]) for k in range(9)])
    idx = [variants[0][k] for k in (0, 2, 5)]
    for v in variants:
        if any(not np.array_equal(v[k], i) for k, i in zip((0, 2, 5), idx)):
            raise ValueError("variants lay the moved objects out differently")
    stack = lambda k: np.stack([v[k] for v in variants])
    moved = set(idx[2].tolist())
    wins = tuple(i for i, w in enumerate(model.mesh.windows)
                 if set(np.asarray(w.field_cells).tolist()) <= moved)
    i32 = lambda a: jnp.asarray(a, jnp.int32)
    return Relocation(point_idx=i32(idx[0]), pos=jnp.asarray(stack(1)), node_idx=i32(idx[1]),
                      node_child=i32(stack(3)), node_cell=i32(stack(4)), cell_idx=i32(idx[2]),
                      cell_path=i32(stack(6)), cell_bits=i32(stack(7)),
                      cell_depth=i32(stack(8)), windows=wins)


def relocate(model: Model, table: Relocation, v) -> Model:
    """`model` with the moved objects of `table` in variant `v` (a traced int is fine)."""
    pos0 = model.pos0.at[table.point_idx].set(table.pos[v])
    mesh = model.mesh
    windows = list(mesh.windows)
    for i in table.windows:
        w = windows[i]
        minx = jnp.min(pos0[mesh.cell_pts[w.field_cells], 0], axis=1)
        windows[i] = w.replace(field_minx=minx)
    return model.replace(pos0=pos0, mesh=mesh.replace(
        node_child=mesh.node_child.at[table.node_idx].set(table.node_child[v]),
        node_cell=mesh.node_cell.at[table.node_idx].set(table.node_cell[v]),
        cell_path=mesh.cell_path.at[table.cell_idx].set(table.cell_path[v]),
        cell_bits=mesh.cell_bits.at[table.cell_idx].set(table.cell_bits[v]),
        cell_depth=mesh.cell_depth.at[table.cell_idx].set(table.cell_depth[v]),
        windows=tuple(windows)))
