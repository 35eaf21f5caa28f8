"""PPO training throughput and learning curves, side by side with evogym's simulation.

    python benchmarks/train_throughput.py                  # throughput: one generation
    python benchmarks/train_throughput.py curve            # learning curves (long: see --help)
    python benchmarks/train_throughput.py --devices 1,2    # time 1 and 2 (forced CPU) devices
    python benchmarks/train_throughput.py --precision float64,float32   # both, interleaved
    python benchmarks/train_throughput.py curve --bodies 1 --precision float32 --exact-eval

throughput: trains a generation of `--bodies` different bodies (evogym's sampler, seeded) on
`--task` for `--updates` PPO updates of the paper's setting (4 envs x 128 steps per body per
update) in one jitted `jaxvox.rl.ppo` program, times it after compilation (compile time reported
apart), and in the same run times evogym 2.0.0 stepping the same bodies with random actions
(simulation only, no learning) with one process per core. jaxvox is timed on one device and
split over every core (`ppo.make_train(cfg, mesh)`, forced host devices on the CPU) in the
same run. Training env steps/s, evogym env steps/s and the ratio of jaxvox's best to evogym go
to stdout and to benchmarks/results/train_throughput-*.json.

curve: best evaluation return against update for `--bodies` bodies x `--seeds` seeds on
Walker-v0 (default 3 x 3, 1000 updates: the paper's length), written as CSV + PNG under
benchmarks/results/. All bodies x seeds train in one batched program, split over every core,
in pieces of `--piece` updates; the state is checkpointed after each piece and a rerun of the
same command resumes from the checkpoint (a long curve can span several sessions).
`--exact-eval` then evaluates every best controller in exact mode (float64, evogym's bits) and
in fast mode at both precisions (one deterministic episode each).

`--precision`: the simulator's (`PPOConfig.precision`); throughput takes a comma list and runs
the precisions one after the other per device count (interleaved).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import ROOT  # noqa: E402  (the repository on sys.path)
from common import RESULTS  # noqa: E402
GOOD_WALKER = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3],
               [3, 3, 0, 3, 3]]


def _evogym_python() -> Path:
    from oracle.evogym_venv import ensure_venv
    return ensure_venv()


def sample_bodies(n: int, seed: int) -> np.ndarray:
    """Bodies from jaxvox's port of evogym's sampler (same weights and validity rule)."""
    from jaxvox.codesign import structure
    rng = np.random.default_rng(seed)
    seen: set = set()
    out = []
    for _ in range(n):
        b = structure.sample_body(rng, seen=seen)
        seen.add(structure.body_hash(b))
        out.append(b)
    return np.stack(out)


def evogym_steps_per_s(task: str, bodies: np.ndarray, seconds: float, procs: int) -> dict:
    """evogym 2.0.0 env steps/s over `procs` processes (benchmarks/evogym_worker.py)."""
    python = _evogym_python()
    rng = np.random.default_rng(0)
    actions = rng.uniform(0.6, 1.6, (len(bodies), 64, 25))
    with tempfile.TemporaryDirectory() as tmp:
        req = {"task": task, "n_procs": procs, "envs_per_proc": max(1, len(bodies) // procs),
               "duration_s": seconds, "warmup_steps": 5}
        inp, outp = Path(tmp) / "in.npz", Path(tmp) / "out.json"
        np.savez(inp, request=np.array(json.dumps(req)), bodies=bodies.astype(np.int64),
                 actions=actions)
        subprocess.run([str(python), str(ROOT / "benchmarks" / "evogym_worker.py"), "bench",
                        str(inp), str(outp)], check=True, timeout=seconds * 4 + 300)
        res = json.loads(outp.read_text())
    return res


def _mesh(n_devices: int):
    import jax
    from sim import shard
    return shard.batch_mesh(jax.local_devices()[:n_devices]) if n_devices > 1 else None


def _train_program(cfg, bodies, n_devices=1):
    import jax
    from jaxvox.rl import ppo
    b = ppo.make_bodies(cfg, list(bodies))
    keys = jax.numpy.stack([jax.random.fold_in(jax.random.key(0), i) for i in range(len(bodies))])
    t = time.perf_counter()
    compiled = jax.jit(ppo.make_train(cfg, _mesh(n_devices)),
                       compiler_options=ppo.compiler_options(cfg)).lower(keys, b).compile()
    return compiled, keys, b, time.perf_counter() - t


def throughput(ns) -> dict:
    import dataclasses

    import jax
    from jaxvox.rl import ppo
    bodies = sample_bodies(ns.bodies, ns.seed)
    cfg = ppo.PPOConfig(task=ns.task, num_updates=ns.updates, eval_interval=10 ** 9)
    # evaluation points (update 0 and the last) add one episode per body where they run
    train_steps = ns.bodies * ns.updates * cfg.batch_size
    by_prec = {prec: {} for prec in ns.precisions}
    print(f"{ns.task}: {ns.bodies} bodies x {ns.updates} updates x {cfg.batch_size} steps")
    for n in ns.device_counts:
        for prec in ns.precisions:                        # interleaved per device count
            c = dataclasses.replace(cfg, precision=prec)
            compiled, keys, b, t_compile = _train_program(c, bodies, n)
            t = time.perf_counter()
            res = compiled(keys, b)
            jax.block_until_ready(res.fitness)
            t_run = time.perf_counter() - t
            by_prec[prec][n] = {"compile_s": t_compile, "run_s": t_run,
                                "env_steps_per_s": train_steps / t_run}
            print(f"  jaxvox PPO training, {prec}, {n} device(s): "
                  f"{train_steps / t_run:10.1f} env steps/s  (compile {t_compile:.1f} s, run "
                  f"{t_run:.1f} s)", flush=True)
    runs = by_prec[ns.precisions[0]]
    best_n = max(runs, key=lambda n: runs[n]["env_steps_per_s"])
    jv = runs[best_n]["env_steps_per_s"]
    procs = ns.procs or os.cpu_count()
    ev = evogym_steps_per_s(ns.task, bodies, ns.evogym_seconds, procs)
    ev_sps = float(ev["steps_per_s"])
    out = {
        "benchmark": "train_throughput", "task": ns.task, "bodies": ns.bodies,
        "updates": ns.updates, "steps_per_update_per_body": cfg.batch_size,
        "precision": ns.precisions[0],
        "jaxvox_by_devices": {str(n): r for n, r in runs.items()}, "best_devices": best_n,
        "by_precision": {prec: {str(n): r for n, r in v.items()} for prec, v in by_prec.items()},
        "jaxvox_compile_s": runs[best_n]["compile_s"], "jaxvox_run_s": runs[best_n]["run_s"],
        "jaxvox_train_env_steps_per_s": jv, "evogym_procs": procs,
        "evogym_sim_env_steps_per_s": ev_sps, "ratio_jaxvox_train_over_evogym_sim": jv / ev_sps,
        "device": str(jax.local_devices()[:max(runs)]), "backend": jax.default_backend(),
        "jax_version": jax.__version__, "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "loadavg_after": os.getloadavg(),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"), "note": ns.note,
    }
    print(f"  evogym sim only     : {ev_sps:10.1f} env steps/s  ({procs} processes)")
    print(f"  ratio jaxvox ({ns.precisions[0]}, {best_n} device(s))/evogym : {jv / ev_sps:10.3f}")
    for prec in ns.precisions[1:]:
        for n, r in by_prec[prec].items():
            r["ratio_vs_first_precision"] = r["env_steps_per_s"] / runs[n]["env_steps_per_s"]
            r["ratio_vs_evogym"] = r["env_steps_per_s"] / ev_sps
            print(f"  {prec} / {ns.precisions[0]} ({n} device(s)): "
                  f"{r['ratio_vs_first_precision']:.3f}; {prec} / evogym "
                  f"{r['ratio_vs_evogym']:.3f}")
    return out


def curve(ns) -> dict:
    import jax
    from jaxvox.rl import ppo
    from jaxvox.codesign import runfolder as rf
    from jaxvox.rl.stepwise import StepwisePPO
    bodies = [np.asarray(GOOD_WALKER)] + (list(sample_bodies(ns.bodies - 1, ns.seed))
                                           if ns.bodies > 1 else [])
    cfg = ppo.PPOConfig(task=ns.task, num_updates=ns.updates, precision=ns.precisions[0])
    stepwise = StepwisePPO(cfg, _mesh(max(ns.device_counts)))
    # every (seed, body) in one batch: body i of seed s gets key fold_in(key(s), i), the key
    # train(key(s), bodies) would give it, so the batch changes nothing but the wall time
    nb, n = len(bodies), len(bodies) * ns.seeds
    keys = jax.numpy.stack([jax.random.fold_in(jax.random.key(s), i)
                            for s in range(ns.seeds) for i in range(nb)])
    keys, b = stepwise.pad((keys, ppo.make_bodies(cfg, bodies * ns.seeds)))
    RESULTS.mkdir(parents=True, exist_ok=True)
    tag = "" if cfg.precision == "float64" else f"-{cfg.precision}"
    base = RESULTS / f"learning_curve-{ns.task}-{nb}x{ns.seeds}x{ns.updates}{tag}"
    ckpt = Path(ns.checkpoint) if ns.checkpoint else base.with_suffix(".partial.npz")
    # wall time of the pieces over every process that worked on it; "steady": pieces whose
    # program was already compiled in that process (the env steps/s reported)
    wall = steady = 0.0
    steady_updates = 0

    def rate():
        return n * steady_updates * cfg.batch_size / steady if steady else float("nan")

    body_arr = np.stack(bodies)
    if ckpt.exists():
        arrays = rf.read_npz(ckpt)
        if not np.array_equal(arrays.pop("bodies", None), body_arr):
            raise SystemExit(f"{ckpt} is the checkpoint of other bodies (another --seed?); "
                             f"remove it or pass another --checkpoint")
        wall, steady, steady_updates = (float(arrays.pop(k)) for k in
                                        ("wall_s", "steady_s", "steady_updates"))
        ck = stepwise.from_arrays(arrays, keys, b)
        print(f"resuming from {ckpt}: {ck.done}/{ns.updates} updates done, {wall:.0f} s so far",
              flush=True)
    else:
        ck = stepwise.begin(keys, b)
    compiled = set()
    while ck.done < ns.updates:
        length = min(ns.piece, ns.updates - ck.done)
        t = time.perf_counter()
        ck = stepwise.advance(ck, b, length)
        jax.block_until_ready(ck.state.best_return)
        dt = time.perf_counter() - t
        wall += dt
        if length in compiled:
            steady, steady_updates = steady + dt, steady_updates + length
        compiled.add(length)
        arrays = stepwise.to_arrays(ck)
        arrays.update(wall_s=np.asarray(wall), steady_s=np.asarray(steady),
                      steady_updates=np.asarray(steady_updates), bodies=body_arr)
        rf.write_bytes(ckpt, rf.npz_bytes(arrays))
        best = np.asarray(ck.state.best_return[:n])
        print(f"{ck.done}/{ns.updates} updates, {wall:.0f} s, {rate():.0f} env steps/s; best "
              f"so far {np.round(best, 3).tolist()}", flush=True)
    res = jax.device_get(stepwise.result(ck, n))
    rows, finals = [], {}
    for seed in range(ns.seeds):
        for i in range(nb):
            k = seed * nb + i
            best = -np.inf
            for u, r in zip(res.eval_updates, res.eval_returns[k]):
                if np.isfinite(r):
                    best = max(best, float(r))
                rows.append([i, seed, int(u), "" if not np.isfinite(r) else float(r),
                             "" if not np.isfinite(best) else best])
            finals[f"body{i}_seed{seed}"] = float(res.fitness[k])
        print(f"seed {seed}: fitness {np.round(np.asarray(res.fitness[seed * nb:(seed + 1) * nb]), 4).tolist()}",
              flush=True)
    print(f"{n} trainings in one program: {wall:.0f} s of training (compilation included), "
          f"{rate():.0f} env steps/s", flush=True)
    csv_path = base.parent / f"{base.name}-{time.strftime('%Y%m%d-%H%M%S')}.csv"
    with csv_path.open("w") as f:
        f.write("body,seed,update,eval_return,best_so_far\n")
        for r in rows:
            f.write(",".join(str(x) for x in r) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4))
    arr = np.array([[np.nan if x == "" else x for x in r] for r in rows], dtype=float)
    for i in range(len(bodies)):
        for s in range(ns.seeds):
            sel = (arr[:, 0] == i) & (arr[:, 1] == s)
            ax.plot(arr[sel, 2], arr[sel, 4], color=f"C{i}", alpha=0.8,
                    label=f"body {i}" if s == 0 else None)
    ax.set_xlabel("PPO update")
    ax.set_ylabel("best evaluation return")
    ax.set_title(f"{ns.task}: {len(bodies)} bodies x {ns.seeds} seeds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(csv_path.with_suffix(".png"))
    print(f"wrote {csv_path} and {csv_path.with_suffix('.png')}")
    ckpt.unlink()
    evals = exact_eval(cfg, bodies, ns.seeds, res) if ns.exact_eval else None
    return {"benchmark": "learning_curve", "task": ns.task, "updates": ns.updates,
            "precision": cfg.precision, "evaluations": evals,
            "bodies": [np.asarray(b).tolist() for b in bodies], "seeds": ns.seeds,
            "fitness": finals, "train_wall_s": wall,
            "env_steps_per_s_compiled_pieces": rate(),
            "devices": max(ns.device_counts), "device": str(jax.devices()[0]),
            "jax_version": jax.__version__}


def exact_eval(cfg, bodies, seeds, res) -> dict:
    """Each training's best controller (network and observation statistics) evaluated in one
    deterministic episode in exact mode (float64, evogym's bits) and in fast mode in float64
    and float32: {"body{i}_seed{s}": {"exact": r, "fast-float64": r, "fast-float32": r}}."""
    import dataclasses
    import functools

    import jax
    import jax.numpy as jnp
    from jaxvox.rl import policy as pol
    from jaxvox.rl import ppo
    out = {}
    for mode, prec in (("exact", "float64"), ("fast", "float64"), ("fast", "float32")):
        su = ppo.setup(dataclasses.replace(cfg, mode=mode, precision=prec))
        ev = jax.jit(functools.partial(ppo.evaluate, su), compiler_options=su.compiler_options)
        t = time.perf_counter()
        for s in range(seeds):
            for i, body in enumerate(bodies):
                k = s * len(bodies) + i
                params = jax.tree.map(lambda x: x[k], res.best_params)
                dt = jnp.float32 if prec == "float32" else jnp.float64
                stats = jax.tree.map(lambda x: jnp.asarray(x[k], dt)
                                     if jnp.issubdtype(x.dtype, jnp.floating) else x[k],
                                     res.best_obs_stats)
                ep = su.eval_env.params(body)
                r = float(ev(params, stats, ep, pol.body_layout(su.eval_env, body),
                             jax.random.key(0)))
                out.setdefault(f"body{i}_seed{s}", {})[f"{mode}-{prec}"] = r
        print(f"evaluated in {mode} mode, {prec} ({time.perf_counter() - t:.0f} s): "
              + ", ".join(f"{k} {v[f'{mode}-{prec}']:.3f}" for k, v in out.items()), flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("what", nargs="?", default="throughput", choices=("throughput", "curve"))
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--bodies", type=int, default=None, help="throughput 25, curve 3")
    p.add_argument("--updates", type=int, default=None, help="throughput 2, curve 1000")
    p.add_argument("--seeds", type=int, default=3, help="curve: seeds per body")
    p.add_argument("--seed", type=int, default=0, help="body sampler seed")
    p.add_argument("--evogym-seconds", type=float, default=20.0)
    p.add_argument("--procs", type=int, default=None, help="evogym processes (cpu count)")
    p.add_argument("--devices", default=None,
                   help="comma list of device counts to time (CPU: forced host devices; "
                        "default: 1 and every core for throughput, every core for curve)")
    p.add_argument("--piece", type=int, default=10,
                   help="curve: updates per jitted piece; the state is checkpointed after each")
    p.add_argument("--checkpoint", default=None,
                   help="curve: checkpoint file (default benchmarks/results/learning_curve-"
                        "TASK-BxSxU.partial.npz); an existing one is resumed, and removed at "
                        "the end")
    p.add_argument("--precision", default="float64",
                   help="the simulator's: float64 or float32 (throughput: a comma list, "
                        "interleaved; the first is compared with evogym)")
    p.add_argument("--exact-eval", action="store_true",
                   help="curve: evaluate the best controllers in exact mode and in fast mode "
                        "at both precisions")
    p.add_argument("--note", default="")
    ns = p.parse_args(argv)
    ns.precisions = ns.precision.split(",")
    if any(x not in ("float64", "float32") for x in ns.precisions):
        p.error(f"--precision: float64 and/or float32, got {ns.precision!r}")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if ns.devices is None:
        ns.device_counts = sorted({1, cores}) if ns.what == "throughput" else [cores]
    else:
        ns.device_counts = sorted({int(x) for x in ns.devices.split(",")})
    import jax
    try:
        jax.config.update("jax_num_cpu_devices", max(ns.device_counts))
    except RuntimeError:
        pass
    jax.config.update("jax_enable_x64", True)       # the simulator computes in float64
    if ns.bodies is None:
        ns.bodies = 25 if ns.what == "throughput" else 3
    if ns.updates is None:
        ns.updates = 2 if ns.what == "throughput" else 1000
    out = throughput(ns) if ns.what == "throughput" else curve(ns)
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{out['benchmark']}-{ns.task}-{time.strftime('%Y%m%d-%H%M%S')}.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
