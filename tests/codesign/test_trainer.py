"""`trainer.train_together`: one generation of several runs (arms) trained in one batch.

A body's training depends only on its body, key and initial controller, not on its batch
mates or slot (tests/rl/test_ppo.py), so each run's robots must get exactly the bits that a
batch of the same size trained for that run alone gives them: their own keys, their own
inheritance (lamarck) or fresh networks (baseline), and their results handed back to them.
"""
from __future__ import annotations

import copy
import dataclasses

import jax
import numpy as np
import pytest

import faults
import sim.shard

from jaxvox.codesign import structure as S
from jaxvox.codesign.config import EvolveConfig
from jaxvox.codesign.population import Robot
from jaxvox.codesign.trainer import Trainer, bucket, controller_templates, train_together

TINY = EvolveConfig(task="Walker-v0", population=3, budget=5, ppo_updates=2, ppo_envs=2,
                    ppo_steps=16, episode_steps=20, eval_interval=1, seed=3)


def _robots():
    rng = np.random.default_rng(11)
    bodies = [S.sample_body(rng) for _ in range(5)]
    parents = []
    for i in range(2):
        p = Robot(0, i, bodies[i], "sample", [], fitness=1.0 + i, best_update=1)
        params, stats = controller_templates(TINY, p.body)
        # a trained-looking parent: weights unlike any fresh network's
        p.params = jax.tree.map(lambda t: rng.normal(0.0, 0.3, t.shape).astype(t.dtype), params)
        p.obs_stats = jax.tree.map(lambda t: np.abs(rng.normal(1.0, 0.2, t.shape))
                                   .astype(t.dtype), stats)
        parents.append(p)
    kids = [Robot(1, 0, bodies[2], "mutation", [[0, 0]]),
            Robot(1, 2, bodies[3], "mutation", [[0, 1]])]
    fresh = [Robot(1, 1, bodies[4], "mutation", [[0, 1]])]
    return parents, kids, fresh


def test_train_together_gives_each_run_its_own_bits():
    # populations of 7: the joint batch of 3 robots is padded to 4 (a quarter of one
    # population above 3)
    lam, base = (dataclasses.replace(TINY, method=m, population=7)
                 for m in ("lamarck", "baseline"))
    assert bucket(3, 14, 8) == 4
    t_lam = Trainer(lam, devices=sim.shard.start_runtime(1))
    t_base = Trainer(base, devices=sim.shard.start_runtime(1), stepwise=t_lam.stepwise)
    parents, kids, fresh = _robots()
    together = copy.deepcopy((kids, fresh))
    curves = train_together([t_lam, t_base], [(together[0], parents, np.random.default_rng(5), 1),
                                              (together[1], None, np.random.default_rng(6), 1)],
                            log=lambda s: None)
    assert [len(c) for c in curves] == [2, 1]
    # alone, in batches of the joint one's size (4: one compiled program for all)
    alone_kids, alone_fresh = copy.deepcopy((kids, fresh))
    res = t_lam.train(t_lam.prepare(alone_kids, parents, np.random.default_rng(5), 1, size=4),
                      log=lambda s: None)
    c_kids = t_lam.fill(alone_kids, res)
    res = t_base.train(t_base.prepare(alone_fresh, None, np.random.default_rng(6), 1, size=4),
                       log=lambda s: None)
    c_fresh = t_base.fill(alone_fresh, res)

    for a, b in zip(together[0] + together[1], alone_kids + alone_fresh):
        assert a.fitness == b.fitness and a.best_update == b.best_update
        assert a.inherited == b.inherited
        jax.tree.map(np.testing.assert_array_equal, a.params, b.params)
        jax.tree.map(np.testing.assert_array_equal, a.obs_stats, b.obs_stats)
    assert curves == [c_kids, c_fresh]
    assert all(r.inherited for r in together[0]) and not together[1][0].inherited
    # the three robots trained differently (their results are not one robot's, copied)
    assert len({r.fitness for r in together[0] + together[1]}) == 3


def test_a_resumed_training_counts_the_updates_it_took_over(tmp_path, monkeypatch):
    """`resumed_robot_updates` counts what a checkpoint brought (the experiment runner's pace
    per robot-update is this process's own training only)."""
    t = Trainer(dataclasses.replace(TINY, population=7), devices=sim.shard.start_runtime(1),
                checkpoint_s=0.0)
    parents, kids, _ = _robots()
    ckpt = tmp_path / "training.npz"

    def stop():
        raise KeyboardInterrupt
    faults.install(monkeypatch.setattr, "update-1-1", stop)
    with pytest.raises(KeyboardInterrupt):
        t.train(t.prepare(copy.deepcopy(kids), parents, np.random.default_rng(5), 1, size=4),
                ckpt, log=lambda s: None)
    assert ckpt.exists() and t.resumed_robot_updates == 0
    logs: list = []
    t.train(t.prepare(copy.deepcopy(kids), parents, np.random.default_rng(5), 1, size=4),
            ckpt, log=logs.append)
    assert any("after update 1 of 2" in s for s in logs), logs
    assert t.resumed_robot_updates == len(kids) * 1
