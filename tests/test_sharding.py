"""sim.shard: a batch of different bodies split over 4 forced host devices gives the same
states as the unsharded vmapped step. Runs in a subprocess so that XLA_FLAGS (device count)
does not leak into the other tests."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    import sim
    from sim import shard
    from jaxvox.structure import sample_body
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
