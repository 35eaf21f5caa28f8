"""evogym 2.0.0 side of benchmarks/sim_throughput.py (run INSIDE the Python 3.10 evogym venv).

    python evogym_worker.py sample N OUT.npz        # evogym.sample_robot((5, 5)) for seeds 0..N-1
    python evogym_worker.py bench IN.npz OUT.json   # env steps/s of gym.make(task, body=...)

The main project never imports evogym; ``sim_throughput.py`` runs this script through a
subprocess with the venv's python (``oracle/evogym_venv.ensure_venv``).

sample: for each seed s, ``random.seed(s); np.random.seed(s); body, conns = sample_robot((5, 5))``
(the same convention as ``oracle/record_evogym.py``). Writes ``bodies`` (N, 5, 5) int64.

bench: IN.npz holds ``request`` (0-d JSON string: task, n_procs, envs_per_proc, duration_s,
warmup_steps), ``bodies`` (K, 5, 5) int64 and ``actions`` (K, L, A) float64 (body k uses its
first n_act(k) columns; row t % L at its t-th step). Each of ``n_procs`` processes (fork; a
barrier lines up their start) makes ``envs_per_proc`` task-level envs
``gym.make(task, body=bodies[(p * envs_per_proc + e) % K])``, resets them, does ``warmup_steps``
untimed steps per env, then steps them round robin for ``duration_s`` seconds of wall time,
calling ``env.reset()`` whenever ``terminated or truncated`` (reset time is inside the timing).
One env step = ``env.step(action)`` = 30 simulator substeps plus the task's observation/reward.
OUT.json: per-process steps, resets and elapsed seconds, and their sum of steps/s.
"""
import json
import multiprocessing as mp
import os
import random
import sys
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore")

import gymnasium as gym  # noqa: E402
import evogym  # noqa: E402
import evogym.envs  # noqa: E402,F401  (registers the tasks)
from evogym import sample_robot  # noqa: E402


def _n_act(body):
    return int(np.sum((body == 3) | (body == 4)))


def _proc(p, req, bodies, actions, barrier, queue):
    try:
        warnings.filterwarnings("ignore")
        K = len(bodies)
        E = int(req["envs_per_proc"])
        envs, acts, ts = [], [], []
        for e in range(E):
            k = (p * E + e) % K
            random.seed(k)
            np.random.seed(k)
            env = gym.make(req["task"], body=bodies[k], disable_env_checker=True)
            env.reset(seed=k)
            envs.append(env)
            acts.append(actions[k][:, :_n_act(bodies[k])].copy())
            ts.append(0)
        L = actions.shape[1]
        resets = 0

        def one(i):
            nonlocal resets
            a = acts[i][ts[i] % L]
            ts[i] += 1
            _, _, term, trunc, _ = envs[i].step(a)
            if term or trunc:
                envs[i].reset()
                resets += 1

        for _ in range(int(req["warmup_steps"])):
            for i in range(E):
                one(i)
        resets = 0
        barrier.wait()
        dur = float(req["duration_s"])
        steps = 0
        t0 = time.perf_counter()
        while True:
            for i in range(E):
                one(i)
            steps += E
            el = time.perf_counter() - t0
            if el >= dur:
                break
        for env in envs:
            env.close()
        queue.put({"proc": p, "steps": steps, "elapsed_s": el, "resets": resets,
                   "steps_per_s": steps / el})
    except BaseException as exc:  # report instead of hanging the parent
        try:
            barrier.abort()
        except Exception:
            pass
        queue.put({"proc": p, "error": repr(exc)})


def bench(in_path, out_path):
    with np.load(in_path, allow_pickle=False) as f:
        req = json.loads(str(f["request"]))
        bodies = f["bodies"]
        actions = f["actions"]
    P = int(req["n_procs"])
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(P)
    queue = ctx.Queue()
    procs = [ctx.Process(target=_proc, args=(p, req, bodies, actions, barrier, queue))
             for p in range(P)]
    for pr in procs:
        pr.start()
    res = [queue.get(timeout=float(req["duration_s"]) + 600) for _ in procs]
    for pr in procs:
        pr.join()
    errs = [r for r in res if "error" in r]
    if errs:
        raise RuntimeError(f"evogym worker process failed: {errs}")
    res.sort(key=lambda r: r["proc"])
    out = {"task": req["task"], "n_procs": P, "envs_per_proc": int(req["envs_per_proc"]),
           "duration_s": float(req["duration_s"]), "procs": res,
           "steps": sum(r["steps"] for r in res), "resets": sum(r["resets"] for r in res),
           "steps_per_s": sum(r["steps_per_s"] for r in res),
           "evogym_file": evogym.__file__, "os_cpu_count": os.cpu_count(),
           "python": sys.version.split()[0], "numpy": np.__version__}
    with open(out_path, "w") as fh:
        json.dump(out, fh)


def sample(n, out_path):
    bodies = []
    for s in range(int(n)):
        random.seed(s)
        np.random.seed(s)
        body, _ = sample_robot((5, 5))
        bodies.append(np.asarray(body).astype(np.int64))
    np.savez(out_path, bodies=np.stack(bodies))


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "sample":
        sample(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 4 and sys.argv[1] == "bench":
        bench(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)
