"""Worlds: evogym's task JSON files (shipped in `sim/worlds/`) and robots added from a matrix.

A `WorldObject` is stored the way the simulator consumes it (docs/physics.md §2.1-§2.2): its structure
top row first, its connections as pairs of flat indices in that top-first layout, and the grid
cell of its bounding box's bottom-left corner.
"""
from __future__ import annotations

import dataclasses
import functools
import json
from importlib import resources

import numpy as np

from .constants import EMPTY, FIXED, H_ACT, ROBOT_SIZE, V_ACT
from .mesh import build_mesh


@dataclasses.dataclass(frozen=True)
class WorldObject:
    name: str
    structure: np.ndarray        # (h, w) int, row 0 = top, voxel codes 0..5
    connections: np.ndarray      # (k, 2) int, flat indices into structure (top-first)
    pos: tuple[int, int]         # (x, y) grid cell of the bottom-left corner, y up

    @property
    def has_actuator(self) -> bool:
        return bool(np.isin(self.structure, (H_ACT, V_ACT)).any())

    def cells(self):
        """World grid cells (x, y), y up, of the non-empty voxels."""
        h, w = self.structure.shape
        ys, xs = np.nonzero(self.structure != EMPTY)
        return [(int(x) + self.pos[0], int(h - 1 - y) + self.pos[1]) for y, x in zip(ys, xs)]


@dataclasses.dataclass(frozen=True)
class World:
    name: str
    width: int                   # grid_width of the JSON file
    height: int
    objects: tuple[WorldObject, ...]   # terrain objects, JSON order
    relocatable: tuple[str, ...] = ()  # objects a task moves between episodes (sim.relocate)


def _file_names() -> list[str]:
    files = resources.files("sim").joinpath("worlds")
    return sorted(f.name[:-5] for f in files.iterdir() if f.name.endswith(".json"))


def world_names() -> list[str]:
    """Shipped world files, plus the worlds evogym's tasks compose from them (`COMPOSED`)."""
    return sorted(set(_file_names()) | set(COMPOSED))


# Traverser-v0 (evogym `traverse.BlockSoup`): loose RIGID blocks (x, y, size) named block_i,
# each a copy of the shipped rigid_{size}x{size} object placed at grid cell (x, y)
TRAVERSER_BLOCKS = (
    [(20, 1, 3), (24, 1, 3), (27, 1, 2), (31, 1, 3), (34, 1, 3), (38, 1, 2), (41, 1, 3),
     (45, 1, 3), (21, 4, 3), (24, 4, 2), (26, 4, 1), (29, 4, 2), (31, 4, 3), (34, 4, 2),
     (36, 4, 2), (40, 4, 3), (43, 4, 2), (46, 4, 3)]
    + [(x, 7, 2) for x in range(20, 45, 3)])

# Catcher-v0 (evogym `manipulate.CatchSmallRect`): the Walker-v0 ground plus a soft package
# and two fixed pegs, all shifted by a random (dx, dy), dx in -6..4, dy in 0..5, each episode
CATCHER_OFFSETS = tuple((dx, dy) for dx in range(-6, 5) for dy in range(0, 6))
CATCHER_PARTS = (("package", "package", (21, 41)), ("peg1", "peg", (17, 39)),
                 ("peg2", "peg", (19, 25)))


def placed(name: str, obj: WorldObject, pos) -> WorldObject:
    """evogym's `WorldObject.from_json(...)`, `set_pos(x, y)`, `rename(name)`."""
    return dataclasses.replace(obj, name=name, pos=(int(pos[0]), int(pos[1])))


def _single(file: str) -> WorldObject:
    objs = load_world(file).objects
    assert len(objs) == 1, file
    return objs[0]


@functools.lru_cache(maxsize=None)
def catcher_world(offset=(0, 0)) -> World:
    """Catcher-v0's world for the episode offset (dx, dy) (one of `CATCHER_OFFSETS`)."""
    dx, dy = (int(v) for v in offset)
    if (dx, dy) not in CATCHER_OFFSETS:
        raise ValueError(f"Catcher-v0 offset {offset!r} outside evogym's -6..4 x 0..5")
    base = load_world("Walker-v0")
    parts = tuple(placed(n, _single(f), (x + dx, y + dy)) for n, f, (x, y) in CATCHER_PARTS)
    return World("Catcher-v0", base.width, base.height, base.objects + parts,
                 relocatable=tuple(n for n, _, _ in CATCHER_PARTS))


def _traverser_world() -> World:
    base = _load_file("Traverser-v0")
    blocks = tuple(placed(f"block_{i}", _single(f"rigid_{s}x{s}"), (x, y))
                   for i, (x, y, s) in enumerate(TRAVERSER_BLOCKS))
    return World("Traverser-v0", base.width, base.height, base.objects + blocks)


COMPOSED = {"Traverser-v0": _traverser_world, "Catcher-v0": lambda: catcher_world((0, 0))}


@functools.lru_cache(maxsize=None)
def load_world(name: str) -> World:
    """The world of evogym's task `name` (e.g. "Walker-v0"): its shipped file, plus the objects
    evogym's task class adds to it (`COMPOSED`: Traverser-v0's blocks, Catcher-v0's package
    and pegs at offset (0, 0)); other names load a shipped file as it is (e.g. "peg")."""
    if not isinstance(name, str) or name not in world_names():
        raise ValueError(f"unknown world {name!r}; shipped worlds: {', '.join(world_names())}")
    if name in COMPOSED:
        return COMPOSED[name]()
    return _load_file(name)


@functools.lru_cache(maxsize=None)
def _load_file(name: str) -> World:
    text = resources.files("sim").joinpath("worlds").joinpath(name + ".json").read_text()
    data = json.loads(text)
    W, H = int(data["grid_width"]), int(data["grid_height"])
    objs = []
    for oname, o in data["objects"].items():
        idx = np.asarray(o["indices"], dtype=np.int64)
        types = np.asarray(o["types"], dtype=np.int64)
        gx, gy = idx % W, idx // W
        x0, y0 = int(gx.min()), int(gy.min())
        w, h = int(gx.max()) - x0 + 1, int(gy.max()) - y0 + 1
        grid = np.zeros((h, w), dtype=np.int64)          # y up, local
        grid[gy - y0, gx - x0] = types
        conns = []
        # scan the local grid bottom-up like evogym, remapping to top-first flat indices
        local = {(int(x - x0), int(y - y0)): str(int(i)) for i, x, y in zip(idx, gx, gy)}
        for y in range(h):
            for x in range(w):
                key = local.get((x, y))
                if key is None or grid[y, x] == EMPTY:
                    continue
                for nei in o["neighbors"].get(key, []):
                    nx, ny = int(nei) % W - x0, int(nei) // W - y0
                    conns.append(((h - 1 - y) * w + x, (h - 1 - ny) * w + nx))
        objs.append(WorldObject(oname, np.flipud(grid).copy(),
                                np.asarray(conns, dtype=np.int64).reshape(-1, 2), (x0, y0)))
    return World(name, W, H, tuple(objs))


def full_connectivity(structure: np.ndarray) -> np.ndarray:
    """All 4-neighbour pairs of non-empty voxels, (k, 2) flat top-first indices (evogym order)."""
    s = np.asarray(structure)
    r, c = s.shape
    pairs = []
    for i in range(r * c):
        x, y = i % c, i // c
        if s[y, x] == EMPTY:
            continue
        if x + 1 < c and s[y, x + 1] != EMPTY:
            pairs.append((i, i + 1))
        if y + 1 < r and s[y + 1, x] != EMPTY:
            pairs.append((i, i + c))
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def connected_components(structure: np.ndarray, connections: np.ndarray) -> int:
    """Number of connected components of the non-empty voxels under the given connections."""
    s = np.asarray(structure)
    cells = [int(i) for i in np.flatnonzero(s.reshape(-1) != EMPTY)]
    parent = {i: i for i in cells}

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for a, b in np.asarray(connections).reshape(-1, 2):
        if int(a) in parent and int(b) in parent:
            parent[find(int(a))] = find(int(b))
    return len({find(i) for i in cells})


def check_robot(structure, connections=None, max_size=ROBOT_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Validate a robot matrix (and connections); return them as int64 arrays.

    Raises ValueError naming the problem: not 2-D, larger than the capacity, codes outside 0..4,
    no voxel, no actuator, malformed connections, or a disconnected body.
    """
    s = np.asarray(structure)
    if s.ndim != 2:
        raise ValueError(f"robot structure must be a 2-D matrix, got shape {s.shape}")
    if s.shape[0] > max_size[0] or s.shape[1] > max_size[1] or s.size == 0:
        raise ValueError(f"robot structure of shape {s.shape} does not fit the capacity {max_size}")
    if not np.issubdtype(s.dtype, np.integer):
        if not np.all(np.isfinite(s)) or not np.all(s == np.round(s)):
            raise ValueError("robot structure must hold integer voxel codes 0..4")
    s = s.astype(np.int64)
    bad = (s < 0) | (s > 4)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"voxel code {s[r, c]} at row {r}, column {c} is outside 0..4 "
                         "(0 empty, 1 rigid, 2 soft, 3 horizontal, 4 vertical actuator)")
    if not (s != EMPTY).any():
        raise ValueError("robot structure has no voxel")
    if not np.isin(s, (H_ACT, V_ACT)).any():
        raise ValueError("robot has no actuator (voxel code 3 or 4)")
    if connections is None:
        conns = full_connectivity(s)
    else:
        conns = np.asarray(connections)
        if conns.ndim != 2 or 2 not in conns.shape:
            raise ValueError(f"connections must be a (2, k) or (k, 2) array, got shape {conns.shape}")
        conns = (conns.T if conns.shape[0] == 2 and conns.shape[1] != 2 else conns).astype(np.int64)
        if conns.size and (conns.min() < 0 or conns.max() >= s.size):
            raise ValueError("connections refer to voxels outside the structure")
        h, w = s.shape
        for a, b in conns:
            a, b = min(a, b), max(a, b)
            if s.flat[a] == EMPTY or s.flat[b] == EMPTY:
                raise ValueError(f"connection ({a}, {b}) touches an empty voxel")
            if not ((b - a == 1 and a // w == b // w) or b - a == w):
                raise ValueError(f"connection ({a}, {b}) does not join 4-neighbours")
    n = connected_components(s, conns)
    if n != 1:
        raise ValueError(f"robot body is not connected: its voxels form {n} separate pieces")
    return s, conns.reshape(-1, 2)


def place_robot(world: World, structure: np.ndarray, connections: np.ndarray,
                pos) -> WorldObject:
    """The robot object at grid cell `pos` (bottom-left), checked against the terrain."""
    try:
        x, y = (int(v) for v in pos)
    except (TypeError, ValueError):
        raise ValueError(f"robot_pos must be an (x, y) pair of grid cells, got {pos!r}") from None
    h, w = structure.shape
    robot = WorldObject("robot", structure, connections, (x, y))
    if x < 0 or y < 0 or x + w > world.width:
        raise ValueError(f"robot at {(x, y)} with size {w}x{h} lies outside the world "
                         f"(width {world.width}, x and y must be >= 0)")
    # evogym refuses an object whose bounding box holds an already placed voxel
    clash = sorted(c for o in world.objects for c in o.cells()
                   if x <= c[0] < x + w and y <= c[1] < y + h)
    if clash:
        raise ValueError(f"robot at {(x, y)} overlaps terrain at grid cell {clash[0]}")
    return robot


def load_order(robot: WorldObject | None, world: World) -> list[WorldObject]:
    """Objects in simulator order: those with actuators first, then by name (docs/physics.md §2.2)."""
    objs = list(world.objects) + ([robot] if robot is not None else [])
    return sorted(objs, key=lambda o: (0 if o.has_actuator else 1, o.name))


__all__ = ["WorldObject", "World", "world_names", "load_world", "catcher_world",
           "CATCHER_OFFSETS", "TRAVERSER_BLOCKS", "full_connectivity",
           "check_robot", "place_robot", "load_order", "FIXED"]


def object_points(obj: WorldObject) -> np.ndarray:
    """(n, 2) initial point positions (metres) of `obj` in the simulator's point order."""
    return np.asarray(build_mesh(obj.structure, obj.connections, obj.pos, 0, 0).points)
