"""The shared compilation cache (sim.xla_cache): whole entries or none, a damaged entry
compiled again with a warning, several processes on one folder at once."""
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim import xla_cache

ROOT = Path(__file__).resolve().parent.parent

# one process: enable the cache in FOLDER, compile K programs (in an order of its own), print
# their results and what the cache did; `vandal` seconds > 0: damage entries meanwhile
WORKER = r'''
import json, os, random, sys, threading, time, warnings
folder, seed, k_programs, vandal = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
from jax import monitoring
from sim import xla_cache
events = {"hits": 0, "requests": 0}
def on_event(name, **kw):
    if name == "/jax/compilation_cache/cache_hits": events["hits"] += 1
    if name == "/jax/compilation_cache/compile_requests_use_cache": events["requests"] += 1
monitoring.register_event_listener(on_event)
where = xla_cache.enable(folder)

def damage():        # truncate, garble or replace entries while the others compile
    rng = random.Random(seed)
    t_end = time.time() + vandal
    while time.time() < t_end:
        files = sorted(where.glob("jit_program*-cache"))
        if files:
            f = rng.choice(files)
            try:
                data = f.read_bytes()
                how = rng.randrange(3)
                if how == 0:
                    f.write_bytes(data[:rng.randrange(len(data))])
                elif how == 1:
                    i = rng.randrange(len(data))
                    f.write_bytes(data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:])
                else:
                    f.write_bytes(os.urandom(len(data)))
            except OSError:
                pass
        time.sleep(0.01)

if vandal > 0:
    t = threading.Thread(target=damage); t.start()
order = list(range(k_programs)); random.Random(seed).shuffle(order)
out = {}
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    for k in order:
        def program(x, k=k):
            for i in range(12):
                x = jnp.sin(x * (k + 1.0) + i) + 0.01 * jnp.tanh(x @ x.T)
            return x.sum()
        out[k] = float(jax.jit(program)(jnp.linspace(0.0, 1.0, 64).reshape(8, 8)))
if vandal > 0:
    t.join()
warned = [str(w.message) for w in caught if issubclass(w.category, xla_cache.CacheWarning)]
print(json.dumps({"out": out, "hits": events["hits"], "requests": events["requests"],
                  "warned": warned, "folder": str(where),
                  "cache": type(xla_cache.active()).__name__}))
'''


def _start(folder, seed, k, vandal=0.0):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("JAXVOX_COMPILATION_CACHE", None)
    return subprocess.Popen([sys.executable, "-c", WORKER, str(folder), str(seed), str(k),
                             str(vandal)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def _finish(p, timeout=600):
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, f"worker ended with {p.returncode}:\n{err[-3000:]}"
    return json.loads(out.strip().splitlines()[-1])


def _entries_whole(folder: Path):
    entries = sorted(folder.glob("*-cache"))
    assert entries, f"no entry written in {folder}"
    for f in entries:
        value, why = xla_cache.unpack(f.read_bytes())
        assert value is not None, f"{f.name}: {why}"
    assert not list(folder.glob(".*.tmp")), "a temporary file was left behind"
    return entries


def test_pack_round_trip_and_every_damage_is_named():
    rng = random.Random(0)
    value = bytes(rng.randrange(256) for _ in range(5000))
    data = xla_cache.pack(value)
    assert xla_cache.unpack(data) == (value, "")
    for cut in (0, 5, len(xla_cache.MAGIC) + 3, xla_cache._HEADER, len(data) // 2, len(data) - 1):
        v, why = xla_cache.unpack(data[:cut])
        assert v is None and why, cut
    for i in (len(xla_cache.MAGIC) + 1, xla_cache._HEADER - 1, xla_cache._HEADER + 7, len(data) - 1):
        bad = data[:i] + bytes([data[i] ^ 1]) + data[i + 1:]
        assert xla_cache.unpack(bad)[0] is None, i
    assert xla_cache.unpack(value)[1] == "not an entry of this cache"
    assert xla_cache.unpack(data + b"x")[0] is None


def test_safe_cache_writes_whole_entries_and_sets_damaged_ones_aside(tmp_path):
    c = xla_cache.SafeCache(tmp_path)
    assert c.get("jit_f-1") is None
    c.put("jit_f-1", b"abc" * 1000)
    assert c.get("jit_f-1") == b"abc" * 1000
    c.put("jit_f-1", b"other")                       # an entry is never replaced
    assert c.get("jit_f-1") == b"abc" * 1000
    f = tmp_path / "jit_f-1-cache"
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.warns(xla_cache.CacheWarning, match="is unusable"):
        assert c.get("jit_f-1") is None
    assert not f.exists() and (tmp_path / "jit_f-1-cache.bad").exists()
    c.put("jit_f-1", b"fresh")
    assert c.get("jit_f-1") == b"fresh"
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []
    for bad in ("", "../x", ".hidden"):
        with pytest.raises(ValueError):
            c.put(bad, b"x")


def test_one_folder_per_kind_of_host(tmp_path):
    assert xla_cache.root_of(tmp_path) == tmp_path
    assert xla_cache.root_of("0") is None and xla_cache.root_of("") is None
    kind = xla_cache.host_kind()
    assert kind.startswith("host-") and kind == xla_cache.host_kind()
    r = _finish(_start(tmp_path, 0, 1))
    assert r["cache"] == "SafeCache"
    assert Path(r["folder"]) == tmp_path / kind
    _entries_whole(tmp_path / kind)


def test_damaged_entries_are_compiled_again(tmp_path):
    first = _finish(_start(tmp_path, 0, 3))
    folder = Path(first["folder"])
    programs = sorted(folder.glob("jit_program*-cache"))
    assert len(programs) == 3
    data = programs[0].read_bytes()
    programs[0].write_bytes(data[: len(data) // 2])             # a partly written entry
    programs[1].write_bytes(os.urandom(len(data)))              # garbage
    again = _finish(_start(tmp_path, 1, 3))
    assert again["out"] == first["out"]
    assert len(again["warned"]) == 2 and all("unusable" in w for w in again["warned"])
    _entries_whole(folder)
    third = _finish(_start(tmp_path, 2, 3))
    assert third["warned"] == [] and third["hits"] == third["requests"]   # all read
    assert first["hits"] == 0 and again["hits"] == third["hits"] - 2      # two compiled again


def test_processes_compiling_one_cache_at_once(tmp_path):
    """Four processes compile the same programs (each in its own order) into one new folder
    while a fifth damages entries at random: none crashes, all agree with a process without
    the cache, and afterwards every entry is whole and a new process compiles nothing."""
    k = 6
    ref = _finish(_start(tmp_path / "alone", 0, k))
    ps = [_start(tmp_path / "shared", s, k) for s in range(4)]
    ps.append(_start(tmp_path / "shared", 9, k, vandal=8.0))
    rs = [_finish(p) for p in ps]
    for r in rs:
        assert r["out"] == ref["out"]
    folder = Path(rs[0]["folder"])
    # the vandal may have left a damaged entry: reading it warns and compiles it again
    after = _finish(_start(tmp_path / "shared", 5, k))
    assert after["out"] == ref["out"]
    _entries_whole(folder)
    last = _finish(_start(tmp_path / "shared", 6, k))
    assert last["warned"] == []
    assert last["hits"] == last["requests"], last             # every program read, none compiled
