"""The command-line side of a run over several processes (`jax.distributed`): the flags that
name the cluster, the cluster they make (`sim.shard.Cluster`), and how a process ends when the
run fails or another process is lost. Shared by `python -m jaxvox.evolve` (one run) and
`python -m jaxvox.experiment` (a grid whose every generation spans the processes);
docs/cluster.md has the recipes.
"""
from __future__ import annotations

import os
import sys
import threading
import traceback

import jax

import sim.shard
from jaxvox.codesign.config import ConfigError
from jaxvox.codesign.runfolder import RunFolderError


def add_cluster_args(p, what: str = "run") -> None:
    """The cluster flags on parser `p` (`what`: "run" or "experiment", for the help)."""
    g = p.add_argument_group(
        "one generation over several processes (jax.distributed; docs/cluster.md)",
        f"Start the same command in every process, on a file system they share: each trains "
        f"its devices' part of every generation, process 0 writes the {what} folder. A {what} "
        f"resumes on any split of the same total device count (--devices counts each "
        f"process's devices).")
    g.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="address of the coordination service, which process 0 starts")
    g.add_argument("--num-processes", type=int, default=None, help=f"processes in the {what}")
    g.add_argument("--process-id", type=int, default=None, help="this process, 0 .. N-1")
    g.add_argument("--distributed", choices=("auto",), default=None,
                   help="auto: jax.distributed.initialize() detects the cluster (Slurm's "
                        "srun, Open MPI, ...) instead of the three flags above")
    g.add_argument("--heartbeat-timeout", type=int, default=None, metavar="SECONDS",
                   help=f"a process silent this long is held dead and the others stop "
                        f"(default {sim.shard.HEARTBEAT_S}; they exit within this plus "
                        f"{LOST_MARGIN_S} s)")


#: seconds past the heartbeat timeout within which the other processes of a run stop once
#: one is lost
LOST_MARGIN_S = 30


def cluster_from_args(ns) -> sim.shard.Cluster | None:
    """The cluster this process joins (None: a run in this process alone); ConfigError
    naming the flags that are wrong."""
    three = {"--coordinator": ns.coordinator, "--num-processes": ns.num_processes,
             "--process-id": ns.process_id}
    given = [k for k, v in three.items() if v is not None]
    if ns.distributed == "auto":
        if given:
            raise ConfigError(f"--distributed auto detects the cluster; it does not go with "
                              f"{', '.join(given)}")
    elif not given:
        if ns.heartbeat_timeout is not None:
            raise ConfigError("--heartbeat-timeout is for a run over several processes "
                              "(--coordinator/--num-processes/--process-id or --distributed "
                              "auto)")
        return None
    elif len(given) < 3:
        missing = [k for k in three if k not in given]
        raise ConfigError(f"{', '.join(given)} needs {' and '.join(missing)} too (a run over "
                          f"several processes takes --coordinator HOST:PORT --num-processes N "
                          f"--process-id I, or --distributed auto)")
    hb = sim.shard.HEARTBEAT_S if ns.heartbeat_timeout is None else ns.heartbeat_timeout
    c = sim.shard.Cluster(ns.coordinator, ns.num_processes, ns.process_id, hb)
    try:
        c.check()
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return c


def stop_lost(e: BaseException, cluster: sim.shard.Cluster) -> None:
    """A run over several processes failed in this process: say why and end the process at
    once (`os._exit`: JAX's shutdown at exit would wait for the others). A failed collective
    means another process is gone; the coordination service names it once its heartbeat
    times out (asked for at most the heartbeat timeout plus LOST_MARGIN_S)."""
    me, n = jax.process_index(), jax.process_count()
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    if isinstance(e, (ConfigError, RunFolderError, sim.shard.ClusterError)):
        print(f"error (process {me} of {n}): {e}", file=sys.stderr, flush=True)
        os._exit(2)
    if not any(w in str(e) for w in ("Gloo", "gloo", "Connection", "UNAVAILABLE",
                                     "heartbeat", "DEADLINE")):
        traceback.print_exc()
        print(f"error (process {me} of {n}): {type(e).__name__}: {text}", file=sys.stderr,
              flush=True)
        os._exit(1)
    others = [p for p in range(n) if p != me]
    who = f"process {others[0]}" if n == 2 else \
        f"one of processes {', '.join(map(str, others))}"
    print(f"error (process {me} of {n}): lost contact with {who} in the middle of the run "
          f"({text}); waiting up to {cluster.heartbeat_s + LOST_MARGIN_S} s for the "
          f"coordination service to say which process is gone", file=sys.stderr, flush=True)
    found: list = []
    asker = threading.Thread(target=lambda: found.append(sim.shard.lost_processes()),
                             daemon=True)
    asker.start()
    asker.join(cluster.heartbeat_s + LOST_MARGIN_S)
    lost = found[0] if found else None
    if lost:
        gone = f"process{'es' if len(lost) > 1 else ''} {', '.join(map(str, lost))} of {n}"
        print(f"error: {gone} stopped (killed, crashed, or its host is gone) in the middle "
              f"of the run", file=sys.stderr)
    elif lost is None and me != 0:
        print(f"error: the coordination service (process 0) cannot be reached: process 0 "
              f"of {n} is gone", file=sys.stderr)
    print("process stopped; finished generations and the last training checkpoint are in "
          "the folder (every write is atomic): start every process again with --resume "
          "FOLDER", file=sys.stderr, flush=True)
    os._exit(3)
