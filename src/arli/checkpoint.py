"""Atomic files: pytree checkpoints (flax msgpack), JSON and JSONL records, run config records."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

import arli

FORMAT = "arli-checkpoint"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` via a temporary file and `os.replace` (never a half-written file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def locked(folder: str | Path):
    """Hold an exclusive advisory lock (`flock`) on `folder`, created if absent. Calls that write one
    summary from several processes (one per core) hold it around their read, merge and write."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def write_json(path: str | Path, obj: Any) -> None:
    """Atomic, indented JSON."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, default=json_default) + "\n").encode())


def json_default(x):
    """`json.dumps(default=...)` for numpy scalars and arrays and dataclasses."""
    if isinstance(x, (np.integer, np.floating, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if dataclasses.is_dataclass(x):
        return dataclasses.asdict(x)
    raise TypeError(f"cannot serialise {type(x).__name__}")


def write_jsonl(path: str | Path, records: list[dict]) -> None:
    """Atomically (re)write a whole JSONL file."""
    atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in records).encode())


def append_jsonl(path: str | Path, record: dict) -> None:
    """Append one record on a line of its own and fsync it. A torn last line (a write cut short) is
    ended first, so the new record never joins it; `read_jsonl` then drops only the fragment."""
    with open(path, "ab") as f:
        if f.tell() > 0:
            with open(path, "rb") as r:
                r.seek(-1, os.SEEK_END)
                if r.read(1) != b"\n":
                    f.write(b"\n")
        f.write((json.dumps(record) + "\n").encode())
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | Path, max_iteration: int | None = None) -> list[dict]:
    """Records of a JSONL file, skipping lines that do not parse (a torn write: `append_jsonl` ends
    it before the next record) and those past `max_iteration`."""
    out = []
    if not Path(path).exists():
        return out
    for line in Path(path).read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if max_iteration is None or rec.get("iteration", 0) <= max_iteration:
            out.append(rec)
    return out


def git_commit() -> str | None:
    """The source tree's git commit, if it is a checkout."""
    try:
        here = Path(__file__).resolve().parent
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        ).stdout.strip() or None
    except Exception:
        return None


def machine() -> str:
    """A short description of the machine a result came from."""
    return f"{platform.machine()} {os.cpu_count()} cores, {platform.system()}, jax {jax.__version__} on {jax.default_backend()}"


KEPT_CHECKPOINTS = "checkpoints"
"""The folder of a run directory where `--keep-checkpoints` keeps pi_rl's actor after every evaluation."""


def kept_checkpoint_path(run_dir: str | Path, iteration: int) -> Path:
    """Where a `--keep-checkpoints` run keeps pi_rl's actor after `iteration` training iterations."""
    return Path(run_dir) / KEPT_CHECKPOINTS / f"{iteration:07d}.msgpack"


def kept_checkpoints(run_dir: str | Path) -> list[Path]:
    """The checkpoints a `--keep-checkpoints` run kept, in training order."""
    return sorted((Path(run_dir) / KEPT_CHECKPOINTS).glob("*.msgpack"))


def command_line() -> str:
    """This process's command line (the program's file name, then its arguments), shell-quoted."""
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


def config_record(cfg: Any) -> dict:
    """The resolved config with the package version, git commit and the command that made it
    (saved in every run dir)."""
    return {"arli_version": arli.__version__, "git_commit": git_commit(), "command": command_line(),
            "config": dataclasses.asdict(cfg)}


def save(path: str | Path, tree: Any, meta: dict, config: Any = None) -> None:
    """Atomically save a pytree (all leaves as numpy) with its metadata and config."""
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]
    payload = {
        "format": FORMAT,
        "version": 1,
        "meta": json.dumps(meta),
        "config": json.dumps(dataclasses.asdict(config) if config is not None else None, default=json_default),
        "leaves": {str(i): x for i, x in enumerate(leaves)},
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(payload))


def read_meta(path: str | Path) -> dict:
    """The metadata of a checkpoint written by `save` (to shape the template `load` needs)."""
    try:
        payload = serialization.msgpack_restore(Path(path).read_bytes())
        return json.loads(payload["meta"])
    except Exception:
        return {}  # `load` reports what is wrong with the file


def _defaults(config: Any) -> dict:
    """The default values of a config's dataclass, as saved (empty if it has required fields)."""
    try:
        return json.loads(json.dumps(dataclasses.asdict(type(config)()), default=json_default))
    except TypeError:
        return {}


def _fill_missing(saved: Any, defaults: Any) -> Any:
    """A saved config with the fields it lacks (added by a later version) at their defaults, nested
    configs included, so that a run can be resumed after an upgrade that only added fields."""
    if not isinstance(saved, dict) or not isinstance(defaults, dict):
        return saved
    return {**defaults, **{k: _fill_missing(v, defaults.get(k)) for k, v in saved.items()}}


def load(path: str | Path, template: Any, config: Any = None, may_differ: tuple[str, ...] = (),
         from_meta: bool = False) -> tuple[Any, dict]:
    """Restore a pytree saved by `save` into the structure of `template`; checks shapes and config
    (top-level config fields named in `may_differ`, such as a longer budget, may change).
    With `from_meta`, `template` is a function of the checkpoint's metadata that returns it (the file
    is read once)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    fix = ("arli writes its checkpoints atomically, so the file was changed or cut off by something else: "
           "restore a copy, or delete it (and metrics.jsonl) to start the run again")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception as err:
        raise ValueError(f"{path} is not a readable arli checkpoint ({type(err).__name__}: {err}); {fix}") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not an arli checkpoint (format {payload.get('format') if isinstance(payload, dict) else None!r}); {fix}")
    if not {"meta", "config", "leaves"} <= set(payload) or not isinstance(payload["leaves"], dict):
        raise ValueError(f"{path} is an incomplete arli checkpoint; {fix}")
    if config is not None:
        now = json.loads(json.dumps(dataclasses.asdict(config), default=json_default))
        saved = _fill_missing(json.loads(payload["config"]), _defaults(config))
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k) and k not in may_differ)
            if diff:
                raise ValueError(
                    f"checkpoint {path} was written with a different config (fields differ: {', '.join(diff)}); "
                    "resume with the same preset and overrides, or start a new run directory"
                )
    meta = json.loads(payload["meta"])
    if from_meta:
        template = template(meta)
    leaves_t, treedef = jax.tree_util.tree_flatten(template)
    saved_leaves = payload["leaves"]
    if len(saved_leaves) != len(leaves_t):
        raise ValueError(f"checkpoint {path} holds {len(saved_leaves)} arrays, expected {len(leaves_t)}")
    leaves = []
    for i, t in enumerate(leaves_t):
        x = saved_leaves[str(i)]
        if np.shape(x) != np.shape(t):
            raise ValueError(f"checkpoint {path}: array {i} has shape {np.shape(x)}, expected {np.shape(t)}")
        leaves.append(jax.numpy.asarray(x, dtype=np.asarray(t).dtype))
    return jax.tree_util.tree_unflatten(treedef, leaves), meta
