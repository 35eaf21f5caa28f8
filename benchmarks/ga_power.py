"""Power of a co-design grid, from the seed-to-seed spread of a finished (or pilot) grid, and what
training robots for fewer PPO updates changes (issue 35).

    python benchmarks/ga_power.py benchmarks/results/codesign/bridgewalker-cpu10h --seeds 5 8 10
    python benchmarks/ga_power.py EXP --short 300          # rank correlation at 300 vs the end

1. Spread: per seed, the final best fitness of each lamarck arm minus the baseline's (the arms
   of a seed share generation 0 and the GA's random stream: the seed is the pair); their sd,
   relative to the baseline's mean final best. With it, `jaxvox.stats.min_detectable` gives
   the smallest gain the exact sign-flip test at 5 % finds 80 % of the time with n seeds, and
   `seeds_needed` the seeds the paper's +11 % needs.
2. Shorter training: every trained robot's fitness (best evaluation so far) at update `short`
   against its fitness at the end of its training, as Spearman's rank correlation and the
   share of the top fifth kept, over all robots of the grid.

Writes benchmarks/results/ga_power-<name>-<date>.json. Reads run folders only; no JAX.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np

import common  # noqa: E402  (the repository on sys.path)

from jaxvox import analysis as an  # noqa: E402
from jaxvox import stats  # noqa: E402
from jaxvox.codesign import runfolder as rf  # noqa: E402


def _ranks(v):
    v = np.asarray(v, np.float64)
    order = np.argsort(v, kind="stable")
    r = np.empty(len(v))
    r[order] = np.arange(len(v))
    for x in np.unique(v):                       # ties: the mean rank
        m = v == x
        r[m] = r[m].mean()
    return r


def spearman(a, b) -> float:
    return float(np.corrcoef(_ranks(a), _ranks(b))[0, 1])


def spread(runs) -> dict:
    by = {}
    for r in runs:
        by.setdefault(r.arm, {})[r.cfg["seed"]] = float(r.best[-1])
    base = by.get("baseline", {})
    if not base:
        raise SystemExit("no baseline arm in the grid")
    mean_base = float(np.mean(list(base.values())))
    out = {"baseline_final": {"by_seed": base, "mean": mean_base,
                              "sd": float(np.std(list(base.values()), ddof=1))}}
    for arm in ("lamarck", "lamarck-cx"):
        seeds = sorted(set(by.get(arm, {})) & set(base))
        d = [by[arm][s] - base[s] for s in seeds]
        if len(d) >= 2:
            out[arm] = {"seeds": seeds, "diff": d, "sd": float(np.std(d, ddof=1)),
                        "sd_pct_of_baseline": 100 * float(np.std(d, ddof=1)) / abs(mean_base)}
    return out


def short_training(paths, short: int) -> dict:
    at_short, at_end, end_upd = [], [], set()
    for p in paths:
        for g in rf.finished_generations(p):
            rec = rf.read_json(rf.gen_dir(p, g) / rf.GENERATION)
            for slot in rec["born"]:
                if rf.load_robot_info(p, g, slot)["fitness"] is None:
                    continue                     # born beyond the budget: never trained
                ev = an.read_curve(rf.robot_dir(p, g, slot) / "curve.csv")
                if not ev or ev[0][0] > short:
                    continue
                at_short.append(max(v for u, v in ev if u <= short))
                at_end.append(max(v for _, v in ev))
                end_upd.add(ev[-1][0])
    if len(at_short) < 3:
        return {"robots": len(at_short)}
    a, b = np.asarray(at_short), np.asarray(at_end)
    k = max(1, len(a) // 5)
    top_s, top_e = set(np.argsort(-a)[:k]), set(np.argsort(-b)[:k])
    return {"robots": len(a), "short_update": short, "end_updates": sorted(end_upd),
            "spearman": spearman(a, b), "top_fifth_kept": len(top_s & top_e) / k,
            "mean_at_short": float(a.mean()), "mean_at_end": float(b.mean()),
            "mean_share_of_end_pct": 100 * float(np.mean(a) / np.mean(b))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("exp", help="experiment folder (or one folder of run folders)")
    p.add_argument("--seeds", type=int, nargs="+", default=[5, 6, 8, 10])
    p.add_argument("--short", type=int, default=300, help="PPO update of the shorter training")
    p.add_argument("--gain", type=float, default=an.PAPER_FINAL_GAIN,
                   help="effect to size for, percent of the baseline's final best")
    p.add_argument("--out", default=None)
    ns = p.parse_args(argv)
    paths = an.expand([ns.exp])
    runs = [an.load_run(q) for q in paths]
    res = {"what": "power of the paired sign-flip test from a grid's seed-to-seed spread "
                   "(benchmarks/ga_power.py)", "grid": str(ns.exp),
           "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")}
    sp = spread(runs)
    res["spread"] = sp
    mean_base = sp["baseline_final"]["mean"]
    rows = []
    for arm in ("lamarck", "lamarck-cx"):
        if arm not in sp:
            continue
        sd = sp[arm]["sd"]
        effect = ns.gain / 100 * abs(mean_base)
        for n in ns.seeds:
            mde = stats.min_detectable(sd, n)
            rows.append({"arm": arm, "seeds": n, "sd": sd,
                         "min_detectable_gain_pct": 100 * mde / abs(mean_base),
                         "power_at_paper_gain": stats.power(effect, sd, n)})
        sp[arm]["seeds_for_paper_gain"] = stats.seeds_needed(effect, sd)
    res["final_gain_power"] = rows
    res["short_training"] = short_training(paths, ns.short)
    print(json.dumps({k: v for k, v in res.items() if k != "spread"}, indent=1))
    for arm in ("lamarck", "lamarck-cx"):
        if arm in sp:
            print(f"{arm}: paired sd {sp[arm]['sd']:.4f} ({sp[arm]['sd_pct_of_baseline']:.1f}% "
                  f"of the baseline's mean), seeds for +{ns.gain:g}% at 80% power: "
                  f"{sp[arm]['seeds_for_paper_gain'] or '> %d' % stats.EXACT_MAX}")
    name = Path(ns.exp).name
    common.write_result(res, f"ga_power-{name}-{dt.date.today():%Y%m%d}", ns.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
