"""Simulator throughput: evogym 2.0.0 (1 process / one per core) vs jaxvox `sim` (batched).

    python benchmarks/sim_throughput.py                 # defaults: ~10 min on 2 CPU cores
    python benchmarks/sim_throughput.py --quick         # smoke test, about a minute
    python benchmarks/sim_throughput.py --device gpu --batch-sizes 1,16,64,256,1024,4096
    python benchmarks/sim_throughput.py --precision float64,float32   # both, interleaved

Same bodies, same actions, same tasks on both sides:

* bodies: evogym's own ``sample_robot((5, 5))`` after ``random.seed(s); np.random.seed(s)`` for
  s = 0..n_bodies-1, drawn inside the evogym venv (``benchmarks/evogym_worker.py sample``);
* actions: body k gets ``np.random.default_rng(seed + k).uniform(0.6, 1.6, (L, n_act_k))`` and
  uses row t % L at its t-th env step (both sides);
* one env step = 30 substeps. evogym: task-level ``env.step`` of ``gym.make(task, body=...)``
  (observation and reward included), reset on ``terminated or truncated``; each process steps
  its own envs for a fixed wall time after a barrier. jaxvox: ``sim.step(model, state, a,
  "fast")`` vmapped over a batch of different bodies (slot j gets body j % n_bodies), scanned
  over a fixed number of steps inside one jitted call; an env that reports the instability is
  reset to its initial state (no task logic: reward/observation are not computed).
* compile time is measured separately (``jit(...).lower(...).compile()``) and excluded. The
  compiled function is called once untimed (warm-up) and the second call is timed; when one
  call takes longer than ``--max-warmup-s`` the warm-up is skipped and the first call of the
  already compiled executable is timed (marked ``timed_call: "first"`` in the JSON).
* exact mode (``mode="exact"``, ``sim.EXACT_COMPILER_OPTIONS``) at batch 1 is reported too.
* ``--precision``: fast mode's precisions to measure (``sim.build(..., precision=...)``); with
  several, each batch size runs them one after the other (interleaved), float32 results under
  ``jaxvox_fast_float32`` with their speed-up over float64 at the same batch.

Output: a table on stdout, ``benchmarks/results/sim_throughput-<backend>-<date>.json`` (device,
JAX version, backend, CPU model, load average, every number) and a log-log PNG next to it.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import common  # noqa: E402,F401  (puts the repository on sys.path)
HERE = Path(__file__).resolve().parent
WORKER = HERE / "evogym_worker.py"
RESULTS = HERE / "results"

ROBOT_POS = {"Walker-v0": (1, 1), "BridgeWalker-v0": (2, 5), "ObstacleTraverser-v1": (2, 4),
             "Carrier-v0": (1, 1), "Carrier-v1": (1, 4), "Pusher-v0": (1, 1)}
DEFAULT_TASKS = ("Walker-v0", "BridgeWalker-v0", "ObstacleTraverser-v1", "Carrier-v0")
DEFAULT_BATCHES = (1, 16, 64, 256, 1024)
ACTION_LEN = 64   # L: rows of the per-body action table, cycled


# --------------------------------------------------------------------------- evogym side

def _venv_python() -> Path:
    from oracle.evogym_venv import ensure_venv
    return ensure_venv()


def _run_worker(python, args, timeout):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONNOUSERSITE"] = "1"
    proc = subprocess.run([str(python), str(WORKER), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=tempfile.gettempdir())
    if proc.returncode != 0:
        raise RuntimeError(f"evogym worker failed (exit {proc.returncode}): {args}\n"
                           f"{proc.stderr[-4000:]}\n{proc.stdout[-1000:]}")


def sample_bodies(python, n, tmp: Path) -> np.ndarray:
    out = tmp / "bodies.npz"
    _run_worker(python, ["sample", n, out], 600)
    with np.load(out) as f:
        return f["bodies"].astype(np.int64)


def action_table(bodies, seed) -> np.ndarray:
    """(K, L, 25) actions; body k uses the first n_act(k) columns, the rest are 1.0 padding."""
    K = len(bodies)
    tab = np.ones((K, ACTION_LEN, 25))
    for k, b in enumerate(bodies):
        n = int(np.sum((b == 3) | (b == 4)))
        tab[k, :, :n] = np.random.default_rng(seed + k).uniform(0.6, 1.6, (ACTION_LEN, n))
    return tab


def bench_evogym(python, task, bodies, actions, n_procs, envs_per_proc, duration, warmup,
                 tmp: Path) -> dict:
    req = {"task": task, "n_procs": n_procs, "envs_per_proc": envs_per_proc,
           "duration_s": duration, "warmup_steps": warmup}
    inp, out = tmp / f"req-{task}-{n_procs}.npz", tmp / f"res-{task}-{n_procs}.json"
    np.savez(inp, request=np.array(json.dumps(req)), bodies=bodies, actions=actions)
    t0 = time.perf_counter()
    _run_worker(python, ["bench", inp, out], duration + 900)
    r = json.loads(out.read_text())
    r["wall_incl_startup_s"] = time.perf_counter() - t0
    return r


# --------------------------------------------------------------------------- jaxvox side

def _make_runner(mode, opts, mesh=None, chunk=None):
    import jax
    import jax.numpy as jnp
    from jax import lax

    import sim

    def run(model, state, acts):
        """One env per (model, state); acts (S, A). Returns (state, n_resets)."""
        s0 = sim.init(model)

        def body(carry, a):
            st, n = carry
            new, bad = sim.step(model, st, a, mode)
            new = jax.tree.map(lambda x, y: jnp.where(bad, x, y), s0, new)
            return (new, n + bad.astype(jnp.int32)), None

        (st, n), _ = lax.scan(body, (state, jnp.zeros((), jnp.int32)), acts)
        return st, n

    if mesh is not None and mesh.devices.size > 1:
        from sim import shard
        # actions arrive batch-major here: (B, S, A)
        return shard.sharded(run, mesh, chunk=chunk, compiler_options=opts)
    from sim import shard
    per_env = shard.chunked(run, chunk)
    # actions arrive step-major here: (S, B, A)
    return jax.jit(lambda m, s, a: per_env(m, s, jnp.swapaxes(a, 0, 1)), compiler_options=opts)


def bench_jaxvox(models_all, tab, B, n_steps, mode, max_warmup_s, mesh=None, chunk=None) -> dict:
    import jax
    import jax.numpy as jnp

    import sim

    K = len(tab)
    idx = np.arange(B) % K
    batch = jax.tree.map(lambda x: x[idx], models_all)
    state = jax.block_until_ready(jax.vmap(sim.init)(batch))
    A = int(models_all.action_capacity)

    def acts_at(t0):
        rows = (t0 + np.arange(n_steps)) % ACTION_LEN
        a = tab[idx][:, rows, :A]                      # (B, S, A)
        if A > tab.shape[2]:
            a = np.concatenate([a, np.ones(a.shape[:2] + (A - tab.shape[2],))], axis=2)
        return jnp.asarray(np.ascontiguousarray(a.transpose(1, 0, 2)),   # the model's float
                           models_all.pos0.dtype)

    f = _make_runner(mode, sim.compiler_options(mode, models_all), mesh, chunk)
    sharded = mesh is not None and mesh.devices.size > 1
    if sharded:
        from sim import shard
        if B % mesh.devices.size:
            raise ValueError(f"batch {B} is not a multiple of {mesh.devices.size} devices")
        batch, state = shard.put((batch, state), mesh)
        acts_at_ = acts_at
        acts_at = lambda t0: shard.put(jnp.swapaxes(acts_at_(t0), 0, 1), mesh)
    a0 = acts_at(0)
    t0 = time.perf_counter()
    compiled = f.lower(batch, state, a0).compile()
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    state, n_bad = jax.block_until_ready(compiled(batch, state, a0))
    first_s = time.perf_counter() - t0
    resets = int(np.sum(n_bad))
    if first_s <= max_warmup_s:
        a1 = acts_at(n_steps)
        t0 = time.perf_counter()
        state, n_bad = jax.block_until_ready(compiled(batch, state, a1))
        timed_s = time.perf_counter() - t0
        timed_call = "second"
        resets += int(np.sum(n_bad))
    else:
        timed_s, timed_call = first_s, "first"
    return {"mode": mode, "batch": B, "steps_per_call": n_steps, "compile_s": compile_s,
            "first_call_s": first_s, "timed_s": timed_s, "timed_call": timed_call,
            "env_steps": B * n_steps, "steps_per_s": B * n_steps / timed_s,
            "unstable_resets": resets, "overflow": int(np.sum(np.asarray(state.overflow)))}


def _key(precision):
    """The results' key of fast mode at `precision` (float64 keeps the historical name)."""
    return "jaxvox_fast" if precision == "float64" else f"jaxvox_fast_{precision}"


def steps_for(B, max_steps, work):
    return int(max(1, min(max_steps, work // B)))


# --------------------------------------------------------------------------- report

def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def print_table(results, batches):
    hdr = (f"{'task':<22}{'evogym 1p':>11}{'evogym ' + str(results['n_cores']) + 'p':>11}"
           f"{'exact B=1':>11}" + "".join(f"{'B=' + str(b):>11}" for b in batches))
    lines = ["env steps/s (one env step = 30 substeps); ratio = jaxvox fast / evogym all cores",
             hdr, "-" * len(hdr)]
    for task, r in results["tasks"].items():
        e1 = r["evogym_1proc"]["steps_per_s"]
        en = r["evogym_all_cores"]["steps_per_s"]
        ex = r["jaxvox_exact_b1"]["steps_per_s"] if r.get("jaxvox_exact_b1") else float("nan")
        fast = {x["batch"]: x["steps_per_s"] for x in r.get("jaxvox_fast", [])}
        lines.append(f"{task:<22}{e1:>11.1f}{en:>11.1f}{ex:>11.1f}"
                     + "".join(f"{fast.get(b, float('nan')):>11.1f}" for b in batches))
        lines.append(f"{'  ratio vs evogym ' + str(results['n_cores']) + 'p':<22}{'':>11}{'':>11}"
                     f"{ex / en:>11.3f}"
                     + "".join(f"{fast.get(b, float('nan')) / en:>11.3f}" for b in batches))
        if r.get("jaxvox_fast_float32"):
            f32 = {x["batch"]: x for x in r["jaxvox_fast_float32"]}
            nan = {"steps_per_s": float("nan"), "speedup_vs_float64": float("nan")}
            lines.append(f"{'  float32':<22}{'':>11}{'':>11}{'':>11}" + "".join(
                f"{f32.get(b, nan)['steps_per_s']:>11.1f}" for b in batches))
            lines.append(f"{'  float32 / float64':<22}{'':>11}{'':>11}{'':>11}" + "".join(
                f"{f32.get(b, nan).get('speedup_vs_float64', float('nan')):>11.3f}"
                for b in batches))
    comp = ["compile s (excluded): " + ", ".join(
        f"{t}: " + " ".join(f"B{x['batch']}={x['compile_s']:.1f}" for x in r.get("jaxvox_fast", [])
                            + r.get("jaxvox_fast_float32", []))
        + (f" exact={r['jaxvox_exact_b1']['compile_s']:.1f}" if r.get("jaxvox_exact_b1") else "")
        for t, r in results["tasks"].items())]
    return "\n".join(lines + comp)


def plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        r = results["tasks"][task]
        for key, label in (("jaxvox_fast", "jaxvox fast"),
                           ("jaxvox_fast_float32", "jaxvox fast float32")):
            if r.get(key):
                ax.plot([x["batch"] for x in r[key]], [x["steps_per_s"] for x in r[key]], "o-",
                        label=label)
        if r.get("jaxvox_exact_b1"):
            ax.plot([1], [r["jaxvox_exact_b1"]["steps_per_s"]], "s", label="jaxvox exact")
        ax.axhline(r["evogym_1proc"]["steps_per_s"], color="gray", ls="--", label="evogym 1 proc")
        ax.axhline(r["evogym_all_cores"]["steps_per_s"], color="k", ls="-",
                   label=f"evogym {results['n_cores']} procs")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("batch size (envs per call)")
        ax.set_title(task)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("env steps / s")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{results['backend']} {results['device']} | {results['cpu_model']} | "
                 f"{results['date'][:10]}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- main

def main(argv=None):
    import sim
    sim.enable_x64()                   # the simulator computes in float64
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default=None, help="comma list (default: 4 tasks; --quick: Walker-v0)")
    p.add_argument("--batch-sizes", default=None, help="comma list (default 1,16,64,256,1024)")
    p.add_argument("--with-4096", action="store_true", help="add batch size 4096")
    p.add_argument("--steps", type=int, default=None,
                   help="max env steps per timed jaxvox call (default 20; --quick 5)")
    p.add_argument("--work", type=int, default=None,
                   help="target env steps (batch x steps) per timed call; steps per call = "
                        "clip(work // batch, 1, --steps) (default 256; --quick 32)")
    p.add_argument("--exact-steps", type=int, default=None, help="exact-mode steps (default 10)")
    p.add_argument("--no-exact", action="store_true")
    p.add_argument("--device", choices=("cpu", "gpu", "tpu"), default="cpu")
    p.add_argument("--devices", type=int, default=0,
                   help="shard each batch over this many local devices (sim.shard); on the CPU "
                        "they are forced host devices, one per core by default (0), as evogym "
                        "uses one process per core; a batch not divisible runs on one device")
    p.add_argument("--chunk", type=int, default=None,
                   help="each device walks its envs this many at a time (sim.shard.chunked; "
                        "same results, smaller working set); default 64 on the CPU, 0 = off")
    p.add_argument("--quick", action="store_true", help="smoke test: Walker-v0, batches 1,16")
    p.add_argument("--n-bodies", type=int, default=None, help="sampled bodies (default 256)")
    p.add_argument("--seed", type=int, default=0, help="action seed")
    p.add_argument("--evogym-seconds", type=float, default=None,
                   help="timed wall seconds per evogym run (default 3; --quick 1)")
    p.add_argument("--envs-per-proc", type=int, default=4)
    p.add_argument("--procs", type=int, default=None, help="evogym 'all cores' procs (os.cpu_count())")
    p.add_argument("--max-warmup-s", type=float, default=4.0,
                   help="skip the warm-up call when one call is slower than this")
    p.add_argument("--precision", default="float64",
                   help="comma list of fast mode's precisions (float64, float32), interleaved")
    p.add_argument("--note", default="", help="free text stored in the JSON")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/...)")
    a = p.parse_args(argv)

    q = a.quick
    tasks = a.tasks.split(",") if a.tasks else (["Walker-v0"] if q else list(DEFAULT_TASKS))
    batches = ([int(b) for b in a.batch_sizes.split(",")] if a.batch_sizes
               else ([1, 16] if q else list(DEFAULT_BATCHES)))
    if a.with_4096 and 4096 not in batches:
        batches.append(4096)
    max_steps = a.steps or (5 if q else 20)
    work = a.work or (32 if q else 256)
    exact_steps = a.exact_steps or (3 if q else 10)
    n_bodies = a.n_bodies or (32 if q else 256)
    ev_s = a.evogym_seconds or (1.0 if q else 3.0)
    n_cores = a.procs or os.cpu_count()
    precisions = a.precision.split(",")
    if any(x not in ("float64", "float32") for x in precisions) or not precisions:
        p.error(f"--precision: a comma list of float64 and float32, got {a.precision!r}")
    unknown = [t for t in tasks if t not in ROBOT_POS]
    if unknown:
        p.error(f"no robot start cell known for {unknown}; known: {sorted(ROBOT_POS)}")

    os.environ["JAX_PLATFORMS"] = {"cpu": "cpu", "gpu": "cuda", "tpu": "tpu"}[a.device]
    if a.devices < 1:
        a.devices = n_cores if a.device == "cpu" else 1
    if a.chunk is None:
        a.chunk = 64 if a.device == "cpu" else 0
    chunk = a.chunk or None
    if a.device == "cpu" and a.devices > 1:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={a.devices}")
    import jax
    import jax.numpy as jnp
    import sim

    mesh = None
    if a.devices > 1:
        from sim import shard
        if len(jax.devices()) < a.devices:
            p.error(f"--devices {a.devices} but only {len(jax.devices())} devices")
        mesh = shard.batch_mesh(jax.devices()[:a.devices])
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    python = _venv_python()
    date = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
    results = {
        "date": date, "device": str(jax.devices()), "backend": jax.default_backend(),
        "jax_version": jax.__version__, "jaxlib_version": getattr(jax.lib, "__version__", None)
        or __import__("jaxlib").__version__,
        "cpu_model": cpu_model(), "n_cores": n_cores, "os_cpu_count": os.cpu_count(),
        "python": platform.python_version(), "platform": platform.platform(),
        "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
        "note": a.note, "load_average_start": load0,
        "config": {"tasks": tasks, "batch_sizes": batches, "max_steps_per_call": max_steps,
                   "work_per_call": work, "exact_steps": exact_steps, "n_bodies": n_bodies,
                   "action_seed": a.seed, "action_table_len": ACTION_LEN,
                   "evogym_seconds": ev_s, "envs_per_proc": a.envs_per_proc,
                   "max_warmup_s": a.max_warmup_s, "devices": a.devices, "chunk": a.chunk,
                   "precisions": precisions, "robot_pos": {t: ROBOT_POS[t] for t in tasks}},
        "definitions": {
            "env_step": "30 substeps",
            "evogym": "task-level gym.make(task, body=...).step, reset on terminated/truncated, "
                      "wall-time limited after a barrier, steps/s summed over processes",
            "jaxvox": "sim.step vmapped over batch (slot j = body j % n_bodies) and lax.scan "
                      "over steps_per_call in one jitted call; unstable envs reset to init; "
                      "no reward/observation; compile (lower+compile) excluded",
        },
        "tasks": {},
    }
    with tempfile.TemporaryDirectory(prefix="jaxvox-bench-") as tmpd:
        tmp = Path(tmpd)
        t0 = time.perf_counter()
        bodies = sample_bodies(python, n_bodies, tmp)
        results["sample_s"] = time.perf_counter() - t0
        tab = action_table(bodies, a.seed)
        results["bodies_n_actuators"] = [int(np.sum((b == 3) | (b == 4))) for b in bodies]
        for task in tasks:
            print(f"[{time.perf_counter() - t_start:6.0f}s] {task}", file=sys.stderr, flush=True)
            r = {"load_average_before": os.getloadavg()}
            r["evogym_1proc"] = bench_evogym(python, task, bodies, tab, 1, a.envs_per_proc,
                                             ev_s, 5, tmp)
            r["evogym_all_cores"] = bench_evogym(python, task, bodies, tab, n_cores,
                                                 a.envs_per_proc, ev_s, 5, tmp)
            print(f"  evogym 1p {r['evogym_1proc']['steps_per_s']:.1f}  "
                  f"{n_cores}p {r['evogym_all_cores']['steps_per_s']:.1f} steps/s",
                  file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            stacked = {}
            for prec in precisions + ([] if "float64" in precisions or a.no_exact
                                      else ["float64"]):
                models = [sim.build(task, b, ROBOT_POS[task], precision=prec) for b in bodies]
                stacked[prec] = jax.tree.map(lambda *x: jnp.stack(x), *models)
                del models
            models_all = stacked.get("float64")
            r["build_s"] = time.perf_counter() - t0
            for prec in precisions:
                r[_key(prec)] = []
            for B in batches:
                m = mesh if mesh is not None and B % a.devices == 0 else None
                for prec in precisions:                          # interleaved per batch
                    x = bench_jaxvox(stacked[prec], tab, B, steps_for(B, max_steps, work),
                                     "fast", a.max_warmup_s, m, chunk)
                    x["devices"] = 1 if m is None else a.devices
                    x["precision"] = prec
                    r[_key(prec)].append(x)
                    print(f"  fast {prec} B={B:<5} {x['steps_per_s']:9.1f} steps/s  "
                          f"({x['devices']} dev, compile {x['compile_s']:.1f}s, "
                          f"{x['steps_per_call']} steps, {x['timed_call']} call "
                          f"{x['timed_s']:.2f}s)", file=sys.stderr, flush=True)
            if "float32" in precisions and "float64" in precisions:
                base = {x["batch"]: x["steps_per_s"] for x in r["jaxvox_fast"]}
                for x in r["jaxvox_fast_float32"]:
                    x["speedup_vs_float64"] = x["steps_per_s"] / base[x["batch"]]
            if not a.no_exact:
                x = bench_jaxvox(models_all, tab, 1, exact_steps, "exact", a.max_warmup_s)
                r["jaxvox_exact_b1"] = x
                print(f"  exact B=1 {x['steps_per_s']:9.1f} steps/s  (compile "
                      f"{x['compile_s']:.1f}s)", file=sys.stderr, flush=True)
            else:
                r["jaxvox_exact_b1"] = None
            en = r["evogym_all_cores"]["steps_per_s"]
            for prec in precisions:
                for x in r[_key(prec)]:
                    x["ratio_vs_evogym_all_cores"] = x["steps_per_s"] / en
            results["tasks"][task] = r
            del models_all, stacked
    results["load_average_end"] = os.getloadavg()
    busy = max(results["load_average_start"][0], results["load_average_end"][0])
    results["cpu_contention"] = (
        f"1-min load average {results['load_average_start'][0]:.2f} at start, "
        f"{results['load_average_end'][0]:.2f} at end on {os.cpu_count()} CPUs"
        + ("; other processes were using the CPU, so CPU numbers are lower bounds and noisy"
           if busy > 0.5 else ""))
    results["total_wall_s"] = time.perf_counter() - t_start

    RESULTS.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(a.out) if a.out else RESULTS / f"sim_throughput-{results['backend']}-{stamp}.json"
    table = print_table(results, batches)
    results["table"] = table
    out.write_text(json.dumps(results, indent=1))
    png = out.with_suffix(".png")
    try:
        plot(results, png)
    except ImportError as e:
        print(f"(no plot: {e})", file=sys.stderr)
        png = None
    print(table)
    print(f"total {results['total_wall_s']:.0f}s; wrote {out}" + (f" and {png}" if png else ""))
    return results


if __name__ == "__main__":
    main()
