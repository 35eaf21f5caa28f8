"""Spread a batch of bodies/envs over every local device (jax.sharding, no process pools).

    mesh = sim.shard.batch_mesh()                       # 1-D mesh over jax.devices()
    run = sim.shard.sharded(per_env_fn, mesh, chunk=64) # jit(shard_map(vmap(per_env_fn)))
    out = run(*sim.shard.put(batched_args, mesh))       # leading axis split over devices

Every argument and result carries the batch on its leading axis, whose length must be a
multiple of the device count (`pad_batch` repeats the last env to get there). Each device runs
`vmap(per_env_fn)` on its own slice: envs never talk to each other, so there is no
communication.

Several processes (hosts) as one JAX program, JAX's multi-controller runtime:

    devs = sim.shard.start_runtime(n, Cluster("host0:1234", 2, process_id))  # before any JAX op
    mesh = sim.shard.batch_mesh(devs)                   # every process's devices
    x = sim.shard.place(host_tree, sim.shard.batch_sharding(mesh))   # same host data everywhere
    host = sim.shard.gather(result, mesh)               # the whole batch, on every process
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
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
    n = _force_cpu_devices(n)
    return jax.local_devices()[:n]


def _force_cpu_devices(n: int) -> int:
    if n is None or n < 1:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        if jax.config.jax_num_cpu_devices < n:          # -1: not set
            jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:          # the backend is up: keep what it has
        pass
    return n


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


def is_key(x) -> bool:
    """Is `x` an array of typed PRNG keys (`jax.random.key`)?"""
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def take_rows(x, idx):
    """`x[idx]` along the leading axis (`idx`: an index array or a slice); a numpy array
    unless `x` is traced (PRNG keys stay typed keys)."""
    if _traced([x]):
        return x[idx]
    if is_key(x):
        data = np.asarray(jax.random.key_data(x))[idx]
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    return np.asarray(x)[idx]


def stack_rows(xs):
    """`jnp.stack(xs)`, as a numpy array unless an entry is traced. The dtype is the entries'
    (numpy arrays carry no weak type: a weakly typed scalar stacks as its full dtype)."""
    xs = list(xs)
    if _traced(xs) or any(is_key(x) for x in xs):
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
    caches (faster for long batches on a CPU; benchmarks/README.md has the measurement).
    None or a batch no longer than `chunk`: plain vmap."""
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


# --- several processes: JAX's multi-controller runtime (jax.distributed) ------------------------
# Every process runs the same program on the same host data; each feeds and runs its own devices'
# rows of a batch (the per-env programs need no communication), and the few collectives (a
# gather of the results, a broadcast of a decision) are XLA's, over gloo between CPU processes.

#: seconds without a heartbeat after which a process is held dead and the others stop
#: (JAX's default)
HEARTBEAT_S = 100


class ClusterError(RuntimeError):
    """This process could not join the cluster (what failed is in the message)."""


@dataclasses.dataclass(frozen=True)
class Cluster:
    """How this process joins a run over several processes: `coordinator` ("HOST:PORT" of the
    coordination service that process 0 starts), `num_processes` and this `process_id`; all
    three None: `jax.distributed.initialize()` detects them (Slurm, Open MPI, Kubernetes, ...).
    `heartbeat_s`: a process silent this long is held dead, and the others stop."""
    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    heartbeat_s: int = HEARTBEAT_S

    @property
    def auto(self) -> bool:
        return self.coordinator is None and self.num_processes is None and \
            self.process_id is None

    def check(self) -> None:
        """ValueError naming what is wrong with the settings."""
        given = [x is not None for x in (self.coordinator, self.num_processes, self.process_id)]
        if any(given) and not all(given):
            raise ValueError("a run over several processes needs all three of the coordinator "
                             "address, the number of processes and this process's id")
        if self.heartbeat_s < 1:
            raise ValueError(f"heartbeat timeout must be at least 1 s, got {self.heartbeat_s}")
        if self.auto:
            return
        host, sep, port = self.coordinator.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"coordinator address must be HOST:PORT, got {self.coordinator!r}")
        if self.num_processes < 1:
            raise ValueError(f"number of processes must be at least 1, got {self.num_processes}")
        if not 0 <= self.process_id < self.num_processes:
            raise ValueError(f"process id must be in 0..{self.num_processes - 1}, got "
                             f"{self.process_id}")


def start_runtime(n: int | None = None, cluster: Cluster | None = None) -> list:
    """Start JAX for a run and return the devices its batches are split over (`batch_devices`).
    What must happen before JAX's first operation (which brings the backend up for good)
    happens here, in this order: on the CPU, gloo for the collectives between processes and
    `n` forced host devices per process (`host_devices`); joining the cluster
    (`jax.distributed.initialize`, when `cluster` is given); then the backend starts. Without
    a cluster this is `host_devices(n)`: one process, as before."""
    if cluster is not None and not jax.distributed.is_initialized():
        cluster.check()
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        _force_cpu_devices(n)
        try:              # RuntimeError if JAX's backend is up already: a bug in the caller
            jax.distributed.initialize(cluster.coordinator, cluster.num_processes,
                                       cluster.process_id,
                                       heartbeat_timeout_seconds=int(cluster.heartbeat_s))
        except ValueError as e:          # --distributed auto outside a cluster, a bad address
            if cluster.auto:
                raise ClusterError(f"jax.distributed found no cluster to join (it detects "
                                   f"Slurm, Open MPI, Kubernetes and Cloud TPU; elsewhere name "
                                   f"the coordinator, process count and id): {e}") from None
            raise ClusterError(f"jax.distributed could not join {cluster.coordinator}: "
                               f"{e}") from None
    return batch_devices(n)


def batch_devices(n: int | None = None) -> list:
    """The devices a batch is split over: `host_devices(n)` in one process; with several
    (jax.distributed) every process's `host_devices(n)`, in `jax.devices()`'s order (process
    by process). Every process must bring as many devices (ValueError otherwise)."""
    local = host_devices(n)
    if jax.process_count() == 1:
        return local
    per_process = {}
    for d in jax.devices():
        per_process.setdefault(d.process_index, []).append(d)
    counts = {p: len(ds) for p, ds in per_process.items()}
    if len(set(counts.values())) != 1 or len(local) != jax.local_device_count():
        raise ValueError(f"every process must bring as many devices (devices per process: "
                         f"{counts}, this one uses {len(local)}); give each the same --devices")
    return [d for p in sorted(per_process) for d in per_process[p]]


def place(tree, sharding):
    """`jax.device_put(tree, sharding)`, also where `sharding` spans several processes' devices:
    each process holds the same host data and puts its own devices' rows (typed PRNG keys go
    as their key data). A leaf already laid out so keeps its buffers (only its sharding is
    renamed: jit compiles a program per input sharding); one laid out otherwise is resharded
    by JAX."""
    if sharding is None or sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def one(x):
        global_ = isinstance(x, jax.Array) and not x.is_fully_addressable
        if is_key(x) and not global_:
            return jax.random.wrap_key_data(one(jax.random.key_data(x)),
                                            impl=jax.random.key_impl(x))
        if global_:
            if x.sharding == sharding or is_key(x):
                return jax.device_put(x, sharding)
            if x.sharding.is_equivalent_to(sharding, x.ndim):
                return jax.make_array_from_single_device_arrays(
                    x.shape, sharding, [s.data for s in x.addressable_shards])
            return jax.device_put(x, sharding)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(one, tree)


@functools.lru_cache(maxsize=None)
def _replicate(mesh: Mesh):
    return jax.jit(lambda tree: tree, out_shardings=NamedSharding(mesh, P()))


def gather(tree, mesh: Mesh):
    """Every leaf of `tree` (arrays over `mesh`'s devices, which may span processes) as a numpy
    array on every process, in one program (an all-gather over the mesh; typed keys come as
    their key data)."""
    tree = jax.tree.map(lambda x: jax.random.key_data(x) if is_key(x) else x, tree)
    return jax.tree.map(lambda x: np.asarray(x.addressable_data(0)), _replicate(mesh)(tree))


def broadcast(value):
    """Process 0's `value` (a numpy scalar or array of the same shape everywhere) on every
    process: how a decision that leads to a collective (e.g. a wall-clock checkpoint) is taken
    the same way everywhere."""
    return multihost_utils.broadcast_one_to_all(np.asarray(value))


def check_same(what: str, arrays: list) -> None:
    """RuntimeError unless every process holds the same `arrays` (their dtypes, shapes and
    bytes; one all-gather of a digest)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    digest = np.frombuffer(h.digest(), np.uint8)
    every = np.asarray(multihost_utils.process_allgather(digest))
    other = [p for p in range(every.shape[0]) if not np.array_equal(every[p], every[0])]
    if other:
        raise RuntimeError(f"{what} differs between processes: process(es) "
                           f"{', '.join(map(str, other))} hold other data than process 0")


def lost_processes() -> list[int] | None:
    """The processes the coordination service holds dead, once it knows (it waits for every
    live process to ask, at most until a dead one's heartbeat times out); None where it cannot
    be asked (e.g. the coordinator, process 0, is gone)."""
    try:
        from jax._src import distributed            # JAX 0.10.2 has no public call for this
        client = distributed.global_state.client
        every = list(range(jax.process_count()))
        live = client.get_live_nodes(every)
    except Exception:                               # noqa: BLE001 (any failure: unknown)
        return None
    return [p for p in every if p not in live]
