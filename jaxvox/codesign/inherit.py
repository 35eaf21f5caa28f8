"""Lamarckian controller inheritance (docs/codesign.md §3) as gathers over fixed-size index
tables, built on the host once per generation (their layout: docs/codesign.md §5).

    opts = inherit.InheritOptions()                              # share_hv=True, no obs stats
    tables = inherit.build_tables("Walker-v0", child_bodies, parent_bodies, parent_idx, cuts,
                                  np.random.default_rng(seed), options=opts)   # host, NumPy
    child_params = jax.jit(inherit.apply)(tables, parent_params, fresh_params)
    child_stats = inherit.apply_obs_stats(tables, parent_stats, fresh_stats)
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxvox.rl import policy as pol
from jaxvox.codesign import structure
from jaxvox.envs import tasks as T
from jaxvox.envs.env import make

FRESH, PARENT1, PARENT2 = -1, 0, 1
KIND_FRESH, KIND_MUTATION, KIND_CROSSOVER = 0, 1, 2

# parameters copied per element (everything but the input rows and the action slots)
_HIDDEN = ((pol.ACTOR_IN, "bias"), (pol.ACTOR_HIDDEN, "kernel"), (pol.ACTOR_HIDDEN, "bias"),
           (pol.CRITIC_IN, "bias"), (pol.CRITIC_HIDDEN, "kernel"), (pol.CRITIC_HIDDEN, "bias"),
           (pol.VALUE_HEAD, "kernel"), (pol.VALUE_HEAD, "bias"))
HIDDEN_LEAVES = tuple(f"{layer}/{p}" for layer, p in _HIDDEN)
_FIRST_KERNEL = f"{pol.ACTOR_IN}/kernel"
_ROW_LEAVES = {_FIRST_KERNEL: 0, f"{pol.CRITIC_IN}/kernel": 1}   # leaf -> tower of `in_src`
_OUT_LEAVES = (f"{pol.MEAN_HEAD}/bias", pol.LOG_STD)
_COL_LEAVES = (f"{pol.MEAN_HEAD}/kernel",)


@dataclasses.dataclass(frozen=True)
class InheritOptions:
    """How a child's controller is inherited.

    share_hv: a horizontal (3) and a vertical (4) actuator at the same cell count as the same
        actuator, so a mutation that turns one into the other keeps the inherited mean row,
        bias and log-std (the reference's behaviour, docs/codesign.md §3.3). False: the child's
        actuator is freshly initialised unless the parent's voxel there has the same code.
        (Crossover children are unaffected: their actuators come with their voxels.)
    inherit_obs_stats: `apply_obs_stats` also carries the parents' observation normaliser
        statistics over, slot by slot with the actor's input table (mean, var; the count is
        parent 1's). False (the reference, which loads and discards them): `apply_obs_stats`
        returns the fresh statistics.
    """
    share_hv: bool = True
    inherit_obs_stats: bool = False


@struct.dataclass
class Tables:
    """Source tables of one generation of B children (see the module docstring)."""
    parent_idx: np.ndarray         # (B, 2) int32 parents in the stacked parent batch (-1: none)
    kind: np.ndarray               # (B,) int8 KIND_FRESH / KIND_MUTATION / KIND_CROSSOVER
    in_src: np.ndarray             # (B, 2, I) int8 first-layer row source, actor / critic
    in_row: np.ndarray             # (B, 2, I) int32 row of the source parent
    out_src: np.ndarray            # (B, A) int8 action-slot source
    hidden: dict                   # name -> (B, *shape) int8 per-element source
    task: str = struct.field(pytree_node=False, default="")
    hidden_size: int = struct.field(pytree_node=False, default=64)
    options: InheritOptions = struct.field(pytree_node=False, default=InheritOptions())

    @property
    def n_inputs(self) -> int:
        return self.in_src.shape[-1]


def input_size(task: str) -> int:
    """Number of policy input slots I of `task`: the env's padded observation size."""
    return make(task).obs_size


def hidden_shapes(hidden: int) -> dict[str, tuple[int, ...]]:
    """Shapes of the per-element (hidden) parameters of `policy.ActorCritic(hidden)`."""
    shape = {(pol.VALUE_HEAD, "kernel"): (hidden, 1), (pol.VALUE_HEAD, "bias"): (1,)}
    return {f"{layer}/{p}": shape.get((layer, p), (hidden, hidden) if p == "kernel" else (hidden,))
            for layer, p in _HIDDEN}


# ---------------------------------------------------------------------------------------------
# Host side: validation and tables
# ---------------------------------------------------------------------------------------------


def _bodies(name: str, bodies) -> np.ndarray:
    arr = np.asarray(bodies)
    if arr.ndim != 3 or arr.shape[1:] != pol.GRID:
        raise ValueError(f"{name} must have shape (n, {pol.GRID[0]}, {pol.GRID[1]}), "
                         f"got {arr.shape}")
    out = np.empty(arr.shape, np.int64)
    for i, b in enumerate(arr):
        try:
            out[i] = structure.validate_body(b)
        except ValueError as e:
            raise ValueError(f"{name}[{i}] is not a valid body: {e}") from None
    return out


def _int_pairs(name: str, x, n: int) -> np.ndarray:
    arr = np.asarray(x)
    if arr.shape != (n, 2) or arr.dtype.kind not in "iu":
        raise ValueError(f"{name} must be an integer array of shape ({n}, 2), got "
                         f"{arr.dtype} {arr.shape}")
    return arr.astype(np.int64)


def _point_slots(body) -> dict[tuple[int, int, int], int]:
    return {key: pol.point_slot(*key) for key in pol.point_keys(body)}


def _actuators(body) -> dict[tuple[int, int], int]:
    return {cell: int(body[cell]) for cell in pol.actuator_cells(body)}


def build_tables(task: str, child_bodies, parent_bodies, parent_idx, cuts,
                 rng: np.random.Generator, options: InheritOptions = InheritOptions(),
                 hidden: int = 64) -> Tables:
    """Source tables for B children of `task` (host side, NumPy).

    child_bodies (B, 5, 5), parent_bodies (P, 5, 5): valid bodies (connected, an actuator).
    parent_idx (B, 2): `[p, -1]` mutation child of parent_bodies[p], `[p1, p2]` crossover
    child, `[-1, -1]` fresh child. cuts (B, 2): `(axis, mid)` of each crossover child, with
    child == `structure.crossover_at(parent_bodies[p1], parent_bodies[p2], axis, mid)`;
    `(-1, -1)` otherwise. `hidden`: the network's hidden size (`PPOConfig.hidden`).
    Raises ValueError on an unknown task, bad shapes, invalid bodies, indices out of range or
    a crossover child that its parents and cut do not produce.
    """
    t = T.get(task)
    head, tail = t.head, t.tail
    S, A = pol.N_POINT_SLOTS, pol.N_ACTION_SLOTS
    I = head + 2 * S + tail
    children = _bodies("child_bodies", child_bodies)
    parents = _bodies("parent_bodies", parent_bodies)
    B, P = children.shape[0], parents.shape[0]
    pidx = _int_pairs("parent_idx", parent_idx, B)
    cuts = _int_pairs("cuts", cuts, B)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")

    # every draw up front, same amount whatever the children are: a seed fixes the tables
    in_coin = rng.integers(0, 2, size=(B, 2, I), dtype=np.int8)
    hid_coin = {name: rng.integers(0, 2, size=(B,) + shape, dtype=np.int8)
                for name, shape in hidden_shapes(hidden).items()}

    kind = np.zeros(B, np.int8)
    in_src = np.full((B, 2, I), FRESH, np.int8)
    in_row = np.broadcast_to(np.arange(I, dtype=np.int32), (B, 2, I)).copy()
    out_src = np.full((B, A), FRESH, np.int8)
    hid = {name: np.full(c.shape, FRESH, np.int8) for name, c in hid_coin.items()}
    ends = np.r_[np.arange(head), head + 2 * S + np.arange(tail)].astype(np.int64)

    cache_pts, cache_act = {}, {}

    def pts(p):
        if p not in cache_pts:
            cache_pts[p] = _point_slots(parents[p])
        return cache_pts[p]

    def acts(p):
        if p not in cache_act:
            cache_act[p] = _actuators(parents[p])
        return cache_act[p]

    for b in range(B):
        p1, p2 = (int(v) for v in pidx[b])
        axis, mid = (int(v) for v in cuts[b])
        for p in (p1, p2):
            if not -1 <= p < P:
                raise ValueError(f"parent_idx[{b}] = {[p1, p2]}: indices must be in -1..{P - 1}")
        child = children[b]
        cpts, cact = _point_slots(child), _actuators(child)
        if p1 < 0:
            if p2 >= 0:
                raise ValueError(f"parent_idx[{b}] = {[p1, p2]}: a single parent goes first")
            if (axis, mid) != (-1, -1):
                raise ValueError(f"cuts[{b}] must be (-1, -1) for a fresh child")
            continue                                              # fresh: all FRESH

        if p2 < 0:                                                # ---- mutation (§3.3)
            if (axis, mid) != (-1, -1):
                raise ValueError(f"cuts[{b}] must be (-1, -1) for a mutation child")
            kind[b] = KIND_MUTATION
            in_src[b, :, ends] = PARENT1
            ppts, pact = pts(p1), acts(p1)
            for key, s in cpts.items():
                if key in ppts:                                   # same (r, c, k): same slot
                    in_src[b, :, head + s] = PARENT1
                    in_src[b, :, head + S + s] = PARENT1
            for cell, code in cact.items():
                if cell in pact and (options.share_hv or pact[cell] == code):
                    out_src[b, cell[0] * pol.GRID[1] + cell[1]] = PARENT1
            for name in hid:
                hid[name][b] = PARENT1
            continue

        # ---- crossover (§3.4)
        if axis not in (0, 1) or not 1 <= mid < pol.GRID[axis]:
            raise ValueError(f"cuts[{b}] = {(axis, mid)}: need axis 0/1 and mid in "
                             f"1..{pol.GRID[axis if axis in (0, 1) else 0] - 1}")
        if not np.array_equal(structure.crossover_at(parents[p1], parents[p2], axis, mid),
                              child):
            raise ValueError(f"child_bodies[{b}] is not crossover_at(parent_bodies[{p1}], "
                             f"parent_bodies[{p2}], axis={axis}, mid={mid})")
        kind[b] = KIND_CROSSOVER
        in_src[b, :, ends] = in_coin[b, :, ends]
        side = (pts(p1), pts(p2))
        has_rc = [{(r, c) for r, c, _ in sp} for sp in side]
        for (r, c, k), s in cpts.items():
            coord = (r, c)[axis]
            for part in (0, 1):                                   # x input, y input
                slot = head + part * S + s
                for tower in (0, 1):
                    if coord < mid:
                        src = PARENT1
                    elif coord > mid:
                        src = PARENT2
                    elif (r, c) in has_rc[0] and (r, c) in has_rc[1]:
                        src = int(in_coin[b, tower, slot])
                    else:
                        src = PARENT1 if (r, c) in has_rc[0] else PARENT2
                    sp = side[src]
                    src_key = (r, c, k) if (r, c, k) in sp else (r, c, 0)
                    if src_key not in sp:                         # impossible for a true cut
                        raise AssertionError(f"child {b}: parent lacks point {(r, c)}")
                    in_src[b, tower, slot] = src
                    in_row[b, tower, slot] = head + part * S + sp[src_key]
        for (r, c) in cact:
            out_src[b, r * pol.GRID[1] + c] = PARENT1 if (r, c)[axis] < mid else PARENT2
        for name in hid:
            hid[name][b] = hid_coin[name][b]

    return Tables(parent_idx=pidx.astype(np.int32), kind=kind, in_src=in_src, in_row=in_row,
                  out_src=out_src, hidden=hid, task=task, hidden_size=hidden, options=options)


# ---------------------------------------------------------------------------------------------
# Device side: the gather
# ---------------------------------------------------------------------------------------------


def _name(path) -> str:
    return "/".join(str(getattr(p, "key", p)) for p in path if getattr(p, "key", p) != "params")


def _pick(code, a, b, fresh):
    return jnp.where(code == PARENT1, a, jnp.where(code == PARENT2, b, fresh))


def _check(tables: Tables, parent_params, fresh_params):
    expected = set(HIDDEN_LEAVES) | set(_ROW_LEAVES) | set(_OUT_LEAVES) | set(_COL_LEAVES)
    B, I, H = tables.in_src.shape[0], tables.n_inputs, tables.hidden_size
    for what, tree, lead in (("parent_params", parent_params, None),
                             ("fresh_params", fresh_params, B)):
        leaves = {_name(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}
        if set(leaves) != expected:
            raise ValueError(f"{what} is not a batch of policy.ActorCritic variables: leaves "
                             f"{sorted(leaves)}")
        k = leaves[_FIRST_KERNEL]
        if k.ndim != 3 or k.shape[1:] != (I, H) or (lead is not None and k.shape[0] != lead):
            want = f"({'P' if lead is None else lead}, {I}, {H})"
            raise ValueError(
                f"{what}: {_FIRST_KERNEL} has shape {k.shape}, the tables (task {tables.task!r}, "
                f"hidden {H}, {B} children) need {want}: params of another task or batch?")
    pk = jax.tree.leaves(parent_params)[0].shape[0]
    for p, x in jax.tree_util.tree_flatten_with_path(parent_params)[0]:
        if x.shape[0] != pk:
            raise ValueError(f"parent_params leaves disagree on the parent axis ({_name(p)})")


def apply(tables: Tables, parent_params, fresh_params):
    """Child params (leading axis B) from stacked parent params (leading axis P) and the
    children's fresh params (leading axis B): one gather + select per leaf, vmapped over
    the children. Jit it; the tables of every generation of a task share one trace."""
    _check(tables, parent_params, fresh_params)
    parent_params = jax.tree.map(jnp.asarray, parent_params)

    def one(t, fresh):
        ia = jnp.maximum(t.parent_idx[0], 0)
        ib = jnp.maximum(t.parent_idx[1], 0)
        pa = jax.tree.map(lambda x: x[ia], parent_params)
        pb = jax.tree.map(lambda x: x[ib], parent_params)

        def leaf(path, f, a, b):
            name = _name(path)
            if name in _ROW_LEAVES:
                tower = _ROW_LEAVES[name]
                rows = t.in_row[tower]
                return _pick(t.in_src[tower][:, None], a[rows], b[rows], f)
            if name in _COL_LEAVES:
                return _pick(t.out_src[None, :], a, b, f)
            if name in _OUT_LEAVES:
                return _pick(t.out_src, a, b, f)
            return _pick(t.hidden[name], a, b, f)

        return jax.tree_util.tree_map_with_path(leaf, fresh, pa, pb)

    return jax.vmap(one)(tables, fresh_params)


def apply_obs_stats(tables: Tables, parent_stats, fresh_stats):
    """Children's observation statistics (`ppo_core.RunningStats`, leading axis B).

    With `options.inherit_obs_stats` False (default, the reference): `fresh_stats` unchanged.
    Otherwise mean and var of input slot s come from the parent and slot the actor's table
    names (fresh where the actor row is fresh), and the sample count from parent 1 (fresh
    children keep their own)."""
    if not tables.options.inherit_obs_stats:
        return fresh_stats
    I = tables.n_inputs
    if parent_stats.mean.shape[-1] != I or fresh_stats.mean.shape[-1] != I:
        raise ValueError(f"statistics of {parent_stats.mean.shape[-1]} / "
                         f"{fresh_stats.mean.shape[-1]} slots, the tables (task "
                         f"{tables.task!r}) need {I}")
    parent_stats = jax.tree.map(jnp.asarray, parent_stats)

    def one(t, fresh):
        ia = jnp.maximum(t.parent_idx[0], 0)
        ib = jnp.maximum(t.parent_idx[1], 0)
        src, rows = t.in_src[0], t.in_row[0]
        field = lambda x, f: _pick(src, x[ia][rows], x[ib][rows], f)
        return fresh.replace(
            mean=field(parent_stats.mean, fresh.mean), var=field(parent_stats.var, fresh.var),
            count=jnp.where(t.kind == KIND_FRESH, fresh.count, parent_stats.count[ia]))

    return jax.vmap(one)(tables, fresh_stats)


__all__ = ["InheritOptions", "Tables", "build_tables", "apply", "apply_obs_stats", "input_size",
           "hidden_shapes", "FRESH", "PARENT1", "PARENT2", "KIND_FRESH",
           "KIND_MUTATION", "KIND_CROSSOVER", "HIDDEN_LEAVES"]
