"""AlohaTransferCube demonstrations on disk in the LeRobotDataset v3.0 layout, and a numpy loader.

The layout (LeRobot's `CODEBASE_VERSION = "v3.0"`, read from `lerobot/datasets/utils.py`), with
images as parquet image columns (no videos, so no codec is needed to write or read it):

    <root>/meta/info.json                          fps 50, features, path templates, totals
    <root>/meta/stats.json                         min / max / mean / std / count per feature
    <root>/meta/tasks.parquet                      one row: task string (pandas index) -> task_index
    <root>/meta/episodes/chunk-000/file-000.parquet   one row per episode: length, frame range, file
    <root>/data/chunk-000/file-NNN.parquet         one row per frame (below); a new file past
                                                   `data_files_size_in_mb`

Frame columns (LeRobot feature names; `index` is global, `frame_index` within the episode):

    observation.images.top       image [64, 64, 3] (PNG bytes in the HF `Image` struct {bytes, path})
    observation.state            float32 [14]  joint state before the action
    observation.environment_state float32 [7]  cube pose before the action (x, y, z, qw, qx, qy, qz)
    action                       float32 [14]  joint targets
    next.reward                  float32       reward stage (0-4) after the action
    next.done / next.success     bool          the episode ended / succeeded with this action
    timestamp float32, frame_index, episode_index, index, task_index int64

Episodes carry their cube `seed` and `success` as extra columns of the episodes table. Each data
file also embeds its Hugging Face `datasets` features in the parquet schema metadata. LeRobot
(0.4.x) is meant to read this folder with `LeRobotDataset(repo_id, root=<root>)`; LeRobot itself is
not installed here (it needs torch). What was checked, with `datasets` 5.2.0 in a separate
environment: the data files load with LeRobot's features (`Dataset.from_parquet(path,
features=...)`) and without them, the image column decodes to 64x64 RGB images, the vectors to
length-14 lists, and `pandas.read_parquet` gives tasks.parquet the task-string index LeRobot looks
tasks up by. arli reads the folder with `load_dataset` (pyarrow and Pillow only, no torch).
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path
from typing import Iterable

import numpy as np

CODEBASE_VERSION = "v3.0"
FPS = 50
TASK = "Pick up the cube with the right arm and transfer it to the left arm."
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_KEY = "observation.images.top"
JOINT_NAMES = [f"{side}_{j}" for side in ("left", "right")
               for j in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """One episode to write (frames 0..n-1)."""

    images: np.ndarray
    """`[n, S, S, 3]` uint8 camera images before each action."""
    state: np.ndarray
    """`[n, 14]` joint state before each action."""
    env_state: np.ndarray
    """`[n, 7]` cube pose before each action."""
    action: np.ndarray
    """`[n, 14]` joint targets."""
    reward: np.ndarray
    """`[n]` reward stage after each action."""
    success: bool
    """The last action succeeded."""
    seed: int
    """Cube seed of the episode."""

    def __post_init__(self):
        n = self.action.shape[0]
        shapes = {"images": self.images.shape[0], "state": self.state.shape[0], "env_state": self.env_state.shape[0],
                  "reward": self.reward.shape[0]}
        bad = {k: v for k, v in shapes.items() if v != n}
        if n == 0 or bad:
            raise ValueError(f"an episode needs >= 1 frame and equal lengths; action has {n}, mismatched: {bad}")


def features(image_size: int) -> dict:
    """The `features` block of info.json."""
    vec = lambda n, names=None: {"dtype": "float32", "shape": [n], "names": names}  # noqa: E731
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    return {
        IMAGE_KEY: {"dtype": "image", "shape": [image_size, image_size, 3], "names": ["height", "width", "channel"]},
        "observation.state": vec(14, JOINT_NAMES),
        "observation.environment_state": vec(7, ["x", "y", "z", "qw", "qx", "qy", "qz"]),
        "action": vec(14, JOINT_NAMES),
        "next.reward": scalar("float32"),
        "next.done": scalar("bool"),
        "next.success": scalar("bool"),
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }


def hf_features(feats: dict) -> dict:
    """The Hugging Face `datasets` features (as `Features.to_dict()` spells them, `Sequence` for fixed
    vectors, which every `datasets` version reads) of LeRobot features: LeRobot's
    `get_hf_features_from_features` mapping. Embedded in each data file's schema metadata so readers
    that do not pass features (plain `datasets`) still decode the image column."""
    out = {}
    for key, ft in feats.items():
        if ft["dtype"] == "image":
            out[key] = {"_type": "Image"}
        elif list(ft["shape"]) == [1]:
            out[key] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            out[key] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": "Sequence"}
    return out


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _unpng(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _frames_table(ep: EpisodeRecord, episode_index: int, start: int, image_size: int):
    import pyarrow as pa

    n = ep.action.shape[0]
    fixed = lambda x, k: pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(x, np.float32).reshape(-1)), k)  # noqa: E731
    done = np.zeros(n, bool)
    done[-1] = True
    succ = np.zeros(n, bool)
    succ[-1] = ep.success
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    table = pa.table({
        IMAGE_KEY: pa.array([{"bytes": _png(im), "path": None} for im in ep.images], image_type),
        "observation.state": fixed(ep.state, 14),
        "observation.environment_state": fixed(ep.env_state, 7),
        "action": fixed(ep.action, 14),
        "next.reward": pa.array(np.asarray(ep.reward, np.float32)),
        "next.done": pa.array(done),
        "next.success": pa.array(succ),
        "timestamp": pa.array(np.arange(n, dtype=np.float32) / np.float32(FPS)),
        "frame_index": pa.array(np.arange(n, dtype=np.int64)),
        "episode_index": pa.array(np.full(n, episode_index, np.int64)),
        "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
        "task_index": pa.array(np.zeros(n, np.int64)),
    })
    hf = {"info": {"features": hf_features(features(image_size))}}
    return table.replace_schema_metadata({b"huggingface": json.dumps(hf).encode()})


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "count": [int(x.shape[0])]}


def _tasks_table():
    """tasks.parquet as pandas writes it: the task string is the (named) index, `task_index` a column."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array([0], pa.int64()), "__index_level_0__": pa.array([TASK])})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def write_dataset(root: str | Path, episodes: Iterable[EpisodeRecord], image_size: int = 64,
                  data_files_size_in_mb: int = 100, overwrite: bool = False) -> dict:
    """Write episodes to `root` in the layout of the module docstring; returns info.json's content."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{root} is not empty; choose a new folder or pass overwrite=True")
        import shutil

        shutil.rmtree(root)
    (root / "meta").mkdir(parents=True)
    buffered, buffered_bytes, file_index = [], 0, 0
    rows, cols = [], {k: [] for k in ("observation.state", "observation.environment_state", "action", "next.reward")}
    image_sums = []
    total = 0

    def flush():
        nonlocal buffered, buffered_bytes, file_index
        if buffered:
            path = root / DATA_PATH.format(chunk_index=0, file_index=file_index)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.concat_tables(buffered), path)
            buffered, buffered_bytes, file_index = [], 0, file_index + 1

    for i, ep in enumerate(episodes):
        if ep.images.shape[1:] != (image_size, image_size, 3):
            raise ValueError(f"episode {i}: images are {ep.images.shape[1:]}, the dataset is {image_size}x{image_size}x3")
        table = _frames_table(ep, i, total, image_size)
        if buffered and buffered_bytes + table.nbytes > data_files_size_in_mb * 2**20:
            flush()
        buffered.append(table)
        buffered_bytes += table.nbytes
        n = ep.action.shape[0]
        rows.append({"episode_index": i, "tasks": [TASK], "length": n, "data/chunk_index": 0, "data/file_index": file_index,
                     "dataset_from_index": total, "dataset_to_index": total + n, "meta/episodes/chunk_index": 0,
                     "meta/episodes/file_index": 0, "seed": int(ep.seed), "success": bool(ep.success)})
        for k, v in zip(cols, (ep.state, ep.env_state, ep.action, ep.reward)):
            cols[k].append(np.asarray(v, np.float32).reshape(n, -1))
        im = ep.images.reshape(n, -1, 3).astype(np.float64) / 255.0
        image_sums.append((im.min((0, 1)), im.max((0, 1)), im.sum((0, 1)), (im**2).sum((0, 1)), im.shape[0] * im.shape[1]))
        total += n
    flush()
    if not rows:
        raise ValueError("no episodes to write")
    episodes_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes_path)
    pq.write_table(_tasks_table(), root / "meta" / "tasks.parquet")

    stats = {k: _stats(np.concatenate(v)) for k, v in cols.items()}
    lo = np.min([s[0] for s in image_sums], 0)
    hi = np.max([s[1] for s in image_sums], 0)
    count = sum(s[4] for s in image_sums)
    mean = np.sum([s[2] for s in image_sums], 0) / count
    std = np.sqrt(np.maximum(np.sum([s[3] for s in image_sums], 0) / count - mean**2, 0.0))
    chan = lambda x: np.asarray(x).reshape(3, 1, 1).tolist()  # noqa: E731  LeRobot's per-channel (c, 1, 1)
    stats[IMAGE_KEY] = {"min": chan(lo), "max": chan(hi), "mean": chan(mean), "std": chan(std), "count": [total]}
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))

    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "aloha",
        "total_episodes": len(rows),
        "total_frames": total,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features(image_size),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return info


def load_dataset(root: str | Path, decode_images: bool = True) -> dict[str, np.ndarray]:
    """All frames of a dataset written by `write_dataset` (or any v3.0 folder with these features):
    `image [N, S, S, 3] uint8` (if `decode_images`), `state [N, 14]`, `env_state [N, 7]`,
    `action [N, 14]`, `reward [N]`, `done [N]`, `success [N]`, `episode_index [N]`, `frame_index [N]`,
    `index [N]`, ordered by `index`."""
    import pyarrow.dataset as ds

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise FileNotFoundError(f"{info_path} not found: {root} is not a LeRobotDataset folder")
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise ValueError(f"{root} is LeRobotDataset {info.get('codebase_version')!r}; this loader reads {CODEBASE_VERSION}")
    paths = sorted((root / "data").glob("*/*.parquet"))
    table = ds.dataset([str(p) for p in paths], format="parquet").to_table().sort_by("index")
    vec = lambda k: np.stack(table.column(k).to_numpy(zero_copy_only=False)).astype(np.float32)  # noqa: E731
    out = {
        "state": vec("observation.state"),
        "env_state": vec("observation.environment_state"),
        "action": vec("action"),
        "reward": table.column("next.reward").to_numpy().astype(np.float32),
        "done": table.column("next.done").to_numpy(zero_copy_only=False).astype(bool),
        "success": table.column("next.success").to_numpy(zero_copy_only=False).astype(bool),
        "episode_index": table.column("episode_index").to_numpy().astype(np.int64),
        "frame_index": table.column("frame_index").to_numpy().astype(np.int64),
        "index": table.column("index").to_numpy().astype(np.int64),
    }
    if decode_images:
        blobs = table.column(IMAGE_KEY).combine_chunks().field("bytes").to_pylist()
        out["image"] = np.stack([_unpng(b) for b in blobs])
    if out["index"].shape[0] != info["total_frames"]:
        raise ValueError(f"{root}: {out['index'].shape[0]} frames in data/ but info.json says {info['total_frames']}")
    return out


def load_episodes(root: str | Path) -> list[dict]:
    """The episodes table (one dict per episode: length, frame range, seed, success, ...)."""
    import pyarrow.parquet as pq

    paths = sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet"))
    return [row for p in paths for row in pq.read_table(p).to_pylist()]
