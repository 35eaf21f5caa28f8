"""jaxvox.analysis on hand-made run folders whose numbers are worked out by hand below."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from handmade import JUMP_FRESH, JUMP_INHERITED, make_run
from jaxvox import analysis as an


# population 4, 2 elites: robots trained after each generation 4, 6, 8, 10.
# best fitness so far after each generation, per arm and seed (generation 0 shared per seed)
BEST = {
    "baseline": {0: [1.0, 1.0, 2.0, 3.0], 1: [0.5, 1.5, 2.0, 2.5]},
    "lamarck": {0: [1.0, 3.0, 3.5, 4.0], 1: [0.5, 2.0, 3.0, 3.0]},
    "lamarck-cx": {0: [1.0, 2.0, 2.5, 3.0], 1: [0.5, 1.0, 2.5, 3.0]},
}
ARM = {"baseline": ("baseline", 0.0), "lamarck": ("lamarck", 0.0),
       "lamarck-cx": ("lamarck", 0.5)}


def make_grid(root: Path, task="Carrier-v0", ppo_updates=600, best=BEST) -> dict:
    robots = {}
    for arm, seeds in best.items():
        for seed, curve in seeds.items():
            p = root / f"{task}-{arm}-s{seed}"
            robots[(arm, seed)] = make_run(p, curve, task=task, method=ARM[arm][0],
                                           crossover_rate=ARM[arm][1], seed=seed,
                                           ppo_updates=ppo_updates)
    return robots


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_numbers_match_the_hand_computation(tmp_path):
    robots = make_grid(tmp_path)
    out = tmp_path / "analysis"
    res = an.analyse(sorted(tmp_path.glob("Carrier-v0-*")), out)
    (name, s), = res["settings"]
    assert name == "Carrier-v0" and list(s["arms"]) == ["lamarck-cx", "lamarck", "baseline"]
    base, lam, cx = (s["arms"][a] for a in ("baseline", "lamarck", "lamarck-cx"))
    assert base["curve"]["x"].tolist() == [4, 6, 8, 10]
    assert base["curve"]["mean"].tolist() == [0.75, 1.25, 2.0, 2.75]
    assert lam["curve"]["mean"].tolist() == [0.75, 2.5, 3.25, 3.5]
    # target: the baseline's final mean 2.75, which its mean curve reaches at 10 robots;
    # lamarck's mean curve reaches it at 8 robots (3.25), lamarck-cx's at 10 (3.0)
    assert base["reach"]["target"] == 2.75 and base["reach"]["n_baseline"] == 10
    assert lam["reach"]["n_arm"] == 8 and lam["reach"]["reduction_pct"] == pytest.approx(20.0)
    assert cx["reach"]["n_arm"] == 10 and cx["reach"]["reduction_pct"] == pytest.approx(0.0)
    # per seed: seed 0 target 3.0 (baseline at 10; lamarck at 6: 40%), seed 1 target 2.5
    # (baseline at 10; lamarck at 8: 20%): mean 30%, sd 14.14
    ps = lam["reach"]["per_seed"]
    assert (ps[0]["n_arm"], ps[0]["n_baseline"], ps[1]["n_arm"]) == (6, 10, 8)
    assert lam["reach"]["per_seed_reduction"]["mean"] == pytest.approx(30.0)
    assert lam["reach"]["per_seed_reduction"]["sd"] == pytest.approx(np.sqrt(200.0))
    # final best: baseline 3.0 / 2.5, lamarck 4.0 / 3.0: +27.27%; lamarck-cx 3.0 / 3.0: +9.09%
    assert base["final"]["mean"] == 2.75 and base["final"]["sd"] == pytest.approx(0.5 / 2 ** 0.5)
    assert lam["final_gain_pct"] == pytest.approx(100 * 0.75 / 2.75)
    assert cx["final_gain_pct"] == pytest.approx(100 * 0.25 / 2.75)
    # jump-start: each child's first evaluation is its fitness - 0.5 (inherited) or - 2.0
    for arm, d, jump, kind in (("lamarck", lam, JUMP_INHERITED, "inherited"),
                               ("baseline", base, JUMP_FRESH, "fresh")):
        kids = [r["fitness"] for s_ in (0, 1) for (g, _), r in robots[(arm, s_)].items() if g]
        assert list(d["jumpstart"]) == [kind] and d["jumpstart"][kind]["children"] == 12
        assert d["jumpstart"][kind]["first_eval"]["mean"] == pytest.approx(np.mean(kids) - jump)
        assert d["jumpstart"][kind]["first_eval_updates"] == [0]
        assert d["jumpstart"][kind]["curve"]["update"] == [0, 2, 4]
        assert d["jumpstart"][kind]["curve"]["mean"][2] == pytest.approx(np.mean(kids))

    # inherited minus fresh: each child's first evaluation is its fitness - 0.5 or - 2.0, its
    # curve (fitness - jump, fitness - 0.25, fitness) has the mean fitness - (jump + 0.25) / 3
    kid_fit = {(arm, s_): [r["fitness"] for (g, _), r in robots[(arm, s_)].items() if g]
               for arm in ("lamarck", "baseline") for s_ in (0, 1)}
    lam_kids = kid_fit[("lamarck", 0)] + kid_fit[("lamarck", 1)]
    base_kids = kid_fit[("baseline", 0)] + kid_fit[("baseline", 1)]
    js = lam["jumpstart_contrast"]
    gap = np.mean(lam_kids) - np.mean(base_kids)
    assert js["first_eval"]["diff"] == pytest.approx(gap + JUMP_FRESH - JUMP_INHERITED)
    assert js["curve_mean"]["diff"] == pytest.approx(gap + (JUMP_FRESH - JUMP_INHERITED) / 3)
    for sd in (0, 1):
        assert js["first_eval"]["by_seed"][sd] == pytest.approx(
            np.mean(kid_fit[("lamarck", sd)]) - np.mean(kid_fit[("baseline", sd)])
            + JUMP_FRESH - JUMP_INHERITED)
    assert "jumpstart_contrast" not in base
    assert js["first_eval"]["paired"] is None          # other bodies than the baseline's
    # the file lists both measures of both lamarck arms
    con = rows(out / "jumpstart_contrast.csv")
    assert [(r["arm"], r["measure"]) for r in con] == [
        (a, m) for a in ("lamarck-cx", "lamarck") for m in ("first_eval", "curve_mean")]

    # the files: tables as CSV and Markdown, figures as PNG, every claim testable here
    red = {r["arm"]: r for r in rows(out / "robots_to_reach.csv")}
    assert float(red["lamarck"]["reduction_pct"]) == pytest.approx(20.0)
    assert red["lamarck"]["robots_to_reach"] == "8" and red["baseline"]["robots_to_reach"] == "10"
    assert float(red["lamarck"]["paper_reduction_pct"]) == 42.0
    assert "| Carrier-v0 | lamarck | 2.75 | 8 | 10 | 10 | 20 | 42 | 30 |" in \
        (out / "robots_to_reach.md").read_text()
    fin = {r["arm"]: r for r in rows(out / "final_fitness.csv")}
    assert float(fin["lamarck"]["mean"]) == 3.5 and fin["lamarck"]["seeds"] == "2"
    assert len(rows(out / "fitness_curves.csv")) == 12
    for fig in ("fitness_Carrier-v0.png", "jumpstart_Carrier-v0.png"):
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    claims = rows(out / "claims.csv")
    assert len(claims) == 5 and all(c["testable"] == "yes" for c in claims), claims
    assert "20.0%" in claims[0]["measured"]
    assert "lamarck +" in claims[4]["measured"] and "95% CI" in claims[4]["measured"]
    summary = (out / "README.md").read_text()
    assert "![fitness_Carrier-v0](fitness_Carrier-v0.png)" in summary
    assert json.loads((out / "analysis.json").read_text())[0][0] == "Carrier-v0"


def test_claims_the_protocol_cannot_test(tmp_path):
    # BridgeWalker-v0, 3 PPO updates, one seed, and generation 0 already as good as the end
    flat = {a: {0: [2.0, 2.0, 2.0, 2.0] if a == "baseline" else c[0]} for a, c in BEST.items()}
    flat["lamarck"][0] = [2.0, 3.0, 3.0, 3.0]
    flat["lamarck-cx"][0] = [2.0, 2.0, 2.5, 2.5]
    make_grid(tmp_path, task="BridgeWalker-v0", ppo_updates=3, best=flat)
    res = an.analyse([tmp_path / f"BridgeWalker-v0-{a}-s0" for a in BEST])
    claims = res["settings"][0][1]["claims"]
    assert not any(c["testable"] for c in claims)
    why = " ".join(c["why_not"] for c in claims)
    for reason in ("3 PPO updates per robot", "one seed per arm",
                   "generation 0 (shared by the arms) already reaches",
                   "solved by the baseline"):
        assert reason in why, (reason, why)
    # one generation of children is too few for the GA's claims, not for the jump-start's
    make_grid(tmp_path / "short", best={a: {sd: c[:2] for sd, c in seeds.items()}
                                        for a, seeds in BEST.items()})
    res_short = an.analyse([tmp_path / "short" / f"Carrier-v0-{a}-s{sd}" for a in BEST
                            for sd in (0, 1)])
    short = {c["claim"]: c for c in res_short["settings"][0][1]["claims"]}
    for claim, c in short.items():
        assert ("1 generation of children after generation 0" in c["why_not"]) == \
            ("Figure 7" not in claim), (claim, c["why_not"])
    # robots to reach: every arm at generation 0 (4 robots), a 0% reduction
    reach = res["settings"][0][1]["arms"]["lamarck"]["reach"]
    assert (reach["n_arm"], reach["n_baseline"], reach["reduction_pct"]) == (4, 4, 0.0)


def test_not_reached_and_cli(tmp_path, capsys):
    worse = {"baseline": {0: [1.0, 2.0, 3.0, 4.0]}, "lamarck": {0: [1.0, 1.5, 2.0, 3.5]}}
    make_grid(tmp_path, best=worse)
    started = tmp_path / "Carrier-v0-lamarck-s1"       # a run with no finished generation yet
    started.mkdir()
    (started / "config.json").write_text((tmp_path / "Carrier-v0-lamarck-s0" / "config.json")
                                         .read_text().replace('"seed": 0', '"seed": 1'))
    out = tmp_path / "out"
    assert an.main([*map(str, sorted(tmp_path.glob("Carrier-*"))), "--out", str(out),
                    "--no-figures"]) == 0
    printed = capsys.readouterr().out
    red = {r["arm"]: r for r in rows(out / "robots_to_reach.csv")}
    assert red["lamarck"]["robots_to_reach"] == "" and red["lamarck"]["reduction_pct"] == ""
    assert [r["seeds"] for r in rows(out / "final_fitness.csv")] == ["1", "1"]
    assert "| Carrier-v0 | lamarck | 4 | - | 10 |" in printed
    assert not list(out.glob("*.png"))
    assert an.main([str(tmp_path / "nope")]) == 2
    assert "neither a run folder" in capsys.readouterr().err


def test_contrast_interval_and_permutation_p():
    rng = np.random.default_rng(1)
    a, b = rng.normal(1.0, 1.0, 18), rng.normal(0.0, 1.0, 18)
    c = an.contrast(a, b)
    assert c["diff"] == pytest.approx(a.mean() - b.mean())
    assert c["ci95"][0] < c["diff"] < c["ci95"][1]
    # the bootstrap interval's half-width is near 1.96 standard errors
    se = np.sqrt(a.var(ddof=1) / 18 + b.var(ddof=1) / 18)
    assert (c["ci95"][1] - c["ci95"][0]) / 2 == pytest.approx(1.96 * se, rel=0.15)
    assert c == an.contrast(a, b)                         # the same numbers each time
    # fully separated groups: no relabelling does as well, p is 1 / (resamples + 1)
    far = an.contrast(b + 100.0, b, resamples=999)
    assert far["p_one_sided"] == pytest.approx(1 / 1000)
    # a group against itself: no difference, p near one half or above
    same = an.contrast(a, a)
    assert same["diff"] == 0.0 and same["p_one_sided"] > 0.4
    # the wrong direction: p near 1
    assert an.contrast(b, a)["p_one_sided"] > 0.95


def test_twins_paired_where_the_lamarck_arm_has_the_baselines_bodies(tmp_path):
    # as in the runner: mutation-only lamarck and the baseline of one seed draw the same
    # children's bodies into the same slots (children_key 0 for both); lamarck-cx other ones
    best = {a: {sd: c for sd, c in seeds.items()} for a, seeds in BEST.items()}
    robots = {}
    for arm, seeds in best.items():
        for sd, curve in seeds.items():
            robots[(arm, sd)] = make_run(
                tmp_path / f"Carrier-v0-{arm}-s{sd}", curve, method=ARM[arm][0],
                crossover_rate=ARM[arm][1], seed=sd, ppo_updates=600,
                children_key=0 if arm != "lamarck-cx" else 1)
    res = an.analyse(sorted(tmp_path.glob("Carrier-v0-*")), tmp_path / "analysis")
    arms = res["settings"][0][1]["arms"]
    pc = arms["lamarck"]["jumpstart_contrast"]["first_eval"]["paired"]
    lam, bl = robots[("lamarck", 0)], robots[("baseline", 0)]
    twins = [(lam[k]["fitness"] - JUMP_INHERITED) - (bl[k]["fitness"] - JUMP_FRESH)
             for sd in (0, 1) for lam, bl in [(robots[("lamarck", sd)],
                                                robots[("baseline", sd)])]
             for k in lam if k[0] > 0 and k in bl and
             np.array_equal(lam[k]["body"], bl[k]["body"])]
    # generation 1 (2 children per seed) follows the shared generation 0: twins throughout
    assert sum(k[0] == 1 for sd in (0, 1) for k in robots[("lamarck", sd)]) == 4
    assert 4 <= pc["pairs"] == len(twins) < 12
    assert pc["diff"] == pytest.approx(np.mean(twins))
    assert pc["ci95"][0] <= pc["diff"] <= pc["ci95"][1]
    assert arms["lamarck-cx"]["jumpstart_contrast"]["first_eval"]["paired"] is None
    claim = res["settings"][0][1]["claims"][-1]["measured"]
    assert "lamarck +" in claim and f"over {len(twins)} twins (same bodies)" in claim, claim
    row = [r for r in rows(tmp_path / "analysis" / "jumpstart_contrast.csv")
           if r["arm"] == "lamarck" and r["measure"] == "first_eval"][0]
    assert row["twins"] == str(len(twins))
    assert float(row["twin_difference"]) == pytest.approx(pc["diff"])


def test_paired_contrast_sign_flips():
    d = np.array([0.3, 0.5, 0.2, 0.4, 0.6, 0.1, 0.35, 0.45])
    c = an.paired_contrast(d, resamples=4999)
    assert c["pairs"] == 8 and c["diff"] == pytest.approx(d.mean())
    # every difference positive: only the all-plus sign pattern (1 in 256) does as well
    assert c["p_one_sided"] == pytest.approx(1 / 256, abs=0.003)
    assert c["ci95"][0] > 0
    assert an.paired_contrast(d * np.array([1, -1] * 4))["p_one_sided"] > 0.1


def test_verdicts_are_computed_from_the_seeds(tmp_path):
    # 5 seeds: lamarck reaches the baseline's final best at 6 robots in every seed (40 %
    # fewer) and ends 1.0 higher; lamarck-cx never reaches it and ends 1.0 lower
    best = {"baseline": {}, "lamarck": {}, "lamarck-cx": {}}
    for sd in range(5):
        top = 3.0 + 0.1 * sd
        best["baseline"][sd] = [1.0, 1.0, 2.0, top]
        best["lamarck"][sd] = [1.0, top, top + 0.5, top + 1.0]
        best["lamarck-cx"][sd] = [1.0, 1.0, 1.5, top - 1.0]
    make_grid(tmp_path, best=best)
    out = tmp_path / "analysis"
    res = an.analyse(sorted(tmp_path.glob("Carrier-v0-*")), out, figures=False)
    claims = {c["claim"].split(":")[0] + (" reach" if "reach" in c["claim"] else " final"
                                          if "final" in c["claim"] else ""): c
              for c in res["settings"][0][1]["claims"]}
    reach, final = claims["lamarck reach"], claims["lamarck final"]
    assert reach["verdict"] == "reproduced" and reach["test"]["mean"] == pytest.approx(40.0)
    assert reach["test"]["p_one_sided"] == 1 / 32 and reach["test"]["n"] == 5
    gain = [100 * 1.0 / np.mean([3.0 + 0.1 * s for s in range(5)])] * 5
    assert final["verdict"] == "reproduced"
    assert final["test"]["mean"] == pytest.approx(np.mean(gain))
    # never reached: counted as reaching with the last robot (0 %); 37 % is ruled out
    cx_reach, cx_final = claims["lamarck-cx reach"], claims["lamarck-cx final"]
    assert cx_reach["verdict"] == "not reproduced" and cx_reach["test"]["ci95"] == [0.0, 0.0]
    assert cx_final["verdict"] == "not reproduced" and cx_final["test"]["mean"] < 0
    table = rows(out / "claims.csv")
    assert [r["verdict"] for r in table[:4]] == ["reproduced", "not reproduced",
                                                  "reproduced", "not reproduced"]
    assert all(r["pairs"] == "5" for r in table[:4])
    # 4 seeds: no sign pattern can reach p <= 0.05, so nothing is reproduced
    for arm in best:
        shutil.rmtree(tmp_path / f"Carrier-v0-{arm}-s4")
    res4 = an.analyse(sorted(tmp_path.glob("Carrier-v0-*")), figures=False)
    lam4 = [c for c in res4["settings"][0][1]["claims"] if c["claim"].startswith("lamarck:")]
    # the final gain (~31 %, every seed) is not significant; nor is +11 % ruled out
    assert lam4[1]["verdict"] == "undecided at this power"
    assert lam4[1]["test"]["p_one_sided"] == 1 / 16
    assert all(c["test"]["min_detectable"] == float("inf") for c in lam4)
    # 40 % in every seed: an interval of one point, below the paper's 42 %
    assert lam4[0]["verdict"] == "not reproduced"
