"""Robot bodies: voxel codes, validity, hashing and the GA's structure operators.

Pure NumPy, no JAX: everything here runs on the host, once per body, outside any trace.
Rules: docs/codesign.md §1 and §2.

    seen = set()                                   # hashes of every body created so far
    body = sample_body(rng, seen=seen); seen.add(body_hash(body))
    child = mutate(rng, body, seen)                # None: gave up; the caller registers it

The operators only read `seen`; the caller registers each accepted body (parents must be in it,
which keeps a crossover child equal to a parent out). Randomness comes from the caller's
`numpy.random.Generator`.
"""

from __future__ import annotations

import math
from collections.abc import Container
from fractions import Fraction
from typing import NamedTuple

import numpy as np

from sim.constants import ROBOT_SIZE

__all__ = [
    "EMPTY",
    "RIGID",
    "SOFT",
    "H_ACT",
    "V_ACT",
    "N_VOXEL_TYPES",
    "ACTUATORS",
    "VOXEL_WEIGHTS",
    "VOXEL_PROBS",
    "DEFAULT_SHAPE",
    "validate_body",
    "is_connected",
    "count_components",
    "has_actuator",
    "is_valid",
    "body_hash",
    "body_from_hash",
    "draw_voxels",
    "sample_body",
    "mutate",
    "crossover_at",
    "crossover",
    "recover_cut",
    "survivor_count",
    "Schedule",
    "generation_schedule",
]

EMPTY = 0
RIGID = 1
SOFT = 2
H_ACT = 3  # horizontal actuator
V_ACT = 4  # vertical actuator
N_VOXEL_TYPES = 5
ACTUATORS = (H_ACT, V_ACT)

#: Relative sampling weights of (EMPTY, RIGID, SOFT, H_ACT, V_ACT), as in evogym's sampler.
VOXEL_WEIGHTS = (0.6, 0.2, 0.2, 0.2, 0.2)
#: The normalised weights: 3/7 for EMPTY and 1/7 for each other type.
VOXEL_PROBS = np.asarray(VOXEL_WEIGHTS) / np.sum(VOXEL_WEIGHTS)

DEFAULT_SHAPE = ROBOT_SIZE

_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


# --------------------------------------------------------------------------- validity


def _as_code_matrix(body) -> np.ndarray:
    """Return ``body`` as a non-empty 2-D int64 matrix of codes 0..4, or raise ValueError.

    Checks shape and codes only, not connectivity or actuators.
    """
    arr = np.asarray(body)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"body must hold numeric voxel codes, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(
            f"body must be a 2-D matrix, got a {arr.ndim}-D array of shape {arr.shape}"
        )
    if arr.size == 0:
        raise ValueError(f"body is empty: shape {arr.shape} has no cells")
    good = np.isin(arr, np.arange(N_VOXEL_TYPES))
    if not good.all():
        bad = sorted({float(v) if arr.dtype.kind == "f" else int(v) for v in arr[~good]})
        raise ValueError(
            "body has voxel codes outside 0..4 "
            f"(0 empty, 1 rigid, 2 soft, 3 H-act, 4 V-act): found {bad}"
        )
    return arr.astype(np.int64)


def count_components(body) -> int:
    """Number of 4-connected pieces formed by the non-empty voxels of a 2-D ``body``.

    Only up/down/left/right neighbours connect; two voxels touching at a corner are
    separate pieces. An all-empty body has 0 pieces.
    """
    filled = np.asarray(body) != EMPTY
    if filled.ndim != 2:
        raise ValueError(f"body must be a 2-D matrix, got shape {filled.shape}")
    # Plain Python lists: a 5x5 flood fill is faster without per-element NumPy indexing.
    todo = {(r, c) for r, row in enumerate(filled.tolist()) for c, v in enumerate(row) if v}
    pieces = 0
    while todo:
        pieces += 1
        stack = [todo.pop()]
        while stack:
            r, c = stack.pop()
            for dr, dc in _NEIGHBOURS:
                cell = (r + dr, c + dc)
                if cell in todo:
                    todo.remove(cell)
                    stack.append(cell)
    return pieces


def is_connected(body) -> bool:
    """True when the non-empty voxels form exactly one 4-connected piece.

    Flood fill over up/down/left/right neighbours; diagonal contact does not count.
    An all-empty body is *not* connected (it has no piece at all).
    """
    return count_components(body) == 1


def has_actuator(body) -> bool:
    """True when the body holds at least one actuator voxel (H_ACT or V_ACT)."""
    arr = np.asarray(body)
    return bool(((arr == H_ACT) | (arr == V_ACT)).any())


def validate_body(body) -> np.ndarray:
    """Check that ``body`` is a valid robot and return it as a fresh int64 matrix.

    Raises ValueError, with a message naming the first problem found, in this order:
    non-numeric dtype, not 2-D, zero cells, codes outside 0..4, no voxel at all,
    non-empty voxels not 4-connected, no actuator.
    """
    arr = _as_code_matrix(body)
    pieces = count_components(arr)
    if pieces == 0:
        raise ValueError("body has no voxels: every cell is EMPTY (0)")
    if pieces > 1:
        raise ValueError(
            f"body is not 4-connected: its voxels form {pieces} separate pieces "
            "(voxels touching only at a corner do not connect)"
        )
    if not has_actuator(arr):
        raise ValueError("body has no actuator: it needs at least one voxel of code 3 or 4")
    return arr


def is_valid(body) -> bool:
    """True when :func:`validate_body` accepts ``body``; never raises."""
    try:
        validate_body(body)
    except ValueError:
        return False
    return True


def _valid_codes(arr: np.ndarray) -> bool:
    """Validity of a matrix already known to be 2-D with codes 0..4 (fast path)."""
    return has_actuator(arr) and is_connected(arr)


# --------------------------------------------------------------------------- hashing


def body_hash(body) -> str:
    """The body's identity: its voxel codes concatenated in row-major order.

    A 5x5 body gives a 25-character string of digits 0..4, e.g. ``"00000" * 4 + "33333"``.
    The shape is not encoded; hashes are only compared between bodies of one shape.
    """
    arr = _as_code_matrix(body)
    return (arr.astype(np.uint8).ravel() + ord("0")).tobytes().decode("ascii")


def body_from_hash(key: str, shape: tuple[int, int] = DEFAULT_SHAPE) -> np.ndarray:
    """Inverse of :func:`body_hash`: rebuild the int64 matrix of ``shape`` from the string."""
    rows, cols = shape
    if len(key) != rows * cols or any(ch not in "01234" for ch in key):
        raise ValueError(f"hash {key!r} is not {rows * cols} digits in 0..4")
    return np.frombuffer(key.encode("ascii"), dtype=np.uint8).astype(np.int64).reshape(
        shape
    ) - ord("0")


# --------------------------------------------------------------------------- sampling


def draw_voxels(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Draw voxel codes i.i.d. per cell with probabilities :data:`VOXEL_PROBS`.

    No validity check: this is the raw per-cell draw used by the sampler and mutation.
    """
    return rng.choice(N_VOXEL_TYPES, size=shape, p=VOXEL_PROBS).astype(np.int64)


def sample_body(
    rng: np.random.Generator,
    shape: tuple[int, int] = DEFAULT_SHAPE,
    seen: Container[str] | None = None,
    max_draws: int = 100_000,
) -> np.ndarray:
    """Sample a random valid body (evogym ``sample_robot`` semantics).

    Every cell is drawn i.i.d. from :data:`VOXEL_WEIGHTS` and the *whole* matrix is redrawn
    until it is connected and has an actuator. With ``seen`` given, a body whose hash is
    in ``seen`` is also redrawn (the initial-population rule); ``seen`` is not modified.
    Raises RuntimeError after ``max_draws`` rejected matrices (a guard, never hit for 5x5).
    """
    shape = tuple(int(s) for s in shape)
    if len(shape) != 2 or min(shape) < 1:
        raise ValueError(f"shape must be two positive ints, got {shape}")
    for _ in range(max_draws):
        body = draw_voxels(rng, shape)
        if _valid_codes(body) and (seen is None or body_hash(body) not in seen):
            return body
    raise RuntimeError(f"no valid unseen body of shape {shape} in {max_draws} draws")


# --------------------------------------------------------------------------- mutation


def mutate(
    rng: np.random.Generator,
    parent,
    seen: Container[str],
    rate: float = 0.1,
    max_attempts: int = 100,
) -> np.ndarray | None:
    """Mutate ``parent`` into a new valid, unseen body, or return None.

    Per attempt, each cell independently is redrawn from :data:`VOXEL_WEIGHTS` with
    probability ``rate`` (the redraw may give back the same code) and otherwise copied
    from the parent. Every attempt starts again from the parent; changes never pile up
    across attempts. The child is accepted when it is connected, has an actuator,
    differs from the parent and its hash is not in ``seen``. After ``max_attempts``
    rejected attempts the function returns None (the caller picks another parent).
    ``seen`` is not modified: register the child's hash yourself.
    """
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"mutation rate must be in [0, 1], got {rate}")
    base = validate_body(parent)
    for _ in range(max_attempts):
        redraw = rng.random(base.shape) < rate
        fresh = draw_voxels(rng, base.shape)
        child = np.where(redraw, fresh, base)
        if (
            not np.array_equal(child, base)
            and _valid_codes(child)
            and body_hash(child) not in seen
        ):
            return child
    return None


# --------------------------------------------------------------------------- crossover


def crossover_at(parent1, parent2, axis: int, mid: int) -> np.ndarray:
    """Join two parents along one straight interior grid line (no validity check).

    ``axis=0`` is a horizontal cut: rows ``0..mid-1`` come from ``parent1`` and rows
    ``mid..`` from ``parent2``. ``axis=1`` is a vertical cut: columns ``0..mid-1`` from
    ``parent1``, columns ``mid..`` from ``parent2``. ``mid`` must lie strictly inside
    the grid (1..4 for a 5x5 body), so a 5x5 grid has 8 cut lines.
    """
    a = _as_code_matrix(parent1)
    b = _as_code_matrix(parent2)
    if a.shape != b.shape:
        raise ValueError(f"parents differ in shape: {a.shape} vs {b.shape}")
    if axis not in (0, 1):
        raise ValueError(f"axis must be 0 (horizontal cut) or 1 (vertical cut), got {axis}")
    size = a.shape[axis]
    if not 1 <= mid <= size - 1:
        raise ValueError(f"mid must be in 1..{size - 1} for axis {axis}, got {mid}")
    child = b.copy()
    if axis == 0:
        child[:mid, :] = a[:mid, :]
    else:
        child[:, :mid] = a[:, :mid]
    return child


def crossover(
    rng: np.random.Generator,
    parent1,
    parent2,
    seen: Container[str],
    max_cuts: int = 100,
) -> tuple[np.ndarray, int, int] | None:
    """One crossover child of an ordered parent pair, as ``(child, axis, mid)``, or None.

    Per try, the cut is drawn uniformly: ``axis`` from {0, 1}, then ``mid`` from
    1..size-1 along that axis (1..4 for 5x5: 8 lines, no diagonals), and the child is
    :func:`crossover_at`. Parent 1 always gives the top/left part; randomising the pair's
    order is the caller's job. An invalid child (disconnected or no actuator) makes it
    draw a new cut for the same pair, up to ``max_cuts`` tries in all; if none is valid,
    None. A valid child whose hash is in ``seen`` gives None at once (the reference then
    draws a new parent pair). ``seen`` is not modified.
    """
    a = validate_body(parent1)
    b = validate_body(parent2)
    if a.shape != b.shape:
        raise ValueError(f"parents differ in shape: {a.shape} vs {b.shape}")
    if min(a.shape) < 2:
        raise ValueError(f"crossover needs at least 2 rows and 2 columns, got {a.shape}")
    for _ in range(max_cuts):
        axis = int(rng.integers(2))
        mid = int(rng.integers(1, a.shape[axis]))
        child = crossover_at(a, b, axis, mid)
        if _valid_codes(child):
            if body_hash(child) in seen:
                return None
            return child, axis, mid
    return None


def recover_cut(parent1, parent2, child) -> tuple[int, int] | None:
    """Find a cut ``(axis, mid)`` with ``crossover_at(parent1, parent2, axis, mid) == child``.

    Searches the horizontal cuts first (mid ascending), then the vertical ones, as the
    reference does when it resumes a run; None when no cut reproduces the child.
    """
    a = _as_code_matrix(parent1)
    b = _as_code_matrix(parent2)
    c = _as_code_matrix(child)
    for axis in (0, 1):
        for mid in range(1, a.shape[axis]):
            if np.array_equal(crossover_at(a, b, axis, mid), c):
                return axis, mid
    return None


# --------------------------------------------------------------------------- selection schedule


def _exact(x) -> Fraction:
    """A rate as an exact fraction of its decimal value (0.6 -> 3/5, not the binary float)."""
    if isinstance(x, (int, Fraction)):
        return Fraction(x)
    return Fraction(str(float(x)))


def survivor_count(
    n_trained: int,
    budget: int,
    population: int,
    rate_high: float = 0.6,
    rate_low: float = 0.0,
) -> int:
    """How many elites survive after a generation, given ``n_trained`` robots so far.

    ``rate = lo + (hi - lo) * (B - n - 1) / (B - 1)`` and
    ``survivors = max(2, ceil(rate * P))``, capped at P. The default ``rate_low=0.0`` is
    evogym's (and the paper text's); both Lamarck repos default to ``rate_low=0.1``.

    The arithmetic is exact (rates are taken at their decimal value), so when
    ``rate * P`` is a whole number the result is that number. The reference code's float
    arithmetic can overshoot by one in that case (e.g. n=32, B=51, P=25, lo=0.1 gives
    7 here, 8 in floats); for the paper's budgets with P=25 both agree.
    """
    if budget < 2:
        raise ValueError(f"budget must be at least 2, got {budget}")
    if population < 1:
        raise ValueError(f"population must be positive, got {population}")
    hi, lo = _exact(rate_high), _exact(rate_low)
    rate = lo + (hi - lo) * Fraction(budget - n_trained - 1, budget - 1)
    return min(population, max(2, math.ceil(rate * population)))


class Schedule(NamedTuple):
    """Planned generation sizes of a GA run (see :func:`generation_schedule`)."""

    survivors: list[int]  # elites kept after generation g, for g = 0..G-1
    children: list[int]  # children born in generation g+1 (= P - survivors[g])
    cumulative: list[int]  # robots trained by the end of generation g, for g = 0..G


def generation_schedule(
    budget: int,
    population: int,
    rate_high: float = 0.6,
    rate_low: float = 0.0,
) -> Schedule:
    """Survivors, children and cumulative trained counts of a whole run.

    Uses the old Lamarck repo's stopping rule: training stops the moment ``budget``
    robots have been trained, even mid-generation, so exactly ``budget`` robots are
    trained (the last generation's extra children stay untrained). Generation 0 trains
    the whole population (or ``budget`` robots, if smaller).
    """
    n = min(population, budget)
    survivors: list[int] = []
    children: list[int] = []
    cumulative = [n]
    while n < budget:
        s = survivor_count(n, budget, population, rate_high, rate_low)
        if s >= population:
            raise ValueError(
                f"population {population} leaves no room for children ({s} survivors)"
            )
        survivors.append(s)
        children.append(population - s)
        n += min(population - s, budget - n)
        cumulative.append(n)
    return Schedule(survivors, children, cumulative)
