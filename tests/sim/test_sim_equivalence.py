"""sim against the real evogym 2.0.0: positions and velocities after every env step.

Cases per world: 10 bodies from evogym's own sampler plus hand-made edge cases (all of them on
Walker-v0, the corner-touch and U-shaped bodies everywhere), uniform random and slow sinusoidal
actions, 200 steps, and evogym's self-collision instability case.

* Exact mode: identical bits, positions and velocities, at every step of every case; in CI
  over the first N_EXACT_SAMPLED = 5 sampled bodies of each world and its edge bodies (exact
  mode costs ~13.5 s per body of BridgeWalker-v0 for 200 steps on a 2-core AMD EPYC: measured
  168 s for 12 bodies, 81 s for 6; with ten sampled bodies the seven exact tests took 808 s
  of a 2,453 s run of the whole suite on 2 workers), over all ten with JAXVOX_SLOW_TESTS=1.
* Fast mode: max |dpos| <= 1e-9 voxels over the first 50 steps and <= 1e-6 over 100 steps.
  Fast mode sums contacts in another order and uses XLA's tanh, so it starts ~1e-14 away from
  evogym; the soft bodies' dynamics are chaotic and amplify that by e every 7-11 steps in the
  worst cases (measured: one BidirectionalWalker-v0 body goes 1e-12 at step 46 to 2.5e-9 at
  step 100; BridgeWalker-v0 reaches 0.16 voxels by step 500), while exact mode stays
  bit-identical on the same cases. No implementation that is not bit-identical can promise
  1e-9 at step 100 or 1e-6 at step 500 for every body.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

import sim
from oracle import cases as C

WORLDS = C.PAPER_TASKS
N_SAMPLED = 10
N_EXACT_SAMPLED = N_SAMPLED if os.environ.get("JAXVOX_SLOW_TESTS") == "1" else 5
T_FAST, T_EXACT = 100, 200
EDGE_EVERYWHERE = ("corner_touch", "u_shape")


def _world_cases(world, sampled):
    edges = C.EDGE_BODIES if world == "Walker-v0" else {k: C.EDGE_BODIES[k] for k in EDGE_EVERYWHERE}
    bodies = list(sampled) + list(edges.values())
    out = []
    for k, body in enumerate(bodies):
        n = C.n_actuators(body)
        T = T_EXACT
        seed = 1000 * WORLDS.index(world) + k
        acts = C.random_actions(n, T, seed) if k % 2 == 0 else C.sine_actions(n, T, 40.0 + k, seed)
        out.append({"task": world, "body": body, "actions": acts, "task_level": False})
    return out


@pytest.fixture(scope="module")
def reference(evogym):
    seeds = list(range(N_SAMPLED * len(WORLDS)))
    bodies = evogym.sample_bodies(seeds)
    cases = []
    for w, world in enumerate(WORLDS):
        cases += _world_cases(world, bodies[w * N_SAMPLED:(w + 1) * N_SAMPLED])
    unstable = {"task": C.UNSTABLE_CASE["task"], "body": C.UNSTABLE_CASE["body"],
                "actions": C.unstable_case_actions()[:210], "task_level": False}
    results = evogym.record(cases + [unstable])
    by_world = {w: [] for w in WORLDS}
    for case, res in zip(cases, results):
        by_world[case["task"]].append((case, res))
    return by_world, (unstable, results[-1])


def _compare(case, res, r, steps):
    """max |dpos|, max |dvel| over the first `steps` steps, after checking the stop step."""
    n = min(steps, res["steps"])
    ref_bad = np.asarray(res["unstable_flags"], dtype=bool)[:n]
    assert np.array_equal(r.unstable[:n], ref_bad), "instability flags differ from evogym"
    P, V = r.positions[: n + 1], r.velocities[: n + 1]
    assert P.shape == res["pos"][: n + 1].shape
    return np.abs(P - res["pos"][: n + 1]).max(), np.abs(V - res["vel"][: n + 1]).max()


@pytest.mark.parametrize("world", WORLDS)
def test_exact_mode_is_bit_identical(reference, world):
    by_world, _ = reference
    pairs = by_world[world]
    pairs = pairs[:N_EXACT_SAMPLED] + pairs[N_SAMPLED:]     # the sampled bodies come first
    rolls = sim.rollout_many(world, [c["body"] for c, _ in pairs], pairs[0][1]["robot_pos"],
                             [c["actions"][:T_EXACT] for c, _ in pairs], mode="exact")
    for k, ((case, res), r) in enumerate(zip(pairs, rolls)):
        assert not r.overflow
        dp, dv = _compare(case, res, r, T_EXACT)
        assert dp == 0.0 and dv == 0.0, f"case {k}: exact mode differs, |dpos| {dp}, |dvel| {dv}"
    print(f"{world}: exact, {len(pairs)} bodies ({N_EXACT_SAMPLED} sampled) x {T_EXACT} steps, "
          "bit-identical")


@pytest.mark.parametrize("world", WORLDS)
def test_fast_mode_matches_evogym(reference, world):
    by_world, _ = reference
    pairs = by_world[world]
    rolls = sim.rollout_many(world, [c["body"] for c, _ in pairs], pairs[0][1]["robot_pos"],
                             [c["actions"][:T_FAST] for c, _ in pairs])
    d50 = d100 = 0.0
    for (case, res), r in zip(pairs, rolls):
        assert not r.overflow
        d50 = max(d50, _compare(case, res, r, 50)[0])
        d100 = max(d100, _compare(case, res, r, T_FAST)[0])
    print(f"{world}: fast, {len(pairs)} bodies, max |dpos| {d50:.3g} voxels over 50 steps, "
          f"{d100:.3g} over {T_FAST}")
    assert d50 <= 1e-9
    assert d100 <= 1e-6


def test_self_collision_instability_is_reproduced(reference):
    _, (case, res) = reference
    assert res["unstable"] and res["unstable_step"] == C.UNSTABLE_CASE["unstable_step"]
    r = sim.rollout(case["task"], case["body"], res["robot_pos"], case["actions"], mode="exact")
    assert len(r.unstable) == res["unstable_step"] + 1 and r.unstable[-1]
    # the visible snapshot stays at the last stable step, bit for bit
    assert np.array_equal(r.positions[-1], r.positions[-2])
    assert np.array_equal(r.positions, res["pos"]) and np.array_equal(r.velocities, res["vel"])
