"""JAX's persistent compilation cache, made safe to share between processes and hosts.

    from sim import xla_cache
    xla_cache.enable()            # before the first jit; $JAXVOX_COMPILATION_CACHE or ~/.cache/jaxvox/xla

jaxvox's programs take tens of seconds to compile on a small CPU, so every entry point keeps
them on disk. JAX 0.10's own file cache (`jax._src.lru_cache.LRUCache`, what
`jax_compilation_cache_dir` turns on) is not made for several processes on one folder, which
is what xdist test workers, the processes of a `jax.distributed` run and the hosts of a grid
on a cluster file system are (docs/cluster.md, "The compilation cache"):

* it writes an entry in place (`Path.write_bytes`; a lock only with a size limit and the
  `filelock` package), so a process can read an entry another is still writing, and two
  processes writing one key interleave their bytes in one file;
* its key for a CPU program names the platform as just "cpu": XLA compiles for the host's
  instruction set, and an entry written on one CPU model is found on another.

Here an entry is written to a temporary file, flushed to disk and renamed into place (a
reader sees a whole entry or none), it carries its length and SHA-256 (a damaged entry is
reported with a warning, set aside and compiled again: never a crash on bad bytes), and the
folder has one subfolder per kind of host (CPU model, its instruction-set flags, the machine
and jaxlib), so hosts of different kinds never read each other's entries. No size limit:
delete the folder to reclaim its space.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import os
import platform
import socket
import warnings
from pathlib import Path

import jax

MAGIC = b"jaxvox-xla-cache 1\n"
_LEN = 8
_DIGEST = 32
_HEADER = len(MAGIC) + _LEN + _DIGEST
_SUFFIX = "-cache"                    # as JAX names its entries
DEFAULT = Path.home() / ".cache" / "jaxvox" / "xla"


class CacheWarning(UserWarning):
    """A cache entry that could not be used (it is compiled again)."""


def host_kind() -> str:
    """A short name for the kind of host a CPU executable runs on: the same for two hosts
    with the same CPU model, instruction-set flags, machine type and jaxlib."""
    parts = [platform.machine(), platform.system(), _jaxlib_version()]
    try:
        with open("/proc/cpuinfo") as f:
            seen = set()
            for line in f:
                name = line.split(":", 1)[0].strip()
                if name in ("model name", "flags", "Features", "CPU implementer", "CPU part") \
                        and name not in seen:
                    seen.add(name)
                    parts.append(line.strip())
    except OSError:                                  # not Linux
        parts.append(platform.processor())
    return "host-" + hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _jaxlib_version() -> str:
    try:
        return importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return jax.__version__


def pack(value: bytes) -> bytes:
    """An entry's bytes on disk: magic, length, SHA-256, then the value JAX gave."""
    return MAGIC + len(value).to_bytes(_LEN, "big") + hashlib.sha256(value).digest() + value


def unpack(data: bytes) -> tuple[bytes | None, str]:
    """(value, "") from an entry's bytes, or (None, what is wrong with them)."""
    if not data.startswith(MAGIC):
        return None, "not an entry of this cache"
    if len(data) < _HEADER:
        return None, f"truncated header ({len(data)} bytes)"
    n = int.from_bytes(data[len(MAGIC):len(MAGIC) + _LEN], "big")
    value = data[_HEADER:]
    if len(value) != n:
        return None, f"{len(value)} bytes where the header says {n}"
    if hashlib.sha256(value).digest() != data[len(MAGIC) + _LEN:_HEADER]:
        return None, "checksum mismatch"
    return value, ""


def _interface():
    from jax._src.compilation_cache_interface import CacheInterface
    return CacheInterface


class SafeCache(_interface()):
    """A folder of entries, one file per key, shared safely by any number of processes
    (JAX's `CacheInterface`: `get(key) -> bytes | None`, `put(key, bytes)`)."""

    def __init__(self, path):
        self.path = self._path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    def _file(self, key: str) -> Path:
        if not key or "/" in key or key.startswith("."):
            raise ValueError(f"bad cache key {key!r}")
        return self.path / f"{key}{_SUFFIX}"

    def get(self, key: str) -> bytes | None:
        f = self._file(key)
        try:
            data = f.read_bytes()
        except FileNotFoundError:
            return None
        value, why = unpack(data)
        if value is None:
            warnings.warn(f"compilation cache entry {f} is unusable ({why}); it is set aside "
                          f"as {f.name}.bad and compiled again", CacheWarning, stacklevel=2)
            try:
                os.replace(f, f.with_name(f.name + ".bad"))
            except OSError:                          # another process moved or replaced it
                pass
        return value

    def put(self, key: str, value: bytes) -> None:
        f = self._file(key)
        if f.exists():
            return
        tmp = f.with_name(f".{f.name}.{socket.gethostname()}.{os.getpid()}."
                          f"{os.urandom(4).hex()}.tmp")
        try:
            with open(tmp, "wb") as out:
                out.write(pack(value))
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, f)        # atomic: a reader sees the old state or the whole entry
        finally:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass

    def clear(self) -> None:
        for f in self.path.glob(f"*{_SUFFIX}"):
            f.unlink(missing_ok=True)


def root_of(path=None) -> Path | None:
    """The cache's root folder: `path`, else $JAXVOX_COMPILATION_CACHE, else a folder already
    given to JAX (`jax_compilation_cache_dir`, e.g. $JAX_COMPILATION_CACHE_DIR), else
    ~/.cache/jaxvox/xla. None when switched off ("" or "0")."""
    if path is None:
        path = os.environ.get("JAXVOX_COMPILATION_CACHE")
    if path is None:
        path = jax.config.jax_compilation_cache_dir or DEFAULT
    path = str(path)
    return None if path in ("", "0") else Path(path)


_ENABLED: dict = {}


def enable(path=None) -> Path | None:
    """Turn on the shared cache under `path` (see `root_of`) for this process; returns the
    folder its entries go to (ROOT/host-KIND), or None when switched off. Call it before
    the first compilation; calling it again with the same folder does nothing."""
    root = root_of(path)
    if root is None:
        return None
    folder = root / host_kind()
    if _ENABLED.get("folder") == folder:
        return folder
    from jax._src import compilation_cache as cc
    cache = SafeCache(folder)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if not hasattr(cc, "_cache_initialized_mutex") or not hasattr(cc, "_cache"):
        warnings.warn("this JAX version's compilation cache cannot be replaced; JAX's own "
                      f"cache is used in {folder} (not safe for several processes)",
                      CacheWarning, stacklevel=2)
        return folder
    with cc._cache_initialized_mutex:
        cc._cache, cc._cache_initialized = cache, True
        # JAX decides once per process whether the cache is used; a decision taken before
        # (none was set up then) is taken again
        cc._cache_checked = False
    _ENABLED["folder"] = folder
    return folder


def active():
    """The cache JAX uses now (a `SafeCache` after `enable`), or None."""
    from jax._src import compilation_cache as cc
    return cc._cache
