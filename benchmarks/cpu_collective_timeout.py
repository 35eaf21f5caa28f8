"""How late may one CPU device reach a collective before XLA ends the process?

    python benchmarks/cpu_collective_timeout.py 800000000     # finished: "psum reached N s late"
    python benchmarks/cpu_collective_timeout.py 1300000000    # aborted by XLA's rendezvous check

Two forced host devices run one program: device 0 first runs ITERATIONS steps of a scalar
loop, device 1 none, then both meet in a psum. jaxlib 0.10.2 aborts the process when a device
is 40 s late (2026-12-22, AMD EPYC: 0.8e9 iterations finished 39.2 s late, 1.3e9 were
aborted). jaxvox's PPO programs split over devices meet in an all-reduce once per update, so a
run starved that long by other work on the machine dies (benchmarks/results/codesign/README.md).
"""
import sys
import time

import jax

jax.config.update("jax_num_cpu_devices", 2)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402
from jax.sharding import Mesh, PartitionSpec as P  # noqa: E402


def main(iterations: int):
    mesh = Mesh(np.array(jax.devices()[:2]), ("d",))

    def per_device(n):
        y = lax.fori_loop(0, n[0], lambda i, c: jnp.sin(c) + 1.0, jnp.zeros((), jnp.float32))
        return lax.psum(y, "d")[None]

    f = jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=P("d"), out_specs=P("d")))
    f(jnp.array([0, 0], jnp.int32)).block_until_ready()          # compile
    t = time.perf_counter()
    f(jnp.array([iterations, 0], jnp.int32)).block_until_ready()
    print(f"finished: psum reached {time.perf_counter() - t:.1f} s late")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 800_000_000)
