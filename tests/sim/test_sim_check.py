"""`python -m sim check`: the golden files, the action codes, the comparison's verdicts on
doctored rollouts, and one real replay (fast mode on Walker-v0's goldens: the whole command,
exact mode included, is what CI runs after the suite)."""
from __future__ import annotations

import numpy as np
import pytest

from sim import check
from sim.__main__ import main
from sim.trajectory import Rollout


def test_golden_files_hold_the_promised_cases():
    goldens = check.load_golden()
    assert [g.world for g in goldens] == ["Carrier-v0", "Walker-v0"]
    walker = goldens[1]
    assert len(walker.names) == 3 and walker.unstable_step == [-1, -1, 60]
    nan_case = walker.actions[2]
    assert np.isnan(nan_case[60:]).all() and np.isfinite(nan_case[:60]).all()
    for g in goldens:
        for a, steps, P in zip(g.actions, g.steps, g.pos):
            ok = a[np.isfinite(a)]
            assert ok.min() >= 0.6 and ok.max() <= 1.6 and len(a) == 100
            assert steps[0] == 0 and P.shape[0] == len(steps) and np.isfinite(P).all()


def test_action_codes_decode_to_evogym_doubles():
    a = check.decode_actions(np.array([0, 125, 250, 255], np.uint8))
    assert a[0] == 0.6 and a[2] == 1.6 and a[1] == 0.6 + 0.5 and np.isnan(a[3])


def _as_rollout(g, i, n_points=300):
    """A rollout holding the golden snapshots of case i (NaN elsewhere)."""
    steps, pts = g.steps[i], g.points[i]
    P = np.full((steps[-1] + 1, 2, n_points), np.nan)
    V = P.copy()
    P[np.ix_(steps, [0, 1], pts)] = g.pos[i]
    V[np.ix_(steps, [0, 1], pts)] = g.vel[i]
    bad = np.zeros(steps[-1], bool)
    if g.unstable_step[i] >= 0:
        bad[g.unstable_step[i]] = True
    return Rollout(positions=P, velocities=V, unstable=bad, overflow=False)


def test_compare_tells_identical_from_different():
    g = check.load_golden()[1]
    rolls = [_as_rollout(g, i) for i in range(len(g.names))]
    assert check.compare(g, rolls) == dict(pos=0.0, vel=0.0, bad=[])
    k = g.points[0][3]
    rolls[0].positions[g.steps[0][5], 1, k] += 1e-7
    c = check.compare(g, rolls)
    assert c["pos"] == pytest.approx(1e-7, rel=1e-3) and c["vel"] == 0.0 and not c["bad"]
    # an instability evogym did not have, or none where it had one
    early = _as_rollout(g, 0)
    early.unstable[40] = True
    late = _as_rollout(g, 2)
    late.unstable[:] = False
    assert len(check.compare(g, [early, rolls[1], late])["bad"]) == 2
    # NaN where evogym is finite
    rolls = [_as_rollout(g, i) for i in range(len(g.names))]
    rolls[1].velocities[g.steps[1][2], 0, g.points[1][0]] = np.nan
    assert "NaN" in check.compare(g, rolls)["bad"][0]


def test_cli_keeps_its_rollout_use_and_adds_check(capsys):
    with pytest.raises(SystemExit) as e:
        main(["check", "--help"])
    assert e.value.code == 0 and "golden" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "--world" in capsys.readouterr().out


def test_fast_replay_of_walker_goldens_is_within_the_check_limit():
    # the replay path itself (it once named programs `sim.trajectory` no longer had, which
    # only `python -m sim check` in CI, after the suite, could show)
    g = check.load_golden()[1]
    c = check.compare(g, check.replay(g, "fast"))
    assert c["bad"] == [] and 0.0 <= c["pos"] <= check.FAST_LIMIT
