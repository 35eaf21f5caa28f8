"""Best fitness against robots trained (the paper's Figure 6), for one run or several.

    python -m jaxvox.plot runs/walker-lamarck-s0 runs/walker-baseline-s0 --out cmp.png

Runs with the same task and method (and crossover rate) are one curve: the mean over their
seeds with the min-max band. The x axis counts robots in the order they were trained
(generation by generation, slot order inside one); y is the best fitness found so far.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.runfolder import RunFolderError


def best_so_far(run: Path) -> tuple[dict, np.ndarray]:
    """(config dict, best fitness after each trained robot (n,)) of a run folder."""
    run = Path(run)
    cfg = rf.read_json(run / rf.CONFIG)
    fits = []
    for g in rf.finished_generations(run):
        rec = rf.read_json(rf.gen_dir(run, g) / rf.GENERATION)
        for slot in rec["born"]:
            f = rf.load_robot_info(run, g, slot)["fitness"]
            if f is not None:
                fits.append(f if math.isfinite(f) else -math.inf)
    return cfg, np.maximum.accumulate(np.asarray(fits, np.float64)) if fits else np.zeros(0)


def _label(cfg: dict) -> str:
    s = f"{cfg['task']} {cfg['method']}"
    if cfg.get("crossover_rate"):
        s += f" (crossover {cfg['crossover_rate']:g})"
    return s


def figure(runs, title: str | None = None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups: dict[str, list[np.ndarray]] = {}
    for run in runs:
        cfg, best = best_so_far(run)
        if len(best):
            groups.setdefault(_label(cfg), []).append(best)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for label, curves in groups.items():
        n = min(len(c) for c in curves)
        ys = np.stack([c[:n] for c in curves])
        x = np.arange(1, n + 1)
        ax.plot(x, ys.mean(0), label=f"{label} ({len(curves)} run{'s' * (len(curves) > 1)})")
        if len(curves) > 1:
            ax.fill_between(x, ys.min(0), ys.max(0), alpha=0.2)
    ax.set_xlabel("robots trained")
    ax.set_ylabel("best fitness so far")
    if title:
        ax.set_title(title)
    if groups:
        ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def save(fig, path: Path) -> None:
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    rf.write_bytes(Path(path), buf.getvalue())
    import matplotlib.pyplot as plt
    plt.close(fig)


def summary(run: Path, path: Path) -> None:
    """summary.png of one run."""
    save(figure([run], title=Path(run).name), path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxvox.plot",
                                description="Best fitness vs robots trained for run folders "
                                            "(same task + method: mean and min-max band).")
    p.add_argument("runs", nargs="+", help="run folders of python -m jaxvox.evolve")
    p.add_argument("--out", default="fitness.png", help="PNG file to write")
    p.add_argument("--title", default=None)
    ns = p.parse_args(argv)
    try:
        save(figure(ns.runs, ns.title), Path(ns.out))
    except RunFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
