"""Record rollouts of the real evogym 2.0.0 simulator (run INSIDE the evogym Python 3.10 venv).

    python record_evogym.py IN.npz OUT.npz

The main project never imports evogym; ``oracle/recorder.py`` writes IN.npz, runs this
script in the venv made by ``oracle/evogym_venv.py`` and reads OUT.npz. Both files are
plain ``np.savez`` archives readable with ``allow_pickle=False``.

Request (IN.npz)
----------------
* ``request``: a 0-d string array holding JSON, either
  - ``{"type": "rollout", "cases": [CASE, ...]}`` with
    ``CASE = {"task": "Walker-v0", "task_level": true, "seed": 0, "has_connections": false}``,
    plus the arrays ``case{i}_body`` (h, w) int (row 0 = top, evogym's robot-matrix layout),
    ``case{i}_actions`` (T, n_act) float64 and, when ``has_connections``,
    ``case{i}_connections`` (2, k) int; or
  - ``{"type": "sample", "seeds": [0, 1, ...], "shape": [5, 5]}``.

Rollout semantics
-----------------
For every case: Python ``random`` and ``numpy.random`` are seeded with ``seed`` (only
BidirectionalWalker-v0 uses them: its goals are drawn from ``random`` in ``__init__`` and again in
``reset()``), then ``env = gym.make(task, body=..., connections=..., disable_env_checker=True)``
(so the gymnasium ``TimeLimit`` wrapper is present) and ``env.reset()``.

* ``task_level`` true: each step is ``env.step(actions[t])`` (the task clips actions to
  [0.6, 1.6]); observations, rewards and termination flags are recorded.
* ``task_level`` false: the same world, but each step is ``sim.set_action("robot", actions[t])``
  then ``sim.step()`` on ``env.unwrapped.sim`` directly (no clipping, no task logic).

``EvoSim.step`` is wrapped on the instance to record its return value (True = unstable, §3.8 of
the physics spec). A rollout stops after the first unstable step, or (task level) after the first
step with ``terminated`` or ``truncated``; ``steps`` says how many env steps were done. With
``"through": true`` in the case it runs all its actions instead (``unstable_step`` etc. are then
the first such steps). ``"translate": [[t, dx, dy, name], ...]`` calls
``sim.translate_object(dx, dy, name)`` just before env step t (it moves the object's current
points by (dx, dy) metres and re-saves the snapshot at the current time, docs/physics.md §3.6); the recorded
``pos``/``vel``/``obs`` entry before step t is the one from before the move.

Result (OUT.npz)
----------------
* ``result``: JSON ``{"type": ..., "evogym_version": "2.0.0", "cases": [META, ...]}`` where META has
  ``task, task_level, seed, steps, unstable, unstable_step (-1 if none), terminated_step (-1),
  truncated_step (-1), robot_pos [x, y] (grid cell of the robot's bottom-left corner),
  objects [[name, n_points], ...] in simulator load order, n_points, n_robot_points, n_act,
  goals_init / goals (BidirectionalWalker-v0: goal x's drawn in __init__ / in reset; else null)``.
* per case i, arrays ``case{i}_NAME``:
  - ``pos``, ``vel``: (steps+1, 2, n_points) float64, ``sim.pos_at_time(sim.get_time())`` /
    ``vel_at_time`` in voxel units (metres / 0.1), after reset and after each step. After an
    unstable step the snapshot does not advance, so the last entry repeats the previous one;
  - ``time``: (steps+1,) int, ``sim.get_time()`` at the same moments;
  - ``unstable_flags``: (steps,) bool, what ``sim.step()`` returned;
  - ``actuator_indices``: (n_act,) int, ``sim.get_actuator_indices("robot")``;
  - task level only: ``obs`` (steps+1, obs_dim) float64 (reset observation first), ``rewards``
    (steps,), ``terminated`` (steps,) bool, ``truncated`` (steps,) bool; for
    BidirectionalWalker-v0 also ``goal_index`` (steps+1,) int (``env.unwrapped.current_goal``).
* for a sample request: ``bodies`` (n, h, w) int64 from ``evogym.sample_robot(shape)`` after
  ``random.seed(s); np.random.seed(s)`` for each seed s, and ``connections{i}`` (2, k) int64.
"""
import json
import random
import sys
import warnings

import numpy as np

warnings.filterwarnings("ignore")

import gymnasium as gym  # noqa: E402
import evogym  # noqa: E402
import evogym.envs  # noqa: E402,F401  (registers the tasks)
from evogym import sample_robot  # noqa: E402


def _load_order(world):
    """Object names in EvoSim load order: actuated objects first, then by name (docs/physics.md §2.2)."""
    def has_act(obj):
        return bool(np.any((obj.grid == 3) | (obj.grid == 4)))
    return [name for _, name in sorted((0 if has_act(o) else 1, name)
                                       for name, o in world.objects.items())]


def _goal_xs(env):
    goals = getattr(env.unwrapped, "goals", None)
    if goals is None:
        return None
    return [int(g.x_goal) for g in goals]


def record_case(i, meta, arrays):
    task = meta["task"]
    task_level = bool(meta.get("task_level", True))
    seed = int(meta.get("seed", 0) or 0)
    body = np.asarray(arrays[f"case{i}_body"]).astype(np.float64)
    conns = arrays.get(f"case{i}_connections") if meta.get("has_connections") else None
    if conns is not None:
        conns = np.asarray(conns).astype(np.int64)
    actions = np.asarray(arrays[f"case{i}_actions"], dtype=np.float64)

    random.seed(seed)
    np.random.seed(seed)
    env = gym.make(task, body=body, connections=conns, disable_env_checker=True)
    goals_init = _goal_xs(env)
    obs0, _ = env.reset()
    u = env.unwrapped
    sim = u.sim
    goals = _goal_xs(env)

    flags = []
    orig_step = sim.step

    def step_and_record():
        unstable = orig_step()
        flags.append(bool(unstable))
        return unstable

    sim.step = step_and_record  # EvoGymBase.step calls self._sim.step()

    n_act = int(sim.get_dim_action_space("robot"))
    if actions.ndim != 2 or actions.shape[1] != n_act:
        raise ValueError(f"case {i} ({task}): actions must be (T, {n_act}), got {actions.shape}")

    def snap():
        t = sim.get_time()
        return t, np.array(sim.pos_at_time(t), dtype=np.float64), \
            np.array(sim.vel_at_time(t), dtype=np.float64)

    t, p, v = snap()
    times, pos, vel = [t], [p], [v]
    obs, rewards, terms, truncs = [np.asarray(obs0, dtype=np.float64)], [], [], []
    goal_index = [int(getattr(u, "current_goal", 0))]
    unstable_step = terminated_step = truncated_step = -1
    through = bool(meta.get("through", False))
    moves = meta.get("translate") or []
    steps = 0
    for k in range(actions.shape[0]):
        for t, dx, dy, name in moves:
            if int(t) == k:
                sim.translate_object(float(dx), float(dy), str(name))
        a = actions[k].copy()
        if task_level:
            o, r, term, trunc, _ = env.step(a)
            obs.append(np.asarray(o, dtype=np.float64))
            rewards.append(float(r))
            terms.append(bool(term))
            truncs.append(bool(trunc))
            goal_index.append(int(getattr(u, "current_goal", 0)))
        else:
            sim.set_action("robot", a)
            sim.step()
        if len(flags) != k + 1:
            raise RuntimeError(f"case {i}: expected exactly one sim.step per env step")
        t, p, v = snap()
        times.append(t)
        pos.append(p)
        vel.append(v)
        steps = k + 1
        if flags[-1] and unstable_step < 0:
            unstable_step = k
        if task_level and terms[-1] and terminated_step < 0:
            terminated_step = k
        if task_level and truncs[-1] and truncated_step < 0:
            truncated_step = k
        if not through and (unstable_step >= 0 or terminated_step >= 0 or truncated_step >= 0):
            break

    names = _load_order(u.world)
    objects = [[n, int(np.asarray(sim.object_pos_at_time(0, n)).shape[1])] for n in names]
    rpos = u.world.objects["robot"].pos
    out_meta = {
        "task": task, "task_level": task_level, "seed": seed, "steps": steps,
        "unstable": unstable_step >= 0, "unstable_step": unstable_step,
        "terminated_step": terminated_step, "truncated_step": truncated_step,
        "robot_pos": [int(rpos.x), int(rpos.y)], "objects": objects,
        "n_points": int(pos[0].shape[1]),
        "n_robot_points": int(np.asarray(sim.object_pos_at_time(0, "robot")).shape[1]),
        "n_act": n_act, "goals_init": goals_init, "goals": goals,
    }
    out = {
        "pos": np.stack(pos), "vel": np.stack(vel),
        "time": np.asarray(times, dtype=np.int64),
        "unstable_flags": np.asarray(flags, dtype=bool),
        "actuator_indices": np.asarray(sim.get_actuator_indices("robot"), dtype=np.int64),
    }
    if task_level:
        out["obs"] = np.stack(obs)
        out["rewards"] = np.asarray(rewards, dtype=np.float64)
        out["terminated"] = np.asarray(terms, dtype=bool)
        out["truncated"] = np.asarray(truncs, dtype=bool)
        if goals is not None:
            out["goal_index"] = np.asarray(goal_index, dtype=np.int64)
    env.close()
    return out_meta, out


def main(in_path, out_path):
    with np.load(in_path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    req = json.loads(str(arrays.pop("request")))
    result = {"type": req["type"], "evogym_version": getattr(evogym, "__version__", "2.0.0")}
    try:
        import importlib.metadata as md
        result["evogym_version"] = md.version("evogym")
    except Exception:
        pass
    out_arrays = {}
    if req["type"] == "rollout":
        metas = []
        for i, meta in enumerate(req["cases"]):
            m, arrs = record_case(i, meta, arrays)
            metas.append(m)
            for k, v in arrs.items():
                out_arrays[f"case{i}_{k}"] = v
        result["cases"] = metas
    elif req["type"] == "sample":
        shape = tuple(int(s) for s in req.get("shape", (5, 5)))
        bodies = []
        for i, s in enumerate(req["seeds"]):
            random.seed(int(s))
            np.random.seed(int(s))
            body, conns = sample_robot(shape)
            bodies.append(np.asarray(body).astype(np.int64))
            out_arrays[f"connections{i}"] = np.asarray(conns).astype(np.int64)
        out_arrays["bodies"] = np.stack(bodies) if bodies else np.zeros((0,) + shape, np.int64)
        result["seeds"] = [int(s) for s in req["seeds"]]
    else:
        raise ValueError(f"unknown request type {req['type']!r}")
    np.savez(out_path, result=np.array(json.dumps(result)), **out_arrays)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python record_evogym.py IN.npz OUT.npz")
    main(sys.argv[1], sys.argv[2])
