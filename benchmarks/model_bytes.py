"""Bytes of a built `sim.Model` per part (core, mesh, earlier, lattice) and host build time,
for each set of modes a model can be built for.

    python benchmarks/model_bytes.py                          # 4 tasks, 8 sampled bodies each
    python benchmarks/model_bytes.py --tasks BridgeWalker-v0 --bodies 32

Bodies: the known good walker first, then sampled ones (seeded). The bytes are the device
arrays' (`nbytes` of every leaf); a batch of B envs holds B times that. Build time: the median
over the bodies of one `sim.build` on the host (the world's terrain is cached after the first
body of a world, as in training). Writes benchmarks/results/model_bytes-STAMP.json.
"""
from __future__ import annotations

import argparse
import time

import common

WALKER = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]]
MODE_SETS = {"fast+exact": ("fast", "exact"), "fast": ("fast",), "exact": ("exact",)}
PARTS = ("mesh", "earlier", "lattice")


def nbytes(tree) -> int:
    import jax
    return sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves(tree))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="Walker-v0,BridgeWalker-v0,Carrier-v0,Traverser-v0")
    p.add_argument("--bodies", type=int, default=8)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)

    import numpy as np

    import sim
    from jaxvox.codesign.structure import sample_body
    from jaxvox.envs.tasks import TASKS

    sim.enable_x64()
    rng = np.random.default_rng(0)
    bodies = [np.array(WALKER)] + [sample_body(rng) for _ in range(a.bodies - 1)]
    out = {"bodies": a.bodies, "time": common.stamp(), "tasks": {}}
    for name in a.tasks.split(","):
        task, rows = TASKS[name], {}
        for label, modes in MODE_SETS.items():
            sizes, secs = [], []
            for b in bodies:
                t = time.perf_counter()
                m = sim.build(task.world, b, task.robot_pos, modes=modes)
                secs.append(time.perf_counter() - t)
                parts = {k: nbytes(getattr(m, k)) for k in PARTS}
                parts["core"] = nbytes(m) - sum(parts.values())
                sizes.append(parts)
            first = sizes[0]
            rows[label] = {"walker_bytes": first, "walker_total": sum(first.values()),
                           "median_total": float(np.median([sum(s.values()) for s in sizes])),
                           "median_build_ms": float(np.median(secs[1:] or secs)) * 1e3}
            print(f"{name:16s} {label:10s} total {rows[label]['walker_total']:>9,d} B "
                  f"(core {first['core']:,}, mesh {first['mesh']:,}, earlier "
                  f"{first['earlier']:,}, lattice {first['lattice']:,}); build "
                  f"{rows[label]['median_build_ms']:.1f} ms", flush=True)
        out["tasks"][name] = rows
    common.write_result(out, f"model_bytes-{out['time']}", a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
