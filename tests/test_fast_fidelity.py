"""Chaos-aware fidelity of fast mode (issue 16), on the paper tasks.

The fixed 1e-9 of `test_sim_equivalence.py` holds only for bodies whose evogym trajectory is
not too sensitive to its last bits; a soft body can amplify a rounding difference by e every few
steps, and evogym itself then leaves its own trajectory when its actions move by one ulp. So fast
mode is held here to what chaotic physics allows (oracle/fidelity.py has the protocol):

* exact mode's rollouts are evogym's, bit for bit (the premise of the two checks below);
* one fast substep from each recorded exact state (before every one of the T_ROLL = 100 env
  steps) agrees with exact mode's substep to SUBSTEP_RTOL = 1e-12 relative in positions,
  velocities (relative to the state's largest |pos| and |vel| over the movable points) and the
  contact forces it applies (relative to the state's largest |F| on the movable points), and
  on the substep's unstable flag;
* over the 100 steps, fast mode's largest divergence from evogym (every point, voxel units) is
  at most YARDSTICK = 10 times the largest divergence from evogym of N_NUDGED = 3 exact-mode
  rollouts whose every action entry is moved by one ulp (random side, seeded), or within
  FLOOR = 1e-9.

Bodies per task, by a fixed rule: evogym's sampler at the task's first K_SAMPLED seeds
(`fidelity.sample_seeds`), then corner_touch (corner-only contact around a hole), u_shape
(arms in self-contact), one_column and ring (a 3x3 hole). The three tests of a task share one
measurement (two compiled programs; one xdist group per task). Numbers are printed per body.

Cost: a task takes 4-5 CPU minutes on this 2-core x86-64 CPU (per program: exact compile
62-70 s, 24 exact rollouts x 100 steps 102-134 s, fast compile 37 s (Carrier-v0's general
engine) to 97 s (Walker-v0's lattice engine), fast run 6 s), so CI runs one world of each kind:
Walker-v0 (terrain only) and Carrier-v0 (a loose package); this file alone: 4 min 29 s wall,
8.7 CPU min on 2 workers on an idle machine. JAXVOX_SLOW_TESTS=1 runs all 7 paper tasks
(55 min wall on 2 workers at load ~10); `benchmarks/fidelity.py` runs all 32 tasks
(docs/tasks.md, "Fast-mode fidelity").

Marked xfail (strict; YARDSTICK_BLIND, see docs/tasks.md): Carrier-v0 with
one_column, fast 0.16 voxels against 2.6e-10 for the nudged exact rollouts, from step 32: the
package misses the one-voxel column, lands flat on the ground, and evogym's contact rounding
decides its sideways kick; actions never reach it, so their nudges cannot measure that.
"""
from __future__ import annotations

import os

import pytest

from oracle import cases as C
from oracle import fidelity as F

SLOW = os.environ.get("JAXVOX_SLOW_TESTS", "") == "1"
CI_TASKS = ("Walker-v0", "Carrier-v0")
K_SAMPLED = 2
_MEASURED: dict = {}


@pytest.fixture(scope="module")
def measured(evogym):
    """task -> one row per body (fidelity.measure), measured on first use."""
    def get(task):
        if task not in _MEASURED:
            sampled = evogym.sample_bodies(F.sample_seeds(task, K_SAMPLED))
            bodies = F.named_bodies(task, sampled)
            rows = F.measure(task, bodies, F.record(evogym, task, bodies))
            for r in rows:
                print(F.row_text(r))
            _MEASURED[task] = rows
        return _MEASURED[task]
    return get


def _marks(task):
    marks = [pytest.mark.xdist_group("fast_fidelity-" + task)]
    if not (SLOW or task in CI_TASKS):
        marks.append(pytest.mark.skip(reason="4-5 CPU min per task: set JAXVOX_SLOW_TESTS=1"))
    return marks


BY_TASK = [pytest.param(t, marks=_marks(t)) for t in C.PAPER_TASKS]
# The one case the action-nudge yardstick cannot judge (measured 0.16 voxels against a bound of
# 2.6e-9, from step 32): the package never touches the robot, so no action nudge reaches it,
# and its flat landing is decided by rounding (exact mode from positions moved one ulp leaves
# evogym by 4e-3..4e-2 at that step). strict: it must keep failing, so a change is noticed.
YARDSTICK_BLIND = {("Carrier-v0", "one_column"): "untouched package's flat landing: action "
                   "nudges never reach it (docs/tasks.md, Fast-mode fidelity)"}


def _body_marks(t, b):
    marks = list(_marks(t))
    if (t, b) in YARDSTICK_BLIND:
        marks.append(pytest.mark.xfail(reason=YARDSTICK_BLIND[t, b], strict=True))
    return marks


BY_BODY = [pytest.param(t, b, marks=_body_marks(t, b)) for t in C.PAPER_TASKS
           for b in F.body_names(t, K_SAMPLED)]


def _row(rows, body):
    (row,) = [r for r in rows if r["body"] == body]
    return row


@pytest.mark.parametrize("task", BY_TASK)
def test_exact_rollouts_are_evogym(measured, task):
    """The recorded exact states are evogym's: the unperturbed exact rollouts equal evogym's
    positions bit for bit at every step, without a contact capacity overflow (nudged and fast
    rollouts included)."""
    rows = measured(task)
    assert [r["body"] for r in rows] == F.body_names(task, K_SAMPLED)
    for r in rows:
        assert not r["overflow"], f"{task} {r['body']}: contact capacity overflow"
        assert r["exact_div"] == 0.0, f"{task} {r['body']}: exact mode off by {r['exact_div']}"


@pytest.mark.parametrize("task", BY_TASK)
def test_one_fast_substep_matches_exact(measured, task):
    """From every recorded exact state, fast mode's substep is exact mode's to 1e-12 relative
    (positions, velocities, contact forces) with the same unstable flag; some states of the
    task have contacts, so the force check is not empty."""
    rows = measured(task)
    for r in rows:
        where = f"{task} {r['body']}"
        for q in ("pos", "vel", "force"):
            err = r["substep_" + q]
            assert err <= F.SUBSTEP_RTOL, \
                f"{where}: one substep, {q} off by {err:.3g} relative (worst before step " \
                f"{r['substep_worst_step'][q]})"
        assert r["substep_unstable_equal"], f"{where}: the substep's unstable flag differs"
    assert sum(r["contact_states"] for r in rows) > 0, f"{task}: no state with a contact"


@pytest.mark.parametrize("task, body", BY_BODY)
def test_fast_rollout_within_evogym_chaos(measured, task, body):
    """Over T_ROLL steps, fast mode's divergence from evogym is within YARDSTICK times that of
    exact mode with every action moved by one ulp, or within FLOOR; and the nudges do move
    exact mode off evogym (the yardstick is measured, not empty)."""
    r = _row(measured(task), body)
    assert r["nudged_div"] > 0, f"{task} {body}: a one-ulp nudge of every action changed nothing"
    assert r["passes"], \
        f"{task} {body}: fast {r['fast_div']:.3g} voxels > bound {r['bound']:.3g} (exact with " \
        f"nudged actions {r['nudged_div']:.3g}), first over at step {r['first_step_over']}"
