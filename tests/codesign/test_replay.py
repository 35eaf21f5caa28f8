"""jaxvox.viz.replay: a saved robot's replay is the episode that gave it its fitness."""
from __future__ import annotations

from pathlib import Path

import sim
from jaxvox.codesign import runfolder as rf
from jaxvox.viz import replay

ROOT = Path(__file__).resolve().parents[2]
# a robot of the issue-35 grid (committed, generation 3 finished) whose evaluation episode
# turns on last bits: a one-env program returns 0.137 for it, the batched one of its
# training 0.5896292678333024 (Carrier-v0's package amplifies the difference)
RUN = ROOT / "benchmarks/results/codesign/carrier-ga-cpu/Carrier-v0-lamarck-s0"
ROBOT = (3, 9)


def test_replay_returns_the_recorded_fitness():
    """Training evaluates robots in batches; the replay runs the same program (a batch of two
    copies), so its return is the fitness recorded in the run folder, to the bit."""
    sim.enable_x64()
    fitness = rf.load_robot_info(RUN, *ROBOT)["fitness"]
    pos, ret, task, body = replay.robot_episode(RUN, *ROBOT)
    assert task == "Carrier-v0" and pos.ndim == 3 and pos.shape[2] == 2
    assert ret == fitness
