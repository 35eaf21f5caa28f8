"""The paper's measurements, from run folders only (Harada & Iba, GECCO '24, Figures 6 and 7).

    python -m jaxvox.analysis runs/exp-paper --out runs/exp-paper/analysis
    python -m jaxvox.analysis runs/a-s0 runs/a-s1 runs/b-s0 runs/b-s1 --out cmp/

Runs are grouped into *settings* (same task, population, budget and PPO settings) and, within
a setting, into *arms* (method + crossover rate); the seeds of an arm are its replicates.

* Best fitness against robots trained (Figure 6): after each generation, the robots trained so
  far (`generation.json`'s n_trained) and the best fitness so far (docs/codesign.md §4); mean, standard
  deviation, min and max over the seeds.
* Robots to reach the baseline's final best fitness: on the mean curves (target: the mean of
  the baseline seeds' final best; each arm's first generation whose mean reaches it; the
  baseline's own count is where its mean curve first reaches its final value), and per seed,
  paired by seed (the arms of a seed share generation 0). Reduction = 1 - n_arm / n_baseline.
* Final best fitness per arm (mean, sd, min, max over seeds; change against the baseline).
* Jump-start (Figure 7): the children (generation >= 1) of each arm, inherited or fresh,
  from their `curve.csv`: the first evaluation's return, and the evaluation return over PPO
  updates (mean and sd over children).
* Which of the paper's claims the protocol can test, and why not where it cannot.

Figures are PNG (matplotlib, imported when drawing), tables CSV and Markdown; `analysis.json`
holds every number.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from jaxvox import stats
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign import structure as S
from jaxvox.codesign.runfolder import RunFolderError

#: the paper's claims (abstract, section 5); fewer robots to reach the baseline's best
PAPER_REDUCTION = {"lamarck": 42.0, "lamarck-cx": 37.0}
PAPER_FINAL_GAIN = 11.0
#: fewer PPO updates per robot: controllers barely learn. At 300 the best evaluation ranks
#: robots much as at 500 does (Spearman 0.75 over the cpu10h grid's 144 robots,
#: benchmarks/results/ga_power-bridgewalker-cpu10h-20261224.json)
MIN_UPDATES = 300
MIN_CHILD_GENERATIONS = 3      # fewer generations after generation 0: selection barely acts
#: tasks the paper reports as solved by the baseline (only the robots-to-reach claim applies)
SOLVED_BY_BASELINE = ("BridgeWalker-v0",)
SETTING_FIELDS = ("task", "population", "budget", "ppo_updates", "ppo_envs", "ppo_steps",
                  "eval_interval", "episode_steps", "mode", "elite_rate_low",
                  "elite_rate_high", "mutation_rate", "precision")
#: a setting's value in run folders written before the field existed
SETTING_DEFAULTS = {"precision": "float64"}


def arm_name(cfg: dict) -> str:
    cx = float(cfg.get("crossover_rate") or 0.0)
    base = cfg["method"]
    if cx == 0.0:
        return base
    return f"{base}-cx" if cx == 0.5 else f"{base}-cx{cx:g}"


@dataclasses.dataclass
class Run:
    path: Path
    cfg: dict
    x: np.ndarray              # (G,) robots trained after each finished generation
    best: np.ndarray           # (G,) best fitness so far after each finished generation
    children: list             # info dicts of trained robots of generation >= 1

    @property
    def arm(self) -> str:
        return arm_name(self.cfg)

    @property
    def complete(self) -> bool:
        return len(self.x) > 0 and self.x[-1] >= self.cfg["budget"]


def load_run(path: Path) -> Run:
    path = Path(path)
    cfg = rf.read_json(path / rf.CONFIG)
    if not isinstance(cfg, dict) or "task" not in cfg or "method" not in cfg:
        raise RunFolderError(f"{path / rf.CONFIG} is not a jaxvox.evolve config")
    xs, ys, children = [], [], []
    best = -math.inf
    for g in rf.finished_generations(path):
        rec = rf.read_json(rf.gen_dir(path, g) / rf.GENERATION)
        for slot in rec["born"]:
            info = rf.load_robot_info(path, g, slot)
            f = info["fitness"]
            if f is None:
                continue
            if math.isfinite(f):
                best = max(best, f)
            if g >= 1:
                info["curve"] = rf.robot_dir(path, g, slot) / "curve.csv"
                children.append(info)
        xs.append(int(rec["n_trained"]))
        ys.append(best)
    return Run(path, cfg, np.asarray(xs, np.int64), np.asarray(ys, np.float64), children)


def read_curve(path: Path) -> list[tuple[int, float]]:
    """(update, evaluation return) of the evaluations in a robot's curve.csv."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        raise RunFolderError(f"missing file {path}") from None
    try:
        return [(int(r["update"]), float(r["eval_return"])) for r in rows if r["eval_return"]]
    except (KeyError, ValueError) as e:
        raise RunFolderError(f"corrupt curve file {path} ({e})") from None


# ---------------------------------------------------------------------------------------------
# the numbers
# ---------------------------------------------------------------------------------------------


def setting_key(cfg: dict) -> tuple:
    return tuple(cfg.get(k, SETTING_DEFAULTS.get(k)) for k in SETTING_FIELDS)


def _stats(v) -> dict:
    v = np.asarray(v, np.float64)
    return {"n": int(len(v)), "mean": float(v.mean()),
            "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max())}


def first_reach(x, y, target) -> int | None:
    """Robots trained at the first generation whose best fitness reaches `target`."""
    hit = np.nonzero(np.asarray(y) >= target)[0]
    return int(np.asarray(x)[hit[0]]) if len(hit) else None


def reduction(n_arm, n_base) -> float | None:
    if n_arm is None or n_base is None:
        return None
    return 100.0 * (n_base - n_arm) / n_base


def arm_curve(runs: list[Run]) -> dict:
    """Mean, sd, min, max over seeds of the best-so-far curves (over their common length)."""
    G = min(len(r.x) for r in runs)
    xs = [tuple(r.x[:G]) for r in runs]
    if len(set(xs)) != 1:
        raise RunFolderError("runs of one arm trained different numbers of robots per "
                             "generation: " + ", ".join(str(r.path) for r in runs))
    ys = np.stack([r.best[:G] for r in runs])
    return {"x": np.asarray(xs[0]), "ys": ys, "mean": ys.mean(0),
            "sd": ys.std(0, ddof=1) if len(runs) > 1 else np.zeros(G),
            "min": ys.min(0), "max": ys.max(0), "seeds": [r.cfg["seed"] for r in runs],
            "complete": all(r.complete for r in runs) and
                        all(len(r.x) == G for r in runs)}


def jumpstart(runs: list[Run]) -> dict:
    """First evaluations and evaluation curves of an arm's children, by inherited/fresh."""
    out = {}
    for kind in ("inherited", "fresh"):
        kids = [(r.cfg["seed"], c) for r in runs for c in r.children
                if bool(c["inherited"]) == (kind == "inherited")]
        if not kids:
            continue
        first, first_upd, by_upd, whole, robots = [], [], {}, [], []
        for seed, c in kids:
            ev = read_curve(c["curve"])
            if not ev:
                continue
            first_upd.append(ev[0][0])
            first.append(ev[0][1])
            whole.append(float(np.mean([v for _, v in ev])))
            robots.append([seed, int(c["gen"]), int(c["id"]), S.body_hash(c["body"])])
            for u, v in ev:
                by_upd.setdefault(u, []).append(v)
        if not first:
            continue
        ups = sorted(by_upd)
        out[kind] = {
            "children": len(kids), "first_eval": _stats(first),
            "first_eval_updates": sorted(set(first_upd)),
            # per evaluated child: (seed, generation, slot, body hash), first evaluation,
            # mean over all its evaluations
            "values": {"robot": robots, "first_eval": first, "curve_mean": whole},
            "curve": {"update": ups,
                      "mean": [float(np.mean(by_upd[u])) for u in ups],
                      "sd": [float(np.std(by_upd[u], ddof=1)) if len(by_upd[u]) > 1 else 0.0
                             for u in ups],
                      "n": [len(by_upd[u]) for u in ups]}}
    return out


def contrast(a, b, resamples: int = 10_000, seed: int = 0) -> dict:
    """mean(a) - mean(b), with a 95% bootstrap interval (each group resampled on its own, with
    replacement) and the one-sided permutation p-value of a difference at least as large when
    the labels are exchanged. Children are treated as independent draws, which those of one
    run are not quite (they share parents and a population). Fixed `seed`: the same numbers
    each time."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    diff = float(a.mean() - b.mean())
    rng = np.random.default_rng(seed)
    boot = (a[rng.integers(0, len(a), (resamples, len(a)))].mean(1)
            - b[rng.integers(0, len(b), (resamples, len(b)))].mean(1))
    lo, hi = np.quantile(boot, [0.025, 0.975])
    pooled = rng.permuted(np.tile(np.concatenate([a, b]), (resamples, 1)), axis=1)
    perm = pooled[:, :len(a)].mean(1) - pooled[:, len(a):].mean(1)
    p = (1 + int(np.sum(perm >= diff - 1e-12 * max(1.0, abs(diff))))) / (resamples + 1)
    return {"n_a": int(len(a)), "n_b": int(len(b)), "diff": diff, "ci95": [float(lo), float(hi)],
            "p_one_sided": float(p)}


def paired_contrast(d, resamples: int = 10_000, seed: int = 0) -> dict:
    """mean(d) of paired differences `d`, with a 95% bootstrap interval (pairs resampled) and
    the one-sided sign-flip permutation p-value of a mean at least as large. Fixed `seed`."""
    d = np.asarray(d, np.float64)
    mean = float(d.mean())
    rng = np.random.default_rng(seed)
    lo, hi = np.quantile(d[rng.integers(0, len(d), (resamples, len(d)))].mean(1),
                         [0.025, 0.975])
    flips = (rng.integers(0, 2, (resamples, len(d))) * 2 - 1) * d
    p = (1 + int(np.sum(flips.mean(1) >= mean - 1e-12 * max(1.0, abs(mean))))) / (resamples + 1)
    return {"pairs": int(len(d)), "diff": mean, "ci95": [float(lo), float(hi)],
            "p_one_sided": float(p)}


def jumpstart_contrast(inh: dict, fresh: dict) -> dict:
    """Inherited children of an arm against the baseline's fresh ones: the first evaluation and
    the mean evaluation return over training, pooled (`contrast`) and seed by seed. Inherited
    children with a fresh twin (same seed, generation, slot and body) are also compared twin
    by twin (`paired`, from `paired_contrast`; None with fewer than 2 twins): the same body
    with the same PPO keys, started from inherited or fresh weights. The mutation-only lamarck
    arm's first children are all twins of the baseline's (both arms draw them from the
    seed's GA random stream and the shared generation 0); later generations part ways."""
    a, b = inh["values"], fresh["values"]
    twin = {tuple(r): i for i, r in enumerate(b["robot"])}
    pairs = [(i, twin[tuple(r)]) for i, r in enumerate(a["robot"]) if tuple(r) in twin]
    out = {}
    for measure in ("first_eval", "curve_mean"):
        c = contrast(a[measure], b[measure])
        twins = [a[measure][i] - b[measure][j] for i, j in pairs]
        c["paired"] = paired_contrast(twins) if len(pairs) >= 2 else None
        if c["paired"] is not None:
            c["paired"]["diffs"] = twins
        by_seed = {}
        for sd in sorted({r[0] for r in a["robot"]} & {r[0] for r in b["robot"]}):
            va = [v for r, v in zip(a["robot"], a[measure]) if r[0] == sd]
            vb = [v for r, v in zip(b["robot"], b[measure]) if r[0] == sd]
            by_seed[sd] = float(np.mean(va) - np.mean(vb))
        c["by_seed"] = by_seed
        c["seeds_ahead"] = sum(v > 0 for v in by_seed.values())
        out[measure] = c
    return out


def analyse_setting(runs: list[Run]) -> dict:
    cfg0 = runs[0].cfg
    arms: dict[str, list[Run]] = {}
    for r in runs:
        arms.setdefault(r.arm, []).append(r)
    order = sorted(arms, key=lambda a: (a != "lamarck-cx", a != "lamarck", a != "baseline", a))
    res = {"setting": {k: cfg0.get(k, SETTING_DEFAULTS.get(k)) for k in SETTING_FIELDS},
           "arms": {}}
    for a in order:
        rs = sorted(arms[a], key=lambda r: r.cfg["seed"])
        seeds = [r.cfg["seed"] for r in rs]
        if len(set(seeds)) != len(seeds):
            raise RunFolderError(f"arm {a} of {cfg0['task']} has two runs of one seed: "
                                 + ", ".join(str(r.path) for r in rs))
        c = arm_curve(rs)
        res["arms"][a] = {"runs": [str(r.path) for r in rs], "curve": c,
                          "final": _stats([r.best[-1] for r in rs]),
                          "final_by_seed": {r.cfg["seed"]: float(r.best[-1]) for r in rs},
                          "gen0_best": _stats([r.best[0] for r in rs]),
                          "jumpstart": jumpstart(rs), "runs_obj": rs}
    base = res["arms"].get("baseline")
    if base is not None:
        bc = base["curve"]
        target = float(bc["mean"][-1])
        n_base = first_reach(bc["x"], bc["mean"], target)
        base_runs = {r.cfg["seed"]: r for r in base["runs_obj"]}
        for a, d in res["arms"].items():
            n = first_reach(d["curve"]["x"], d["curve"]["mean"], target)
            per_seed = {}
            for r in d["runs_obj"]:
                b = base_runs.get(r.cfg["seed"])
                if b is None:
                    continue
                t = float(b.best[-1])
                nb = first_reach(b.x, b.best, t)
                na = first_reach(r.x, r.best, t)
                # an arm that never reaches the target counts as reaching it with its last
                # robot: an upper bound of its reduction (<= 0) for the verdict's test
                per_seed[r.cfg["seed"]] = {"target": t, "n_baseline": nb, "n_arm": na,
                                           "reduction_pct": reduction(na, nb),
                                           "reduction_bound_pct": reduction(
                                               na if na is not None else int(r.x[-1]), nb)}
            reds = [v["reduction_pct"] for v in per_seed.values()]
            d["reach"] = {"target": target, "n_baseline": n_base, "n_arm": n,
                          "budget": int(d["curve"]["x"][-1]),
                          "reduction_pct": reduction(n, n_base), "per_seed": per_seed,
                          "per_seed_reduction": _stats(reds) if reds and None not in reds
                          else None,
                          "per_seed_not_reached": sum(v is None for v in reds)}
            d["final_gain_pct"] = 100.0 * (d["final"]["mean"] - base["final"]["mean"]) / abs(
                base["final"]["mean"]) if base["final"]["mean"] != 0 else None
        fresh = base["jumpstart"].get("fresh")
        for a, d in res["arms"].items():
            inh = d["jumpstart"].get("inherited")
            if inh and fresh:
                d["jumpstart_contrast"] = jumpstart_contrast(inh, fresh)
    res["claims"] = claims(res)
    return res


def claims(res: dict) -> list[dict]:
    """What the setting can say about each of the paper's claims, and why not where not."""
    s, arms = res["setting"], res["arms"]
    seeds = min((d["final"]["n"] for d in arms.values()), default=0)
    common = []
    if s["ppo_updates"] < MIN_UPDATES:
        common.append(f"{s['ppo_updates']} PPO updates per robot (< {MIN_UPDATES}: the "
                      f"controllers barely learn)")
    if seeds < 2:
        common.append("one seed per arm (no spread)")
    if any(not d["curve"]["complete"] for d in arms.values()):
        common.append("some runs are not finished")
    # the GA's claims also need selection to act over several generations
    ga = list(common)
    kids = len(S.generation_schedule(s["budget"], s["population"], s["elite_rate_high"],
                                     s["elite_rate_low"]).children)
    if kids < MIN_CHILD_GENERATIONS:
        ga.append(f"{kids} generation{'s' if kids != 1 else ''} of children after generation "
                  f"0 ({s['budget']} robots per run, population {s['population']}): "
                  f"selection acts too few times")
    out = []
    base = arms.get("baseline")
    for a in ("lamarck", "lamarck-cx"):
        d = arms.get(a)
        why = list(ga)
        measured = None
        if d is None or base is None:
            why.append(f"no {'baseline' if base is None else a} arm")
        else:
            r = d["reach"]
            measured = ("not reached" if r["reduction_pct"] is None else
                        f"{r['reduction_pct']:.1f}% (mean curves: {r['n_arm']} vs "
                        f"{r['n_baseline']} robots)")
            if r["n_baseline"] is not None and r["n_baseline"] <= s["population"]:
                why.append("generation 0 (shared by the arms) already reaches the baseline's "
                           "final best, so every arm needs the same robots")
        out.append(_judged({"claim": f"{a}: fewer robots trained to reach the baseline's "
                                     f"final best",
                            "paper": f"{PAPER_REDUCTION[a]:.0f}% fewer", "measured": measured,
                            "testable": not why, "why_not": "; ".join(why)},
                           None if d is None or base is None else
                           [v["reduction_bound_pct"] for v in d["reach"]["per_seed"].values()],
                           PAPER_REDUCTION[a], "percent points of reduction, per seed"))
    for a in ("lamarck", "lamarck-cx"):
        d = arms.get(a)
        why = list(ga)
        measured = None
        if s["task"] in SOLVED_BY_BASELINE:
            why.append(f"the paper reports {s['task']} as solved by the baseline: only the "
                       f"robots-to-reach claim applies")
        if d is None or base is None:
            why.append(f"no {'baseline' if base is None else a} arm")
        elif d.get("final_gain_pct") is not None:
            measured = f"{d['final_gain_pct']:+.1f}%"
        diffs = None
        if d is not None and base is not None and base["final"]["mean"] != 0:
            fb = base["final_by_seed"]
            diffs = [100.0 * (v - fb[sd]) / abs(base["final"]["mean"])
                     for sd, v in d["final_by_seed"].items() if sd in fb]
        out.append(_judged({"claim": f"{a}: higher final best fitness than the baseline",
                            "paper": f"+{PAPER_FINAL_GAIN:.0f}%", "measured": measured,
                            "testable": not why, "why_not": "; ".join(why)},
                           diffs, PAPER_FINAL_GAIN,
                           "percent of the baseline's mean final best, per seed"))
    inh = [d["jumpstart"].get("inherited") for d in arms.values()]
    inh = [j for j in inh if j]
    fresh = base["jumpstart"].get("fresh") if base else None
    why = list(common)
    measured = None
    if not inh or not fresh:
        why.append("needs inherited children (a lamarck arm) and fresh ones (the baseline)")
    else:
        m_inh = np.average([j["first_eval"]["mean"] for j in inh],
                           weights=[j["first_eval"]["n"] for j in inh])
        measured = (f"first evaluation {m_inh:.4g} (inherited) vs "
                    f"{fresh['first_eval']['mean']:.4g} (fresh)")
        for a, d in arms.items():
            c = d.get("jumpstart_contrast", {}).get("first_eval")
            if c:
                pc = c["paired"]
                how = (f"{pc['pairs']} twins (same bodies)" if pc else
                       f"{c['n_a']} vs {c['n_b']} children")
                pc = pc or c
                measured += (f"; {a} {pc['diff']:+.4g} over {how}, 95% CI "
                             f"[{pc['ci95'][0]:+.4g}, {pc['ci95'][1]:+.4g}], p = "
                             f"{pc['p_one_sided']:.2g}, ahead in "
                             f"{c['seeds_ahead']}/{len(c['by_seed'])} seeds")
        first = max(u for j in inh + [fresh] for u in j["first_eval_updates"])
        if first > 0.1 * s["ppo_updates"]:
            why.append(f"the first evaluation comes at update {first}, late in "
                       f"{s['ppo_updates']} updates")
    fe = (arms.get("lamarck") or {}).get("jumpstart_contrast", {}).get("first_eval", {})
    if (fe.get("paired") or {}).get("diffs"):
        diffs, unit = fe["paired"]["diffs"], ("first evaluation, lamarck child minus its fresh "
                                              "twin (the baseline's child of the same body "
                                              "and PPO keys)")
    else:
        diffs, unit = list(fe.get("by_seed", {}).values()), (
            "first evaluation, mean of lamarck's children minus the baseline's, per seed")
    out.append(_judged({"claim": "inherited children start ahead of fresh ones (Figure 7)",
                        "paper": "higher returns from the first evaluation on",
                        "measured": measured, "testable": not why, "why_not": "; ".join(why)},
                       diffs, 0.0, unit))
    return out


def _judged(row: dict, diffs, effect: float, unit: str) -> dict:
    """`row` with its verdict (`jaxvox.stats.verdict` of the paired differences `diffs`
    against the paper's `effect`); "not testable" where the protocol cannot test the claim."""
    if not row["testable"] or not diffs:
        row["verdict"] = "not testable"
        row["test"] = None
    else:
        v = stats.verdict(diffs, effect)
        v["unit"] = unit
        row["verdict"], row["test"] = v["verdict"], v
    return row


def group(runs: list[Run]) -> dict[tuple, list[Run]]:
    out: dict[tuple, list[Run]] = {}
    for r in runs:
        out.setdefault(setting_key(r.cfg), []).append(r)
    return out


def expand(paths) -> list[Path]:
    """Run folders named, or inside the named experiment folders (their manifest's order)."""
    out = []
    for p in map(Path, paths):
        if (p / "experiment.json").exists():
            m = rf.read_json(p / "experiment.json")
            out += [p / r["folder"] for r in m["runs"] if (p / r["folder"] / rf.CONFIG).exists()]
        elif (p / rf.CONFIG).exists():
            out.append(p)
        else:
            raise RunFolderError(f"{p} is neither a run folder ({rf.CONFIG}) nor an "
                                 f"experiment folder (experiment.json)")
    return out


# ---------------------------------------------------------------------------------------------
# tables and figures
# ---------------------------------------------------------------------------------------------


def fmt(v, digits=4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if math.isfinite(v) else str(v)
    return str(v)


def md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _csv_cell(v):
    return "" if v is None else (repr(v) if isinstance(v, float) else v)


def write_table(out: Path, name: str, header, rows) -> list[Path]:
    rf.write_csv(out / f"{name}.csv", list(header), [[_csv_cell(v) for v in r] for r in rows])
    rf.write_bytes(out / f"{name}.md", md_table(header, rows).encode())
    return [out / f"{name}.csv", out / f"{name}.md"]


def tables(results: list[tuple[str, dict]]) -> dict[str, tuple[list, list]]:
    t = {k: ([], []) for k in ("final_fitness", "robots_to_reach", "robots_to_reach_per_seed",
                               "jumpstart_first_eval", "jumpstart_contrast", "claims",
                               "fitness_curves",
                               "jumpstart_curves")}

    def put(name, header, row):
        if not t[name][0]:
            t[name][0].extend(header)
        t[name][1].append(row)

    for name, res in results:
        for a, d in res["arms"].items():
            f = d["final"]
            put("final_fitness", ["setting", "arm", "seeds", "mean", "sd", "min", "max",
                                  "vs_baseline_pct", "gen0_best_mean"],
                [name, a, f["n"], f["mean"], f["sd"], f["min"], f["max"],
                 d.get("final_gain_pct"), d["gen0_best"]["mean"]])
            if "reach" in d:
                r = d["reach"]
                ps = r["per_seed_reduction"]
                put("robots_to_reach", ["setting", "arm", "target", "robots_to_reach",
                                        "baseline_robots", "budget", "reduction_pct",
                                        "paper_reduction_pct", "per_seed_reduction_mean",
                                        "per_seed_reduction_sd", "seeds_not_reached"],
                    [name, a, r["target"], r["n_arm"], r["n_baseline"], r["budget"],
                     r["reduction_pct"], PAPER_REDUCTION.get(a),
                     None if ps is None else ps["mean"], None if ps is None else ps["sd"],
                     r["per_seed_not_reached"]])
                for seed, v in r["per_seed"].items():
                    put("robots_to_reach_per_seed",
                        ["setting", "arm", "seed", "target", "robots_to_reach",
                         "baseline_robots", "reduction_pct"],
                        [name, a, seed, v["target"], v["n_arm"], v["n_baseline"],
                         v["reduction_pct"]])
            c = d["curve"]
            for i, x in enumerate(c["x"]):
                put("fitness_curves", ["setting", "arm", "robots_trained", "seeds", "mean",
                                       "sd", "min", "max"],
                    [name, a, int(x), len(c["seeds"]), float(c["mean"][i]), float(c["sd"][i]),
                     float(c["min"][i]), float(c["max"][i])])
            for kind, j in d["jumpstart"].items():
                fe = j["first_eval"]
                put("jumpstart_first_eval", ["setting", "arm", "children", "kind", "evaluated",
                                             "first_eval_update", "mean", "sd", "min", "max"],
                    [name, a, j["children"], kind, fe["n"],
                     "/".join(map(str, j["first_eval_updates"])), fe["mean"], fe["sd"],
                     fe["min"], fe["max"]])
                cv = j["curve"]
                for u, m, s, n in zip(cv["update"], cv["mean"], cv["sd"], cv["n"]):
                    put("jumpstart_curves", ["setting", "arm", "kind", "update", "children",
                                             "mean_eval_return", "sd"],
                        [name, a, kind, u, n, m, s])
            for measure, c in d.get("jumpstart_contrast", {}).items():
                pc = c["paired"] or {}
                put("jumpstart_contrast", ["setting", "arm", "measure", "inherited", "fresh",
                                           "difference", "ci95_low", "ci95_high",
                                           "p_one_sided", "seeds_ahead", "seeds", "twins",
                                           "twin_difference", "twin_ci95_low",
                                           "twin_ci95_high", "twin_p_one_sided"],
                    [name, a, measure, c["n_a"], c["n_b"], c["diff"], c["ci95"][0],
                     c["ci95"][1], c["p_one_sided"], c["seeds_ahead"], len(c["by_seed"]),
                     pc.get("pairs"), pc.get("diff"), pc.get("ci95", [None])[0],
                     pc.get("ci95", [None, None])[1], pc.get("p_one_sided")])
        for c in res["claims"]:
            v = c["test"] or {}
            ci = v.get("ci95") or [None, None]
            put("claims", ["setting", "claim", "paper", "measured", "verdict", "pairs",
                           "mean_difference", "ci95_low", "ci95_high", "p_one_sided",
                           "detectable_at_80pct_power", "pairs_for_paper_effect", "unit",
                           "testable", "why_not"],
                [name, c["claim"], c["paper"], c["measured"], c["verdict"], v.get("n"),
                 v.get("mean"), ci[0], ci[1], v.get("p_one_sided"), v.get("min_detectable"),
                 v.get("pairs_for_paper_effect"), v.get("unit"),
                 "yes" if c["testable"] else "no", c["why_not"] or "-"])
    return t


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def fitness_figure(name: str, res: dict):
    """Figure 6: best fitness so far against robots trained, mean and min-max over seeds."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for a, d in res["arms"].items():
        c = d["curve"]
        n = len(c["seeds"])
        ax.step(c["x"], c["mean"], where="post", marker="o", ms=3,
                label=f"{a} ({n} seed{'s' * (n > 1)})")
        if n > 1:
            ax.fill_between(c["x"], c["min"], c["max"], step="post", alpha=0.2)
    base = res["arms"].get("baseline")
    if base is not None:
        ax.axhline(base["reach"]["target"], color="grey", ls=":", lw=1,
                   label="baseline's final best (mean)")
    ax.set_xlabel("robots trained")
    ax.set_ylabel("best fitness so far")
    ax.set_title(f"{name}: best fitness (mean, min-max over seeds)", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def jumpstart_figure(name: str, res: dict):
    """Figure 7: evaluation return of the children over PPO updates, inherited vs fresh."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    drawn = False
    for a, d in res["arms"].items():
        for kind, j in d["jumpstart"].items():
            cv = j["curve"]
            u, m, s = (np.asarray(cv[k], np.float64) for k in ("update", "mean", "sd"))
            ax.plot(u, m, marker=".", label=f"{a} children, {kind} (n={j['children']})")
            ax.fill_between(u, m - s, m + s, alpha=0.15)
            drawn = True
    ax.set_xlabel("PPO update")
    ax.set_ylabel("evaluation return (mean +- sd)")
    ax.set_title(f"{name}: children's learning curves", fontsize=10)
    if drawn:
        ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def png_bytes(fig) -> bytes:
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    _plt().close(fig)
    return buf.getvalue()


def setting_names(keys: list[tuple]) -> dict[tuple, str]:
    """The task, or the task and what differs where one task has several settings."""
    names = {}
    for k in keys:
        same = [o for o in keys if o[0] == k[0]]
        if len(same) == 1:
            names[k] = k[0]
        else:
            diff = [f"{f}{v}" for i, (f, v) in enumerate(zip(SETTING_FIELDS, k))
                    if i and len({o[i] for o in same}) > 1]
            names[k] = f"{k[0]}-" + "-".join(str(d) for d in diff)
    return names


def analyse(paths, out: Path | None = None, figures: bool = True) -> dict:
    """Analyse run folders (or experiment folders); write tables, figures and analysis.json
    to `out` when given. Returns {"settings": [(name, result)], "tables", "files"}."""
    runs = [r for r in map(load_run, expand(paths)) if len(r.x)]   # not yet started: left out
    if not runs:
        raise RunFolderError("no run folder with a finished generation to analyse")
    groups = group(runs)
    names = setting_names(list(groups))
    results = [(names[k], analyse_setting(rs)) for k, rs in groups.items()]
    t = tables(results)
    files: list[Path] = []
    if out is not None:
        out = Path(out)
        for name, (header, rows) in t.items():
            if rows:
                files += write_table(out, name, header, rows)
        if figures:
            for name, res in results:
                slug = name.replace("/", "_")
                for kind, fn in (("fitness", fitness_figure), ("jumpstart", jumpstart_figure)):
                    if kind == "jumpstart" and not any(d["jumpstart"] for d in
                                                       res["arms"].values()):
                        continue
                    p = out / f"{kind}_{slug}.png"
                    rf.write_bytes(p, png_bytes(fn(name, res)))
                    files.append(p)
        rf.write_json(out / "analysis.json", [(n, _jsonable(r)) for n, r in results])
        files.append(out / "analysis.json")
        rf.write_bytes(out / "README.md", summary_md(results, t, files, out).encode())
        files.append(out / "README.md")
    return {"settings": results, "tables": t, "files": files}


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items() if k != "runs_obj"}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    return v


#: the tables a summary shows (name -> title), in this order
HEADLINE_TABLES = {
    "claims": "What this protocol can and cannot test",
    "robots_to_reach": "Robots trained to reach the baseline's final best",
    "final_fitness": "Final best fitness",
    "jumpstart_first_eval": "Jump-start: first evaluation of children",
    "jumpstart_contrast": "Jump-start: inherited minus fresh children (bootstrap 95% CI, "
                          "one-sided permutation p)",
}


def summary_md(results, t, files, out: Path) -> str:
    parts = ["# Co-design analysis\n",
             "Generated by `python -m jaxvox.analysis` from the run folders alone.\n"]
    for name, res in results:
        s = res["setting"]
        parts.append(f"## {name}\n\npopulation {s['population']}, {s['budget']} robots per "
                     f"run, {s['ppo_updates']} PPO updates of {s['ppo_envs']} envs x "
                     f"{s['ppo_steps']} steps, evaluation every {s['eval_interval']}, "
                     f"episodes {s['episode_steps'] or 'of the task'}\n")
        for f in files:
            if f.suffix == ".png" and f.stem.endswith(name.replace("/", "_")):
                parts.append(f"![{f.stem}]({f.name})\n")
    for name, title in HEADLINE_TABLES.items():
        header, rows = t[name]
        if rows:
            parts.append(f"## {title}\n\n" + md_table(header, rows))
    return "\n".join(parts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxvox.analysis",
                                description="Figures 6 and 7 and the paper's measurements "
                                            "(robots to reach the baseline's best, final "
                                            "fitness, jump-start) from run folders.")
    p.add_argument("paths", nargs="+", help="run folders and/or experiment folders")
    p.add_argument("--out", default=None,
                   help="folder for the tables and figures (default: EXP/analysis for one "
                        "experiment folder, else ./analysis)")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    ns = p.parse_args(argv)
    out = ns.out
    if out is None:
        one = Path(ns.paths[0])
        out = one / "analysis" if len(ns.paths) == 1 and (one / "experiment.json").exists() \
            else Path("analysis")
    try:
        res = analyse(ns.paths, Path(out), figures=not ns.no_figures)
    except RunFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for name, (header, rows) in res["tables"].items():
        if name in HEADLINE_TABLES and rows:
            print(f"\n{name}:\n" + md_table(header, rows))
    print(f"wrote {len(res['files'])} files to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
