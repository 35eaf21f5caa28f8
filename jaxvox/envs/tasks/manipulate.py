"""Carrier-v0, Carrier-v1 and Pusher-v0 (`manipulate.py`, PackageBase) (docs/tasks.md).

obs `[rv.x, rv.y, b.x - r.x, b.y - r.y, bv.x, bv.y, rel_pos(robot)(2n)]` with r, rv, b, bv the
means of the `(x/0.1)*0.1` arrays of the robot's and the package's points.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import sim
import sim.relocate
import sim.world

from .base import Task, bonus, mul, unstable_penalty
from .common import VOXEL


@dataclasses.dataclass(frozen=True)
class PackageTask(Task):
    kind: str = "carry"                # "carry" (Carrier-v0), "table" (Carrier-v1), "push"
    goal_x: int = 99                   # finish line (grid cells) of "carry" and "push"

    def observe(self, ctx, pos, vel, tstate):
        r, rv = self.robot_com(ctx, pos), self.robot_com(ctx, vel)
        b, bv = self.object_com(ctx, pos, "package"), self.object_com(ctx, vel, "package")
        head = jnp.stack([rv[0], rv[1], b[0] - r[0], b[1] - r[1], bv[0], bv[1]])
        return jnp.concatenate([head, self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, tstate):
        bi, bf = self.object_com(ctx, pre, "package"), self.object_com(ctx, post, "package")
        ri, rf = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        if self.kind == "carry":                       # CarrySmallRect.get_reward_carry
            rew = mul(ctx, bf[0] - bi[0], 0.5)
            rew = rew + mul(ctx, rf[0] - ri[0], 0.5)
            thresh = 3.0 * VOXEL
        elif self.kind == "table":                     # CarrySmallRectToTable.get_reward_carry
            # evogym first computes 2*(|48.5*0.1 - bi.x| - |48.5*0.1 - bf.x|) and then
            # overwrites it (kept as coded): only the robot's progress to x = 4 m counts
            rew = jnp.abs(40 * VOXEL - ri[0]) - jnp.abs(40 * VOXEL - rf[0])
            thresh = jnp.where(bf[0] > 20 * VOXEL, 4.0 * VOXEL, 6.0 * VOXEL)
        else:                                          # PackageBase.get_reward
            rew = mul(ctx, bf[0] - bi[0], 0.75)
            rew = rew + mul(ctx, rf[0] - ri[0], 0.5)
            rew = rew + (jnp.abs(ri[0] - bi[0]) - jnp.abs(rf[0] - bf[0]))
            thresh = 0.0 * VOXEL
        rew = jnp.where(bf[1] < thresh, rew + mul(ctx, 10.0, bf[1] - bi[1]), rew)
        rew = unstable_penalty(rew, unstable)
        if self.kind == "table":                       # no success termination
            return rew, unstable, tstate
        win = rf[0] > self.goal_x * VOXEL
        return bonus(rew, win, 1.0), unstable | win, tstate


CARRIER = PackageTask("Carrier-v0", (1, 1), 500, head=6, tail=0, kind="carry")
CARRIER_TABLE = PackageTask("Carrier-v1", (1, 4), 1000, head=6, tail=0, kind="table")
PUSHER = PackageTask("Pusher-v0", (1, 1), 500, head=6, tail=0, kind="push")
# Pusher-v1 (`PushSmallRectOnOppositeSide`): PackageBase's reward (thresh_height 0), +1 at 69
PUSHER_V1 = PackageTask("Pusher-v1", (13, 1), 600, head=6, tail=0, kind="push", goal_x=69)


def _package_head(task, ctx, pos, vel):
    """PackageBase.get_obs: `[rv.x, rv.y, b.x - r.x, b.y - r.y, bv.x, bv.y]`."""
    r, rv = task.robot_com(ctx, pos), task.robot_com(ctx, vel)
    b, bv = task.object_com(ctx, pos, "package"), task.object_com(ctx, vel, "package")
    return jnp.stack([rv[0], rv[1], b[0] - r[0], b[1] - r[1], bv[0], bv[1]])


@dataclasses.dataclass(frozen=True)
class ThrowerTask(Task):
    """Thrower-v0 (`ThrowSmallRect`): obs as Carrier (6 + 2n); reward
    `db.x + m` with the motion penalty `m = (r.x(pre) - r.x(post)) * 0.25`, negated when
    `r.x(post) < 0`; -3 and terminated when unstable (no other termination)."""

    def observe(self, ctx, pos, vel, tstate):
        return jnp.concatenate([_package_head(self, ctx, pos, vel), self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, tstate):
        bi, bf = self.object_com(ctx, pre, "package"), self.object_com(ctx, post, "package")
        ri, rf = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        m = mul(ctx, ri[0] - rf[0], 0.25)
        m = jnp.where(rf[0] < 0, -m, m)
        rew = (bf[0] - bi[0]) + m
        return unstable_penalty(rew, unstable), unstable, tstate


@dataclasses.dataclass(frozen=True)
class LifterTask(Task):
    """Lifter-v0 (`LiftSmallRect`): obs `[PackageBase obs(6), ort(package)(1), rel_pos(2n)]`;
    reward `10 db.y + 10 (|G - b.x(pre)| - |G - b.x(post)|)` with G = 5.5 * 0.1, plus
    `20 dr.y` while `r.y(post) < 3 * 0.1`; -3 and terminated when unstable (nothing else)."""

    def observe(self, ctx, pos, vel, tstate):
        return jnp.concatenate([_package_head(self, ctx, pos, vel),
                                self.object_ort_obs(ctx, pos, "package"),
                                self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, tstate):
        bi, bf = self.object_com(ctx, pre, "package"), self.object_com(ctx, post, "package")
        ri, rf = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        rew = mul(ctx, bf[1] - bi[1], 10)
        goal = 5.5 * VOXEL
        rew = rew + mul(ctx, jnp.abs(goal - bi[0]) - jnp.abs(goal - bf[0]), 10)
        rew = jnp.where(rf[1] < 3 * VOXEL, rew + mul(ctx, 20, rf[1] - ri[1]), rew)
        return unstable_penalty(rew, unstable), unstable, tstate


@dataclasses.dataclass(frozen=True)
class BeamTask(Task):
    """BeamToppler-v0 (`ToppleBeam`, kind "topple") and BeamSlider-v0 (`SlideBeam`, "slide").

    obs `[b - r (2), vel_com(robot)(2), vel_com(beam)(2), ort(beam)(1), rel_pos(2n)]` with b, r
    the means of the `(x/0.1)*0.1` points of the object 'beam' and of the robot; reward
    `|b.x(pre) - r.x(pre)| - |b.x(post) - r.x(post)|`, then topple: `+ |db.x| * 1.0
    + |db.y| * 3.0 + (b.y(pre) - b.y(post)) * 10`, slide: `+ db.x * 1.0`; -3 when unstable;
    terminated and +1 once `b.x(post) < 2 * 0.1`."""
    kind: str = "topple"

    def observe(self, ctx, pos, vel, tstate):
        b, r = self.object_com(ctx, pos, "beam"), self.robot_com(ctx, pos)
        d = b - r
        return jnp.concatenate([jnp.stack([d[0], d[1]]), self.vel_com_obs(ctx, vel),
                                self.object_vel_com_obs(ctx, vel, "beam"),
                                self.object_ort_obs(ctx, pos, "beam"), self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, tstate):
        bi, bf = self.object_com(ctx, pre, "beam"), self.object_com(ctx, post, "beam")
        ri, rf = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        rew = jnp.abs(bi[0] - ri[0]) - jnp.abs(bf[0] - rf[0])
        if self.kind == "topple":
            rew = rew + mul(ctx, jnp.abs(bf[0] - bi[0]), 1.0)
            rew = rew + mul(ctx, jnp.abs(bf[1] - bi[1]), 3.0)
            rew = rew + mul(ctx, bi[1] - bf[1], 10)
        else:
            rew = rew + mul(ctx, bf[0] - bi[0], 1.0)
        rew = unstable_penalty(rew, unstable)
        done = bf[0] < 2 * VOXEL
        return bonus(rew, done, 1.0), unstable | done, tstate


THROWER = ThrowerTask("Thrower-v0", (1, 1), 300, head=6, tail=0)
LIFTER = LifterTask("Lifter-v0", (2, 3), 300, head=7, tail=0)
BEAM_TOPPLER = BeamTask("BeamToppler-v0", (1, 1), 1000, head=7, tail=0, kind="topple")
BEAM_SLIDER = BeamTask("BeamSlider-v0", (1, 1), 1000, head=7, tail=0, kind="slide")


# --- Catcher-v0: package and pegs placed at random every episode ---------------------------------

@struct.dataclass
class CatchParams:
    offset: jax.Array          # (2,) int32 (dx, dy) to replay; ignored unless `fixed`
    fixed: jax.Array           # () bool


@struct.dataclass
class CatchState:
    offset: jax.Array          # (2,) int32 this episode's (dx, dy)
    variant: jax.Array         # () int32 index into sim.world.CATCHER_OFFSETS


@functools.lru_cache(maxsize=None)
def _catcher_table(robot_pos):
    """Rows of the package and pegs for every offset (body independent: from a 1-voxel robot)."""
    worlds = [sim.world.catcher_world(o) for o in sim.world.CATCHER_OFFSETS]
    with jax.ensure_compile_time_eval():          # host side even when first needed in a trace
        ref = sim.build(worlds[sim.world.CATCHER_OFFSETS.index((0, 0))], np.full((1, 1), 3),
                        robot_pos)
        return sim.relocate.relocation(ref, worlds, ("package", "peg1", "peg2"))


@dataclasses.dataclass(frozen=True)
class CatcherTask(Task):
    """Catcher-v0 (`CatchSmallRect`). World: Walker-v0's ground, the robot at (22, 1), a soft 3x2
    'package' at (21 + dx, 41 + dy) and fixed 1x5 pegs 'peg1' at (17 + dx, 39 + dy) and 'peg2'
    at (19 + dx, 25 + dy); evogym draws dx = randint(-6, 4), dy = randint(0, 5) with Python's
    `random` in every reset (here: from the reset key, or replayed with
    `env.params(body, offset=(dx, dy))`).

    obs `[b - r (2), vel_com(robot)(2), vel_com(package)(2), ort(package)(1), rel_pos(2n)]`;
    reward `|r.x(pre) - b.x(pre)| - |r.x(post) - b.x(post)|`, plus `10 db.y` while
    `b.y(post) < 5 * 0.1`; -3 and terminated when unstable (nothing else)."""

    @property
    def world(self):
        return "Catcher-v0"

    def task_params(self, goals=None, offset=None):
        if goals is not None:
            raise ValueError(f"{self.name} has no goals")
        _catcher_table(self.robot_pos)             # tabulate the 66 placements (once)
        if offset is None:
            return CatchParams(offset=jnp.zeros(2, jnp.int32), fixed=jnp.zeros((), bool))
        off = tuple(int(v) for v in np.asarray(offset).reshape(-1))
        if off not in sim.world.CATCHER_OFFSETS:
            raise ValueError(f"Catcher-v0 offset must be (dx, dy) with dx in -6..4, dy in 0..5, "
                             f"got {offset!r}")
        return CatchParams(offset=jnp.asarray(off, jnp.int32), fixed=jnp.ones((), bool))

    def init_state(self, key, tp: CatchParams):
        kx, ky = jax.random.split(key)
        drawn = jnp.stack([jax.random.randint(kx, (), -6, 5, dtype=jnp.int32),
                           jax.random.randint(ky, (), 0, 6, dtype=jnp.int32)])
        off = jnp.where(tp.fixed, tp.offset, drawn)
        return CatchState(offset=off, variant=(off[0] + 6) * 6 + off[1])

    def episode_model(self, model, ts):
        if ts is None:
            return model
        return sim.relocate.relocate(model, _catcher_table(self.robot_pos), ts.variant)

    def observe(self, ctx, pos, vel, tstate):
        b, r = self.object_com(ctx, pos, "package"), self.robot_com(ctx, pos)
        return jnp.concatenate([jnp.stack([b[0] - r[0], b[1] - r[1]]), self.vel_com_obs(ctx, vel),
                                self.object_vel_com_obs(ctx, vel, "package"),
                                self.object_ort_obs(ctx, pos, "package"),
                                self.rel_pos_obs(ctx, pos)])

    def reward(self, ctx, pre, post, unstable, tstate):
        bi, bf = self.object_com(ctx, pre, "package"), self.object_com(ctx, post, "package")
        ri, rf = self.robot_com(ctx, pre), self.robot_com(ctx, post)
        rew = jnp.abs(ri[0] - bi[0]) - jnp.abs(rf[0] - bf[0])
        rew = jnp.where(bf[1] < 5 * VOXEL, rew + mul(ctx, 10, bf[1] - bi[1]), rew)
        return unstable_penalty(rew, unstable), unstable, tstate


CATCHER = CatcherTask("Catcher-v0", (22, 1), 400, head=7, tail=0)
