"""Main-Python front end to the evogym 2.0.0 reference recorder (``record_evogym.py``).

evogym is never imported here. ``record`` writes a request .npz, runs ``record_evogym.py`` in the
Python 3.10 evogym venv (``evogym_venv.ensure_venv``) through a subprocess and reads the result
.npz back. Results are cached under ``oracle/cache/`` (git-ignored), keyed by a SHA-256
of the request (JSON metadata and every array's dtype, shape and bytes) and of the source of
``record_evogym.py``, so a given case set is recorded once and later sessions reuse it; editing
the recorder script invalidates the cache.

API::

    record(cases, cache_dir=None, python=None, timeout=600) -> list[dict]
    sample_bodies(seeds, shape=(5, 5), cache_dir=None, python=None, with_connections=False)
        -> list[np.ndarray]  (or list[(body, connections)])

A case is a dict::

    {"task": "Walker-v0",                 # gym id
     "body": (h, w) int array,            # row 0 = top (evogym layout)
     "actions": (T, n_act) float array,   # n_act = number of type-3/4 voxels
     "connections": (2, k) int array,     # optional; default evogym's full connectivity
     "task_level": True,                  # optional; False drives env.unwrapped.sim directly
     "seed": 0,                           # optional; seeds `random`/`np.random` before gym.make
     "through": False,                    # optional; True: go on after unstable/terminated
     "translate": [(t, dx, dy, name)]}    # optional; sim.translate_object(dx, dy, name) (metres)
                                          # before env step t (NaN and inf allowed)

Each result dict holds the case's metadata (``task, task_level, seed, steps, unstable,
unstable_step, terminated_step, truncated_step, robot_pos, objects, n_points, n_robot_points,
n_act, goals_init, goals``) and its arrays (``pos, vel`` (steps+1, 2, n_points) in voxel units,
``time``, ``unstable_flags``, ``actuator_indices``; at task level also ``obs, rewards,
terminated, truncated`` and, for BidirectionalWalker-v0, ``goal_index``). See the docstring of
``record_evogym.py`` for the exact semantics.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import tempfile
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterable, Sequence

import numpy as np

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "record_evogym.py"
DEFAULT_CACHE_DIR = HERE / "cache"


def _canonical_case(i: int, case: dict) -> tuple[dict, dict[str, np.ndarray]]:
    unknown = set(case) - {"task", "body", "actions", "connections", "task_level", "seed",
                           "through", "translate"}
    if unknown:
        raise ValueError(f"case {i}: unknown keys {sorted(unknown)}")
    body = np.ascontiguousarray(np.asarray(case["body"]), dtype=np.int64)
    if body.ndim != 2:
        raise ValueError(f"case {i}: body must be 2-D, got shape {body.shape}")
    actions = np.ascontiguousarray(np.asarray(case["actions"], dtype=np.float64))
    if actions.ndim != 2:
        raise ValueError(f"case {i}: actions must be (T, n_act), got shape {actions.shape}")
    n_act = int(np.sum((body == 3) | (body == 4)))
    if actions.shape[1] != n_act:
        raise ValueError(f"case {i}: body has {n_act} actuators but actions are {actions.shape}")
    meta = {
        "task": str(case["task"]),
        "task_level": bool(case.get("task_level", True)),
        "seed": int(case.get("seed", 0) or 0),
        "has_connections": case.get("connections") is not None,
    }
    if case.get("through"):
        meta["through"] = True
    if case.get("translate"):
        moves = [[int(t), float(dx), float(dy), str(name)] for t, dx, dy, name in case["translate"]]
        meta["translate"] = moves
    arrays = {f"case{i}_body": body, f"case{i}_actions": actions}
    if meta["has_connections"]:
        conns = np.ascontiguousarray(np.asarray(case["connections"]), dtype=np.int64)
        if conns.ndim != 2 or conns.shape[0] != 2:
            raise ValueError(f"case {i}: connections must be (2, k), got {conns.shape}")
        arrays[f"case{i}_connections"] = conns
    return meta, arrays


def _request_key(request: dict, arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    h.update(SCRIPT.read_bytes())
    h.update(json.dumps(request, sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"|{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]


def _load_npz(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("result")))
    return meta, arrays


def _run_request(request: dict, arrays: dict[str, np.ndarray], cache_dir, python,
                 timeout: float) -> tuple[dict, dict[str, np.ndarray]]:
    cache_dir = DEFAULT_CACHE_DIR if cache_dir is None else Path(cache_dir)
    key = _request_key(request, arrays)
    cached = cache_dir / f"{request['type']}-{key}.npz"
    if cached.exists():
        try:
            return _load_npz(cached)
        except Exception:  # a corrupt cache file: record again
            cached.unlink(missing_ok=True)
    if python is None:
        from .evogym_venv import ensure_venv
        python = ensure_venv()
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="jaxvox-rec-") as tmp:
        in_path, out_path = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(in_path, request=np.array(json.dumps(request)), **arrays)
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        env["PYTHONNOUSERSITE"] = "1"
        cmd = [str(python), str(SCRIPT), str(in_path), str(out_path)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                                  cwd=tmp, env=env)
        except subprocess.TimeoutExpired as e:
            raise RuntimeError(f"evogym recorder timed out after {timeout} s: {cmd}") from e
        if proc.returncode != 0 or not out_path.exists():
            raise RuntimeError(
                f"evogym recorder failed (exit {proc.returncode}): {cmd}\n"
                f"--- stderr ---\n{proc.stderr[-6000:]}\n--- stdout ---\n{proc.stdout[-2000:]}"
            )
        result = _load_npz(out_path)
        fd, tmp_cache = tempfile.mkstemp(dir=cache_dir, suffix=".npz.tmp")
        os.close(fd)
        Path(tmp_cache).write_bytes(out_path.read_bytes())
        os.replace(tmp_cache, cached)  # atomic: parallel workers never see a partial file
    return result


def record(cases: Sequence[dict], cache_dir=None, python=None, timeout: float = 600
           ) -> list[dict[str, Any]]:
    """Record evogym rollouts of ``cases`` (see the module docstring); one dict per case."""
    metas, arrays = [], {}
    for i, case in enumerate(cases):
        m, a = _canonical_case(i, case)
        metas.append(m)
        arrays.update(a)
    request = {"type": "rollout", "cases": metas}
    meta, out = _run_request(request, arrays, cache_dir, python, timeout)
    results = []
    for i, m in enumerate(meta["cases"]):
        d = dict(m)
        prefix = f"case{i}_"
        for k, v in out.items():
            if k.startswith(prefix):
                d[k[len(prefix):]] = v
        results.append(d)
    return results


def sample_bodies(seeds: Iterable[int], shape=(5, 5), cache_dir=None, python=None,
                  with_connections: bool = False, timeout: float = 600):
    """evogym's own ``sample_robot(shape)`` after ``random.seed(s); np.random.seed(s)``, per seed.

    Returns a list of (h, w) int64 bodies, or of (body, connections) pairs.
    """
    seeds = [int(s) for s in seeds]
    request = {"type": "sample", "seeds": seeds, "shape": [int(shape[0]), int(shape[1])]}
    _, out = _run_request(request, {}, cache_dir, python, timeout)
    bodies = [np.array(b) for b in out["bodies"]]
    if with_connections:
        return [(b, out[f"connections{i}"]) for i, b in enumerate(bodies)]
    return bodies


def client() -> SimpleNamespace:
    """The real evogym 2.0.0 in its side venv (created on first use): ``python`` (the venv's
    interpreter), ``record(cases, ...)`` and ``sample_bodies(seeds, ...)`` bound to it."""
    from .evogym_venv import ensure_venv
    python = ensure_venv()
    return SimpleNamespace(python=python, record=partial(record, python=python),
                           sample_bodies=partial(sample_bodies, python=python))


def episode_params(task: str, res: dict) -> dict:
    """`Env.params` keywords that replay evogym's episode draw of a recorded case (Catcher-v0:
    the package offset, read back from the initial snapshot; other tasks draw nothing)."""
    if task != "Catcher-v0":
        return {}
    names = [n for n, _ in res["objects"]]
    counts = [c for _, c in res["objects"]]
    k = names.index("package")
    start = sum(counts[:k])
    pkg = res["pos"][0][:, start:start + counts[k]]          # voxel units
    x0, y0 = int(round(pkg[0].min())), int(round(pkg[1].min()))
    return {"offset": (x0 - 21, y0 - 41)}
