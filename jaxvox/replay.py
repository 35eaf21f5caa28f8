"""Replay a trained robot of a run folder: one deterministic episode, as frames or a GIF.

    frames = replay.robot_frames(run, gen, id)       # list of (H, W, 3) uint8
    replay.write_gif(frames, "robot.gif")
    replay.best_gif(run, run / "best.gif")           # the run's fittest trained robot

The episode is the evaluation episode of training (Gaussian mean action, the robot's saved
observation statistics, the task's time limit), rendered with `jaxvox.render` (NumPy only,
no OpenGL); GIFs are written with Pillow.
"""
from __future__ import annotations

import functools
import io
import math
from pathlib import Path

import numpy as np

from . import runfolder as rf
from .runfolder import RunFolderError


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


@functools.lru_cache(maxsize=8)
def _episode_fn(task: str, mode: str, episode_steps: int | None):
    import jax
    import jax.numpy as jnp

    from . import ppo
    from .env import make
    from .wrappers import TimeLimit
    cfg = ppo.PPOConfig(task=task, mode=mode)
    env = TimeLimit(make(task, mode), episode_steps)

    def episode(params, stats, ep, layout, key):
        obs, st = env.reset(key, ep)

        def step(c, _):
            obs, st, done, ret = c
            a = ppo.policy_actions(cfg, params, stats, ep, layout, obs).astype(ret.dtype)
            obs2, st2, r, term, trunc, _ = env.step(key, st, a, ep)
            keep = lambda new, old: jax.tree.map(lambda u, v: jnp.where(done, v, u), new, old)
            c2 = (keep(obs2, obs), keep(st2, st), done | term | trunc,
                  ret + jnp.where(done, 0.0, r))
            return c2, (st.env_state.sim.snap_pos, done)

        c0 = (obs, st, jnp.zeros((), bool), jnp.zeros((), obs.dtype))
        (_, _, _, ret), (pos, done) = jax.lax.scan(step, c0, None,
                                                   length=env.max_episode_steps)
        return pos, done, ret

    return env, jax.jit(episode)


def robot_episode(run: Path, gen: int, slot: int):
    """(positions (T, n_points, 2) metres, episode return, task, body) of a saved robot."""
    import jax

    from . import policy as pol
    from .evolve import EvolveConfig
    from .trainer import controller_templates
    run = Path(run)
    cfg = EvolveConfig.from_json(rf.read_json(run / rf.CONFIG), run / rf.CONFIG)
    info = rf.load_robot_info(run, gen, slot)
    if info["fitness"] is None:
        raise RunFolderError(f"robot gen {gen} id {slot} of {run} was never trained")
    body = np.asarray(info["body"], np.int64)
    params, stats = rf.load_controller(run, gen, slot, *controller_templates(cfg, body))
    env, fn = _episode_fn(cfg.task, cfg.mode, cfg.episode_steps)
    ep = env.params(body)
    layout = pol.body_layout(env, body)
    pos, done, ret = jax.device_get(fn(params, stats, ep, layout, jax.random.key(0)))
    T = int(np.argmax(done)) if done.any() else len(done)
    return pos[:max(T, 1)], float(ret), cfg.task, body


def frames(task: str, body, positions, every: int = 4, width: int = 384,
           height: int = 192) -> list[np.ndarray]:
    from . import render
    lay = render.layout(task, body)
    return [render.render_frame(lay, p, width=width, height=height)
            for p in positions[::every]]


def write_gif(images: list[np.ndarray], path: Path, fps: float = 25.0) -> None:
    """Write frames to `path` as a looping GIF, atomically."""
    from PIL import Image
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


__all__ = ["best_robot", "robot_episode", "frames", "write_gif", "robot_gif", "best_gif"]
