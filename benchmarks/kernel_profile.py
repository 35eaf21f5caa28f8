"""Where fast mode's lattice step spends its CPU time, kernel by kernel and engine function by
engine function.

    pip install xprof                    # reads JAX's traces (not a dependency of jaxvox)
    python benchmarks/kernel_profile.py --task BridgeWalker-v0 --batch 64
    python benchmarks/kernel_profile.py --task Walker-v0 --batch 64 --devices 1 --top 40
    python benchmarks/kernel_profile.py --task Walker-v0 --devices 1 --xla-defaults   # plain jit

Builds a batch of sampled bodies, walks it 10 random-action env steps into a contact state,
compiles one 30-substep env step (`sim.lattice.advance`) split over `--devices` forced host
devices as `sim_throughput.py` does (one per core by default), traces a few calls with
`jax.profiler` and reads the trace with xprof. Every kernel is charged to the innermost Python
function in its source stack (XLA keeps the stack of each fused op).

The times are the kernels' own (exclusive) times summed over every thread. On this CPU with one
device per core that sum is what the cores spend; with one device XLA runs independent kernels
on both cores at once, so removing a kernel there need not shorten the step (session 15:
`benchmarks/README.md`). Tracing adds a few microseconds to every kernel, so small kernels look
dearer than they are: decide with `lattice_ab.py`, never with this alone.
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import re
import sys
import tempfile
import time

import common  # noqa: E402  (the repository on sys.path)
CONTROL = ("while", "cond", "conditional", "call")


def _stacks(hlo: str) -> dict:
    """HLO text -> {instruction name: [(function, line), ...] innermost first}."""
    lines = hlo.split("\n")

    def table(name):
        out, i = {}, lines.index(name)
        for ln in lines[i + 1:]:
            if not ln.strip():
                break
            k, v = ln.split(" ", 1)
            out[int(k)] = v
        return out

    funcs, locs, frames = table("FunctionNames"), table("FileLocations"), table("StackFrames")
    num = lambda key, v: int(re.search(key + r"=(\d+)", v).group(1))

    def stack(fid):
        out, seen = [], set()
        while fid and fid not in seen:
            seen.add(fid)
            v = frames[fid]
            loc, parent = locs[num("file_location_id", v)], num("parent_frame_id", v)
            out.append((funcs[num("function_name_id", loc)].strip('"'), num("line", loc)))
            if parent == fid:
                break
            fid = parent
        return out

    return {m.group(1): stack(int(m.group(2)))
            for m in re.finditer(r"%([\w.\-]+) = [^\n]*?stack_frame_id=(\d+)", hlo)}


def _exclusive(trace: dict):
    """Trace events -> {kernel: exclusive us} and {kernel: count}, nested events per thread."""
    ev = [e for e in trace["traceEvents"] if e.get("ph") == "X" and not e["name"].startswith("end:")]
    per_thread = collections.defaultdict(list)
    for e in ev:
        per_thread[(e["pid"], e["tid"])].append(e)
    excl, count = collections.Counter(), collections.Counter()
    for es in per_thread.values():
        es.sort(key=lambda e: (e["ts"], -e["dur"]))
        open_ = []
        for e in es:
            while open_ and open_[-1]["ts"] + open_[-1]["dur"] <= e["ts"]:
                open_.pop()
            if open_:
                excl[open_[-1]["name"]] -= e["dur"]
            excl[e["name"]] += e["dur"]
            count[e["name"]] += 1
            open_.append(e)
    return excl, count


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--devices", type=int, default=0, help="forced host devices (0: one per core)")
    p.add_argument("--calls", type=int, default=3, help="traced env steps")
    p.add_argument("--top", type=int, default=25, help="kernels listed")
    p.add_argument("--xla-defaults", action="store_true",
                   help="compile with XLA's default passes, not the world's compiler options")
    a = p.parse_args(argv)
    try:
        from xprof.convert import raw_to_tool_data
    except ImportError:
        raise SystemExit("kernel_profile.py reads traces with xprof: pip install xprof")
    import jax
    n_dev = a.devices if a.devices > 0 else len(os.sched_getaffinity(0))
    jax.config.update("jax_num_cpu_devices", n_dev)
    jax.config.update("jax_enable_x64", True)
    from lattice_ab import warm_batch
    from sim import constants as C
    from sim import lattice as L
    from sim import shard

    if a.batch % n_dev:
        raise SystemExit(f"batch {a.batch} is not a multiple of {n_dev} devices")
    B = a.batch
    batch, st, goals, opts = warm_batch(a.task, B)
    mesh = shard.batch_mesh(jax.devices()[:n_dev])
    f = shard.sharded(lambda m, s, g: L.advance(m, s, g, C.SUBSTEPS)[0], mesh,
                      compiler_options=None if a.xla_defaults else opts)
    args = shard.put((batch, st, goals), mesh)
    compiled = f.lower(*args).compile()
    stacks = _stacks(compiled.as_text())
    for _ in range(3):
        jax.block_until_ready(compiled(*args))
    t = time.perf_counter()
    for _ in range(a.calls):
        jax.block_until_ready(compiled(*args))
    wall = (time.perf_counter() - t) / a.calls
    out_dir = tempfile.mkdtemp(prefix="kernel_profile-")
    jax.profiler.start_trace(out_dir)
    for _ in range(a.calls):
        jax.block_until_ready(compiled(*args))
    jax.profiler.stop_trace()
    pb = glob.glob(out_dir + "/plugins/profile/*/*.xplane.pb")[0]
    data, _ = raw_to_tool_data.xspace_to_tool_data([pb], "trace_viewer", {})
    excl, count = _exclusive(json.loads(data if isinstance(data, str) else data.decode()))

    per_fn, n_fn, kernels = collections.Counter(), collections.Counter(), {}
    for name, us in excl.items():
        if name.split(".")[0] in CONTROL or name not in stacks:
            continue                              # runtime, control flow, Python frames
        frames = stacks[name]
        fn = frames[0][0] if frames else "?"
        per_fn[fn] += us / a.calls
        n_fn[fn] += count[name] / a.calls
        kernels[name] = (us / a.calls, count[name] / a.calls,
                         " <- ".join(f"{f}:{ln}" for f, ln in frames[:3]))
    total = sum(per_fn.values())
    print(f"{a.task} B={B} on {n_dev} device(s): {wall * 1e3:.1f} ms per env step untraced; "
          f"kernels {total / 1e3:.1f} ms of thread time per traced env step")
    print("\nper engine function (innermost in the source stack):")
    for fn, us in per_fn.most_common():
        print(f"  {us / 1e3:8.2f} ms  {100 * us / total:5.1f} %  {n_fn[fn]:8.0f} kernels  {fn}")
    print(f"\nthe {a.top} dearest kernels:")
    top = sorted(kernels.items(), key=lambda kv: -kv[1][0])[:a.top]
    for name, (us, n, where) in top:
        print(f"  {us / 1e3:8.2f} ms  {n:6.0f} x  {us / max(n, 1):8.1f} us each  {name}  ({where})")
    res = {"benchmark": "kernel_profile", "task": a.task, "batch": B, "devices": n_dev,
           "xla_defaults": a.xla_defaults, "time": time.strftime("%Y-%m-%d %H:%M:%S"),
           "jax_version": jax.__version__,
           "ms_per_env_step_untraced": wall * 1e3, "kernel_ms_per_env_step": total / 1e3,
           "per_function_ms": {k: v / 1e3 for k, v in per_fn.most_common()},
           "kernels_per_function": dict(n_fn),
           "top_kernels": [{"name": n, "ms": v[0] / 1e3, "count": v[1], "source": v[2]}
                           for n, v in top]}
    print()
    tag = "-xla-defaults" if a.xla_defaults else ""
    common.write_result(res, f"kernel_profile-{a.task}-B{B}-{common.stamp()}{tag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
