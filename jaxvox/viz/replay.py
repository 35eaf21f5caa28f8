"""Replay a trained robot of a run folder: one deterministic episode, as frames or a GIF.

    frames = replay.robot_frames(run, gen, id)       # list of (H, W, 3) uint8
    replay.write_gif(frames, "robot.gif")
    replay.best_gif(run, run / "best.gif")           # the run's fittest trained robot

The episode is the evaluation episode of training (Gaussian mean action, the robot's saved
observation statistics, the task's time limit), rendered with `jaxvox.envs.draw` (NumPy
only, no OpenGL); GIFs are written with Pillow. `python -m jaxvox.render` is `main`.
"""
from __future__ import annotations

import argparse
import functools
import io
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

import sim
from sim import precision as P
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.config import EvolveConfig
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.codesign.trainer import controller_templates
from jaxvox.envs import draw
from jaxvox.rl import policy as pol
from jaxvox.rl import ppo


def best_robot(run: Path) -> tuple[int, int]:
    """(gen, id) of the fittest trained robot of the run's finished generations."""
    best, where = -math.inf, None
    for g in rf.finished_generations(run):
        rec = rf.read_json(rf.gen_dir(run, g) / rf.GENERATION)
        for slot in rec["born"]:
            info = rf.load_robot_info(run, g, slot)
            f = info["fitness"]
            if f is not None and (where is None or f > best):
                best, where = f, (g, slot)
    if where is None:
        raise RunFolderError(f"{run} holds no trained robot yet")
    return where


#: bodies in the replay's batch: training evaluates its robots in batches, and XLA compiles a
#: batch of one (or no batch) into a program whose last bits differ from a batch of two or
#: more; in a chaotic task (Carrier-v0's package) that changes the return. Any batch of two or
#: more gives training's bits, so the robot is replayed beside a copy of itself.
REPLAY_BATCH = 2


@functools.lru_cache(maxsize=8)
def _episode_program(cfg: EvolveConfig):
    """The PPO setup of a run's training and its jitted recorded evaluation episode, over a
    batch of `REPLAY_BATCH` copies of one robot (the first one's result returned)."""
    su = ppo.setup(cfg.ppo_config())
    batched = jax.vmap(functools.partial(ppo.evaluate_episode, su))

    def first(params, stats, ep, layout, key):
        copies = lambda x: jnp.stack([x] * REPLAY_BATCH)  # noqa: E731
        out = batched(*jax.tree.map(copies, (params, stats, ep, layout, key)))
        return jax.tree.map(lambda y: y[0], out)

    return su, jax.jit(first, compiler_options=su.compiler_options)


def robot_episode(run: Path, gen: int, slot: int):
    """(positions (T, n_points, 2) metres, episode return, task, body) of a saved robot, run
    by the program training evaluates with (`REPLAY_BATCH`): where the task's reset draws
    nothing at random, the episode that gave the robot its fitness, the return equal to it."""
    run = Path(run)
    cfg = EvolveConfig.from_json(rf.read_json(run / rf.CONFIG), run / rf.CONFIG)
    info = rf.load_robot_info(run, gen, slot)
    if info["fitness"] is None:
        raise RunFolderError(f"robot gen {gen} id {slot} of {run} was never trained")
    body = np.asarray(info["body"], np.int64)
    params, stats = rf.load_controller(run, gen, slot, *controller_templates(cfg, body))
    su, fn = _episode_program(cfg)
    ep = su.eval_env.params(body)
    layout = pol.body_layout(su.eval_env, body)
    pos, done, ret = jax.device_get(fn(params, stats, ep, layout, jax.random.key(0)))
    T = int(np.argmax(done)) if done.any() else len(done)
    pos = P.metres(ep.model, np.asarray(pos[:max(T, 1)], np.float64))   # float32 runs: voxels
    return pos, float(ret), cfg.task, body


def frames(task: str, body, positions, every: int = 4, width: int = 384,
           height: int = 192) -> list[np.ndarray]:
    lay = draw.layout(task, body)
    return [draw.render_frame(lay, p, width=width, height=height)
            for p in positions[::every]]


def write_gif(images: list[np.ndarray], path: Path, fps: float = 25.0) -> None:
    """Write frames to `path` as a looping GIF, atomically."""
    if not images:
        raise ValueError("no frames to write")
    pil = [Image.fromarray(np.asarray(im, np.uint8)) for im in images]
    buf = io.BytesIO()
    pil[0].save(buf, format="GIF", save_all=True, append_images=pil[1:], loop=0,
                duration=int(round(1000.0 / fps)))
    rf.write_bytes(Path(path), buf.getvalue())


def robot_gif(run: Path, gen: int, slot: int, path: Path, every: int = 4) -> float:
    pos, ret, task, body = robot_episode(run, gen, slot)
    write_gif(frames(task, body, pos, every=every), path)
    return ret


def best_gif(run: Path, path: Path, every: int = 4) -> tuple[int, int]:
    g, slot = best_robot(run)
    robot_gif(run, g, slot, path, every=every)
    return g, slot


def main(argv=None) -> int:
    """`python -m jaxvox.render RUN [--robot GEN/ID] [--out FILE.gif]`."""
    sim.enable_x64()
    p = argparse.ArgumentParser(prog="python -m jaxvox.render",
                                description="Render a trained robot of a run folder as a GIF "
                                            "(one deterministic episode, no OpenGL).")
    p.add_argument("run", help="run folder of python -m jaxvox.evolve")
    p.add_argument("--robot", default=None, metavar="GEN/ID",
                   help="e.g. 3/12 for gen_03/id_12 (default: the fittest robot)")
    p.add_argument("--out", default=None, help="GIF path (default RUN/gen_GG-id_II.gif)")
    p.add_argument("--every", type=int, default=4, help="draw every N-th env step")
    ns = p.parse_args(argv)
    run = Path(ns.run)
    try:
        if ns.robot is None:
            gen, slot = best_robot(run)
        else:
            try:
                gen, slot = (int(x) for x in ns.robot.split("/"))
            except ValueError:
                p.error(f"--robot must be GEN/ID, e.g. 3/12, got {ns.robot!r}")
        out = Path(ns.out) if ns.out else run / f"gen_{gen:02d}-id_{slot:02d}.gif"
        ret = robot_gif(run, gen, slot, out, every=ns.every)
    except RunFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} (robot gen {gen} id {slot}, episode return {ret:.4f})")
    return 0


__all__ = ["main", "best_robot", "robot_episode", "frames", "write_gif", "robot_gif", "best_gif"]
