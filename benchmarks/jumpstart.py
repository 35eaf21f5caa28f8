"""Jump-start of Lamarckian inheritance (the paper's Figure 7 effect), measured with jaxvox.

    python benchmarks/jumpstart.py                          # defaults: Walker-v0, ~21 min*
    python benchmarks/jumpstart.py --parent-updates 20 --children 4     # quick smoke run
    python benchmarks/jumpstart.py --parent-cache /tmp/parent.npz       # reuse a trained parent

1. Train the parent body (default the known good Walker
   [[3,3,3,3,3],[3,3,3,3,3],[3,3,0,3,3],[3,3,0,3,3],[3,3,0,3,3]]) with `jaxvox.rl.ppo` for
   `--parent-updates` updates (paper settings otherwise: 4 envs x 128 steps, evaluation every
   `--eval-interval` updates); keep its best evaluation's params and observation statistics
   (`TrainResult.best_params` / `best_obs_stats`), as children inherit them.
2. Draw `--children` mutation children of it with `structure.mutate` (rate 0.1, unseen bodies).
3. Give each child two initial networks from the same fresh key: the fresh one
   (`policy.init_params`, what the non-inherit arm gets) and the inherited one
   (`inherit.apply`, docs/codesign.md §3.3).
4. First evaluation, the same for both arms (same PPO keys):
   * `after_update0`: `ppo.make_train` with one update and an evaluation after update 0
     (`eval_min_episodes=0`): one PPO update, obs statistics from its 512 steps, then one
     deterministic episode. This is the primary number: the children's normalisers start fresh,
     as in the paper (obs statistics are not inherited).
   * `pretrain_fresh_stats`: one deterministic episode before any training, statistics fresh
     (mean 0, var 1).
   * `pretrain_parent_stats`: the same, with the parent's statistics carried over slot by slot
     (`InheritOptions(inherit_obs_stats=True)`; both arms get the same statistics).

(*) measured on the shared 2-core CPU at load average 4-6: parent 100 updates 11 min (compile
included), the children's evaluations 10 min. 100 updates do not make a good Walker (the first
result's parent scored 0.02); `--parent-updates 1001` is the paper's training length.

Writes `benchmarks/results/jumpstart-<task>-<stamp>.json` (config, command, timings, parent
fitness and curve, per-child bodies and returns, means and paired differences) and a `.csv`
with one row per child and arm.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import functools
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

import common  # noqa: E402,F401  (puts the repository on sys.path)
from common import RESULTS  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

jax.config.update("jax_enable_x64", True)       # the simulator computes in float64

import jaxvox  # noqa: E402
from jaxvox.codesign import inherit  # noqa: E402
from jaxvox.codesign import structure  # noqa: E402
from jaxvox.rl import ppo  # noqa: E402
from jaxvox.rl import policy as pol  # noqa: E402
from jaxvox.rl import ppo_core as core  # noqa: E402

WALKER_BODY = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3],
               [3, 3, 0, 3, 3]]
ARMS = ("inherited", "fresh")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="Walker-v0")
    ap.add_argument("--body", default=json.dumps(WALKER_BODY), help="parent body as JSON")
    ap.add_argument("--parent-updates", type=int, default=100)
    ap.add_argument("--eval-interval", type=int, default=25)
    ap.add_argument("--children", type=int, default=10)
    ap.add_argument("--max-episode-steps", type=int, default=None,
                    help="episode length (default: the task's, 500 for Walker-v0)")
    ap.add_argument("--seed", type=int, default=0, help="GA (mutation) seed and PPO key")
    ap.add_argument("--mutation-rate", type=float, default=0.1)
    ap.add_argument("--no-pretrain-eval", action="store_true",
                    help="skip the two before-training evaluations")
    ap.add_argument("--parent-cache", default=None,
                    help=".npz to load the trained parent from / save it to")
    ap.add_argument("--out", default=str(RESULTS))
    return ap.parse_args(argv)


def _save_parent(path, res):
    flat, _ = jax.tree_util.tree_flatten((res.best_params, res.best_obs_stats))
    np.savez(path, *[np.asarray(x) for x in flat], fitness=np.asarray(res.fitness),
             eval_returns=np.asarray(res.eval_returns), eval_updates=np.asarray(res.eval_updates),
             best_update=np.asarray(res.best_update))


def _load_parent(path, like):
    z = np.load(path)
    _, treedef = jax.tree_util.tree_flatten(like)
    n = treedef.num_leaves
    leaves = [jnp.asarray(z[f"arr_{i}"]) for i in range(n)]
    params, stats = jax.tree_util.tree_unflatten(treedef, leaves)
    return params, stats, {k: np.asarray(z[k]) for k in ("fitness", "eval_returns",
                                                          "eval_updates", "best_update")}


def make_evaluate(cfg: ppo.PPOConfig):
    """Batched deterministic episode (raw return), statistics frozen: ppo's own evaluation."""
    return jax.jit(jax.vmap(functools.partial(ppo.evaluate, ppo.setup(cfg))),
                   compiler_options=ppo.compiler_options(cfg))


def main(argv=None):
    args = parse_args(argv)
    t_start = time.time()
    timings = {}
    rng = np.random.default_rng(args.seed)
    parent = structure.validate_body(np.asarray(json.loads(args.body)))
    env = jaxvox.make(args.task)
    load0 = os.getloadavg()

    # ---- 1. the parent ----------------------------------------------------------------------
    pcfg = ppo.PPOConfig(task=args.task, num_updates=args.parent_updates,
                         eval_interval=args.eval_interval,
                         max_episode_steps=args.max_episode_steps)
    pbodies = ppo.make_bodies(pcfg, [parent])
    net = ppo.network(pcfg)
    init1 = jax.vmap(lambda k, lay: pol.init_params(net, k, lay))
    stats_like = core.stats_init(env.obs_size, jnp.float64)
    t = time.time()
    if args.parent_cache and Path(args.parent_cache).exists():
        like = (init1(jax.random.split(jax.random.key(0), 1), pbodies.layout),
                jax.tree.map(lambda x: x[None], stats_like))
        p_params, p_stats, pinfo = _load_parent(args.parent_cache, like)
        print(f"parent loaded from {args.parent_cache}", flush=True)
    else:
        def progress(j, r, best):
            print(f"  parent update {int(j):4d}: eval {np.asarray(r)} best {np.asarray(best)} "
                  f"({time.time() - t:.0f} s)", flush=True)

        train = jax.jit(ppo.make_train(dataclasses.replace(pcfg, progress=progress)),
                        compiler_options=ppo.compiler_options(pcfg))
        res = train(jax.random.key(args.seed), pbodies)
        jax.block_until_ready(res.fitness)
        if args.parent_cache:
            _save_parent(args.parent_cache, res)
        p_params, p_stats = res.best_params, res.best_obs_stats
        pinfo = {k: np.asarray(getattr(res, k)) for k in ("fitness", "eval_returns",
                                                           "eval_updates", "best_update")}
    timings["parent_s"] = time.time() - t
    print(f"parent fitness {pinfo['fitness']} at update {pinfo['best_update']} "
          f"({timings['parent_s']:.0f} s)", flush=True)

    # ---- 2. mutation children -----------------------------------------------------------------
    seen = {structure.body_hash(parent)}
    kids = []
    while len(kids) < args.children:
        c = structure.mutate(rng, parent, seen, rate=args.mutation_rate)
        if c is not None:
            seen.add(structure.body_hash(c))
            kids.append(c)
    kids = np.stack(kids)
    B = len(kids)

    # ---- 3. initial networks ----------------------------------------------------------------
    t = time.time()
    tables = inherit.build_tables(args.task, kids, parent[None], [[0, -1]] * B, [[-1, -1]] * B,
                                  rng, options=inherit.InheritOptions(inherit_obs_stats=True))
    kbodies = ppo.make_bodies(pcfg, list(kids))
    init_keys = jax.random.split(jax.random.key(args.seed + 1), B)
    fresh = init1(init_keys, kbodies.layout)
    inherited = jax.jit(inherit.apply)(tables, p_params, fresh)
    fresh_stats = jax.vmap(lambda _: stats_like)(jnp.arange(B))
    kid_stats = inherit.apply_obs_stats(tables, p_stats, fresh_stats)
    timings["init_s"] = time.time() - t

    both = lambda a, b: jax.tree.map(lambda u, v: jnp.concatenate([u, v]), a, b)
    params2 = both(inherited, fresh)                       # arm-major: inherited, then fresh
    bodies2 = jax.tree.map(lambda x: jnp.concatenate([x, x]), kbodies)
    returns = {}

    # ---- 4a. before training ----------------------------------------------------------------
    if not args.no_pretrain_eval:
        t = time.time()
        evaluate = make_evaluate(pcfg)
        ekeys = jnp.concatenate([init_keys, init_keys])
        for name, st in (("pretrain_fresh_stats", both(fresh_stats, fresh_stats)),
                         ("pretrain_parent_stats", both(kid_stats, kid_stats))):
            r = np.asarray(evaluate(params2, st, bodies2.env, bodies2.layout, ekeys))
            returns[name] = {"inherited": r[:B].tolist(), "fresh": r[B:].tolist()}
            print(f"{name}: inherited {r[:B].mean():.3f}  fresh {r[B:].mean():.3f}", flush=True)
        timings["pretrain_eval_s"] = time.time() - t

    # ---- 4b. after update 0 (ppo's own first evaluation) ---------------------------------------
    t = time.time()
    ccfg = dataclasses.replace(pcfg, num_updates=1, eval_interval=1, eval_min_episodes=0)
    ctrain = jax.jit(ppo.make_train(ccfg), compiler_options=ppo.compiler_options(ccfg))
    tkeys = jax.random.split(jax.random.key(args.seed + 2), B)
    cres = ctrain(jnp.concatenate([tkeys, tkeys]), bodies2, params2)
    r = np.asarray(cres.eval_returns[:, 0])
    returns["after_update0"] = {"inherited": r[:B].tolist(), "fresh": r[B:].tolist()}
    print(f"after_update0: inherited {r[:B].mean():.3f}  fresh {r[B:].mean():.3f}", flush=True)
    timings["after_update0_s"] = time.time() - t
    timings["total_s"] = time.time() - t_start

    # ---- report -------------------------------------------------------------------------------
    def summary(d):
        a, b = np.asarray(d["inherited"]), np.asarray(d["fresh"])
        diff = a - b
        return {"inherited_mean": float(a.mean()), "inherited_std": float(a.std(ddof=1)),
                "fresh_mean": float(b.mean()), "fresh_std": float(b.std(ddof=1)),
                "paired_diff_mean": float(diff.mean()),
                "paired_diff_se": float(diff.std(ddof=1) / np.sqrt(len(diff))),
                "inherited_better": int(np.sum(diff > 0)), "n": int(len(diff))}

    tab = jax.tree.map(np.asarray, tables)
    kid_info = []
    for i, k in enumerate(kids):
        src = tab.in_src[i, 0]
        head, S = env.task.head, pol.N_POINT_SLOTS
        pts = len(pol.point_keys(k))
        shared = int(np.sum(src[head:head + S] == inherit.PARENT1))
        acts = len(pol.actuator_cells(k))
        kid_info.append({"body": k.tolist(), "hash": structure.body_hash(k),
                         "cells_changed": int(np.sum(k != parent)),
                         "points": pts, "points_inherited": shared,
                         "actuators": acts,
                         "actuators_inherited": int(np.sum(tab.out_src[i] == inherit.PARENT1))})
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"jumpstart-{args.task}-{stamp}"
    report = {
        "command": "python benchmarks/jumpstart.py " + " ".join(shlex.quote(a) for a in
                                                                 (argv or sys.argv[1:])),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(),
        "device": str(jax.devices()), "jax_version": jax.__version__,
        "python": platform.python_version(), "os_cpu_count": os.cpu_count(),
        "load_average_start": load0, "load_average_end": os.getloadavg(),
        "args": vars(args), "ppo_config": {k: v for k, v in dataclasses.asdict(pcfg).items()
                                           if k != "progress"},
        "parent": {"body": parent.tolist(), "fitness": float(pinfo["fitness"][0]),
                   "best_update": int(pinfo["best_update"][0]),
                   "eval_updates": pinfo["eval_updates"].tolist(),
                   "eval_returns": [None if not np.isfinite(x) else float(x)
                                    for x in pinfo["eval_returns"][0]]},
        "children": kid_info, "returns": returns,
        "summary": {k: summary(v) for k, v in returns.items()},
        "timings_s": timings,
    }
    stem.with_suffix(".json").write_text(json.dumps(report, indent=1))
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["child", "hash", "cells_changed", "points_inherited", "points",
                    "actuators_inherited", "actuators", "arm"] + list(returns))
        for i, ki in enumerate(kid_info):
            for arm in ARMS:
                w.writerow([i, ki["hash"], ki["cells_changed"], ki["points_inherited"],
                            ki["points"], ki["actuators_inherited"], ki["actuators"], arm]
                           + [f"{returns[m][arm][i]:.6f}" for m in returns])
    print(json.dumps(report["summary"], indent=1))
    print(f"wrote {stem}.json / .csv  ({timings['total_s']:.0f} s)")
    return report


if __name__ == "__main__":
    main()
