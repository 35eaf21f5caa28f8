"""Bad states as evogym 2.0.0 has them: NaN and inf actions, NaN and inf positions, explosions.

What evogym does (read from its C++, then recorded here through its public API):

* `np.clip` keeps NaN, so a NaN action makes the actuated springs' target lengths NaN. In the
  first substep the springs' forces turn every point they touch NaN; the instability test of
  that substep still sees the boxes of the finite start positions. The second substep's boxes
  hold NaN, and evogym's box test (`min_a > max_b || ...` rejects) lets a NaN box overlap every
  box, so the robot's non-neighbour pair count exceeds its surface cells: "unstable". The step
  returns at once: no snapshot, `sim_time` unchanged, reward -3 + 0 progress, terminated, the
  observation of the previous step (finite). The hidden state stays NaN, so every later step
  is unstable at its first substep (-3, terminated, the same observation) until `reset()`.
* A body too small to exceed its threshold (2x2, 1x3: every non-neighbour pair counts, and
  that is still not more than its surface cells) is never unstable: the NaN shows in the
  snapshot, the observation and the reward (NaN), and the episode is not terminated.
* inf actions are clipped to 1.6 (and -inf to 0.6): nothing special.
* NaN / inf positions (`translate_object` moves an object's points and re-saves the snapshot):
  a NaN or inf robot is unstable at once (a NaN snapshot was already saved, so the reward is
  NaN - 3); a NaN package in Carrier-v0 stays NaN (no contact force reaches the robot from it;
  only the robot is tested) and its observation entries and the reward are NaN.
* An explosion without NaN: a 2x2 robot moved 10 m below the ground plane (y = 0) gains ~12
  orders of magnitude of velocity per step (1e13 -> 1e75 voxels/s over 6 steps) and is never
  flagged; a 5x5 body moved 1 m down is unstable at once.

jaxvox's exact mode reproduces all of it bit for bit (NaN patterns included, through the
explosion); fast mode the same flags and NaN patterns, values within 1e-9, except that the
explosion's values (chaotic: rounding is amplified ~1e12 times a step) only agree in size.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvox
import sim
from jaxvox.envs import gym_env
from sim import stability
from oracle import cases as C

pytestmark = pytest.mark.xdist_group("gym-env")     # shares compiled steps with test_gym_env

TOL = 1e-9          # voxels (positions), observation and reward units
VEL_TOL = 1e-6      # voxels / s
B5, B2 = np.full((5, 5), 3), np.full((2, 2), 3)


def _sine(n, T, nan_at=None, cols=slice(None)):
    a = C.sine_actions(n, T, 10.0, 0)
    if nan_at is not None:
        a[nan_at, cols] = np.nan
    return a


def _inf_actions():
    a = C.sine_actions(25, 4, 10.0, 0)
    a[1, ::2] = np.inf
    a[2, 1::2], a[2, ::2] = -np.inf, np.inf
    return a


# name -> recorder case (through: evogym keeps stepping after unstable / terminated)
CASES = {
    "nan_actions": dict(task="Walker-v0", body=B5, actions=_sine(25, 7, 3)),
    "nan_first_step": dict(task="Walker-v0", body=B5, actions=_sine(25, 2, 0)),
    "nan_one_entry": dict(task="Walker-v0", body=C.U_SHAPE, actions=_sine(16, 6, 3, 5)),
    "nan_small_body": dict(task="Walker-v0", body=B2, actions=_sine(4, 5, 2)),
    "inf_actions": dict(task="Walker-v0", body=B5, actions=_inf_actions()),
    "robot_inf_pos": dict(task="Walker-v0", body=B5, actions=_sine(25, 4),
                          translate=[(2, np.inf, 0.0, "robot")]),
    "explode_below_ground": dict(task="Walker-v0", body=B2,
                                 actions=np.r_[[1.0], np.resize([0.6, 1.6], 6)][:, None]
                                 .repeat(4, 1), translate=[(1, 0.0, -10.0, "robot")]),
    "sunk_5x5": dict(task="Walker-v0", body=B5, actions=_sine(25, 3),
                     translate=[(1, 0.0, -1.0, "robot")]),
    "carrier_nan_actions": dict(task="Carrier-v0", body=B5, actions=_sine(25, 5, 2)),
    "carrier_package_nan": dict(task="Carrier-v0", body=B5, actions=_sine(25, 5),
                                translate=[(2, np.nan, np.nan, "package")]),
}
for _c in CASES.values():
    _c["through"] = True

# what evogym does in each case (asserted on the recording, so a change would show)
EXPECT_UNSTABLE = {"nan_actions": [0, 0, 0, 1, 1, 1, 1], "nan_first_step": [1, 1],
                   "nan_one_entry": [0, 0, 0, 1, 1, 1], "nan_small_body": [0] * 5,
                   "inf_actions": [0] * 4, "robot_inf_pos": [0, 0, 1, 1],
                   "explode_below_ground": [0] * 7, "sunk_5x5": [0, 1, 1],
                   "carrier_nan_actions": [0, 0, 1, 1, 1], "carrier_package_nan": [0] * 5}


@pytest.fixture(scope="module")
def recorded(evogym):
    names = list(CASES)
    return dict(zip(names, evogym.record([CASES[n] for n in names])))


def _fns(task, mode):
    """(env, jitted reset, jitted step): the gymnasium env's cached programs, so that this file
    and tests/envs/test_gym_env.py (same xdist group) compile each (task, mode) once."""
    reset, step = gym_env._single_fns(task, mode)
    return jaxvox.make(task, mode), reset, step


def _rows(model, name):
    """Global point rows of object `name` (the robot's come first)."""
    if name == "robot":
        return np.arange(int(model.n_robot_points))
    (start, count), = [(s, c) for n, s, c in model.objects if n == name]
    return np.arange(start, start + count)


def translate(model, state: sim.State, dx, dy, name) -> sim.State:
    """evogym's `sim.translate_object(dx, dy, name)`: the object's current points move by
    (dx, dy) metres (pos_last and vel_true are left alone) and the snapshot is saved again."""
    pos = state.pos.at[_rows(model, name)].add(jnp.array([dx, dy]))
    return state.replace(pos=pos, snap_pos=pos, snap_vel=state.vel)


def run_jaxvox(case, mode):
    """The case through jaxvox's functional env: evogym's recorded quantities."""
    env, reset, step = _fns(case["task"], mode)
    params = env.params(case["body"])
    keep = np.asarray(params.model.point_mask)
    _, obs, st = reset(jax.random.PRNGKey(0), params)
    snap = lambda s: (np.asarray(s.snap_pos)[keep].T / 0.1, np.asarray(s.snap_vel)[keep].T / 0.1)
    out = {k: [] for k in ("obs", "pos", "vel", "rewards", "terminated", "unstable_flags")}

    def put(obs, s):
        p, v = snap(s.sim)
        out["obs"].append(env.unpad_obs(obs, params))
        out["pos"].append(p)
        out["vel"].append(v)

    put(obs, st)
    for k, a in enumerate(case["actions"]):
        for t, dx, dy, name in case.get("translate", []):
            if t == k:
                st = st.replace(sim=translate(params.model, st.sim, dx, dy, name))
        obs, st, r, term, bad, _ = step(st, jnp.asarray(env.pad_action(a, params)), params)
        put(obs, st)
        out["rewards"].append(float(r))
        out["terminated"].append(bool(term))
        out["unstable_flags"].append(bool(bad))
    return {k: np.asarray(v) for k, v in out.items()}


def _same_nan(a, b):
    return np.array_equal(np.isnan(a), np.isnan(b)) and np.array_equal(np.isinf(a), np.isinf(b))


def _max_diff(a, b):
    """Largest |a - b| over the entries finite in both (after checking NaN/inf agree)."""
    assert _same_nan(a, b), "NaN / inf entries differ"
    fin = np.isfinite(a)
    assert np.array_equal(a[np.isinf(a)], b[np.isinf(b)])
    return float(np.max(np.abs(a[fin] - b[fin]), initial=0.0))


def test_evogym_reacts_as_described(recorded):
    """The recordings themselves: what evogym 2.0.0 does with each bad input."""
    for name, rec in recorded.items():
        assert rec["steps"] == len(CASES[name]["actions"]), name
        np.testing.assert_array_equal(rec["unstable_flags"], EXPECT_UNSTABLE[name], err_msg=name)
    r = recorded["nan_actions"]
    assert np.array_equal(r["rewards"][3:], [-3.0] * 4) and r["terminated"][3:].all()
    assert np.all(np.isfinite(r["obs"])) and np.array_equal(r["time"], [0, 1, 2, 3, 3, 3, 3, 3])
    assert np.array_equal(r["obs"][3], r["obs"][-1])           # the snapshot did not move
    s = recorded["nan_small_body"]
    assert np.isnan(s["rewards"][2:]).all() and not s["terminated"].any()
    assert np.isnan(s["obs"][3:]).all() and np.isnan(s["pos"][3:, :, :s["n_robot_points"]]).all()
    c = recorded["carrier_package_nan"]
    names = [n for n, _ in c["objects"]]
    ends = np.cumsum([0] + [k for _, k in c["objects"]])
    pkg = slice(ends[names.index("package")], ends[names.index("package") + 1])
    nan = np.isnan(c["pos"][3:])
    assert nan[:, :, pkg].all() and nan.sum() == nan[:, :, pkg].sum()       # only the package
    assert np.isnan(c["obs"][3:]).any(axis=0).sum() == 4                    # its pos and vel
    v = np.abs(recorded["explode_below_ground"]["vel"]).max(axis=(1, 2))
    assert np.all(np.isfinite(v)) and v[-1] > 1e70 and v[2] < 1e15
    # inf actions are clipped: the same steps as 1.6 / 0.6
    i = recorded["inf_actions"]
    assert not i["terminated"].any() and np.isfinite(i["obs"]).all()


@pytest.mark.parametrize("name", list(CASES))
def test_exact_mode_is_bit_identical(recorded, name):
    rec, got = recorded[name], run_jaxvox(CASES[name], "exact")
    for k in ("unstable_flags", "terminated"):
        np.testing.assert_array_equal(got[k], rec[k], err_msg=k)
    for k in ("pos", "vel", "obs", "rewards"):          # NaN == NaN here; every bit else equal
        np.testing.assert_array_equal(got[k], rec[k], err_msg=k)


@pytest.mark.parametrize("name", list(CASES))
def test_fast_mode_matches_evogym(recorded, name):
    rec, got = recorded[name], run_jaxvox(CASES[name], "fast")
    np.testing.assert_array_equal(got["unstable_flags"], rec["unstable_flags"])
    if name == "explode_below_ground":
        # chaotic: the same explosion (never flagged), its size within a few decades; where
        # the robot lands (the +1 of com_x > 6 and terminated) is chance
        lv = lambda v: np.log10(np.abs(v).max(axis=(1, 2))[2:])         # noqa: E731
        assert np.all(np.isfinite(got["vel"])) and np.abs(lv(got["vel"]) - lv(rec["vel"])).max() < 4
        return
    np.testing.assert_array_equal(got["terminated"], rec["terminated"])
    for k in ("pos", "vel", "obs", "rewards"):
        assert _max_diff(got[k], rec[k]) <= (VEL_TOL if k == "vel" else TOL), k


def test_nan_boxes_overlap_every_box():
    """stability.unstable on hand-made positions: a NaN robot exceeds the threshold unless it
    is too small; one NaN corner makes its cell's box overlap every other; inf is not NaN."""
    f = jax.jit(stability.unstable)
    for body, want in ((B5, True), (C.U_SHAPE, True), (B2, False), (np.full((1, 3), 3), False),
                       (np.full((1, 4), 3), True)):
        model = sim.build("Walker-v0", body, (1, 1))
        n = int(model.n_robot_points)
        pos = model.pos0
        assert not bool(f(model, pos, 0))
        assert bool(f(model, pos.at[:n].set(jnp.nan), 0)) == want, body
        assert bool(f(model, pos, model.n_robot_surface + 1))          # the finite count
    model = sim.build("Walker-v0", B5, (1, 1))
    # one NaN corner: the top-left cell overlaps its 13 non-neighbour surface cells, both ways
    # 26 pairs > 16 surface cells
    assert bool(f(model, model.pos0.at[0, 0].set(jnp.nan), 0))
    assert not bool(f(model, model.pos0.at[0, 0].set(jnp.inf), 0))


def test_rollout_inputs_still_refuse_nan():
    model = sim.build("Walker-v0", B2, (1, 1))
    with pytest.raises(ValueError, match="NaN"):
        sim.pad_actions(model, np.full((3, 4), np.nan))

