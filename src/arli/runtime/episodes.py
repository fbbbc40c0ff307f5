"""Recorded episodes of the online actor: one file per episode, the learner's source of truth
(docs/design.md sections 3 and 7).

On-disk format (`FORMAT = "arli-episode"`, `VERSION = 1`): `<run_dir>/episodes/<index:06d>.npz`, a
NumPy `.npz` archive, deflated (an image env's decision holds eight float32 images, ~400 kB, that
deflate to a few percent of that; `numpy.load` reads stored and deflated archives alike), written
atomically (temporary file + `os.replace`, so a reader never sees half a file and a killed writer
leaves none). Index `k` is the k-th episode of the run, over every session.
It holds, with `n` decisions (chunks) and `m` latent transitions:

decision arrays (row i: the decision of chunk i, in order; O is the size of the robot's
observation, for an image env its `view`: the `image_shape` image in [0, 1], row-major, channels
last, then the state, all float32 as the policies read them)
    `s_b`            [n, O]     s_{t-d}: the observation the backbone encoded
    `a_inter`        [n, d, A]  a_{t-d:t}: the intermediate actions committed while it ran
    `s_rl_obs`       [n, O]     s_{t-d_rl}: the freshest observation when pi_rl was called
    `s_rl`           [n, R]     the RL state pi_rl saw (the method's variant of the three above,
                                restricted to `rl_features` of the observations if set)
    `w`              [n, W]     the noise that was denoised (warm-up noise or pi_rl's sample)
    `j`              [n]        chunk index in the episode
    `backbone_step`, `rl_step`, `ready_step`, `due_step`  [n]  episode steps: backbone observation,
                                pi_rl observation, first tick the chunk was usable, its deadline
    `param_version`  [n]        learner publication that chose w (0: warm-up noise, no pi_rl yet)
    `latency_ms`     [n, 3]     encode, pi_rl, denoise wall-clock latency
    `wall_time`      [n]        Unix time at the decision's commit

transition arrays (row i: decision i to decision i + 1, the last one to the episode's end)
    `obs` [m, R], `actions` [m, W], `rewards` [m], `masks` [m], `discounts` [m], `next_obs` [m, R]
                                exactly the replay rows `arli.agents.sac.update` reads;
                                m = n for an ended episode, n - 1 (or 0) for one the run stopped

`meta`: a 0-d string array holding JSON: `format`, `version`, `index`, `success`, `done`,
`truncated`, `finished` (False: the run stopped mid-episode), `label_source` (env | callback | key |
timeout), `steps`, `duration_s` (steps at the control rate), `ended_at` (Unix time), `env_reward`,
`rate_hz`, `timing` (H, e, d, d_rl, mode, first_chunk), `method`, `rl_state`, `noise`, `reward`,
`gamma`, `env`, `rl_features` (observation indices in s_rl; null: all), `image_shape` (the image
at the start of each observation; null: a vector env), `session` (index of the session's first episode), `deadline_misses` (the episode's
late chunks), `policy_decisions` (decisions pi_rl made, the rest used warm-up noise), `transitions` (m).

Read with `numpy.load(path)` (no pickles) or `read`; `write` and `read` round-trip exactly.
"""

from __future__ import annotations

import dataclasses
import io
import json
import re
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from arli import metrics
from arli.checkpoint import atomic_write_bytes, json_default

FORMAT = "arli-episode"
VERSION = 1
DECISION_KEYS = ("s_b", "a_inter", "s_rl_obs", "s_rl", "w", "j", "backbone_step", "rl_step", "ready_step",
                 "due_step", "param_version", "latency_ms", "wall_time")
TRANSITION_KEYS = ("obs", "actions", "rewards", "masks", "discounts", "next_obs")
META_KEYS = ("index", "success", "done", "truncated", "finished", "label_source", "steps", "duration_s")
_NAME = re.compile(r"^(\d{6,})\.npz$")


@dataclasses.dataclass(frozen=True)
class Episode:
    """One recorded episode: its arrays (module docstring) and its JSON meta."""

    meta: dict[str, Any]
    """Scalars of the episode (`index`, `success`, `steps`, `duration_s`, the timing, ...)."""
    arrays: dict[str, np.ndarray]
    """Decision arrays `[n, ...]` and transition arrays `[m, ...]` by name."""

    @property
    def index(self) -> int:
        """Position of the episode in the run."""
        return int(self.meta["index"])

    @property
    def num_transitions(self) -> int:
        """m: latent transitions it holds."""
        return int(self.arrays["rewards"].shape[0])

    def transitions(self) -> dict[str, np.ndarray]:
        """The replay rows `[m, ...]` (`obs, actions, rewards, masks, discounts, next_obs`)."""
        return {k: self.arrays[k] for k in TRANSITION_KEYS}


def episode_name(index: int) -> str:
    """File name of episode `index`."""
    return f"{index:06d}.npz"


def episode_dir(run_dir: str | Path) -> Path:
    """Where a run keeps its episodes."""
    return Path(run_dir) / "episodes"


def to_bytes(ep: Episode) -> bytes:
    """The episode as `.npz` bytes (what `write` stores and a Ray learner receives)."""
    missing = [k for k in (*DECISION_KEYS, *TRANSITION_KEYS) if k not in ep.arrays]
    missing += [f"meta.{k}" for k in META_KEYS if k not in ep.meta]
    if missing:
        raise ValueError(f"episode lacks {missing}; build it with arli.runtime.episodes.from_decisions")
    meta = {"format": FORMAT, "version": VERSION, **ep.meta}
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(meta, default=json_default)), **ep.arrays)
    return buf.getvalue()


def from_bytes(data: bytes, what: str = "episode") -> Episode:
    """Inverse of `to_bytes`; a ValueError says what is wrong with the file."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as err:
        raise ValueError(f"{what} is not a readable .npz ({type(err).__name__}: {err}); episodes are written "
                         "atomically, so something else changed or cut it: restore it or delete it") from err
    if "meta" not in arrays:
        raise ValueError(f"{what} has no meta; it is not an arli episode")
    meta = json.loads(str(arrays.pop("meta")))
    if meta.get("format") != FORMAT:
        raise ValueError(f"{what} has format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise ValueError(f"{what} is episode format version {meta.get('version')}; this arli reads {VERSION}")
    missing = [k for k in (*DECISION_KEYS, *TRANSITION_KEYS) if k not in arrays]
    if missing:
        raise ValueError(f"{what} lacks arrays {missing}")
    return Episode(meta=meta, arrays=arrays)


def write(run_dir: str | Path, ep: Episode) -> Path:
    """Atomically write `ep` as `episodes/<index>.npz` of `run_dir`; returns the path."""
    path = episode_dir(run_dir) / episode_name(ep.index)
    atomic_write_bytes(path, to_bytes(ep))
    return path


def put(run_dir: str | Path, name: str, data: bytes) -> bool:
    """Store an episode received as bytes under `name` unless it is there already (idempotent);
    True if it was written."""
    if not _NAME.match(name):
        raise ValueError(f"episode file name {name!r} is not <index>.npz")
    path = episode_dir(run_dir) / name
    if path.exists():
        return False
    from_bytes(data, name)  # refuse a damaged one before it becomes a source of truth
    atomic_write_bytes(path, data)
    return True


def read(path: str | Path) -> Episode:
    """The episode stored at `path`."""
    path = Path(path)
    return from_bytes(path.read_bytes(), str(path))


def read_meta(path: str | Path) -> dict[str, Any]:
    """Only the meta of the episode at `path` (the arrays are not read)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
    except Exception as err:
        raise ValueError(f"{path} is not a readable arli episode ({type(err).__name__}: {err})") from err
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def list_episodes(run_dir: str | Path) -> list[Path]:
    """The run's episode files, by index (temporary files of a write in progress are not listed)."""
    d = episode_dir(run_dir)
    if not d.exists():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def next_index(run_dir: str | Path) -> int:
    """Index of the next episode to record (resuming a run continues its numbering)."""
    files = list_episodes(run_dir)
    return int(_NAME.match(files[-1].name).group(1)) + 1 if files else 0


def from_decisions(index: int, decisions: list[dict], transitions: list[dict], meta: dict[str, Any],
                   obs_dim: int, action_dim: int, d: int, rl_dim: int, w_dim: int) -> Episode:
    """An episode from the wall-clock runtime's decisions and latent transitions (dicts as
    `arli.runtime.realtime.Runtime` records them) and its meta; empty arrays keep their shapes."""
    def stack(key, shape, dtype, rows=decisions):
        return np.asarray([r[key] for r in rows], dtype).reshape((len(rows),) + shape)

    arrays = {
        "s_b": stack("obs_b", (obs_dim,), np.float32),
        "a_inter": stack("intermediate", (d, action_dim), np.float32),
        "s_rl_obs": stack("obs_rl", (obs_dim,), np.float32),
        "s_rl": stack("s_rl", (rl_dim,), np.float32),
        "w": stack("w", (w_dim,), np.float32),
        "j": stack("j", (), np.int32),
        "backbone_step": stack("backbone_step", (), np.int32),
        "rl_step": stack("rl_step", (), np.int32),
        "ready_step": stack("ready_step", (), np.int32),
        "due_step": stack("due_step", (), np.int32),
        "param_version": stack("param_version", (), np.int64),
        "latency_ms": np.asarray([[r["latency_ms"][s] for s in ("encode", "pi_rl", "denoise")] for r in decisions],
                                 np.float32).reshape(len(decisions), 3),
        "wall_time": stack("wall_time", (), np.float64),
        "obs": stack("obs", (rl_dim,), np.float32, transitions),
        "actions": stack("actions", (w_dim,), np.float32, transitions),
        "rewards": stack("rewards", (), np.float32, transitions),
        "masks": stack("masks", (), np.float32, transitions),
        "discounts": stack("discounts", (), np.float32, transitions),
        "next_obs": stack("next_obs", (rl_dim,), np.float32, transitions),
    }
    return Episode(meta={"index": int(index), **meta, "transitions": len(transitions)}, arrays=arrays)


def concat_transitions(eps: Iterable[Episode]) -> dict[str, np.ndarray]:
    """The transitions of several episodes, in order, as one `[sum m, ...]` batch."""
    eps = list(eps)
    return {k: np.concatenate([e.arrays[k] for e in eps]) for k in TRANSITION_KEYS} if eps else {}


def successes_per_hour(records: list[dict], window: int = 20) -> float:
    """Throughput of the last `window` ended episodes (`success`, `duration_s` each): the paper's
    successes per hour (`arli.metrics.successes_per_hour`)."""
    ended = [r for r in records if r.get("finished", True)][-window:]
    return metrics.successes_per_hour([float(r["duration_s"]) for r in ended], [bool(r["success"]) for r in ended])

