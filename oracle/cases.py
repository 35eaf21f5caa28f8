"""Equivalence cases shared by the tests that compare jaxvox with evogym 2.0.0 (pure numpy).

* ``PAPER_TASKS``: the seven worlds of the reproduction.
* Hand-made edge-case bodies (evogym robot-matrix layout, row 0 = top; voxel codes
  0 EMPTY, 1 RIGID, 2 SOFT, 3 H_ACT, 4 V_ACT), collected in ``EDGE_BODIES``.
* Action generators ``random_actions``, ``sine_actions`` and ``square_actions``.
* ``UNSTABLE_CASE``: a body + action pattern for which evogym's ``sim.step()`` reports the
  self-collision instability (docs/physics.md §3.5), found by search against the real evogym.
"""
from __future__ import annotations

import numpy as np

EMPTY, RIGID, SOFT, H_ACT, V_ACT, FIXED = 0, 1, 2, 3, 4, 5

PAPER_TASKS = [
    "Walker-v0",
    "BridgeWalker-v0",
    "BidirectionalWalker-v0",
    "ObstacleTraverser-v1",
    "Carrier-v0",
    "Carrier-v1",
    "Pusher-v0",
]

# Robot start cell (bottom-left of the robot's bounding box) per task (docs/tasks.md).
ROBOT_START = {
    "Walker-v0": (1, 1),
    "BridgeWalker-v0": (2, 5),
    "BidirectionalWalker-v0": (33, 1),
    "ObstacleTraverser-v1": (2, 4),
    "Carrier-v0": (1, 1),
    "Carrier-v1": (1, 4),
    "Pusher-v0": (1, 1),
}

# --- hand-made edge-case bodies -------------------------------------------------------------

# All RIGID except a single H_ACT in the centre (a body needs at least one actuator).
RIGID_ONE_ACT = np.array([
    [1, 1, 1, 1, 1],
    [1, 1, 1, 1, 1],
    [1, 1, 3, 1, 1],
    [1, 1, 1, 1, 1],
    [1, 1, 1, 1, 1],
], dtype=np.int64)

# All SOFT with actuators of both kinds (no rigid voxel at all).
SOFT_ACTS = np.array([
    [2, 3, 2, 3, 2],
    [4, 2, 4, 2, 4],
    [2, 3, 2, 3, 2],
    [4, 2, 4, 2, 4],
    [2, 3, 2, 3, 2],
], dtype=np.int64)

# Full 5x5 of H_ACT: the 36-point / 110-edge robot (docs/physics.md §2.7).
ALL_H_ACT = np.full((5, 5), H_ACT, dtype=np.int64)

# One row (1x5).
ONE_ROW = np.array([[3, 3, 3, 3, 3]], dtype=np.int64)

# One column (5x1).
ONE_COLUMN = np.array([[4], [4], [4], [4], [4]], dtype=np.int64)

# Corner touch: cells (x=0, y=1) and (x=1, y=2) (x = column, y = row from the top) touch only at a
# corner, cells (1, 1) and (0, 2) are empty, and the body is 4-connected around the hole through
# row 0 and column 2. evogym therefore creates TWO coincident points at that corner (docs/physics.md §2.3:
# corners are shared only along connected 4-neighbour chains): the BR corner of (0, 1) and the TL
# corner of (1, 2). In the robot's local grid that corner is at column offset 1 and row offset 2
# from the top-left, i.e. at voxel coordinates (px + 1, py + h - 2) = (px + 1, py + 1) for a
# robot placed at grid cell (px, py) (bottom-left) with h = 3; in Walker-v0 (px, py) = (1, 1),
# so the duplicated point is at (2.0, 2.0) in voxel units (0.2 m, 0.2 m).
CORNER_TOUCH = np.array([
    [3, 1, 3],
    [2, 0, 4],
    [0, 3, 3],
], dtype=np.int64)
CORNER_TOUCH_LOCAL = (1, 2)  # (column, row-from-top) of the duplicated corner in the local grid


def corner_touch_point(task: str = "Walker-v0") -> tuple[float, float]:
    """Voxel-unit (x, y) of CORNER_TOUCH's duplicated corner point in ``task``'s world."""
    px, py = ROBOT_START[task]
    h = CORNER_TOUCH.shape[0]
    cx, cy = CORNER_TOUCH_LOCAL
    return float(px + cx), float(py + h - cy)


# RIGID voxels directly next to actuators (checkerboard), which exercises the shared side-edge
# spring constants (docs/physics.md §2.4) and the rigid Gauss-Seidel pass next to actuated edges.
RIGID_NEXT_TO_ACTS = np.array([
    [1, 3, 1, 4, 1],
    [3, 1, 4, 1, 3],
    [1, 4, 1, 3, 1],
    [4, 1, 3, 1, 4],
    [1, 3, 1, 4, 1],
], dtype=np.int64)

# A U shape with one-voxel-wide gap: self-contact between the arms.
U_SHAPE = np.array([
    [3, 4, 0, 4, 3],
    [3, 4, 0, 4, 3],
    [3, 4, 0, 4, 3],
    [3, 4, 0, 4, 3],
    [1, 1, 1, 1, 1],
], dtype=np.int64)

# A ring: one-voxel walls around a 3x3 hole (4-connected, no corner-only contact), whose inner
# walls can touch each other. Used by the fast-mode fidelity cases (oracle/fidelity.py);
# kept out of EDGE_BODIES so that the other tests' case sets stay as they are.
RING = np.array([
    [3, 3, 3, 3, 3],
    [4, 0, 0, 0, 4],
    [4, 0, 0, 0, 4],
    [4, 0, 0, 0, 4],
    [3, 3, 3, 3, 3],
], dtype=np.int64)

EDGE_BODIES = {
    "rigid_one_act": RIGID_ONE_ACT,
    "soft_acts": SOFT_ACTS,
    "all_h_act": ALL_H_ACT,
    "one_row": ONE_ROW,
    "one_column": ONE_COLUMN,
    "corner_touch": CORNER_TOUCH,
    "rigid_next_to_acts": RIGID_NEXT_TO_ACTS,
    "u_shape": U_SHAPE,
}


def n_actuators(body) -> int:
    body = np.asarray(body)
    return int(np.sum((body == H_ACT) | (body == V_ACT)))


# --- action generators --------------------------------------------------------------------------

def random_actions(n_act: int, T: int, seed: int) -> np.ndarray:
    """(T, n_act) float64, i.i.d. uniform in [0.6, 1.6]."""
    return np.random.default_rng(seed).uniform(0.6, 1.6, size=(T, n_act))


def sine_actions(n_act: int, T: int, period: float, seed: int) -> np.ndarray:
    """(T, n_act) float64 slow sinusoids spanning [0.6, 1.6], a random phase per actuator."""
    phase = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, size=n_act)
    t = np.arange(T, dtype=np.float64)[:, None]
    return 1.1 + 0.5 * np.sin(2.0 * np.pi * t / float(period) + phase[None, :])


def square_actions(T: int, period: int, phase, lo: float = 0.6, hi: float = 1.6) -> np.ndarray:
    """(T, n_act) bang-bang square waves: actuator i is ``hi`` while
    ``(t + phase[i]) % period < period / 2`` and ``lo`` otherwise (t = 0, 1, ...)."""
    phase = np.asarray(phase, dtype=np.int64)
    t = np.arange(T, dtype=np.int64)[:, None]
    return np.where(((t + phase[None, :]) % period) < period / 2, hi, lo).astype(np.float64)


# --- the self-collision instability cases -------------------------------------------------------

# Found by a random search against the real evogym 2.0.0 (bodies from evogym's sample_robot with
# a few voxel distributions, square-wave actions of random period and per-actuator phase, 300
# steps, five tasks; about 1 run in 60 went unstable). For each case evogym's sim.step() returns
# True (unstable, docs/physics.md §3.5) at env step index ``unstable_step`` (0-based), i.e. on the
# (unstable_step + 1)-th step; the task's step() then returns reward -3 and terminated=True.
#
# "Robustness": the same case with the actions perturbed by uniform noise of +-eps (then clipped
# to [0.6, 1.6]), 7 noise seeds + the exact actions. UNSTABLE_CASE (Walker-v0) was unstable in
# 8/8 runs at eps = 1e-6 (always at step 206) and 8/8 at eps = 1e-3 (steps 206..250), so a port
# that is close but not bit-identical should still hit the instability near step 206.

def _case(task, body, period, phase, unstable_step, note):
    return {"task": task, "body": np.array(body, dtype=np.int64), "period": period,
            "phase": list(phase), "steps": 300, "unstable_step": unstable_step, "note": note}


UNSTABLE_CASES = {
    "Walker-v0": _case(
        "Walker-v0",
        [[2, 0, 0, 0, 0],
         [3, 2, 3, 4, 3],
         [4, 3, 2, 1, 4],
         [0, 2, 0, 0, 3],
         [0, 3, 3, 0, 3]],
        4, [0, 1, 2, 1, 3, 0, 1, 0, 0, 0, 2], 206,
        "eps=1e-6: 8/8 at 206; eps=1e-3: 8/8 in 206..250"),
    "ObstacleTraverser-v1": _case(
        "ObstacleTraverser-v1",
        [[4, 3, 2, 2, 3],
         [1, 2, 4, 0, 3],
         [0, 2, 3, 1, 2],
         [4, 0, 3, 2, 2],
         [4, 4, 4, 3, 4]],
        7, [0, 0, 1, 2, 5, 6, 3, 0, 2, 3, 3, 3, 4], 118,
        "eps=1e-6: 8/8 at 118; eps=1e-3: 6/8 in 118..132"),
    "Pusher-v0": _case(
        "Pusher-v0",
        [[2, 2, 4, 2, 2],
         [2, 0, 4, 0, 4],
         [3, 0, 0, 2, 3],
         [4, 3, 4, 4, 3],
         [0, 0, 4, 2, 2]],
        19, [15, 0, 6, 15, 11, 13, 11, 15, 15, 14, 12], 200,
        "eps=1e-6: 8/8 at 200; eps=1e-3: 5/8 in 200..217"),
    "Carrier-v0": _case(
        "Carrier-v0",
        [[0, 3, 0, 0, 0],
         [0, 4, 3, 2, 0],
         [4, 4, 0, 0, 0],
         [4, 3, 2, 3, 0],
         [0, 3, 4, 0, 0]],
        30, [4, 4, 20, 7, 10, 26, 22, 8, 25, 27], 140,
        "eps=1e-6: 8/8 at 140; eps=1e-3: 2/8"),
    "BridgeWalker-v0": _case(
        "BridgeWalker-v0",
        [[4, 2, 4, 1, 3],
         [3, 0, 4, 0, 0],
         [4, 0, 4, 0, 0],
         [4, 0, 2, 3, 0],
         [0, 0, 1, 0, 0]],
        37, [26, 24, 18, 10, 31, 35, 8, 9, 11], 163,
        "eps=1e-6: 8/8 in 159..163; eps=1e-3: 5/8 in 160..163"),
}

# The main case: the most robust one, in the simplest world.
UNSTABLE_CASE = UNSTABLE_CASES["Walker-v0"]


def unstable_case_actions(case: dict = UNSTABLE_CASE) -> np.ndarray:
    """(case["steps"], n_act) square-wave actions of an UNSTABLE_CASES entry."""
    return square_actions(case["steps"], case["period"], case["phase"])


# --- the other 25 tasks of evogym 2.0.0 (issue #8) -----------------------------------------------

OTHER_TASKS = [
    "CaveCrawler-v0", "Jumper-v0", "Flipper-v0", "Balancer-v0", "Balancer-v1", "UpStepper-v0",
    "DownStepper-v0", "ObstacleTraverser-v0", "Hurdler-v0", "GapJumper-v0", "PlatformJumper-v0",
    "Traverser-v0", "Lifter-v0", "Pusher-v1", "BeamToppler-v0", "BeamSlider-v0", "Thrower-v0",
    "Catcher-v0", "AreaMaximizer-v0", "AreaMinimizer-v0", "WingspanMazimizer-v0",
    "HeightMaximizer-v0", "Climber-v0", "Climber-v1", "Climber-v2",
]
ALL_TASKS = PAPER_TASKS + OTHER_TASKS

# Robot start cells of those tasks (the `add_from_array('robot', body, x, y)` of each class)
ROBOT_START.update({
    "CaveCrawler-v0": (1, 2), "Jumper-v0": (32, 1), "Flipper-v0": (60, 1),
    "Balancer-v0": (15, 3), "Balancer-v1": (10, 1), "UpStepper-v0": (1, 1),
    "DownStepper-v0": (1, 11), "ObstacleTraverser-v0": (2, 1), "Hurdler-v0": (2, 4),
    "GapJumper-v0": (1, 6), "PlatformJumper-v0": (1, 6), "Traverser-v0": (1, 9),
    "Lifter-v0": (2, 3), "Pusher-v1": (13, 1), "BeamToppler-v0": (1, 1),
    "BeamSlider-v0": (1, 1), "Thrower-v0": (1, 1), "Catcher-v0": (22, 1),
    "AreaMaximizer-v0": (7, 1), "AreaMinimizer-v0": (7, 1), "WingspanMazimizer-v0": (7, 1),
    "HeightMaximizer-v0": (7, 1), "Climber-v0": (1, 1), "Climber-v1": (1, 1),
    "Climber-v2": (1, 1),
})
