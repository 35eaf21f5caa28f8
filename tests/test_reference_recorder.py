"""Tests of the evogym 2.0.0 reference recorder (oracle/)."""
import random
import subprocess
import threading
import time

import numpy as np
import pytest

from oracle import cases as C
from oracle import evogym_venv, recorder

WALKER_BODY = np.array([
    [3, 3, 3, 3, 3],
    [4, 2, 3, 1, 4],
    [4, 3, 0, 3, 4],
    [3, 3, 0, 3, 3],
    [4, 4, 0, 4, 4],
])


def walker_case(T=20, seed=7):
    return dict(task="Walker-v0", body=WALKER_BODY,
                actions=C.random_actions(C.n_actuators(WALKER_BODY), T, seed))


def is_connected(body):
    body = np.asarray(body)
    cells = {tuple(c) for c in np.argwhere(body != 0)}
    if not cells:
        return False
    todo, seen = [next(iter(cells))], set()
    while todo:
        c = todo.pop()
        if c in seen:
            continue
        seen.add(c)
        for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (c[0] + d[0], c[1] + d[1])
            if n in cells and n not in seen:
                todo.append(n)
    return seen == cells


def full_connectivity(body):
    r, c = body.shape
    out = []
    for i in range(r * c):
        x, y = i % c, i // c
        if body[y, x] == 0:
            continue
        if x + 1 < c and body[y, x + 1] != 0:
            out.append([i, i + 1])
        if y + 1 < r and body[y + 1, x] != 0:
            out.append([i, i + c])
    return np.array(out).T


def bidirectional_goals(rng):
    """BiWalk.set_random_goals(20, 50, 100) with the given `random.Random` (docs/tasks.md)."""
    cur, dist, goals = 35, 0, []
    while dist < 100:
        nx = rng.randrange(20, 50)
        dist += abs(cur - nx)
        cur = nx
        goals.append(nx)
    return goals


# --- the venv -----------------------------------------------------------------------------------

def test_venv_works(evogym):
    assert evogym.python.exists()
    assert (evogym.python.parent.parent / evogym_venv.MARKER_NAME).exists()
    out = subprocess.run(
        [str(evogym.python), "-c",
         "import sys, importlib.metadata as m, numpy; import evogym; "
         "print(sys.version_info[:2], m.version('evogym'), numpy.__version__)"],
        capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("(3, 10) 2.0.0 1."), out.stdout
    assert evogym_venv.ensure_venv() == evogym.python  # fast path, same answer


def test_no_python310_gives_clear_error(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXVOX_PY310", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))        # no pyenv, no python3.10
    monkeypatch.setenv("PYENV_ROOT", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(RuntimeError, match="No Python 3.10 interpreter found"):
        evogym_venv.find_python310()


def test_wrong_py310_env_var_gives_clear_error(monkeypatch):
    import sys
    monkeypatch.setenv("JAXVOX_PY310", sys.executable)  # the main Python is not 3.10
    with pytest.raises(RuntimeError, match="JAXVOX_PY310"):
        evogym_venv.find_python310()


def test_venv_build_is_locked_and_marked(monkeypatch, tmp_path):
    """Parallel callers build once; a venv without the marker is (re)built."""
    venv = tmp_path / "venv"
    monkeypatch.setenv("JAXVOX_EVOGYM_VENV", str(venv))
    calls = []

    def fake_build(v):
        calls.append(v)
        time.sleep(0.3)  # long enough for the other threads to queue on the lock
        (v / "bin").mkdir(parents=True)
        (v / "bin" / "python").write_text("")
        (v / evogym_venv.MARKER_NAME).write_text(evogym_venv.MARKER_CONTENT)

    monkeypatch.setattr(evogym_venv, "_build", fake_build)
    results = []
    threads = [threading.Thread(target=lambda: results.append(evogym_venv.ensure_venv()))
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [venv]
    assert results == [venv / "bin" / "python"] * 4
    # a half-built venv (no marker) is not accepted
    (venv / evogym_venv.MARKER_NAME).unlink()
    assert not evogym_venv._is_complete(venv)
    ok, _ = evogym_venv._verify(venv / "bin" / "python")
    assert not ok


# --- rollouts -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def walker_runs(evogym, tmp_path_factory):
    """Walker-v0 recorded twice in one process (cases 0, 1) and once in another (fresh cache)."""
    a = evogym.record([walker_case(), walker_case()], cache_dir=tmp_path_factory.mktemp("c1"))
    b = evogym.record([walker_case()], cache_dir=tmp_path_factory.mktemp("c2"))
    return a[0], a[1], b[0]


def test_walker_shapes(walker_runs):
    r = walker_runs[0]
    n_act = C.n_actuators(WALKER_BODY)
    n = r["n_points"]
    assert r["steps"] == 20 and not r["unstable"]
    assert r["pos"].shape == (21, 2, n) and r["vel"].shape == (21, 2, n)
    assert r["pos"].dtype == np.float64
    assert n == r["n_robot_points"] + 202  # ground: 202 pinned points (docs/physics.md §2.7)
    assert [o[0] for o in r["objects"]] == ["robot", "ground"]
    assert r["robot_pos"] == [1, 1]
    assert r["n_act"] == n_act and r["actuator_indices"].shape == (n_act,)
    np.testing.assert_array_equal(r["time"], np.arange(21))
    assert r["obs"].shape == (21, 2 + 2 * r["n_robot_points"])
    assert r["rewards"].shape == (20,) and r["terminated"].shape == (20,)
    assert not r["unstable_flags"].any() and not r["terminated"].any()


def test_walker_initial_state_and_obs_alignment(walker_runs):
    r = walker_runs[0]
    nr = r["n_robot_points"]
    p0 = r["pos"][0]
    # points start on the integer grid (voxel units), robot inside its 5x5 box at (1, 1)
    np.testing.assert_allclose(p0, np.round(p0), atol=1e-12)
    q = np.round(p0[:, :nr])  # (1e-15 off: metres / 0.1 is not exact)
    assert q[0].min() == 1 and q[0].max() == 6 and q[1].min() == 1 and q[1].max() == 6
    assert np.all(r["vel"][0] == 0)
    # the ground never moves
    assert np.all(r["pos"][:, :, nr:] == p0[None, :, nr:])
    # obs rel_pos is (P - mean P) * 0.1 of the same snapshot as `pos` (docs/physics.md §5)
    for t in (0, 10, 20):
        P = r["pos"][t, :, :nr]
        rel = (P - P.mean(axis=1, keepdims=True)) * 0.1
        np.testing.assert_allclose(r["obs"][t, 2:], np.concatenate([rel[0], rel[1]]),
                                   rtol=0, atol=1e-12)
    # Walker reward = delta com_x (metres)
    com = r["pos"][:, 0, :nr].mean(axis=1) * 0.1
    np.testing.assert_allclose(r["rewards"], np.diff(com), rtol=0, atol=1e-12)
    assert np.abs(r["pos"][-1] - p0).max() > 1e-3  # it did move


def test_recording_is_deterministic(walker_runs):
    a, b, c = walker_runs
    for k in ("pos", "vel", "obs", "rewards", "time", "actuator_indices"):
        np.testing.assert_array_equal(a[k], b[k])  # same process
        np.testing.assert_array_equal(a[k], c[k])  # another process


def test_cache_returns_identical_arrays(evogym, tmp_path, monkeypatch):
    first = evogym.record([walker_case(T=5, seed=3)], cache_dir=tmp_path)
    assert len(list(tmp_path.glob("rollout-*.npz"))) == 1

    def no_subprocess(*a, **k):
        raise AssertionError("cache miss: the recorder ran again")

    monkeypatch.setattr(recorder.subprocess, "run", no_subprocess)
    again = recorder.record([walker_case(T=5, seed=3)], cache_dir=tmp_path, python="/nonexistent")
    assert again[0].keys() == first[0].keys()
    for k, v in first[0].items():
        if isinstance(v, np.ndarray):
            assert v.dtype == again[0][k].dtype
            np.testing.assert_array_equal(v, again[0][k])
        else:
            assert v == again[0][k]
    # a different request is a different key
    with pytest.raises(AssertionError, match="cache miss"):
        recorder.record([walker_case(T=5, seed=4)], cache_dir=tmp_path, python="/nonexistent")


def test_recorder_failure_shows_stderr(evogym, tmp_path):
    bad = dict(task="NoSuchTask-v9", body=WALKER_BODY, actions=np.ones((1, C.n_actuators(WALKER_BODY))))
    with pytest.raises(RuntimeError, match="NoSuchTask"):
        evogym.record([bad], cache_dir=tmp_path)


def test_sample_bodies(evogym, tmp_path):
    seeds = [0, 1, 2, 3, 4, 5]
    a = evogym.sample_bodies(seeds, cache_dir=tmp_path / "a", with_connections=True)
    b = evogym.sample_bodies(seeds, cache_dir=tmp_path / "b")
    assert len(a) == len(b) == len(seeds)
    for (body, conns), body2 in zip(a, b):
        assert body.shape == (5, 5) and body.dtype == np.int64
        np.testing.assert_array_equal(body, body2)
        assert set(np.unique(body)) <= {0, 1, 2, 3, 4}
        assert C.n_actuators(body) >= 1
        assert is_connected(body)
        np.testing.assert_array_equal(conns, full_connectivity(body))
    assert len({bb.tobytes() for bb in b}) == len(seeds)


def test_tasks_edge_bodies_and_goals(evogym):
    """Every paper task and every edge body records; BiWalk goals follow the seeded `random`."""
    body = C.ALL_H_ACT
    todo = [dict(task=t, body=body, actions=C.sine_actions(25, 3, 40, 0), seed=11)
            for t in C.PAPER_TASKS]
    todo += [dict(task="Walker-v0", body=b, actions=C.random_actions(C.n_actuators(b), 3, 1))
             for b in C.EDGE_BODIES.values()]
    res = evogym.record(todo)
    for t, r in zip(C.PAPER_TASKS, res):
        assert r["task"] == t and r["steps"] == 3 and not r["unstable"]
        assert tuple(r["robot_pos"]) == C.ROBOT_START[t]
        assert r["n_robot_points"] == 36
        assert r["objects"][0] == ["robot", 36]
    biwalk = res[C.PAPER_TASKS.index("BidirectionalWalker-v0")]
    rng = random.Random(11)
    assert biwalk["goals_init"] == bidirectional_goals(rng)  # drawn in __init__
    assert biwalk["goals"] == bidirectional_goals(rng)       # drawn again in reset()
    assert biwalk["obs"][0, -2] == pytest.approx(biwalk["goals"][0] * 0.1)
    sizes = {"Walker-v0": 238, "BridgeWalker-v0": 356, "BidirectionalWalker-v0": 178,
             "ObstacleTraverser-v1": 326, "Carrier-v0": 250, "Carrier-v1": 183, "Pusher-v0": 250}
    for t, r in zip(C.PAPER_TASKS, res):
        assert r["n_points"] == sizes[t]  # docs/physics.md §2.7
    for (name, b), r in zip(C.EDGE_BODIES.items(), res[len(C.PAPER_TASKS):]):
        assert r["steps"] == 3, name
        assert r["n_act"] == C.n_actuators(b), name


def test_corner_touch_duplicates_a_point(evogym):
    b = C.CORNER_TOUCH
    (r,) = evogym.record([dict(task="Walker-v0", body=b, actions=np.ones((0, C.n_actuators(b))))])
    nr = r["n_robot_points"]
    p = r["pos"][0, :, :nr].T
    same = [(i, j) for i in range(nr) for j in range(i + 1, nr) if np.all(p[i] == p[j])]
    assert len(same) == 1, same
    np.testing.assert_allclose(p[same[0][0]], C.corner_touch_point("Walker-v0"), atol=1e-12)
    # 8 cells: 4 corners per cell, shared along 4-neighbour chains, plus the duplicate
    assert nr == 16


# --- instability ---------------------------------------------------------------------------------

def _check_unstable(r, k):
    assert r["unstable"] and r["unstable_step"] == k
    assert r["steps"] == k + 1
    assert r["unstable_flags"][-1] and not r["unstable_flags"][:-1].any()
    assert r["time"][-1] == r["time"][-2] == k  # the snapshot did not advance
    np.testing.assert_array_equal(r["pos"][-1], r["pos"][-2])


def test_unstable_case_is_unstable_in_evogym(evogym):
    case = C.UNSTABLE_CASE
    acts = C.unstable_case_actions()
    assert acts.shape == (300, C.n_actuators(case["body"]))
    k = case["unstable_step"]
    task_r, sim_r = evogym.record([
        dict(task=case["task"], body=case["body"], actions=acts),
        dict(task=case["task"], body=case["body"], actions=acts, task_level=False),
    ])
    for r in (task_r, sim_r):
        _check_unstable(r, k)
    assert task_r["terminated"][-1] and not task_r["terminated"][:-1].any()
    assert task_r["rewards"][-1] == -3.0
    np.testing.assert_array_equal(task_r["obs"][-1], task_r["obs"][-2])
    np.testing.assert_array_equal(task_r["pos"], sim_r["pos"])  # same physics either way


def test_all_unstable_cases(evogym):
    todo = list(C.UNSTABLE_CASES.values())
    res = evogym.record([dict(task=c["task"], body=c["body"], actions=C.unstable_case_actions(c))
                         for c in todo])
    for c, r in zip(todo, res):
        _check_unstable(r, c["unstable_step"])
        assert r["terminated"][-1] and r["rewards"][-1] < -2.0, c["task"]
