"""Spread a batch of bodies/envs over every local device (jax.sharding, no process pools).

    mesh = sim.shard.batch_mesh()                       # 1-D mesh over jax.devices()
    run = sim.shard.sharded(per_env_fn, mesh, chunk=64) # jit(shard_map(vmap(per_env_fn)))
    out = run(*sim.shard.put(batched_args, mesh))       # leading axis split over devices

Every argument and result carries the batch on its leading axis, whose length must be a
multiple of the device count (`pad_batch` repeats the last env to get there). Each device runs
`vmap(per_env_fn)` on its own slice: envs never talk to each other, so there is no
communication. With several hosts, call `jax.distributed.initialize()` first in every process;
`jax.devices()` then lists all hosts' devices and the same code spans them (each process feeds
its own addressable shard, see benchmarks/README.md).
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named "batch" over `devices` (default: all of `jax.devices()`)."""
    devs = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devs), (AXIS,))


def host_devices(n: int | None = None) -> list:
    """The local devices a batch should be split over. On the CPU, XLA runs the simulator's
    small kernels on one core, so `n` forced host devices (default: the cores this process may
    use) put every core to work; this must happen before JAX's first operation, afterwards the
    CPU devices that already exist are used. On an accelerator: its local devices (`n` caps)."""
    if n is None or n < 1:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        if jax.config.jax_num_cpu_devices < n:          # -1: not set
            jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:          # the backend is up: keep what it has
        pass
    return jax.local_devices()[:n]


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(AXIS))


def pad_batch(tree, multiple: int):
    """Pad every leaf's leading axis to a multiple of `multiple` by repeating its last row.
    Returns (padded tree, original batch size)."""
    leaves = jax.tree.leaves(tree)
    n = leaves[0].shape[0]
    extra = (-n) % multiple
    if extra == 0:
        return tree, n
    idx = np.concatenate([np.arange(n), np.full(extra, n - 1)])
    return jax.tree.map(lambda x: take_rows(x, idx), tree), n


# --- host-side batching -----------------------------------------------------------------------
# An eager `jnp.stack` or `x[idx]` on a jax array compiles a small XLA program for every new
# shape: stacking one generation's env params and policy layouts and padding its batch took
# ~500 of them (~15 s) at every start of `python -m jaxvox.evolve`. Concrete arrays are batched
# here with numpy instead (the same values: copies of rows); a tracer goes through jnp.

def _traced(xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def take_rows(x, idx):
    """`x[idx]` along the leading axis (`idx`: an index array or a slice); a numpy array
    unless `x` is traced (PRNG keys stay typed keys)."""
    if _traced([x]):
        return x[idx]
    if _is_key(x):
        data = np.asarray(jax.random.key_data(x))[idx]
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    return np.asarray(x)[idx]


def stack_rows(xs):
    """`jnp.stack(xs)`, as a numpy array unless an entry is traced. The dtype is the entries'
    (numpy arrays carry no weak type: a weakly typed scalar stacks as its full dtype)."""
    xs = list(xs)
    if _traced(xs) or any(_is_key(x) for x in xs):
        return jnp.stack(xs)
    return np.stack([np.asarray(x) for x in xs])


def put(tree, mesh: Mesh):
    """Place a batched pytree with its leading axis split over the mesh's devices."""
    n = mesh.devices.size
    for x in jax.tree.leaves(tree):
        if x.shape[0] % n:
            raise ValueError(f"batch {x.shape[0]} is not a multiple of {n} devices; use pad_batch")
    return jax.device_put(tree, batch_sharding(mesh))


def chunked(fn, chunk: int | None = None):
    """`vmap(fn)` that walks a long batch in slices of `chunk` envs (`lax.map` with
    `batch_size`): same results, bit for bit, but each slice's working set stays in the CPU's
    caches (Walker-v0 on this 2-core CPU: 256 envs in one vmap 188 env steps/s, in slices of
    64 245). None or a batch no longer than `chunk`: plain vmap."""
    vf = jax.vmap(fn)
    if chunk is None:
        return vf

    def run(*args):
        n = jax.tree.leaves(args)[0].shape[0]
        if n <= chunk:
            return vf(*args)
        return jax.lax.map(lambda a: fn(*a), args, batch_size=chunk)
    return run


def sharded(fn, mesh: Mesh, chunk: int | None = None, **jit_kwargs):
    """jit(shard_map(vmap(fn))): `fn` maps one env's arguments to its results. `chunk`: each
    device walks its slice `chunk` envs at a time (see `chunked`)."""
    spec = P(AXIS)
    # check_vma off: the per-env code (scans whose carries start from constants) needs no
    # replication bookkeeping, every value is per-device
    body = jax.shard_map(chunked(fn, chunk), mesh=mesh, in_specs=spec, out_specs=spec,
                         check_vma=False)
    return jax.jit(body, **jit_kwargs)
