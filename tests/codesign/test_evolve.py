"""`python -m jaxvox.evolve` end to end: run folder contents, kill -9 and resume, bad input.

Tiny runs (population 3, budget 5, 3 PPO updates of 2 envs x 16 steps, 20-step episodes) in
subprocesses sharing one persistent XLA cache, so each PPO program compiles once per session.
"""
from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxvox.codesign import structure as S

TINY = ["--task", "Walker-v0", "--population", "3", "--budget", "5", "--ppo-updates", "3",
        "--ppo-envs", "2", "--ppo-steps", "16", "--episode-steps", "20", "--eval-interval", "2",
        "--seed", "3", "--no-progress"]
ROOT = Path(__file__).resolve().parents[2]
FAULTS = ROOT / "tests" / "faults.py"     # runs evolve with a fault injected
# one worker runs this file: its tests share one uninterrupted reference run
pytestmark = pytest.mark.xdist_group("evolve")


@pytest.fixture(scope="module")
def xla_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("xla-cache")


def evolve(args, cache, kill_at=None, check=True, nan_robots=None):
    env = dict(os.environ, JAXVOX_COMPILATION_CACHE=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)     # the suite's shared cache (conftest): the
    # tests here count this run's own entries; faults from outside (tests/faults.py)
    inject = (["--kill-at", kill_at] if kill_at else []) + \
        (["--nan-robots", nan_robots] if nan_robots else [])
    cmd = [sys.executable, str(FAULTS), *inject, "jaxvox.evolve"] if inject else \
        [sys.executable, "-m", "jaxvox.evolve"]
    p = subprocess.run([*cmd, *args], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=1200)
    if check and p.returncode != 0:
        raise AssertionError(f"evolve failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


def folder_files(run: Path) -> dict[str, bytes]:
    """Every file of a run except the figures, by relative path."""
    return {str(f.relative_to(run)): f.read_bytes() for f in sorted(run.rglob("*"))
            if f.is_file() and f.suffix not in (".png", ".gif")}


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory, xla_cache):
    out = tmp_path_factory.mktemp("runs") / "baseline"
    p = evolve(TINY + ["--method", "baseline", "--out", str(out)], xla_cache)
    # before others; the entries lie in the cache's folder for this kind of host (sim.xla_cache)
    p.cached = sorted(f.name.split("-")[0] for f in xla_cache.glob("host-*/*-cache"))
    return out, p


def test_run_folder_has_every_file(baseline_run):
    out, p = baseline_run
    assert str(out) in p.stdout and "done: 5 robots trained" in p.stdout
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["population"] == 3 and cfg["budget"] == 5 and cfg["method"] == "baseline"
    mask = os.umask(0)
    os.umask(mask)
    assert (out / "config.json").stat().st_mode & 0o777 == 0o666 & ~mask   # not mkstemp's 0600
    assert "generation 0: 3 robots x 3 PPO updates trained in" in p.stdout
    # two batch sizes (3 then 1 robots): one update program each, whether its state came
    # from `begin` or from the previous update (a second sharding would compile it again)
    assert p.cached.count("jit_advance") == 2, p.cached
    rows = list(csv.reader((out / "fitness.csv").open()))
    assert rows[0] == ["generation", "robots_trained", "slot_0", "slot_1", "slot_2"]
    # P = 3, B = 5: generation 0 trains 3, then one child per generation (2 elites survive)
    assert [r[1] for r in rows[1:]] == ["3", "4", "5"]
    seen, trained = set(), 0
    for g in range(3):
        rec = json.loads((out / f"gen_{g:02d}" / "generation.json").read_text())
        assert len(rec["slots"]) == 3 and rec["fitness"] == [
            None if x == "" else float(x) for x in rows[1 + g][2:]]
        if g:
            assert len(rec["survivors"]) == 2 and len(rec["born"]) == 1
        for slot in rec["born"]:
            d = out / f"gen_{g:02d}" / f"id_{slot:02d}"
            body = np.load(d / "body.npy")
            assert S.is_valid(body) and S.body_hash(body) not in seen
            seen.add(S.body_hash(body))
            info = json.loads((d / "info.json").read_text())
            assert info["body"] == body.tolist() and info["trained"]
            assert info["operator"] == ("sample" if g == 0 else "mutation")
            assert not info["inherited"]
            assert (d / "controller.msgpack").stat().st_size > 1000
            curve = list(csv.reader((d / "curve.csv").open()))
            assert curve[0][:3] == ["update", "env_steps", "eval_return"] and len(curve) == 4
            evals = [float(r[2]) for r in curve[1:] if r[2]]
            assert evals and info["fitness"] == max(evals)
            trained += 1
    assert trained == 5
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image
    gif = Image.open(out / "best.gif")
    assert gif.format == "GIF" and gif.n_frames >= 3
    assert not list(out.rglob("*.tmp"))


def test_render_and_plot_commands(baseline_run, tmp_path):
    out, _ = baseline_run
    gif = tmp_path / "r.gif"
    p = subprocess.run([sys.executable, "-m", "jaxvox.render", str(out), "--robot", "1/0",
                        "--out", str(gif)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    from PIL import Image
    assert Image.open(gif).n_frames >= 3
    png = tmp_path / "f.png"
    p = subprocess.run([sys.executable, "-m", "jaxvox.plot", str(out), str(out), "--out",
                        str(png)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert png.read_bytes()[:4] == b"\x89PNG"
    p = subprocess.run([sys.executable, "-m", "jaxvox.render", str(out), "--robot", "7/0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 2 and "gen_07" in p.stderr and "Traceback" not in p.stderr


def test_kill_and_resume_equals_uninterrupted(baseline_run, xla_cache, tmp_path):
    """kill -9 twice (in generation 1's training, after 2 of its 3 updates were checkpointed;
    while generation 2 was being written), resume each time: nothing finished is lost or
    changed, the training continues from its checkpoint, and the folder ends identical to the
    uninterrupted run's (which wrote no checkpoint before its last update)."""
    ref, _ = baseline_run
    out = tmp_path / "killed"
    p = evolve(TINY + ["--method", "baseline", "--out", str(out), "--checkpoint-minutes", "0"],
               xla_cache, kill_at="update-1-2", check=False)
    assert p.returncode == -9, p.stderr            # SIGKILL, as kill -9
    assert (out / "gen_00" / "generation.json").exists()
    assert not (out / "gen_01").exists()
    assert (out / "training.npz").exists()
    for kill_at, done in (("saving-2", 1), (None, 2)):
        before = folder_files(out)
        p = evolve(["--resume", str(out), "--no-progress"], xla_cache, kill_at=kill_at,
                   check=kill_at is None)
        if kill_at:
            assert p.returncode == -9, p.stderr
            assert "resuming generation 1's training after update 2 of 3" in p.stdout, p.stdout
            assert list((out / "gen_02").glob("id_*/info.json"))         # half written
            assert not (out / "gen_02" / "generation.json").exists()
        else:
            assert "resuming" in p.stdout
            assert not (out / "training.npz").exists()
        after = folder_files(out)
        assert (out / f"gen_{done:02d}" / "generation.json").exists()
        for name, data in before.items():          # nothing finished was lost or changed
            if name == "training.npz":
                continue
            if "generation.json" in name or name == "config.json" or "gen_00" in name:
                assert after[name] == data, name
    assert folder_files(out) == folder_files(ref)


def test_a_nan_robot_leaves_its_run_and_batch_alone(baseline_run, xla_cache, tmp_path):
    """Robot 1 of generation 0 goes unstable at every step (the trainer's fault injection:
    NaN rest lengths on its actuated springs, what a NaN action does). The run finishes, the
    robot's fitness is evogym's -3 of an episode ended by instability, its learning curve is
    finite, and robots 0 and 2, trained in the same batch, are byte-identical to the clean run."""
    ref, _ = baseline_run
    out = tmp_path / "nan"
    p = evolve(TINY + ["--method", "baseline", "--out", str(out)], xla_cache, nan_robots="1")
    assert "done: 5 robots trained" in p.stdout
    bad = json.loads((out / "gen_00" / "id_01" / "info.json").read_text())
    assert bad["fitness"] == -3.0, bad
    curve = list(csv.reader((out / "gen_00" / "id_01" / "curve.csv").open()))
    assert len(curve) > 1 and all(math.isfinite(float(v)) for row in curve[1:] for v in row if v)
    mine, clean = folder_files(out), folder_files(ref)
    for slot in ("id_00", "id_02"):
        names = [k for k in clean if k.startswith(f"gen_00/{slot}/")]
        assert names and all(mine[k] == clean[k] for k in names), slot
    assert json.loads((ref / "gen_00" / "id_01" / "info.json").read_text())["fitness"] != -3.0


def test_lamarck_crossover_run(tmp_path, xla_cache):
    out = tmp_path / "lamarck"
    evolve(TINY + ["--method", "lamarck", "--crossover-rate", "0.5", "--budget", "6",
                   "--seed", "5", "--out", str(out)], xla_cache)
    ops = []
    for g in range(1, 4):
        rec = json.loads((out / f"gen_{g:02d}" / "generation.json").read_text())
        for slot in rec["born"]:
            info = json.loads((out / f"gen_{g:02d}" / f"id_{slot:02d}" / "info.json").read_text())
            assert info["inherited"] and info["trained"]
            ops.append(info["operator"])
            if info["operator"] == "crossover":
                (g1, i1), (g2, i2) = info["parents"]
                p1 = np.load(out / f"gen_{g1:02d}" / f"id_{i1:02d}" / "body.npy")
                p2 = np.load(out / f"gen_{g2:02d}" / f"id_{i2:02d}" / "body.npy")
                assert np.array_equal(S.crossover_at(p1, p2, *info["cut"]), info["body"])
            else:
                assert len(info["parents"]) == 1 and info["cut"] is None
    assert len(ops) == 3


def _fails(args, cache, *needles):
    p = evolve(args, cache, check=False)
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr
    for n in needles:
        assert n in p.stderr, p.stderr
    return p


def test_bad_input_is_refused_clearly(tmp_path, xla_cache, baseline_run):
    ref, _ = baseline_run
    _fails(["--task", "Walker-v9", "--no-progress"], xla_cache, "unknown task 'Walker-v9'")
    _fails(["--population", "6", "--budget", "4", "--out", str(tmp_path / "a")], xla_cache,
           "budget (4) must be at least the population (6)")
    assert not (tmp_path / "a").exists()
    p = subprocess.run([sys.executable, "-m", "jaxvox.evolve", "--method", "darwin"], cwd=ROOT,
                       capture_output=True, text=True)
    assert p.returncode == 2 and "invalid choice: 'darwin'" in p.stderr
    # an --out folder holding another run is never touched
    before = folder_files(ref)
    _fails(TINY + ["--method", "lamarck", "--out", str(ref)], xla_cache,
           "already holds a different run")
    _fails(TINY + ["--method", "baseline", "--out", str(ref)], xla_cache, "--resume")
    assert folder_files(ref) == before
    # corrupt or partial folders on --resume name the file and keep everything
    _fails(["--resume", str(tmp_path / "nothing")], xla_cache, "config.json")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{not json")
    _fails(["--resume", str(bad)], xla_cache, str(bad / "config.json"), "corrupt JSON")
    import shutil
    broken = tmp_path / "broken"
    shutil.copytree(ref, broken)
    victim = broken / "gen_01" / "id_00" / "controller.msgpack"
    victim.write_bytes(victim.read_bytes()[:50])
    (broken / "gen_02" / "generation.json").unlink()    # so the run has work left
    snapshot = folder_files(broken)
    _fails(["--resume", str(broken)], xla_cache, str(victim))
    assert folder_files(broken) == snapshot
    # a corrupt training checkpoint: named, kept, nothing else touched
    stale = tmp_path / "stale"
    shutil.copytree(ref, stale)
    (stale / "gen_02" / "generation.json").unlink()
    (stale / "training.npz").write_bytes(b"PK\x03\x04 not an npz")
    snapshot = folder_files(stale)
    _fails(["--resume", str(stale)], xla_cache, str(stale / "training.npz"), "corrupt")
    assert folder_files(stale) == snapshot
