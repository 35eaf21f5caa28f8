"""evogym's bounding-box trees over surface cells (docs/physics.md §2.5, §4.2), host side, once per object.

Only the *order* in which the C++ traversal reaches leaf pairs depends on the tree; the JAX
step reproduces that order from each leaf's root-to-leaf path (see `contacts.py`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .mesh import BOT, BR, BL, LEFT, RIGHT, TL, TOP, TR, Mesh
from .uset import OrderedIntSet

_DBL_MAX = 1.7976931348623157e308


@dataclasses.dataclass
class Tree:
    surface: list          # surface cells (positions in mesh.cells) in the C++ list order
    child: np.ndarray      # (n_nodes, 2) int, -1 for leaves
    leaf_cell: np.ndarray  # (n_nodes,) position in mesh.cells for leaves, -1 otherwise
    root: int


def _box(points, cell):
    idx = [cell.tl, cell.tr, cell.br, cell.bl]
    p = points[idx]
    return (p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max())


def _union_area(A, B):
    return (max(A[2], B[2]) - min(A[0], B[0])) * (max(A[3], B[3]) - min(A[1], B[1]))


def build_tree(mesh: Mesh) -> Tree:
    cells = mesh.cells
    listed = OrderedIntSet()
    for ci in mesh.surface:                      # inserted in increasing order
        listed.add(ci)
    surface = list(listed)
    boxes = [_box(mesh.points, cells[ci]) for ci in surface]
    neigh = [OrderedIntSet() for _ in surface]
    node_of_gi = {cells[ci].gi: i for i, ci in enumerate(surface)}
    w = mesh.w
    for i, ci in enumerate(surface):
        c = cells[ci]
        for flag, off in ((TOP, -w), (BOT, w), (LEFT, -1), (RIGHT, 1)):
            if c.flags[flag] and (c.gi + off) in node_of_gi:
                neigh[i].add(node_of_gi[c.gi + off])
        if len(neigh[i]) == 0:
            for flag, off in ((TL, -w - 1), (TR, -w + 1), (BL, w - 1), (BR, w + 1)):
                if c.flags[flag] and (c.gi + off) in node_of_gi:
                    neigh[i].add(node_of_gi[c.gi + off])
    child = [(-1, -1)] * len(surface)
    done = [False] * len(surface)
    while True:
        best, pa, pb = _DBL_MAX, -1, -1
        for i in range(len(child)):
            if done[i]:
                continue
            for j in neigh[i]:
                if done[j]:
                    continue
                area = _union_area(boxes[i], boxes[j])
                if area < best:
                    best, pa, pb = area, i, j
        if pa < 0:
            for i in range(len(child)):
                if done[i]:
                    continue
                for j in range(len(child)):
                    if done[j] or i == j:
                        continue
                    area = _union_area(boxes[i], boxes[j])
                    if area < best:
                        best, pa, pb = area, i, j
        if pa < 0:
            break
        new = len(child)
        A, B = boxes[pa], boxes[pb]
        boxes.append((min(A[0], B[0]), min(A[1], B[1]), max(A[2], B[2]), max(A[3], B[3])))
        child.append((pa, pb))
        done += [False]
        merged = OrderedIntSet()
        for k in neigh[pa]:
            merged.add(k)
        for k in neigh[pb]:
            merged.add(k)
        merged.discard(pa)
        merged.discard(pb)
        neigh.append(merged)
        done[pa] = done[pb] = True
        for k in merged:
            neigh[k].discard(pa)
            neigh[k].discard(pb)
            neigh[k].add(new)
    leaf_cell = np.full(len(child), -1, dtype=np.int64)
    leaf_cell[: len(surface)] = surface
    return Tree(surface=surface, child=np.asarray(child, dtype=np.int64).reshape(-1, 2),
                leaf_cell=leaf_cell, root=len(child) - 1)


def leaf_paths(tree: Tree):
    """For every leaf node: the nodes from the root down to it and the child bits (0 = a)."""
    paths = {}

    def walk(node, nodes, bits):
        a, b = tree.child[node]
        if a < 0:
            paths[node] = (nodes + [node], bits)
            return
        walk(a, nodes + [node], bits + [0])
        walk(b, nodes + [node], bits + [1])
    if len(tree.child):
        walk(tree.root, [], [])
    return paths
