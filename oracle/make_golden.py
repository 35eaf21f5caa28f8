"""Record the golden evogym 2.0.0 trajectories that `python -m sim check` replays.

    python -m oracle.make_golden        # writes sim/golden/<world>.npz

Each world file holds a few cases recorded with the real evogym (through `recorder.record`,
driving `env.unwrapped.sim` directly: no task, no clipping). Actions are small integer codes,
decoded by `sim.check.decode_actions` (0.6 + k / 250, code 255 = NaN), so that the replay feeds
the simulator exactly the doubles evogym was given. Stored: every `EVERY`-th snapshot and the
last one, positions and velocities of the moving objects (the robot, Carrier-v0's package) in
voxel units, and the step at which evogym reported its instability (-1 if none).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sim.check import decode_actions

from . import cases as C
from .recorder import record, sample_bodies

OUT = Path(__file__).resolve().parents[1] / "sim" / "golden"
T, EVERY = 100, 10
README_BODY = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3],
                        [3, 3, 0, 3, 3]])
MOVING = ("robot", "package")


def _codes(n_act, seed, nan_at=None):
    codes = np.random.default_rng(seed).integers(0, 251, size=(T, n_act)).astype(np.uint8)
    if nan_at is not None:
        codes[nan_at:] = 255
    return codes


def golden_cases():
    sampled = sample_bodies([101, 102])
    full = np.full((5, 5), 3)
    return {
        "Walker-v0": [("readme walker", README_BODY, _codes(22, 1)),
                      ("sampled body", sampled[0], _codes(C.n_actuators(sampled[0]), 2)),
                      ("NaN actions from step 60", full, _codes(25, 3, nan_at=60))],
        "Carrier-v0": [("sampled body", sampled[1], _codes(C.n_actuators(sampled[1]), 4)),
                       ("all horizontal actuators", full, _codes(25, 5))],
    }


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for world, cases in golden_cases().items():
        recs = record([dict(task=world, body=b, actions=decode_actions(c), task_level=False)
                       for _, b, c in cases])
        arrays, meta = {}, []
        for i, ((name, body, codes), r) in enumerate(zip(cases, recs)):
            ends = np.cumsum([0] + [k for _, k in r["objects"]])
            names = [n for n, _ in r["objects"]]
            pts = np.concatenate([np.arange(ends[j], ends[j + 1]) for j, n in enumerate(names)
                                  if n in MOVING])
            steps = np.unique(np.r_[np.arange(0, r["steps"] + 1, EVERY), r["steps"]])
            arrays[f"case{i}_body"] = np.asarray(body, np.int8)
            arrays[f"case{i}_codes"] = codes
            arrays[f"case{i}_points"] = pts.astype(np.int32)
            arrays[f"case{i}_steps"] = steps.astype(np.int32)
            arrays[f"case{i}_pos"] = r["pos"][steps][:, :, pts]
            arrays[f"case{i}_vel"] = r["vel"][steps][:, :, pts]
            meta.append(dict(name=name, robot_pos=r["robot_pos"], steps=int(r["steps"]),
                             unstable_step=int(r["unstable_step"]), n_points=int(r["n_points"])))
        info = dict(world=world, evogym="2.0.0", cases=meta)
        path = OUT / f"{world}.npz"
        np.savez_compressed(path, meta=np.array(json.dumps(info)), **arrays)
        print(f"{path}: {len(cases)} cases, {path.stat().st_size / 1024:.1f} KiB")


if __name__ == "__main__":
    main()
