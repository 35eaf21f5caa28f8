"""`python -m sim`: simulate one robot on Walker-v0 and print what happened; `check`: replay
the golden evogym 2.0.0 trajectories and say whether exact mode is bit-identical here.

    python -m sim [--world Walker-v0] [--steps 200] [--mode fast|exact] [--seed 0]
    python -m sim check [--mode both|exact|fast]      # exit status 1 if exact mode differs
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

import sim
from sim import check as C

BODY = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]])
START = {"Walker-v0": (1, 1), "BridgeWalker-v0": (2, 5), "BidirectionalWalker-v0": (33, 1),
         "ObstacleTraverser-v1": (2, 4), "Carrier-v0": (1, 1), "Carrier-v1": (1, 4), "Pusher-v0": (1, 1)}


def check(argv):
    ap = argparse.ArgumentParser(prog="python -m sim check", description=C.__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", default="both", choices=("both",) + sim.MODES)
    args = ap.parse_args(argv)
    modes = ("exact", "fast") if args.mode == "both" else (args.mode,)
    return C.run(modes)


def main(argv=None):
    sim.enable_x64()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["check"]:
        return check(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="Walker-v0", choices=sorted(START))
    ap.add_argument("--steps", type=int, default=200, help="env steps of 30 substeps each")
    ap.add_argument("--mode", default="fast", choices=sim.MODES)
    ap.add_argument("--seed", type=int, default=0, help="seed of the sinusoidal gait's phases")
    args = ap.parse_args(argv)
    n = int(np.isin(BODY, (3, 4)).sum())
    phase = np.random.default_rng(args.seed).uniform(0, 2 * np.pi, n)
    t = np.arange(args.steps)[:, None]
    actions = 1.1 + 0.5 * np.sin(2 * np.pi * t / 20 + phase)
    t0 = time.perf_counter()
    r = sim.rollout(args.world, BODY, START[args.world], actions, mode=args.mode)
    wall = time.perf_counter() - t0
    k = 36                                           # this body's points come first
    dx = r.positions[-1, 0, :k].mean() - r.positions[0, 0, :k].mean()
    print(f"{args.world}, {args.mode} mode: {len(r.unstable)} steps in {wall:.1f} s "
          f"(compile included); the robot's centre moved {dx:+.2f} voxels in x"
          + ("; evogym's self-collision instability ended the rollout" if r.unstable.any() else ""))


if __name__ == "__main__":
    sys.exit(main())
