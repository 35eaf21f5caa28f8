"""One co-design generation in two processes (jax.distributed, one CPU device each, gloo
between them) against one process with two devices: wall time, robot-update rate and what
the processes' coordination costs.

    python benchmarks/distributed_ab.py                         # Walker-v0, 8 bodies x 30 updates
    python benchmarks/distributed_ab.py --population 4 --ppo-updates 6    # a quick look

Each side trains generation 0 of the same run (`jaxvox.codesign.trainer.Trainer.run`, what
`python -m jaxvox.evolve` runs, with its checkpoint file: process 0's clock decides each
update whether to save, a broadcast), in fresh processes started by this script:

* start-up: `sim.shard.start_runtime` (with two processes: `jax.distributed.initialize`,
  process 0's coordination service, the gloo handshake, the CPU backend);
* first update: compilation or the persistent cache's load (process 1 compiles every time:
  JAX 0.10.2 writes the cache from process 0 only, and its CPU cache key holds the process's
  own topology);
* steady update: the median time of updates 3..N (an update = every body's PPO update; with
  evaluations, as in a run);
* coordination: the time in the collectives the two-process path adds (the batch check, the
  per-update broadcast, the gathers of the checkpoint and the result), summed over the
  generation, on process 0.

Figures printed for each side, and the ratios, and written to
benchmarks/results/distributed_ab-STAMP.json. Use a quiet machine (see `uptime`).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common  # noqa: E402  (the repository on sys.path)

ROOT = common.ROOT


def worker(ns) -> None:
    """One process of one side: train generation 0, print its timings as one JSON line."""
    import sim
    import sim.shard

    cluster = None
    if ns.num_processes > 1:
        cluster = sim.shard.Cluster(f"localhost:{ns.port}", ns.num_processes, ns.process_id, 60)
    sim.enable_x64()
    t = time.perf_counter()
    devs = sim.shard.start_runtime(ns.devices, cluster)
    start_s = time.perf_counter() - t

    import numpy as np

    from jaxvox.codesign import loop
    from jaxvox.codesign.config import EvolveConfig
    from jaxvox.codesign.population import next_generation
    from jaxvox.codesign.trainer import Trainer

    coord = {"s": 0.0, "calls": 0}

    def timed(fn):
        def run(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                coord["s"] += time.perf_counter() - t
                coord["calls"] += 1
        return run

    for name in ("broadcast", "gather", "check_same"):
        setattr(sim.shard, name, timed(getattr(sim.shard, name)))
    loop.enable_compilation_cache()
    cfg = EvolveConfig(task=ns.task, population=ns.population, budget=ns.population,
                       ppo_updates=ns.ppo_updates, eval_interval=ns.eval_interval,
                       method="baseline", seed=0)
    rng = np.random.default_rng([cfg.seed, 0])
    born, _, _ = next_generation(rng, cfg, 0, [], set(), 0)
    stamps = []
    trainer = Trainer(cfg, on_update=lambda j: stamps.append(time.perf_counter()),
                      devices=devs, checkpoint_s=600.0)
    t = time.perf_counter()
    trainer.run(born, None, rng, 0, Path(ns.ckpt), log=lambda msg: None)
    gen_s = time.perf_counter() - t
    dts = np.diff(stamps)
    print(json.dumps({"process": ns.process_id, "start_s": start_s, "gen_s": gen_s,
                      "first_update_s": stamps[0] - t,
                      "steady_update_s": float(np.median(dts[1:])) if len(dts) > 1 else None,
                      "coordination_s": coord["s"], "coordination_calls": coord["calls"],
                      "devices": trainer.n_devices}), flush=True)


def side(ns, processes: int) -> list[dict]:
    """Start one side's processes and collect their JSON lines."""
    port = _free_port()
    with tempfile.TemporaryDirectory() as d:
        procs = []
        for i in range(processes):
            cmd = [sys.executable, __file__, "--worker", "--process-id", str(i),
                   "--num-processes", str(processes), "--port", str(port),
                   "--devices", str(2 // processes), "--task", ns.task,
                   "--population", str(ns.population), "--ppo-updates", str(ns.ppo_updates),
                   "--eval-interval", str(ns.eval_interval),
                   "--ckpt", str(Path(d) / "training.npz")]
            procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True))
        t = time.perf_counter()
        outs = [p.communicate()[0] for p in procs]
        wall = time.perf_counter() - t
    rows = []
    for p, out in zip(procs, outs):
        if p.returncode != 0:
            raise SystemExit(f"a worker failed ({p.returncode}):\n{out}")
        rows.append(json.loads(out.strip().splitlines()[-1]))
    rows[0]["wall_s"] = wall
    return rows


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--population", type=int, default=8)
    p.add_argument("--ppo-updates", type=int, default=30)
    p.add_argument("--eval-interval", type=int, default=10)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--num-processes", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--devices", type=int, default=2, help=argparse.SUPPRESS)
    p.add_argument("--ckpt", default=None, help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.worker:
        worker(ns)
        return 0
    print(f"{ns.task}, {ns.population} bodies x {ns.ppo_updates} PPO updates (evaluation every "
          f"{ns.eval_interval}); load average before: {os.getloadavg()[0]:.2f}", flush=True)
    one = side(ns, 1)[0]
    two = side(ns, 2)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    robot_updates = ns.population * ns.ppo_updates
    print(f"{'':34s} {'1 process x 2 devices':>22s} {'2 processes x 1 device':>23s}")
    rows = [("start-up (runtime, backend) s", "start_s"),
            ("first update (compile/cache) s", "first_update_s"),
            ("generation s", "gen_s"), ("wall, processes started to ended s", "wall_s"),
            ("steady update s", "steady_update_s"),
            ("coordination in the generation s", "coordination_s")]
    for label, k in rows:
        print(f"{label:34s} {one[k]:22.3f} {two[0][k]:23.3f}")
    print(f"{'process 1: start-up / first update s':34s} {'':22s} "
          f"{two[1]['start_s']:11.3f} / {two[1]['first_update_s']:.3f}")
    print(f"{'collective calls (process 0)':34s} {one['coordination_calls']:22d} "
          f"{two[0]['coordination_calls']:23d}")
    for label, r in (("1 process x 2 devices", one), ("2 processes x 1 device", two[0])):
        print(f"{label}: {ns.population / r['steady_update_s']:.2f} robot-updates/s steady, "
              f"{robot_updates / r['gen_s']:.2f} over the whole generation (compilation in)")
    print(f"two processes / one: steady update "
          f"{two[0]['steady_update_s'] / one['steady_update_s']:.3f}x the time, generation "
          f"{two[0]['gen_s'] / one['gen_s']:.3f}x")
    common.write_result({"args": vars(ns), "one_process_2_devices": one,
                         "two_processes_1_device": two}, f"distributed_ab-{common.stamp()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
