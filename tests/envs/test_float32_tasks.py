"""The task layer of float32 envs (positions in voxels, `Consts.tenth` = 1) against float64's
(metres): every lattice task's observation, reward and termination from the same snapshots.

The snapshots are the reset state moved by fixed rigid motions (the robot turned by 0.2 rad,
then 0.3 rad, about its first point and shifted) plus seeded noise, so that observations,
progress rewards and orientations are all exercised away from their thresholds; no physics
runs (cheap: only the task layer compiles). Not at rest: there evogym's orientation is
rounding noise in either precision (a point's cosine that rounds above 1 is clamped to 0.99999,
whose acos is 4.5e-3; float64 reads e.g. 0.0012 for a robot at rest, float32 0.0007).
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvox
import sim
from jaxvox.codesign.structure import sample_body
from jaxvox.envs.tasks import TASK_NAMES, TASKS
from sim import precision as P

LATTICE_TASKS = [t for t in TASK_NAMES if sim.on_lattice(TASKS[t].world)]
#: one task of each task class (and the paper's); JAXVOX_SLOW_TESTS=1: every lattice task
CI_TASKS = ("Walker-v0", "BridgeWalker-v0", "BidirectionalWalker-v0", "Carrier-v0",
            "ObstacleTraverser-v1", "Pusher-v0", "Lifter-v0", "Climber-v0", "Flipper-v0",
            "Balancer-v0", "Jumper-v0", "AreaMaximizer-v0")
SLOW = os.environ.get("JAXVOX_SLOW_TESTS", "") == "1"
OBS_ATOL = 2e-5           # observations are O(1-10): float32's rounding, a few ulps
REWARD_ATOL = 2e-6        # a step's reward is a difference of O(1) means


def _moved(pos, rng, parts, angle, shift):
    """pos (N, 2) metres -> a moved snapshot: each part (start, count) turned by `angle` about
    its first point and shifted by `shift` metres, every point noised."""
    p = np.array(pos, np.float64)
    c, s = np.cos(angle), np.sin(angle)
    for start, count in parts:
        sl = slice(start, start + count)
        o = p[start].copy()
        p[sl] = o + (p[sl] - o) @ np.array([[c, s], [-s, c]]) + np.asarray(shift)
    return p + rng.normal(0, 0.002, p.shape)


def _transition(env, params, pre, post, vel):
    fn = jax.jit(lambda pa, a, b, v: env.transition(pa, env.reset(jax.random.PRNGKey(0), pa)[1]
                                                    .task, a, b, v, jnp.zeros((), bool))[:3])
    return jax.device_get(fn(params, pre, post, vel))


@pytest.mark.parametrize("task", LATTICE_TASKS if SLOW else CI_TASKS)
def test_float32_task_layer_matches_float64(task):
    rng = np.random.default_rng(LATTICE_TASKS.index(task))
    body = sample_body(rng)
    e64, e32 = jaxvox.make(task), jaxvox.make(task, precision="float32")
    p64, p32 = e64.params(body), e32.params(body)
    # the robot and every object (terrain too: the task layer reads it, never moves it)
    parts = [(0, int(p64.model.n_robot_points))] + [(st, c) for _, st, c in p64.model.objects]
    start = np.asarray(p64.model.pos0)
    pre = _moved(start, rng, parts, 0.2, (0.013, 0.008))
    post = _moved(start, rng, parts, 0.3, (0.037, 0.021))
    vel = rng.normal(0, 0.3, start.shape)
    s = P.VOXELS_PER_METRE
    f32 = lambda x: jnp.asarray((np.asarray(x) * s).astype(np.float32))  # noqa: E731
    obs64, r64, t64 = _transition(e64, p64, jnp.asarray(pre), jnp.asarray(post), jnp.asarray(vel))
    obs32, r32, t32 = _transition(e32, p32, f32(pre), f32(post), f32(vel))
    assert obs32.dtype == np.float32 and r32.dtype == np.float32
    mask = np.asarray(p64.obs_mask)
    np.testing.assert_allclose(obs32[mask], obs64[mask], rtol=1e-5, atol=OBS_ATOL)
    assert abs(float(r32) - float(r64)) <= REWARD_ATOL + 1e-5 * abs(float(r64)), (r32, r64)
    assert bool(t32) == bool(t64)


def test_float32_env_refuses_what_it_cannot_run():
    with pytest.raises(P.PrecisionError, match="exact mode computes in float64"):
        jaxvox.make("Walker-v0", mode="exact", precision="float32")
    with pytest.raises(P.PrecisionError, match="off it"):
        jaxvox.make("Traverser-v0", precision="float32")
