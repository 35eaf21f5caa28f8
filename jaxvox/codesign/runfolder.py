"""The run folder of `python -m jaxvox.evolve`: layout, atomic writes, validation on resume.

    runs/NAME/
      config.json                 the run's settings (an existing folder must hold the same)
      fitness.csv                 one row per finished generation, one column per slot
      gen_GG/generation.json      written last: the generation is finished (commit marker)
      gen_GG/id_II/body.npy       the robot born in generation GG into slot II
      gen_GG/id_II/controller.msgpack   best params + observation statistics (flax msgpack)
      gen_GG/id_II/info.json      operator, parents, cut, fitness, best update, ...
      gen_GG/id_II/curve.csv      evaluation returns and training returns per update
      summary.png, best.gif       figures (rewritten as the run goes)
      training.npz                checkpoint of the generation in training (plain arrays),
                                  removed once that generation is committed

Every file is written to a temporary name in its folder and renamed into place, so a crash
(even `kill -9`) never leaves a half-written file under a final name. No result is ever
deleted (only the training checkpoint, once its generation is written). Readers raise
`RunFolderError` naming the file that is missing or corrupt.
"""
from __future__ import annotations

import csv
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from flax import serialization

CONFIG = "config.json"
FITNESS = "fitness.csv"
GENERATION = "generation.json"
TRAINING = "training.npz"


class RunFolderError(Exception):
    """A run folder that cannot be used as asked (what and which file is in the message)."""


# ---------------------------------------------------------------------------------------------
# atomic writes
# ---------------------------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()


def write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)           # as open() would make it, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def npz_bytes(arrays: dict) -> bytes:
    """`arrays` (name -> numpy array) as the bytes of an uncompressed .npz file."""
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def read_npz(path: Path) -> dict:
    """Every array of the .npz file `path` (no pickled objects); RunFolderError if unreadable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise RunFolderError(f"corrupt file {path} ({e})") from None


def write_json(path: Path, obj: Any) -> None:
    write_bytes(path, (json.dumps(obj, indent=1, allow_nan=True) + "\n").encode())


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    write_bytes(path, buf.getvalue().encode())


def write_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr), allow_pickle=False)
    write_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------------------------------
# reading with clear errors
# ---------------------------------------------------------------------------------------------


def read_json(path: Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunFolderError(f"missing file {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunFolderError(f"corrupt JSON in {path}: {e}") from None


def read_npy(path: Path) -> np.ndarray:
    path = Path(path)
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise RunFolderError(f"missing file {path}") from None
    except (ValueError, OSError, EOFError) as e:
        raise RunFolderError(f"corrupt array file {path}: {e}") from None


# ---------------------------------------------------------------------------------------------
# layout
# ---------------------------------------------------------------------------------------------


def gen_dir(run: Path, gen: int) -> Path:
    return Path(run) / f"gen_{gen:02d}"


def robot_dir(run: Path, gen: int, slot: int) -> Path:
    return gen_dir(run, gen) / f"id_{slot:02d}"


def finished_generations(run: Path) -> list[int]:
    """Generations 0, 1, ... whose commit marker exists, in order, stopping at the first gap."""
    out = []
    g = 0
    while (gen_dir(run, g) / GENERATION).exists():
        out.append(g)
        g += 1
    return out


def save_robot(run: Path, robot: dict, controller: bytes | None, curve: tuple | None) -> None:
    """Write one robot's folder; `info.json` last (a robot is complete once it exists)."""
    d = robot_dir(run, robot["gen"], robot["id"])
    write_npy(d / "body.npy", np.asarray(robot["body"], np.int64))
    if controller is not None:
        write_bytes(d / "controller.msgpack", controller)
    if curve is not None:
        header, rows = curve
        write_csv(d / "curve.csv", header, rows)
    info = {k: v for k, v in robot.items() if k != "body"}
    info["body"] = np.asarray(robot["body"]).tolist()
    write_json(d / "info.json", info)


def load_robot_info(run: Path, gen: int, slot: int) -> dict:
    d = robot_dir(run, gen, slot)
    info = read_json(d / "info.json")
    body = read_npy(d / "body.npy")
    if not isinstance(info, dict) or "fitness" not in info or "body" not in info:
        raise RunFolderError(f"corrupt robot record {d / 'info.json'}: fields missing")
    if not np.array_equal(np.asarray(info["body"]), body):
        raise RunFolderError(f"{d / 'body.npy'} does not match {d / 'info.json'}")
    info["body"] = body
    return info


def controller_bytes(params, obs_stats) -> bytes:
    return serialization.msgpack_serialize(
        {"params": serialization.to_state_dict(params),
         "obs_stats": serialization.to_state_dict(obs_stats)})


def load_controller(run: Path, gen: int, slot: int, params_template, stats_template):
    """(params, obs_stats) of a robot, restored into the given templates' structure."""
    path = robot_dir(run, gen, slot) / "controller.msgpack"
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        params = serialization.from_state_dict(params_template, raw["params"])
        stats = serialization.from_state_dict(stats_template, raw["obs_stats"])
    except FileNotFoundError:
        raise RunFolderError(f"missing file {path}") from None
    except Exception as e:  # msgpack / structure errors come in many types
        raise RunFolderError(f"corrupt controller file {path}: {type(e).__name__}: {e}") from None
    return params, stats


def write_fitness_csv(run: Path, generations: list[dict]) -> None:
    if not generations:
        return
    P = len(generations[0]["fitness"])
    rows = [[g["gen"], g["n_trained"]] + ["" if f is None else repr(f) for f in g["fitness"]]
            for g in generations]
    write_csv(Path(run) / FITNESS, ["generation", "robots_trained"]
              + [f"slot_{i}" for i in range(P)], rows)


__all__ = ["RunFolderError", "write_bytes", "write_json", "write_csv", "write_npy", "read_json",
           "read_npy", "gen_dir", "robot_dir", "finished_generations", "save_robot",
           "load_robot_info", "controller_bytes", "load_controller", "write_fitness_csv",
           "CONFIG", "FITNESS", "GENERATION"]
