"""python -m jaxvox.experiment: protocols, the grid, generation 0 shared by the arms, resume
after a kill, skipping finished runs.

Most tests replace `jaxvox.evolve.main` by a stand-in GA that writes run folders of evolve's
layout in no time (the runner only ever calls evolve's command line, and reads run folders);
one test (JAXVOX_SLOW_TESTS=1) runs the real tiny protocol end to end (a kill, a resume, the
analysis, the report).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import faults
from handmade import curve_rows
from jaxvox import evolve
from jaxvox import analysis as an
from jaxvox import experiment as ex
from jaxvox import manifest as mf
from jaxvox import protocols
from jaxvox.codesign import loop
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign import structure as S

ROOT = Path(__file__).resolve().parent.parent
FAULTS = ROOT / "tests" / "faults.py"      # a command with a fault injected


class Killed(BaseException):
    """Stands in for kill -9: nothing after the raise runs."""


def folder_files(run: Path) -> dict[str, bytes]:
    return {str(f.relative_to(run)): f.read_bytes() for f in sorted(run.rglob("*"))
            if f.is_file() and f.suffix not in (".png", ".gif")}


class FakeEvolve:
    """evolve.main's contract on the folder: --out makes a run (refusing a used folder),
    --resume continues one from its finished generations; a generation is committed by its
    generation.json; best.gif at the end. Fitness: generation 0 depends on the seed only."""

    def __init__(self, kill=None):
        self.calls: list[tuple[str, str]] = []
        self.kill = kill                       # (run folder name, generation) to die in

    def __call__(self, argv):
        ns = evolve.parser().parse_args(argv)
        if ns.resume:
            out = Path(ns.resume)
            cfg = ex.saved_config(out)
        else:
            cfg, out = evolve.config_from_args(ns), Path(ns.out)
            if out.exists() and any(out.iterdir()):
                return 2
            out.mkdir(parents=True, exist_ok=True)
            rf.write_json(out / rf.CONFIG, cfg.to_json())
        self.calls.append((out.name, "resume" if ns.resume else "new"))
        sched = S.generation_schedule(cfg.budget, cfg.population, cfg.elite_rate_high,
                                      cfg.elite_rate_low)
        recs = [rf.read_json(rf.gen_dir(out, g) / rf.GENERATION)
                for g in rf.finished_generations(out)]
        for g in range(len(recs), len(sched.cumulative)):
            n_prev = recs[-1]["n_trained"] if recs else 0
            n_new = sched.cumulative[g] - n_prev
            if g == 0:
                slots, pop = list(range(cfg.population)), [None] * cfg.population
            else:
                pop = [tuple(s) for s in recs[-1]["slots"]]
                fit = recs[-1]["fitness"]
                slots = sorted(sorted(range(cfg.population), key=lambda i: fit[i])[:n_new])
            fitness = list(recs[-1]["fitness"]) if recs else [None] * cfg.population
            for slot in slots:
                lam = cfg.method == "lamarck"
                f = 0.1 * cfg.seed + 0.01 * slot + (g * (1.0 + lam + cfg.crossover_rate)
                                                    if g else 0.0)
                body = S.sample_body(np.random.default_rng([cfg.seed, g, slot]))
                info = {"gen": g, "id": slot, "body": body,
                        "operator": "sample" if g == 0 else "mutation",
                        "parents": [] if g == 0 else [list(pop[(slot + 1) % len(pop)])],
                        "cut": None, "inherited": bool(g and lam), "trained": True,
                        "fitness": f, "best_update": 4}
                rf.save_robot(out, info, None, curve_rows(f, info["inherited"]))
                if self.kill == (out.name, g):
                    raise Killed                   # after its first robot was written
                pop[slot], fitness[slot] = (g, slot), f
            rec = {"gen": g, "n_trained": sched.cumulative[g], "slots": [list(p) for p in pop],
                   "survivors": [], "born": slots, "fitness": fitness}
            rf.write_json(rf.gen_dir(out, g) / rf.GENERATION, rec)
            recs.append(rec)
            rf.write_fitness_csv(out, recs)
        (out / "best.gif").write_bytes(b"GIF89a fake")
        return 0


def test_protocols_are_the_papers_and_stated():
    p = protocols.PROTOCOLS["paper"]
    want = {"BridgeWalker-v0": 250, "Carrier-v0": 500, "Carrier-v1": 330,
            "BidirectionalWalker-v0": 750, "ObstacleTraverser-v1": 750, "Pusher-v0": 750}
    assert set(p.tasks) == set(want) and p.tasks[0] == "BridgeWalker-v0"
    specs = protocols.grid(p, list(protocols.ARMS))
    assert len(specs) == 6 * 3 * 3
    for s in specs:
        cfg = protocols.config_of(s)
        assert (cfg.task, cfg.population, cfg.budget, cfg.ppo_updates, cfg.eval_interval,
                cfg.ppo_envs, cfg.ppo_steps) == (s.task, 25, want[s.task], 1000, 50, 4, 128)
        assert (cfg.method, cfg.crossover_rate) == protocols.ARMS[s.arm]
    assert {s.seed for s in specs} == {0, 1, 2}
    assert protocols.config_of(specs[0]).crossover_rate == 0.5 and specs[0].arm == "lamarck-cx"
    for name in ("paper", "cpu10h", "ga-cpu"):
        assert protocols.PROTOCOLS[name].for_results
        assert protocols.PROTOCOLS[name].ppo_updates >= an.MIN_UPDATES
    # ga-cpu tests the GA's claims: >= 5 generations of children, >= 5 seeds (with 4 no sign
    # pattern of the paired test reaches p <= 0.05), population >= 10, >= 300 updates
    ga = protocols.PROTOCOLS["ga-cpu"]
    kids = S.generation_schedule(ga.budget, ga.population).children
    assert len(kids) >= 5 and len(ga.seeds) >= 5 and ga.population >= 10
    assert ga.tasks == ("Carrier-v0",) and ga.robot_updates("Carrier-v0", 3) * 5 == 150_000
    dry = protocols.describe(ga, list(protocols.ARMS), True)
    assert "Carrier-v0: ~20.8 h at 0.5 s per robot-update" in dry and "cost: ~20.8 h" in dry
    assert not protocols.PROTOCOLS["tiny"].for_results
    short = protocols.customise(protocols.PROTOCOLS["cpu10h"], ppo_updates=100)
    assert short.name == "cpu10h+ppo_updates=100" and not short.for_results
    assert protocols.customise(protocols.PROTOCOLS["paper"], tasks=["Carrier-v0"]).name == "paper"
    # robot-updates: BridgeWalker-v0, 3 arms sharing generation 0: (250 + 2 x 225) x 1000
    assert p.robot_updates("BridgeWalker-v0", 3) == 700_000
    assert p.robot_updates("BridgeWalker-v0", 3, share_gen0=False) == 750_000
    help_ = ex.parser().format_help()
    for text in ("cpu10h: ", "population 10, 16 robots per run", "paper: ",
                 "Carrier-v1 330", "tiny: "):
        assert text in help_, text


def test_grid_kill_resume_skip(tmp_path, monkeypatch, capsys):
    exp = tmp_path / "exp"
    fake = FakeEvolve(kill=("Walker-v0-lamarck-s0", 1))
    monkeypatch.setattr(evolve, "main", fake)
    args = ["--protocol", "tiny", "--seeds", "0", "1", "--out", str(exp), "--no-progress",
            "--one-by-one"]
    with pytest.raises(Killed):
        ex.main(args)
    # run 1 died in its generation 1: generation 0 copied from run 0, nothing else finished
    assert fake.calls == [("Walker-v0-lamarck-cx-s0", "new"), ("Walker-v0-lamarck-s0", "resume")]
    m = json.loads((exp / mf.MANIFEST).read_text())
    assert [r["status"] for r in m["runs"][:3]] == ["done", "running", "pending"]
    assert m["runs"][1]["gen0_from"] == "Walker-v0/lamarck-cx/s0"
    assert m["protocol"]["name"] == "tiny" and m["protocol"]["seeds"] == [0, 1]
    assert m["runs"][1]["evolve_args"][:6] == ["--task", "Walker-v0", "--method", "lamarck",
                                               "--crossover-rate", "0.0"]
    lam = exp / "Walker-v0-lamarck-s0"
    assert rf.finished_generations(lam) == [0]
    assert list((lam / "gen_01").glob("id_*/info.json"))          # half written, as a kill
    first = folder_files(exp / "Walker-v0-lamarck-cx-s0")
    stamp = (exp / "Walker-v0-lamarck-cx-s0" / "best.gif").stat().st_mtime_ns
    (exp / "Walker-v0-baseline-s0.seeding").mkdir()                 # a killed copy's leftover
    (exp / "Walker-v0-baseline-s0.seeding" / "junk").write_text("x")
    capsys.readouterr()

    fake.calls.clear()
    fake.kill = None
    assert ex.main(["--resume", str(exp)]) == 0
    printed = capsys.readouterr().out
    assert fake.calls == [("Walker-v0-lamarck-s0", "resume"), ("Walker-v0-baseline-s0", "resume"),
                          ("Walker-v0-lamarck-cx-s1", "new"), ("Walker-v0-lamarck-s1", "resume"),
                          ("Walker-v0-baseline-s1", "resume")]
    assert "[1/6] Walker-v0/lamarck-cx/s0: finished, skipped" in printed
    assert folder_files(exp / "Walker-v0-lamarck-cx-s0") == first
    assert (exp / "Walker-v0-lamarck-cx-s0" / "best.gif").stat().st_mtime_ns == stamp
    assert not list(exp.glob("*.seeding"))
    m = json.loads((exp / mf.MANIFEST).read_text())
    assert all(r["status"] == "done" for r in m["runs"])
    killed = m["runs"][1]["sessions"]
    assert len(killed) == 2 and killed[0]["killed"] and killed[1]["rc"] == 0
    # every arm of a seed holds the same generation 0, byte for byte; each its own config
    for seed in (0, 1):
        runs = [exp / f"Walker-v0-{a}-s{seed}" for a in protocols.ARMS]
        g0 = [{k: v for k, v in folder_files(r).items() if k.startswith("gen_00")} for r in runs]
        assert g0[0] and g0[0] == g0[1] == g0[2]
        assert [json.loads((r / "config.json").read_text())["method"] for r in runs] == \
            ["lamarck", "lamarck", "baseline"]
        assert all(ex.trained(r) == 5 for r in runs)
    assert g0[0] != {k: v for k, v in folder_files(exp / "Walker-v0-baseline-s0").items()
                     if k.startswith("gen_00")}                       # seeds differ
    # the analysis was written, and says that tiny tests no claim
    claims = (exp / "analysis" / "claims.md").read_text()
    assert "3 PPO updates per robot" in claims and "| yes |" not in claims
    assert (exp / "analysis" / "fitness_Walker-v0.png").exists()
    assert "--- " in (exp / mf.LOG).read_text()
    # the experiment's report: the runs table, the analysis, one section per run
    from jaxvox import report as rp
    html = rp.report(exp, render=False).read_text()
    assert html.count("<tr><td><a href=") == 6 and html.count('<section class="run"') == 6
    assert 'id="fig6-Walker-v0"' in html and 'id="fig7-Walker-v0"' in html
    assert 'id="Walker-v0-lamarck-s1-fitness-plot"' in html and 'id="robots_to_reach"' in html

    # a third time: everything is skipped
    fake.calls.clear()
    assert ex.main(["--resume", str(exp), "--no-analysis"]) == 0
    assert fake.calls == []
    assert capsys.readouterr().out.count("finished, skipped") == 6


def test_unshared_gen0_gives_the_same_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(evolve, "main", FakeEvolve())
    shared, own = tmp_path / "shared", tmp_path / "own"
    base = ["--protocol", "tiny", "--no-progress", "--no-analysis", "--one-by-one"]
    assert ex.main(base + ["--out", str(shared)]) == 0
    assert ex.main(base + ["--out", str(own), "--no-share-gen0"]) == 0
    m = json.loads((own / mf.MANIFEST).read_text())
    assert [r["gen0_from"] for r in m["runs"]] == [None, None, None]
    for a in protocols.ARMS:
        assert folder_files(shared / f"Walker-v0-{a}-s0") == folder_files(own / f"Walker-v0-{a}-s0")


def test_refuses_what_it_cannot_continue(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(evolve, "main", FakeEvolve())
    exp = tmp_path / "exp"
    assert ex.main(["--protocol", "tiny", "--out", str(exp), "--arms", "baseline",
                    "--no-analysis", "--one-by-one"]) == 0
    capsys.readouterr()
    assert ex.main(["--protocol", "tiny", "--out", str(exp), "--no-analysis"]) == 2
    assert "holds another experiment" in capsys.readouterr().err
    # the same command again continues (nothing to do)
    assert ex.main(["--protocol", "tiny", "--out", str(exp), "--arms", "baseline",
                    "--no-analysis"]) == 0
    # a run folder that holds another run is named, and left alone
    run = exp / "Walker-v0-baseline-s0"
    cfg = json.loads((run / "config.json").read_text())
    cfg["mutation_rate"] = 0.2
    (run / "config.json").write_text(json.dumps(cfg))
    before = folder_files(run)
    assert ex.main(["--resume", str(exp)]) == 2
    err = capsys.readouterr().err
    assert str(run) in err and "other settings" in err
    assert folder_files(run) == before
    assert ex.main(["--protocol", "tiny", "--tasks", "Walker-v9", "--dry-run"]) == 2
    assert ex.main(["--protocol", "tiny", "--population", "2", "--dry-run"]) == 2
    assert "population must be at least 3" in capsys.readouterr().err
    assert ex.main(["--resume", str(tmp_path / "none")]) == 2
    assert "experiment.json" in capsys.readouterr().err
    assert ex.main(["--protocol", "cpu10h", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "9 runs" in out and "42,000 robot-updates" in out
    assert "--task BridgeWalker-v0 --method lamarck --crossover-rate 0.5 --population 10 " \
           "--budget 16 --ppo-updates 500" in out


@pytest.mark.skipif(os.environ.get("JAXVOX_SLOW_TESTS") != "1",
                    reason="trains for real (two tiny runs compile the PPO programs: 8.4 CPU "
                           "minutes measured); set JAXVOX_SLOW_TESTS=1")
@pytest.mark.xdist_group("experiment-real")
def test_tiny_protocol_for_real(tmp_path):
    """The real thing, smallest: the tiny grid with two arms, killed (kill -9) as the second
    run starts, resumed; then the report of the experiment. The rest of this file checks the
    runner against a stand-in evolve; this checks that the real evolve continues a run whose
    generation 0 the runner copied (that such a run ends byte-identical to one that trained its
    own generation 0 was measured once, 25 of 25 files, and follows from evolve's resume)."""
    exp = tmp_path / "exp"
    env = dict(os.environ, JAXVOX_COMPILATION_CACHE=str(tmp_path / "xla"))
    cmd = [sys.executable, str(FAULTS), "--kill-at", "experiment-run-1", "jaxvox.experiment",
           "--protocol", "tiny", "--arms",
           "lamarck", "baseline", "--out", str(exp), "--no-progress", "--one-by-one"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1500)
    assert p.returncode == -9, p.stdout + p.stderr
    assert "generation 0 copied from Walker-v0/lamarck/s0" in p.stdout
    p = subprocess.run([sys.executable, "-m", "jaxvox.experiment", "--resume", str(exp),
                        "--no-progress"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=1500)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "[1/2] Walker-v0/lamarck/s0: finished, skipped" in p.stdout
    assert "resuming python -m jaxvox.evolve --resume" in p.stdout
    assert "resuming" in p.stdout and "1 generation(s) done" in p.stdout
    lam, base = exp / "Walker-v0-lamarck-s0", exp / "Walker-v0-baseline-s0"
    for run in (lam, base):
        assert ex.trained(run) == 5 and (run / "best.gif").exists()
    g0 = lambda r: {k: v for k, v in folder_files(r).items() if k.startswith("gen_00")}  # noqa
    assert g0(lam) == g0(base)
    info = json.loads((base / "gen_01" / "id_00" / "info.json").read_text()) \
        if (base / "gen_01" / "id_00").exists() else \
        json.loads(next((base / "gen_01").glob("id_*/info.json")).read_text())
    assert not info["inherited"]
    kid = json.loads(next((lam / "gen_01").glob("id_*/info.json")).read_text())
    assert kid["inherited"] and kid["trained"]
    assert (exp / "analysis" / "robots_to_reach.md").exists()
    p = subprocess.run([sys.executable, "-m", "jaxvox.report", str(exp), "--no-render"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    html = (exp / "report.html").read_text()
    assert html.count('id="fig6-Walker-v0"') == 1 and 'id="claims"' in html
    assert html.count("data:image/gif") == 2         # each run's best.gif


def _fake_training(robots, cfg, parents_pop, gen):
    """Stands in for PPO: a fitness from the run's seed, the generation and the body, the
    controller a fresh network (so runs resume from their saved controllers)."""
    import jax

    from jaxvox.codesign.trainer import controller_templates
    curves = []
    for r in robots:
        r.inherited = cfg.method == "lamarck" and parents_pop is not None
        code = int(S.body_hash(r.body)) % 997
        r.fitness = 0.1 * cfg.seed + 0.001 * code + gen * (1.0 + r.inherited)
        r.best_update = 1
        r.params, r.obs_stats = jax.tree.map(lambda t: np.zeros(t.shape, t.dtype),
                                             controller_templates(cfg, r.body))
        curves.append(curve_rows(r.fitness, r.inherited))
    return curves


def test_lockstep_saves_what_one_by_one_saves(tmp_path, monkeypatch, capsys):
    """The arms side by side (default) against one after another, the training replaced by
    the same stand-in: every run folder the same, byte for byte, also when the side-by-side
    experiment is killed between two arms' saves of one generation and resumed."""
    from jaxvox.codesign import trainer as tr
    calls = []

    def together(trainers, jobs, ckpt=None, log=print):
        assert len({t.stepwise for t in trainers}) == 1       # one batch, one program
        calls.append([(t.cfg.method, t.cfg.crossover_rate, gen, len(robots))
                      for t, (robots, _, _, gen) in zip(trainers, jobs)])
        return [_fake_training(robots, t.cfg, parents, gen)
                for t, (robots, parents, _, gen) in zip(trainers, jobs)]

    def alone(self, robots, parents, rng, gen, ckpt=None, log=print):
        calls.append([(self.cfg.method, self.cfg.crossover_rate, gen, len(robots))])
        return _fake_training(robots, self.cfg, parents, gen)

    monkeypatch.setattr(tr.Trainer, "run", alone)
    monkeypatch.setattr(loop, "train_together", together)
    monkeypatch.setattr(evolve, "write_best_gif", lambda out, log: (out / "best.gif")
                        .write_bytes(b"GIF89a fake"))
    base = ["--protocol", "tiny", "--no-progress", "--no-analysis", "--devices", "1"]
    one, side = tmp_path / "one", tmp_path / "side"
    assert ex.main(base + ["--out", str(one), "--one-by-one"]) == 0
    assert len(calls) == 7 and all(len(c) == 1 for c in calls)    # 3 + 2 + 2 generations
    calls.clear()

    hits = []

    def fault():
        hits.append(1)
        if len(hits) == 1:
            raise Killed                       # after the first arm saved generation 1

    faults.install(monkeypatch.setattr, "finished-1", fault)
    with pytest.raises(Killed):
        ex.main(base + ["--out", str(side)])
    lam_cx, lam, bl = ("lamarck", 0.5), ("lamarck", 0.0), ("baseline", 0.0)
    # generation 0 once, alone (the other arms copy it), then generation 1 of the three arms
    # together
    assert calls == [[(*lam_cx, 0, 3)], [(*lam_cx, 1, 1), (*lam, 1, 1), (*bl, 1, 1)]]
    m = json.loads((side / mf.MANIFEST).read_text())
    assert m["lockstep"] and [r["gen0_from"] for r in m["runs"]] == \
        [None, "Walker-v0/lamarck-cx/s0", "Walker-v0/lamarck-cx/s0"]
    assert [ex.trained(side / r["folder"]) for r in m["runs"]] == [4, 3, 3]
    calls.clear()
    capsys.readouterr()
    assert ex.main(["--resume", str(side), "--no-progress", "--no-analysis",
                    "--devices", "1"]) == 0
    assert "arms finished side by side" in capsys.readouterr().out
    # the two arms left in generation 1, then the last generation of all three
    assert calls == [[(*lam, 1, 1), (*bl, 1, 1)],
                     [(*lam_cx, 2, 1), (*lam, 2, 1), (*bl, 2, 1)]]
    m = json.loads((side / mf.MANIFEST).read_text())
    assert all(r["status"] == "done" for r in m["runs"])
    assert m["runs"][0]["sessions"][-1]["lockstep"] == [r["key"] for r in m["runs"]]
    last = m["runs"][0]["sessions"][-1]
    assert last["cpu"] == mf.session_info()["cpu"] != "" and last["cores"] == os.cpu_count()
    assert last["jaxvox_commit"] == m["jaxvox_commit"]
    assert not list(side.glob("lockstep-*.npz"))
    for r in m["runs"]:
        a, b = folder_files(one / r["folder"]), folder_files(side / r["folder"])
        assert len(a) > 20 and a == b, r["folder"]
        assert (side / r["folder"] / "best.gif").exists()
    # the mutation-only lamarck arm's first children are the baseline's bodies in the same
    # slots (the analysis compares them twin by twin)
    twins = [sorted((f.parent.name, f.read_bytes()) for f in
                    (side / f"Walker-v0-{arm}-s0").glob("gen_01/id_*/body.npy"))
             for arm in ("lamarck", "baseline")]
    assert twins[0] and twins[0] == twins[1]
    # inherited in the lamarck arms' children only
    kids = [json.loads(f.read_text()) for f in (side / "Walker-v0-baseline-s0").glob(
        "gen_01/id_*/info.json")]
    assert kids and not any(k["inherited"] for k in kids)
    kids = [json.loads(f.read_text()) for f in (side / "Walker-v0-lamarck-s0").glob(
        "gen_01/id_*/info.json")]
    assert kids and all(k["inherited"] for k in kids)


@pytest.mark.skipif(os.environ.get("JAXVOX_SLOW_TESTS") != "1",
                    reason="trains for real (the tiny grid's PPO programs compile); set "
                           "JAXVOX_SLOW_TESTS=1")
@pytest.mark.xdist_group("experiment-real")
def test_tiny_protocol_side_by_side_for_real(tmp_path):
    """The arms side by side with the real trainer: killed (kill -9) right after the first arm
    saved generation 1, resumed; the other two arms train generation 1 again together, then
    all three the last generation."""
    exp = tmp_path / "exp"
    env = dict(os.environ, JAXVOX_COMPILATION_CACHE=str(tmp_path / "xla"))
    cmd = [sys.executable, str(FAULTS), "--kill-at", "finished-1", "jaxvox.experiment",
           "--protocol", "tiny", "--out", str(exp), "--no-progress", "--no-analysis"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1500)
    assert p.returncode == -9, p.stdout + p.stderr
    assert "generation 1: 3 robots x 3 PPO updates trained in" in p.stdout
    runs = [exp / f"Walker-v0-{a}-s0" for a in protocols.ARMS]
    assert [ex.trained(r) for r in runs] == [4, 3, 3]
    p = subprocess.run([sys.executable, "-m", "jaxvox.experiment", "--resume", str(exp),
                        "--no-progress", "--no-analysis"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "generation 1: 2 robots x 3 PPO updates trained in" in p.stdout
    assert "generation 2: 3 robots x 3 PPO updates trained in" in p.stdout
    assert "3 arms finished side by side" in p.stdout
    assert [ex.trained(r) for r in runs] == [5, 5, 5]
    assert all((r / "best.gif").exists() for r in runs)
    assert not list(exp.glob("lockstep-*.npz")) and not list(exp.glob("*/training.npz"))
    g0 = [{k: v for k, v in folder_files(r).items() if k.startswith("gen_00")} for r in runs]
    assert g0[0] and g0[0] == g0[1] == g0[2]
    for r, inherited in zip(runs, (True, True, False)):
        kids = [json.loads(f.read_text()) for f in r.glob("gen_0[12]/id_*/info.json")]
        assert len(kids) == 2 and all(k["inherited"] == inherited and k["trained"]
                                      and np.isfinite(k["fitness"]) for k in kids), kids
    m = json.loads((exp / mf.MANIFEST).read_text())
    assert m["lockstep"] and all(r["status"] == "done" for r in m["runs"])


def test_a_killed_session_ends_at_its_last_heartbeat(tmp_path):
    """A session a kill left open is closed at the last heartbeat of the process that opened
    it, not at the folder's file times (a git checkout stamps every file with the checkout's
    time); without a heartbeat of that process, the file times, marked as such."""
    exp, t0 = tmp_path / "exp", 1_800_000_000.0
    (exp / "run").mkdir(parents=True)
    (exp / "run" / "config.json").write_text("{}")
    os.utime(exp / "run" / "config.json", (t0 + 50_000, t0 + 50_000))      # "checked out" later
    m = {"runs": [{"folder": "run", "sessions": [{"t0": t0 - 900, "end": "x", "wall_s": 5.0},
                                                  {"t0": t0, "end": None}]}]}
    rf.write_json(exp / mf.HEARTBEAT, {"pid": 1, "start": t0 - 2, "alive": t0 + 321.5})
    mf.close_killed_sessions(m, exp)
    old, s = m["runs"][0]["sessions"]
    assert old == {"t0": t0 - 900, "end": "x", "wall_s": 5.0}            # closed ones untouched
    assert s["killed"] and s["end_from"] == "heartbeat" and s["wall_s"] == 321.5
    # a heartbeat of a later process cannot date it: the file times
    s.update(end=None)
    rf.write_json(exp / mf.HEARTBEAT, {"pid": 2, "start": t0 + 10, "alive": t0 + 20})
    mf.close_killed_sessions(m, exp)
    assert s["end_from"] == "file times" and s["wall_s"] == 50_000
    (exp / mf.HEARTBEAT).write_text("{not json")                          # unreadable: same
    s.update(end=None)
    mf.close_killed_sessions(m, exp)
    assert s["end_from"] == "file times"


def test_the_heartbeat_beats(tmp_path):
    import time
    heart = mf.Heartbeat(tmp_path, every=0.05)
    first = json.loads((tmp_path / mf.HEARTBEAT).read_text())
    time.sleep(0.3)
    heart.stop()
    last = json.loads((tmp_path / mf.HEARTBEAT).read_text())
    assert last["pid"] == os.getpid() and last["start"] == first["start"]
    assert last["alive"] - first["alive"] >= 0.2
    assert not heart._thread.is_alive()


def test_precision_reaches_every_run():
    """--precision float32 renames the protocol, reaches each run's evolve arguments and its
    config (PPO's too); float64 protocols keep their arguments (old grids resume unchanged);
    float32 with exact mode or a world off the lattice is refused by name."""
    from jaxvox.codesign.config import ConfigError, EvolveConfig
    p = protocols.customise(protocols.PROTOCOLS["ga-cpu"], precision="float32")
    assert p.precision == "float32" and "precision=float32" in p.name
    for s in protocols.grid(p, list(protocols.ARMS)):
        assert s.evolve_args[-2:] == ("--precision", "float32")
        cfg = protocols.config_of(s)
        assert cfg.precision == "float32" and cfg.ppo_config().precision == "float32"
    assert all("--precision" not in s.evolve_args
               for s in protocols.grid(protocols.PROTOCOLS["ga-cpu"], list(protocols.ARMS)))
    # a manifest written before the field existed reads as float64
    old = protocols.PROTOCOLS["ga-cpu"].to_json()
    del old["precision"]
    assert protocols.Protocol.from_json(old) == protocols.PROTOCOLS["ga-cpu"]
    with pytest.raises(ConfigError, match="fast mode only"):
        EvolveConfig(precision="float32", mode="exact").validate()
    with pytest.raises(ConfigError, match="Catcher-v0 is off it"):
        EvolveConfig(task="Catcher-v0", precision="float32").validate()
    with pytest.raises(ConfigError, match="precision must be"):
        EvolveConfig(precision="float16").validate()
