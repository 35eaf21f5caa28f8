"""sim.shard: a batch of different bodies split over 4 forced host devices gives the same
states as the unsharded vmapped step. Runs in a subprocess so that XLA_FLAGS (device count)
does not leak into the other tests."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from sim import xla_cache; xla_cache.enable()   # the suite's cache (tests/conftest.py)
    import sim
    from sim import shard
    sim.enable_x64()
    from jaxvox.codesign.structure import sample_body
    assert len(jax.devices()) == 4, jax.devices()
    rng = np.random.default_rng(3)
    models = [sim.build("Walker-v0", sample_body(rng), (1, 1)) for _ in range(6)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *models)
    acts = jnp.asarray(rng.uniform(0.6, 1.6, (6, 3, batch.action_capacity)))

    def run(model, acts):
        def body(s, a):
            return sim.step(model, s, a)[0], None
        return jax.lax.scan(body, sim.init(model), acts)[0].pos

    ref = jax.jit(jax.vmap(run))(batch, acts)
    mesh = shard.batch_mesh()
    (pb, pa), n = shard.pad_batch((batch, acts), 4)
    assert n == 6 and pa.shape[0] == 8
    pb, pa = shard.put((pb, pa), mesh)
    out = shard.sharded(run, mesh)(pb, pa)
    assert len(out.sharding.device_set) == 4
    assert out.addressable_shards[0].data.shape[0] == 2
    np.testing.assert_allclose(np.asarray(out)[:n], np.asarray(ref), rtol=0, atol=1e-12)
    try:
        shard.put(batch, mesh)
        raise SystemExit("expected a ValueError for a batch of 6 on 4 devices")
    except ValueError:
        pass
    print("OK", np.abs(np.asarray(out)[:n] - np.asarray(ref)).max())
""")


def test_sharded_step_matches_vmap():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-1000:]
    assert "OK" in proc.stdout


PPO_SCRIPT = textwrap.dedent("""
    import jax
    from sim import xla_cache; xla_cache.enable()   # the suite's cache (tests/conftest.py)
    jax.config.update("jax_num_cpu_devices", 2)
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np
    from jaxvox.rl import ppo
    from jaxvox.codesign.structure import sample_body
    from sim import shard
    devs = shard.host_devices(2)
    assert len(devs) == 2, devs
    cfg = ppo.PPOConfig(num_envs=2, num_steps=8, num_updates=3, update_epochs=2,
                        num_minibatches=2, eval_interval=2, max_episode_steps=8,
                        eval_min_episodes=1)
    rng = np.random.default_rng(5)
    bodies = [sample_body(rng) for _ in range(3)]
    keys = jax.random.split(jax.random.key(7), 3)
    opts = ppo.compiler_options(cfg)
    sharded = jax.jit(ppo.make_train(cfg, shard.batch_mesh(devs)), compiler_options=opts)
    plain = jax.jit(ppo.make_train(cfg), compiler_options=opts)
    compiled = sharded.lower(keys, ppo.make_bodies(cfg, bodies)).compile()   # compiled once
    got = jax.device_get(compiled(keys, ppo.make_bodies(cfg, bodies)))
    # the devices never meet in a collective during the training: XLA's CPU runtime aborts a
    # process whose device comes 40 s late to one (benchmarks/cpu_collective_timeout.py);
    # only dropping the padding body at the end gathers (make_train; StepwisePPO pads outside)
    hlo = compiled.as_text()
    found = [op for op in ("all-reduce", "all-to-all", "collective-permute", "reduce-scatter")
             if op in hlo]
    assert not found, found
    assert got.fitness.shape == (3,) and got.eval_returns.shape == (3, 2), got.eval_returns.shape
    assert got.eval_updates.shape == (2,)
    # 3 bodies on 2 devices: [b0, b1] on one, [b2, b2 (padding)] on the other; each device's
    # slice must give the plain program's result on that slice. Not bit for bit: the
    # partitioned program is compiled anew and fast mode's fused arithmetic rounds
    # differently (~1e-12 seen); the tolerance is test_ppo's batch-vs-alone one
    a = jax.device_get(plain(keys[:2], ppo.make_bodies(cfg, bodies[:2])))
    b = jax.device_get(plain(keys[jnp.array([2, 2])], ppo.make_bodies(cfg, [bodies[2]] * 2)))
    for i, (ref, j) in enumerate([(a, 0), (a, 1), (b, 0)]):
        for name in ("fitness", "eval_returns", "final_params", "best_obs_stats", "metrics"):
            jax.tree.map(lambda u, w: np.testing.assert_allclose(
                np.asarray(u)[i], np.asarray(w)[j], rtol=1e-5, atol=1e-6),
                         getattr(got, name), getattr(ref, name))
    assert np.all(np.isfinite(got.eval_returns))
    print("OK", got.fitness)
""")


def test_sharded_ppo_equals_plain_program_per_device():
    """ppo.make_train(cfg, mesh): bodies split over 2 forced CPU devices, padded to a
    multiple of 2; every body's result equals the unsharded program run on its device's
    slice (to rounding), and the padding is dropped."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, "-c", PPO_SCRIPT], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-1000:]
    assert "OK" in proc.stdout


def test_chunked_vmap_is_bit_identical():
    """shard.chunked walks 6 envs 4 at a time (a full slice and a remainder) with the same bits
    as one vmap."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import sim
    from jaxvox.codesign.structure import sample_body
    from sim import shard
    rng = np.random.default_rng(4)
    models = [sim.build("Walker-v0", sample_body(rng), (1, 1)) for _ in range(6)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *models)
    acts = jnp.asarray(rng.uniform(0.6, 1.6, (6, 2, batch.action_capacity)))

    def run(model, acts):
        return jax.lax.scan(lambda s, a: (sim.step(model, s, a)[0], None), sim.init(model),
                            acts)[0].pos

    ref = jax.jit(jax.vmap(run))(batch, acts)
    got = jax.jit(shard.chunked(run, 4))(batch, acts)
    assert got.shape == ref.shape == (6,) + models[0].pos0.shape
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    assert float(jnp.abs(got - batch.pos0).max()) > 0       # the envs moved
