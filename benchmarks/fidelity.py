"""Chaos-aware fidelity of fast mode over evogym's 32 tasks (the slow run of issue 16).

    python benchmarks/fidelity.py                              # all 32 tasks
    python benchmarks/fidelity.py --tasks Walker-v0,Carrier-v0 --sampled 2
    python benchmarks/fidelity.py --tasks Walker-v0 --out results/f.json   # resumable
    python benchmarks/fidelity.py --markdown results/a.json,results/b.json     # table only

The protocol of `tests/test_fast_fidelity.py` (`oracle/fidelity.py`), on every task:
per task the first `--sampled` evogym-sampled bodies of the task's seeds and the edge shapes
(corner_touch, u_shape, one_column, ring), seeded uniform random actions, 100 env steps;
evogym 2.0.0 recorded at simulator level in its Python 3.10 venv (cached under
oracle/cache/). Per body: exact mode's divergence from evogym (0: bit-identical), the
largest divergence of 3 exact rollouts with every action moved by one ulp, fast mode's
divergence and their ratio (voxel units, every point, over the 100 steps), the verdict (fast
within 10x the nudged divergence or 1e-9), the largest divergence of `--state-nudged` exact
rollouts started from initial positions moved by one ulp (reported, not judged: evogym's
sensitivity also where actions cannot reach, e.g. a loose package the robot never touches),
the one-substep relative errors of fast mode against exact mode from the exact states
before every step (positions, velocities, contact forces), fast mode's whole env step from each
of those states against exact mode's next state (`step_div`, voxel units: rounding only, unless
a contact is missed inside the step; `--no-one-step` skips it), and the divergences of the
robot's own points alone (`fast_div_robot`, `nudged_div_robot`).

Writes `benchmarks/results/fidelity-<backend>-<stamp>.json` (config, machine, timings, one row
per body) as each task finishes and prints the markdown table of docs/tasks.md ("Fast-mode
fidelity"). With `--out` naming a file an earlier run wrote, the tasks it finished are kept and
skipped (an interrupted run goes on where it stopped; its settings must be the same); two
processes given disjoint `--tasks` and their own `--out` use both cores, and `--markdown`
joins their files into one table. Measured run time (2026-12-24, AMD EPYC, 2 cores, two
processes of 16 tasks each, without the one-step program): 42 min of wall time for all 32, 19 s
(HeightMaximizer-v0) to 768 s (Traverser-v0's 27 blocks) per task.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import sys
import time
from pathlib import Path

import common  # noqa: E402,F401  (puts the repository on sys.path)
from common import RESULTS  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)       # the simulator computes in float64

from oracle import cases as C  # noqa: E402
from oracle import fidelity as F  # noqa: E402
from oracle import recorder  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=",".join(C.ALL_TASKS), help="comma-separated task ids")
    ap.add_argument("--sampled", type=int, default=2, help="evogym-sampled bodies per task")
    ap.add_argument("--nudged", type=int, default=F.N_NUDGED,
                    help="exact rollouts with every action moved by one ulp (the yardstick)")
    ap.add_argument("--state-nudged", type=int, default=3,
                    help="exact rollouts from initial positions moved by one ulp (reported only)")
    ap.add_argument("--no-one-step", action="store_true",
                    help="skip fast mode's whole env step from each exact state (a 3rd program)")
    ap.add_argument("--out", default=None,
                    help="JSON path (default benchmarks/results/...); an existing one is resumed")
    ap.add_argument("--markdown", default=None,
                    help="print the table of these comma-separated JSON files and exit")
    return ap.parse_args(argv)


def _e(x) -> str:
    return "0" if x == 0 else f"{x:.1e}"


def _sn(r) -> str:
    return "" if r.get("state_nudged_div") is None else _e(r["state_nudged_div"])


def markdown(rows) -> str:
    """One line per body: divergences (voxel units), ratio, verdict, one-substep errors."""
    out = ["| task | body | fast | exact, actions 1 ulp | ratio | within | exact, start 1 ulp "
           "| substep pos | substep vel | substep force (contact states) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = "yes" if r["passes"] else f"**no** (step {r['first_step_over']})"
        if r["exact_div"] != 0 or r["overflow"]:
            ok += f", exact {_e(r['exact_div'])}" + (", overflow" if r["overflow"] else "")
        out.append(f"| {r['task']} | {r['body']} | {_e(r['fast_div'])} | {_e(r['nudged_div'])} "
                   f"| {r['ratio']:.2g} | {ok} | {_sn(r)} | {_e(r['substep_pos'])} "
                   f"| {_e(r['substep_vel'])} "
                   f"| {_e(r['substep_force'])} ({r['contact_states']}) |")
    return "\n".join(out)


def summary(rows) -> str:
    """One line per task: its worst body by each measure (the table's short form)."""
    out = ["| task | worst fast (body) | exact, actions 1 ulp, same body | largest ratio (body) "
           "| within | exact bit-identical | worst one-substep pos / vel / force | contact states |",
           "|---|---|---|---|---|---|---|---|"]
    for task in dict.fromkeys(r["task"] for r in rows):
        rs = [r for r in rows if r["task"] == task]
        worst = max(rs, key=lambda r: r["fast_div"])
        top = max(rs, key=lambda r: r["ratio"])
        bad = [r["body"] for r in rs if not r["passes"]]
        within = f"all {len(rs)}" if not bad else \
            f"{len(rs) - len(bad)} of {len(rs)} (**not** {', '.join(bad)})"
        exact = sum(r["exact_div"] == 0 and not r["overflow"] for r in rs)
        exact = f"all {len(rs)}" if exact == len(rs) else f"**{exact} of {len(rs)}**"
        sub = " / ".join(_e(max(r[q] for r in rs)) for q in ("substep_pos", "substep_vel",
                                                              "substep_force"))
        states = f"{sum(r['contact_states'] for r in rs)} / {sum(r['steps'] for r in rs)}"
        out.append(f"| {task} | {_e(worst['fast_div'])} ({worst['body']}) "
                   f"| {_e(worst['nudged_div'])} | {top['ratio']:.2g} ({top['body']}) | {within} "
                   f"| {exact} | {sub} | {states} |")
    return "\n".join(out)


def _memory_maps() -> int | None:
    """How many memory maps this process holds (Linux; None elsewhere)."""
    try:
        return len(Path("/proc/self/maps").read_text().splitlines())
    except OSError:
        return None


def _resume(out: Path, result: dict) -> set[str]:
    """Take over the finished tasks of an earlier run written to `out` (same settings only)."""
    if not out.exists():
        return set()
    try:
        old = json.loads(out.read_text())
        old_config, old_rows, old_seconds = old["config"], old["rows"], old["seconds"]
    except (ValueError, KeyError, TypeError) as e:
        sys.exit(f"{out} exists but is not a fidelity result ({e!r}); name another --out")
    same = {k: v for k, v in result["config"].items() if k != "tasks"}
    if {k: old_config.get(k) for k in same} != same:
        sys.exit(f"{out} was written with other settings ({old_config}); name another --out")
    done = {t for t in old_seconds if t != "total"}
    result["rows"] = [r for r in old_rows if r["task"] in done]
    result["seconds"] = old_seconds
    result["resumed_from"] = old.get("resumed_from", []) + [old["date"]]
    return done


def main(argv=None):
    args = parse_args(argv)
    if args.markdown:
        rows = []
        for path in [p for p in args.markdown.split(",") if p]:
            rows += json.loads(Path(path).read_text())["rows"]
        print(summary(rows) + "\n\n" + markdown(rows))
        return
    tasks = [t for t in args.tasks.split(",") if t]
    unknown = set(tasks) - set(C.ALL_TASKS)
    if unknown:
        sys.exit(f"unknown tasks: {sorted(unknown)}")
    evogym = recorder.client()
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    backend = jax.default_backend()
    out = Path(args.out) if args.out else RESULTS / f"fidelity-{backend}-{stamp}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "command": " ".join([sys.executable] + sys.argv), "date": stamp, "backend": backend,
        "device": str(jax.devices()[0]), "jax": jax.__version__, "machine": platform.machine(),
        "processor": platform.processor(), "load_average_start": os.getloadavg(),
        "config": {"tasks": tasks, "sampled": args.sampled, "edges": list(F.EDGE_NAMES),
                   "steps": F.T_ROLL, "nudged": args.nudged, "state_nudged": args.state_nudged,
                   "yardstick": F.YARDSTICK, "one_step": not args.no_one_step,
                   "floor": F.FLOOR, "substep_rtol": F.SUBSTEP_RTOL},
        "seconds": {}, "rows": [],
    }
    done = _resume(out, result)
    t_all = time.time() - result["seconds"].get("total", 0.0)
    for task in tasks:
        if task in done:
            print(f"{task}: kept from {out}", flush=True)
            continue
        t0 = time.time()
        bodies = F.named_bodies(task, evogym.sample_bodies(F.sample_seeds(task, args.sampled)))
        cpu = {}
        rows = F.measure(task, bodies, F.record(evogym, task, bodies), args.nudged,
                         args.state_nudged, seconds=cpu, one_step=not args.no_one_step)
        result["rows"] += rows
        result["seconds"][task] = {"wall": round(time.time() - t0, 1), **cpu}
        for r in rows:
            print(F.row_text(r), flush=True)
        print(f"{task}: {result['seconds'][task]} (wall s; CPU s per program)", flush=True)
        result["load_average_end"] = os.getloadavg()
        result["seconds"]["total"] = round(time.time() - t_all, 1)
        # each task compiles its own programs; dropping them keeps a 32-task process under the
        # kernel's limit of memory maps (LLVM maps every compiled section: two runs of 16 tasks
        # each without this died "Unable to allocate section memory" in their 16th, one of
        # them holding 62,795 maps of the 65,530 allowed)
        F.forget_programs()
        result["memory_maps"] = result.get("memory_maps", []) + [[task, _memory_maps()]]
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(result, indent=1))
        os.replace(tmp, out)
    print(summary(result["rows"]) + "\n\n" + markdown(result["rows"]))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
