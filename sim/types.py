"""The simulator's pytrees. Shapes are fixed per world (capacities), never per body.

N = point capacity (robot block padded to `robot_point_capacity`, then every other object's
points in evogym load order), E = edge capacity (same layout), C = surface-cell capacity
(robot block: one slot per grid cell of the robot bounding size, then terrain surface cells in
tree-list order), Q = static candidate cell pairs, M = tree nodes, D = longest root-to-leaf path.
"""
from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class Window:
    """Candidate pairs between a small object (driver) and a large anchored one (field)."""
    field_cells: jax.Array     # (F,) int32 field surface cells sorted by initial min x
    field_minx: jax.Array      # (F,) float64 initial min x of those cells, metres
    driver_lo: int = struct.field(pytree_node=False)   # driver cells are [driver_lo, driver_hi)
    driver_hi: int = struct.field(pytree_node=False)
    size: int = struct.field(pytree_node=False)        # window length (cells)
    driver_first: bool = struct.field(pytree_node=False)  # driver's object precedes the field's
    rank: int = struct.field(pytree_node=False)        # object-pair rank i * n_obj + j
    margin: float = struct.field(pytree_node=False)    # metres


@struct.dataclass
class FastBlock:
    """Fast mode's candidate (main cell, corner, ref cell) slots from the static pair list,
    grouped by main cell: R rows of one object, D candidate ref cells each (padded)."""
    main: jax.Array            # (R,) int32 main cell of each row
    ref: jax.Array             # (R, D) int32 candidate ref cells (padding repeats a cell)
    weight: jax.Array          # (R, 4, D) float64 how often evogym resolves (main corner k, ref):
    #                            number of valid static pairs giving it, 0 = never (padding,
    #                            masked cell, or the corner is one of ref's points)


@struct.dataclass
class MeshTerms:
    """What the mesh engines read (exact mode, and the earlier fast path on worlds off the
    lattice): springs in evogym's order with local ends, surface cells, bounding-box trees,
    candidate pairs, and the runtime constants that keep XLA from refolding their formulas."""
    # points carrying RK4 state
    mov_idx: jax.Array         # (Nm,) int32 points carrying RK4 state: robot block, free terrain
    mov_mask: jax.Array        # (Nm,) bool  real and not pinned
    pin_pos: jax.Array         # (Np, 2) float64 pinned spring ends (local indices Nm + j)
    # geometry of every edge (contacts)
    edge_a: jax.Array          # (E,) int32 global point index, after surface orientation
    edge_b: jax.Array          # (E,) int32
    on_surface: jax.Array      # (E,) bool
    # springs that touch a movable point, in evogym edge order; ends in local indices
    spring_a: jax.Array        # (S,) int32
    spring_b: jax.Array        # (S,) int32
    stiff: jax.Array           # (S,) float64 k
    spring_mask: jax.Array     # (S,) bool
    inc_edge: jax.Array        # (Nm, 8) int32 incident springs: a-sides ascending, then b-sides
    inc_sign: jax.Array        # (Nm, 8) float64 -1 (a-side), +1 (b-side), 0 (padding)
    gs_edge: jax.Array         # (G,) int32 springs of RIGID side edges in Gauss-Seidel order
    gs_mask: jax.Array         # (G,) bool
    gs_near: jax.Array         # (G, 16) int32 entries whose spring shares a point with the entry's
    # surface cells
    cell_pts: jax.Array        # (C, 4) int32 corner points TL, TR, BR, BL
    cell_edges: jax.Array      # (C, 4) int32 side edges top, right, bottom, left
    cell_mask: jax.Array       # (C,) bool
    cell_gxy: jax.Array        # (C, 2) int32 (x, y) in the object's local top-first grid
    # trees (contact order of exact mode)
    node_child: jax.Array      # (M, 2) int32, -1 for leaves
    node_cell: jax.Array       # (M,) int32 surface cell of a leaf, -1 otherwise
    cell_path: jax.Array       # (C, D + 1) int32 nodes from the object's root to the cell's leaf
    cell_bits: jax.Array       # (C, D) int32 child taken at each level (0 = child a)
    cell_depth: jax.Array      # (C,) int32
    # candidate pairs
    pair_x: jax.Array          # (Q,) int32 cell of the earlier object (tree order)
    pair_y: jax.Array          # (Q,) int32
    pair_rank: jax.Array       # (Q,) int32 object-pair rank i * n_obj + j
    pair_mask: jax.Array       # (Q,) bool
    robot_self: jax.Array      # (Q,) bool robot pair that counts for the instability test
    windows: tuple             # of Window
    # runtime divisors: XLA turns division by a literal into a reciprocal multiply (docs/physics.md §6)
    six: jax.Array             # (Nm, 2) float64 of 6.0
    dt: jax.Array              # (N, 2) float64 of 1e-4
    # runtime constants: XLA folds chains of literal multiplications (1200*x*-1*0.2 -> x*-240)
    k_friction: jax.Array      # () float64 1200.0
    mu_d: jax.Array            # () float64 0.2
    k_ground: jax.Array        # () float64 1.4e7
    exact_consts: jax.Array    # (15,) float64 constants of exact mode's tanh (exactmath)
    # static
    active_capacity: int = struct.field(pytree_node=False)      # overlapping cell pairs kept
    contact_capacity: int = struct.field(pytree_node=False)     # contacts summed in exact order
    path_length: int = struct.field(pytree_node=False)          # longest pair path (bits)
    tree_depth: int = struct.field(pytree_node=False)           # D


@struct.dataclass
class Earlier:
    """The earlier fast path's terms (fast mode on worlds off the lattice; it reads
    `MeshTerms` too)."""
    blocks: tuple              # of FastBlock (fast mode's form of the static pairs)
    rows: int = struct.field(pytree_node=False)          # corner rows kept
    per_row: int = struct.field(pytree_node=False)       # ref cells per row
    contacts: int = struct.field(pytree_node=False)      # inside slots resolved


@struct.dataclass
class Model:
    """One body in its world. The core is what every engine and the tasks read; each engine's
    own terms are a sub-struct, None where the model was built without that engine
    (`sim.build(..., modes=, fast_engine=)`; `sim.dynamics.engine` says which one steps it)."""
    pos0: jax.Array            # (N, 2) float64 initial positions, metres
    point_mask: jax.Array      # (N,) bool   real point
    point_free: jax.Array      # (N,) bool   real and not pinned (the points that move)
    # actuators: targets in the springs' order (mesh engines: evogym's; the lattice maps them)
    rest: jax.Array            # (S,) float64 L0
    act_slot: jax.Array        # (S, 2) int32 action indices owning the spring, -1 = none
    act_count: jax.Array       # (S,) float64 number of owning actuators (0 = passive)
    # per-body counts
    n_robot_points: jax.Array  # () int32
    n_robot_edges: jax.Array   # () int32
    n_actuators: jax.Array     # () int32
    n_robot_surface: jax.Array  # () int32
    # the engines' own terms
    mesh: MeshTerms | None     # exact mode's (and the earlier fast path's)
    earlier: Earlier | None    # the earlier fast path's (worlds off the lattice)
    lattice: object            # the lattice engine's (sim.lattice_build.Lattice): fast mode
    # static
    action_capacity: int = struct.field(pytree_node=False)
    robot_point_capacity: int = struct.field(pytree_node=False)
    robot_edge_capacity: int = struct.field(pytree_node=False)
    robot_size: tuple = struct.field(pytree_node=False)         # (h, w) capacity
    objects: tuple = struct.field(pytree_node=False)            # ((name, start, count), ...) non-robot


@struct.dataclass
class State:
    pos: jax.Array             # (N, 2) float64 metres (RK4 state)
    vel: jax.Array             # (N, 2) float64 m/s (RK4 state)
    pos_last: jax.Array        # (N, 2) float64 position at the end of the previous substep
    vel_true: jax.Array        # (N, 2) float64 (pos - pos_last) / dt of the previous substep
    snap_pos: jax.Array        # (N, 2) float64 the visible snapshot (evogym's history[sim_time])
    snap_vel: jax.Array        # (N, 2) float64
    time: jax.Array            # () int32 evogym's sim_time
    overflow: jax.Array        # () bool a contact capacity was exceeded at some substep
