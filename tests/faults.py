"""Faults injected from outside the product code, for the kill/resume and NaN tests.

In a test process:

    faults.install(monkeypatch.setattr, "finished-1", stop)    # stop() runs at that point

Around a command (a kill -9 at the point, robots 1 and 4 made unstable):

    python tests/faults.py --kill-at update-1-2 --nan-robots 1,4 jaxvox.evolve ARGS...

Fault points, each found at a seam of the product code by wrapping the function there (none of
the product code knows about them):

    trained-G       generation G is trained, nothing of it saved (`loop._save_generation`)
    saving-G        the first robot folder of generation G is written (`runfolder.save_robot`)
    finished-G      generation G is committed: folder, fitness.csv, summary (`loop.Run.commit`)
    update-G-D      the training checkpoint after update D of generation G is written
                    (`runfolder.write_bytes` of a .npz holding gen and done; in the other
                    processes of a run over several, once they gathered it: `StepwisePPO.to_arrays`)
    experiment-run-K  `jaxvox.experiment --one-by-one` is about to run its run K (evolve's
                    `main`, named by the run folder in its arguments)

NaN robots: the robots of those ids (any generation) get NaN rest lengths on their actuated
springs when their batch is prepared (`Trainer.prepare`), so evogym's step reports every step
unstable, as after a NaN action.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import io
import json
import os
import signal
import sys
from pathlib import Path
from typing import Callable

import numpy as np


def kill() -> None:
    """kill -9 of this process."""
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def install(patch: Callable, point: str, action: Callable[[], None] = kill) -> None:
    """Run `action()` each time fault point `point` is reached; `patch(owner, name, value)`
    replaces an attribute (pytest's `monkeypatch.setattr`, or `setattr` in a process of its
    own)."""
    from jaxvox import evolve
    from jaxvox.codesign import loop
    from jaxvox.codesign import runfolder as rf

    if point.startswith("update-"):
        _at_checkpoint(patch, *(int(x) for x in point[len("update-"):].split("-")), action)
    elif point.startswith("experiment-run-"):
        k = int(point[len("experiment-run-"):])
        main = evolve.main

        def evolve_main(argv=None):
            argv = list(argv or [])
            flag = "--resume" if "--resume" in argv else "--out"
            run = Path(argv[argv.index(flag) + 1])
            runs = json.loads((run.parent / "experiment.json").read_text())["runs"]
            if [r["folder"] for r in runs].index(run.name) == k:
                action()
            return main(argv)
        patch(evolve, "main", evolve_main)
    else:
        what, _, gen = point.rpartition("-")
        gen = int(gen)
        if what == "trained":
            save = loop._save_generation

            def save_generation(out, g, *a, **kw):
                if g == gen:
                    action()
                return save(out, g, *a, **kw)
            patch(loop, "_save_generation", save_generation)
        elif what == "saving":
            save_robot, first = rf.save_robot, []

            def save_robot_then(run, robot, *a, **kw):
                save_robot(run, robot, *a, **kw)
                if robot["gen"] == gen and not first:
                    first.append(robot["id"])
                    action()
            patch(rf, "save_robot", save_robot_then)
        elif what == "finished":
            commit = loop.Run.commit

            def commit_then(self, p, *a, **kw):
                commit(self, p, *a, **kw)
                if p.gen == gen:
                    action()
            patch(loop.Run, "commit", commit_then)
        else:
            raise ValueError(f"unknown fault point {point!r}")


def _at_checkpoint(patch, g: int, d: int, action) -> None:
    """`action()` once the checkpoint after update `d` of generation `g` is taken: in the
    process that writes it (process 0), after `runfolder.write_bytes` wrote it; in the other
    processes of a run over several, which take part in it but write nothing, after its
    arrays are gathered (`StepwisePPO.to_arrays`, the generation noted by `Trainer.train`)."""
    import jax

    from jaxvox.codesign import runfolder as rf
    from jaxvox.codesign import trainer as tr

    write, train, to_arrays = rf.write_bytes, tr.Trainer.train, tr.StepwisePPO.to_arrays
    gen: dict = {}

    def write_bytes(path, data):
        write(path, data)
        if Path(path).suffix == ".npz":
            with np.load(io.BytesIO(data)) as z:
                if "done" in z and int(z["gen"]) == g and int(z["done"]) == d:
                    action()

    def train_noting(self, batch, *a, **kw):
        gen["now"] = batch.gen
        return train(self, batch, *a, **kw)

    def gathered(self, ck):
        arrays = to_arrays(self, ck)
        if jax.process_index() != 0 and gen.get("now") == g and int(ck.done) == d:
            action()
        return arrays
    patch(rf, "write_bytes", write_bytes)
    patch(tr.Trainer, "train", train_noting)
    patch(tr.StepwisePPO, "to_arrays", gathered)


def nan_robots(patch: Callable, ids) -> None:
    """Robots `ids` get NaN rest lengths on their actuated springs in every batch."""
    import jax.numpy as jnp

    from jaxvox.codesign import trainer as tr

    want = {int(i) for i in ids}
    prepare = tr.Trainer.prepare

    def poisoned(self, robots, *a, **kw):
        batch = prepare(self, robots, *a, **kw)
        rows = len(batch.grids)
        pad = list(robots) + [robots[0]] * (rows - len(robots))
        sel = np.array([r.id in want for r in pad])[:, None]
        m = batch.bodies.env.model
        rest = jnp.where(sel & (m.act_count > 0), jnp.nan, m.rest)
        bodies = batch.bodies.replace(env=batch.bodies.env.replace(model=m.replace(rest=rest)))
        return dataclasses.replace(batch, bodies=bodies)
    patch(tr.Trainer, "prepare", poisoned)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="run a jaxvox command with faults injected")
    p.add_argument("--kill-at", default=None, help="a fault point (see the module's doc)")
    p.add_argument("--nan-robots", default=None, help="robot ids, comma-separated")
    p.add_argument("module", help="jaxvox.evolve or jaxvox.experiment")
    p.add_argument("args", nargs=argparse.REMAINDER)
    ns = p.parse_args(argv)
    if ns.kill_at:
        install(setattr, ns.kill_at)
    if ns.nan_robots:
        nan_robots(setattr, ns.nan_robots.split(","))
    return importlib.import_module(ns.module).main(ns.args)


if __name__ == "__main__":
    # run as a script, this folder comes first on sys.path, where tests/sim would shadow sim
    here = Path(__file__).resolve().parent
    sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != here]
    sys.exit(main())
