"""The gymnasium front ends (jaxvox.envs.gym_env, jaxvox.envs.draw) against evogym 2.0.0's own envs.

* `import jaxvox` registers `jaxvox/<Task>`; spaces and `max_episode_steps` equal those of
  evogym's `gym.make(task, body=...)` (read from the real evogym in its side venv).
* Whole episodes through `gymnasium.make` (fast mode, actions partly outside [0.6, 1.6] so that
  evogym's clipping matters): observations and rewards within 1e-9 of evogym's, identical
  terminated / truncated; gymnasium's time limit with a short override.
* Step/reset compiled once per task (a new body does not retrace); seeds drive the key.
* Rendering (rgb_array): image shape, dtype, the voxel colours.
* `JaxvoxVectorEnv`: equal to gymnasium's `SyncVectorEnv` of single envs, autoreset included.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import jaxvox
from jaxvox.envs import gym_env
from jaxvox.envs import draw as render
from oracle import cases as C

pytestmark = [pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning"),
              # one worker: its tests (and tests/sim/test_bad_states.py) share compiled steps
              pytest.mark.xdist_group("gym-env")]

T_STEPS = 60
TOL = 1e-9
RECORD_TASKS = ("Walker-v0", "Carrier-v0")
# every voxel type, 25 actuator-free / actuator voxels mixed: H and V actuators both present
MIXED = np.array([[3, 4, 3, 4, 3],
                  [4, 1, 2, 1, 4],
                  [3, 2, 3, 2, 3],
                  [4, 1, 2, 1, 4],
                  [3, 4, 0, 4, 3]], dtype=np.int64)
# 25 actuators like C.ALL_H_ACT (the same spaces), in another arrangement
CHECKER = np.where((np.arange(25).reshape(5, 5) % 2) == 0, 3, 4).astype(np.int64)

_EVOGYM_SPACES = r"""
import json, sys, warnings
warnings.filterwarnings("ignore")
import numpy as np, gymnasium as gym, evogym.envs
req = json.loads(sys.stdin.read())
out = {}
for task in req["tasks"]:
    env = gym.make(task, body=np.asarray(req["body"], dtype=float), disable_env_checker=True)
    o, a = env.observation_space, env.action_space
    box = lambda s: dict(shape=list(s.shape), dtype=str(s.dtype), low=sorted(set(s.low.tolist())),
                         high=sorted(set(s.high.tolist())))
    out[task] = dict(obs=box(o), act=box(a), max_episode_steps=env.spec.max_episode_steps)
    env.close()
print(json.dumps(out))
"""


def _box(s):
    return dict(shape=list(s.shape), dtype=str(s.dtype), low=sorted(set(s.low.tolist())),
                high=sorted(set(s.high.tolist())))


def _actions(n_act, T, seed):
    """Uniform in [0.4, 1.8]: about a third of the entries are clipped by the env."""
    return np.random.default_rng(seed).uniform(0.4, 1.8, size=(T, n_act))


@pytest.fixture(scope="module")
def recorded(evogym):
    body = evogym.sample_bodies([1])[0]
    cases = [dict(task=t, body=body, actions=_actions(C.n_actuators(body), T_STEPS, k))
             for k, t in enumerate(RECORD_TASKS)]
    return {c["task"]: (c, r) for c, r in zip(cases, evogym.record(cases))}


def _run(env, actions, seed=0):
    obs, _ = env.reset(seed=seed)
    out = dict(obs=[obs], rew=[], term=[], trunc=[])
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        for k, v in zip(("obs", "rew", "term", "trunc"), (obs, r, term, trunc)):
            out[k].append(v)
        if term or trunc:
            break
    return {k: np.asarray(v) for k, v in out.items()}


# --- registration and spaces --------------------------------------------------------------------

def test_ids_spaces_and_limits_match_evogym(evogym):
    body = C.U_SHAPE
    env_vars = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run([str(evogym.python), "-c", _EVOGYM_SPACES], capture_output=True,
                          text=True, timeout=300, env=dict(env_vars, PYTHONNOUSERSITE="1"),
                          # Traverser-v0 last: evogym 2.0.0 passes an uninitialised connection
                          # array for its 1x1 block, which can crash the next env built
                          input=json.dumps(dict(tasks=sorted(jaxvox.TASK_NAMES,
                                                             key=lambda t: t == "Traverser-v0"),
                                                body=body.tolist())))
    assert proc.returncode == 0, proc.stderr[-3000:]
    ref = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(ref) == set(jaxvox.TASK_NAMES) and len(ref) == 32
    for task in jaxvox.TASK_NAMES:
        env_id = "jaxvox/" + task
        assert env_id in gymnasium.registry
        env = gymnasium.make(env_id, body=body, connections=None, render_mode=None)
        assert env.spec.max_episode_steps == ref[task]["max_episode_steps"]
        assert _box(env.observation_space) == ref[task]["obs"], task
        assert _box(env.action_space) == ref[task]["act"], task
        assert env.action_space.shape == (C.n_actuators(body),)
        env.close()
    assert ref["Walker-v0"]["obs"]["low"] == [-100.0] and ref["Walker-v0"]["act"]["low"] == [0.6]
    assert ref["ObstacleTraverser-v1"]["max_episode_steps"] == 1000


# --- episodes against evogym ----------------------------------------------------------------------

@pytest.mark.parametrize("task", RECORD_TASKS)
def test_episodes_match_evogym(recorded, task):
    case, res = recorded[task]
    acts = case["actions"]
    assert ((acts < 0.6) | (acts > 1.6)).mean() > 0.2        # evogym's clipping is exercised
    env = gymnasium.make("jaxvox/" + task, body=case["body"])
    out = _run(env, acts)
    assert res["steps"] == T_STEPS and len(out["rew"]) == T_STEPS
    assert out["obs"].shape == res["obs"].shape
    assert np.max(np.abs(out["obs"] - res["obs"])) <= TOL
    assert np.max(np.abs(out["rew"] - res["rewards"])) <= TOL
    assert np.array_equal(out["term"], res["terminated"])
    assert np.array_equal(out["trunc"], res["truncated"])
    assert np.abs(res["rewards"]).max() > 0
    assert all(env.observation_space.contains(o) for o in out["obs"])


def test_time_limit_override_truncates(recorded):
    case, res = recorded["Walker-v0"]
    env = gymnasium.make("jaxvox/Walker-v0", body=case["body"], max_episode_steps=5)
    assert env.spec.max_episode_steps == 5
    out = _run(env, case["actions"])
    assert out["trunc"].tolist() == [False] * 4 + [True]
    assert not out["term"].any()
    assert np.max(np.abs(out["obs"] - res["obs"][:6])) <= TOL     # evogym's first 5 steps
    obs, _ = env.reset()                                           # a new episode
    assert np.max(np.abs(obs - res["obs"][0])) <= TOL
    _, _, _, trunc, _ = env.step(case["actions"][0])
    assert not trunc


def test_new_body_does_not_recompile():
    counts = gym_env.TRACE_COUNTS
    key = ("Walker-v0", "fast", "step")
    before = counts[key]
    for b in (C.ALL_H_ACT, C.ONE_ROW, C.U_SHAPE):
        env = gymnasium.make("jaxvox/Walker-v0", body=b)
        env.reset(seed=0)
        env.step(np.ones(C.n_actuators(b)))
    assert counts[key] - before <= 1 and counts[key] >= 1          # at most the first compile
    assert counts[("Walker-v0", "fast", "reset")] == 1


def test_seed_drives_bidirectional_goals():
    env = gymnasium.make("jaxvox/BidirectionalWalker-v0", body=C.ALL_H_ACT)
    u = env.unwrapped

    def goals():
        t = u.state.task
        return np.asarray(t.goals)[:int(t.n_goals)].tolist()
    o1, _ = env.reset(seed=3)
    g1 = goals()
    g1b = (env.reset(), goals())[1]                # next reset: the key stream goes on
    o2, _ = env.reset(seed=3)
    assert goals() == g1 and np.array_equal(o1, o2)
    assert g1b != g1
    env.reset(seed=4)
    assert goals() != g1
    assert all(20 <= g < 50 for g in g1)


# --- rendering -------------------------------------------------------------------------------------

def test_render_rgb_array():
    env = gymnasium.make("jaxvox/Walker-v0", body=MIXED, render_mode="rgb_array")
    env.reset(seed=0)
    img0 = env.render()
    assert isinstance(img0, np.ndarray) and img0.shape == (256, 512, 3)
    assert img0.dtype == np.uint8
    colours = {tuple(c) for c in img0.reshape(-1, 3)}
    for code in (1, 2, 3, 4, 5):                  # rigid, soft, H act, V act, fixed terrain
        assert render.COLORS[code] in colours, code
    h_act = np.all(img0 == render.COLORS[3], axis=-1)
    # 8 H actuator voxels of 16 x 16 pixels (the camera: 3.2 m over 512 px), outlines aside
    assert 8 * 12 * 12 <= h_act.sum() <= 8 * 17 * 17
    for _ in range(15):
        env.step(np.full(C.n_actuators(MIXED), 1.6))
    img1 = env.render()
    assert not np.array_equal(img0, img1)          # the voxels moved
    plain = gymnasium.make("jaxvox/Walker-v0", body=MIXED)
    plain.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert plain.render() is None


def test_import_is_lazy():
    code = ("import sys, jaxvox, gymnasium; assert 'jaxvox/Pusher-v0' in gymnasium.registry; "
            "bad = [m for m in ('matplotlib', 'PIL', 'jaxvox.viz', 'jaxvox.rl') "
            "if m in sys.modules]; assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 0, proc.stderr[-2000:]


# --- the vector env -------------------------------------------------------------------------------

def test_vector_env_equals_sync_vector_env():
    bodies, T, limit = [C.ALL_H_ACT, CHECKER], 11, 4
    acts = _actions(25, T * 2, 7).reshape(T, 2, 25)
    venv = gymnasium.make_vec("jaxvox/Walker-v0", num_envs=2, bodies=bodies,
                              max_episode_steps=limit, vectorization_mode="vector_entry_point")
    assert isinstance(venv, gym_env.JaxvoxVectorEnv)
    sync = SyncVectorEnv([lambda b=b: gymnasium.make("jaxvox/Walker-v0", body=b,
                                                     max_episode_steps=limit) for b in bodies])
    assert venv.single_observation_space == sync.single_observation_space
    assert venv.observation_space.shape == (2, 74) and venv.action_space.shape == (2, 25)
    o_v, _ = venv.reset(seed=5)
    o_s, _ = sync.reset(seed=5)
    assert np.max(np.abs(o_v - o_s)) <= 1e-12
    trunc_seen = []
    for t in range(T):
        ov, rv, tv, uv, _ = venv.step(acts[t])
        os_, rs, ts, us, _ = sync.step(acts[t])
        assert np.max(np.abs(ov - os_)) <= TOL, t
        assert np.max(np.abs(rv - rs)) <= TOL, t
        assert np.array_equal(tv, ts) and np.array_equal(uv, us), t
        trunc_seen.append(bool(uv.all()))
    assert trunc_seen == [False, False, False, True, False] * 2 + [False]
    assert not np.allclose(ov[0], ov[1])           # two different bodies


def test_vector_env_padded_bodies_match_single_envs():
    bodies = [C.ONE_ROW, MIXED]                     # 2 envs: the compiled batch of the test above
    venv = gym_env.JaxvoxVectorEnv("Walker-v0", bodies=bodies, padded=True)
    with pytest.raises(ValueError):
        gym_env.JaxvoxVectorEnv("Walker-v0", bodies=bodies)
    assert venv.observation_space.shape == (2, venv.functional.obs_size)
    T = 6
    acts = _actions(25, T * 2, 11).reshape(T, 2, 25)
    obs, _ = venv.reset(seed=0)
    seq = [obs]
    for t in range(T):
        seq.append(venv.step(acts[t])[0])
    seq = np.stack(seq)                             # (T+1, 3, obs_size)
    for i, b in enumerate(bodies):
        n = C.n_actuators(b)
        single = _run(gymnasium.make("jaxvox/Walker-v0", body=b), acts[:, i, :n])
        mine = seq[:, i][:, venv.obs_mask[i]]
        assert mine.shape == single["obs"].shape
        assert np.max(np.abs(mine - single["obs"])) <= TOL
        assert np.all(seq[:, i][:, ~venv.obs_mask[i]] == 0)
    # copies of one body through make_vec: all rows equal under equal actions
    copies = gymnasium.make_vec("jaxvox/Walker-v0", num_envs=2, body=C.ONE_ROW,
                                vectorization_mode="vector_entry_point")
    copies.reset(seed=0)
    o = copies.step(np.tile(acts[0, 0, :5], (2, 1)))[0]
    assert o.shape == (2, 2 + 2 * 12) and np.array_equal(o[0], o[1])
    assert np.max(np.abs(o[0] - seq[1, 0][venv.obs_mask[0]])) <= TOL
    assert copies.unwrapped.max_episode_steps == 500


def test_vector_env_same_step_autoreset():
    venv = gym_env.JaxvoxVectorEnv("Walker-v0", body=C.ALL_H_ACT, num_envs=2,
                                   max_episode_steps=3, autoreset_mode=AutoresetMode.SAME_STEP)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    acts = _actions(25, 8, 3).reshape(4, 2, 25)
    o0, _ = venv.reset(seed=0)
    single = _run(gymnasium.make("jaxvox/Walker-v0", body=C.ALL_H_ACT, max_episode_steps=3),
                  acts[:, 0])
    for t in range(3):
        obs, rew, term, trunc, info = venv.step(acts[t])
        assert abs(rew[0] - single["rew"][t]) <= TOL
    assert trunc.all() and "final_obs" in info and info["_final_obs"].all()
    assert np.max(np.abs(info["final_obs"][0] - single["obs"][3])) <= TOL
    assert np.max(np.abs(obs - o0)) <= 1e-12        # reset in the same step
    obs, rew, term, trunc, info = venv.step(acts[3])
    assert not trunc.any() and "final_obs" not in info


# --- a NaN action (evogym: unstable, -3, terminated, the previous observation) --------------------

NAN_AT, NAN_T = 3, 6


@pytest.fixture(scope="module")
def nan_recorded(evogym):
    """evogym through a NaN action at step NAN_AT (stepping on after it) and the same actions
    without it, on the 25-actuator body of the vector tests."""
    clean = C.sine_actions(25, NAN_T, 10.0, 0)
    nan = clean.copy()
    nan[NAN_AT] = np.nan
    cases = [dict(task="Walker-v0", body=C.ALL_H_ACT, actions=a, through=True)
             for a in (nan, clean)]
    return (nan, clean), evogym.record(cases)


def test_nan_action_matches_evogym(nan_recorded):
    (acts, _), (rec, _) = nan_recorded
    assert rec["unstable_flags"][NAN_AT:].all() and not rec["unstable_flags"][:NAN_AT].any()
    env = gymnasium.make("jaxvox/Walker-v0", body=C.ALL_H_ACT)
    obs, _ = env.reset(seed=0)
    got = dict(obs=[obs], rew=[], term=[], bad=[])
    for a in acts:                        # on past the termination, as evogym allows
        obs, r, term, trunc, info = env.step(a)
        for k, v in zip(("obs", "rew", "term", "bad"), (obs, r, term, info["unstable"])):
            got[k].append(v)
    got = {k: np.asarray(v) for k, v in got.items()}
    assert np.all(np.isfinite(got["obs"]))
    assert np.max(np.abs(got["obs"] - rec["obs"])) <= TOL
    assert np.max(np.abs(got["rew"] - rec["rewards"])) <= TOL
    assert np.array_equal(got["term"], rec["terminated"])
    assert np.array_equal(got["bad"], rec["unstable_flags"])
    np.testing.assert_array_equal(got["rew"][NAN_AT:], -3.0)


def test_vector_env_nan_action_matches_evogym(nan_recorded):
    """Env 0 gets the NaN action, env 1 not: env 0 is evogym's unstable step, then reset by
    NEXT_STEP autoreset (evogym's reset observation, reward 0); env 1 never notices."""
    (nan, clean), (rec_nan, rec_clean) = nan_recorded
    venv = gym_env.JaxvoxVectorEnv("Walker-v0", bodies=[C.ALL_H_ACT, C.ALL_H_ACT])
    obs, _ = venv.reset(seed=0)
    assert np.max(np.abs(obs - rec_clean["obs"][0])) <= TOL
    for t in range(NAN_AT + 2):
        obs, rew, term, trunc, info = venv.step(np.stack([nan[t], clean[t]]))
        assert np.max(np.abs(obs[1] - rec_clean["obs"][t + 1])) <= TOL, t
        assert abs(rew[1] - rec_clean["rewards"][t]) <= TOL and not term[1], t
        if t <= NAN_AT:
            assert np.max(np.abs(obs[0] - rec_nan["obs"][t + 1])) <= TOL, t
            assert rew[0] == pytest.approx(rec_nan["rewards"][t], abs=TOL), t
            assert term[0] == rec_nan["terminated"][t] and info["unstable"][0] == (t == NAN_AT)
        else:                                                      # the autoreset step
            assert np.max(np.abs(obs[0] - rec_nan["obs"][0])) <= TOL
            assert rew[0] == 0.0 and not term[0] and not info["unstable"][0]
