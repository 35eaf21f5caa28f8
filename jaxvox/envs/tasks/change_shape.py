"""AreaMaximizer-v0, AreaMinimizer-v0, WingspanMazimizer-v0, HeightMaximizer-v0
(`change_shape.py`), all in the world 'ShapeChange' with the robot at (7, 1).

obs `[rel_pos(2n)]` (no head, no tail). The area tasks reward 10 x the change of the area of
the convex hull of the robot's points, which evogym finds with its own Jarvis march (the
start point is the first point of least x; a point replaces the running endpoint when the
endpoint equals the current hull point or the turn test `CCW` fails; `CCW` accepts collinear
points) and measures with the shoelace sum in hull order; both are reproduced operation by
operation here, collinear points and all, so that the area is bit-identical. The span tasks
reward the change of `max - min` of the points' x (wingspan) or y (height).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import lax

from . import common as cm
from .base import Task, mul, unstable_penalty


def _ccw(ctx, p1, p2, p3):
    """evogym's `CCW(p1, p2, p3)`: `(p3.y-p1.y)(p2.x-p1.x) >= (p2.y-p1.y)(p3.x-p1.x)`."""
    return mul(ctx, p3[1] - p1[1], p2[0] - p1[0]) >= mul(ctx, p2[1] - p1[1], p3[0] - p1[0])


def hull_area(ctx, S: jax.Array, n) -> jax.Array:
    """`convex_poly_area(jarvis_march(S))` of the first n points of (R, 2) `S`."""
    R = S.shape[0]
    real = jnp.arange(R) < n
    xs = jnp.where(real, S[:, 0], jnp.inf)
    start = jnp.argmin(xs)                       # first index of the least x
    p0 = S[start]

    def march(carry):
        i, hull, cur, _ = carry
        hull = hull.at[i].set(cur)

        def scan_j(j, end):
            cand = S[j]
            same = (end[0] == cur[0]) & (end[1] == cur[1])
            take = (j < n) & (same | ~_ccw(ctx, cand, cur, end))
            return jnp.where(take, cand, end)
        end = lax.fori_loop(1, R, scan_j, S[0])
        closed = (end[0] == p0[0]) & (end[1] == p0[1])
        return i + 1, hull, end, closed

    def cond(carry):
        i, _, _, closed = carry
        return ~closed & (i < R)

    hull0 = jnp.zeros((R, 2), S.dtype)
    m, hull, _, _ = lax.while_loop(cond, march, (jnp.zeros((), jnp.int32), hull0, p0,
                                                 jnp.zeros((), bool)))

    def shoelace(i, area):
        j = jnp.where(i + 1 >= m, 0, i + 1)
        term = mul(ctx, hull[i, 0], hull[j, 1]) - mul(ctx, hull[j, 0], hull[i, 1])
        return jnp.where(i < m, area + term, area)
    area = lax.fori_loop(0, R, shoelace, jnp.zeros((), S.dtype))
    return mul(ctx, 0.5, area)


@dataclasses.dataclass(frozen=True)
class ShapeTask(Task):
    """kind "max_area": reward `(A(post) - A(pre)) * 10`; "min_area": `(A(pre) - A(post)) * 10`;
    "max_x" / "max_y": reward `span(post) - span(pre)` of the points' x / y. -3 and terminated
    when unstable; no other termination."""
    kind: str = "max_area"

    @property
    def world(self):
        return "ShapeChange"

    def observe(self, ctx, pos, vel, tstate):
        return self.rel_pos_obs(ctx, pos)

    def _points(self, ctx, x):
        return cm.round_trip(self.robot(ctx, x), self.robot(ctx, ctx.consts.tenth), ctx.zero)

    def reward(self, ctx, pre, post, unstable, tstate):
        q1, q2 = self._points(ctx, pre), self._points(ctx, post)
        n = ctx.model.n_robot_points
        if self.kind in ("max_area", "min_area"):
            a1, a2 = hull_area(ctx, q1, n), hull_area(ctx, q2, n)
            d = a2 - a1 if self.kind == "max_area" else a1 - a2
            r = mul(ctx, d, 10)
        else:
            k = 0 if self.kind == "max_x" else 1
            real = jnp.arange(q1.shape[0]) < n

            def span(q):
                return (jnp.max(jnp.where(real, q[:, k], -jnp.inf))
                        - jnp.min(jnp.where(real, q[:, k], jnp.inf)))
            r = span(q2) - span(q1)
        return unstable_penalty(r, unstable), unstable, tstate


AREA_MAXIMIZER = ShapeTask("AreaMaximizer-v0", (7, 1), 600, head=0, tail=0, kind="max_area")
AREA_MINIMIZER = ShapeTask("AreaMinimizer-v0", (7, 1), 600, head=0, tail=0, kind="min_area")
WINGSPAN_MAXIMIZER = ShapeTask("WingspanMazimizer-v0", (7, 1), 600, head=0, tail=0,
                               kind="max_x")
HEIGHT_MAXIMIZER = ShapeTask("HeightMaximizer-v0", (7, 1), 500, head=0, tail=0, kind="max_y")
