"""LeRobot datasets: write v3.0, read v3.0 and v2.1 (GR00T's datasets are v2.1).

v3.0 layout (many episodes per file)::

    meta/info.json  meta/stats.json  meta/tasks.parquet (index = task string, column task_index)
    meta/episodes/chunk-000/file-000.parquet
    data/chunk-000/file-000.parquet   (observation.state, action, timestamp, frame_index,
                                       episode_index, index, task_index)

v2.1 layout: ``meta/tasks.jsonl``, ``meta/episodes.jsonl`` and one parquet file per episode under
``data/chunk-XXX/episode_XXXXXX.parquet``.

Usage::

    write_lerobot_v3("data/mw", [Episode("push the puck", states, actions)], fps=80)
    ds = read_lerobot("data/mw")          # either version
    for ep in ds.episodes(): ep.task, ep.states (T, S), ep.actions (T, A)
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from moira.errors import ConfigError

__all__ = ["Episode", "LeRobotData", "read_lerobot", "write_lerobot_v21", "write_lerobot_v3"]

STATE_KEY = "observation.state"
ACTION_KEY = "action"
_V3_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"


@dataclass(frozen=True)
class Episode:
    """One recorded episode."""

    # The instruction (LeRobot's task string).
    task: str
    # (T, S) float32 observations, one per step, before the action.
    states: np.ndarray
    # (T, A) float32 actions (the labels: for noisy recording, the expert's clean action).
    actions: np.ndarray
    # Free metadata kept in the episodes table (e.g. the env name, the seed).
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.states.ndim != 2 or self.actions.ndim != 2 or len(self.states) != len(self.actions):
            raise ConfigError(
                f"episode of task {self.task!r}: states {self.states.shape} and actions "
                f"{self.actions.shape} must be (T, S) and (T, A) with the same T"
            )


def _vector_column(x: np.ndarray) -> pa.Array:
    x = np.ascontiguousarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def _frames_table(episodes: Sequence[Episode], task_index: dict[str, int], fps: float, first: int = 0) -> pa.Table:
    states = np.concatenate([e.states for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    lengths = [len(e.states) for e in episodes]
    frame = np.concatenate([np.arange(n) for n in lengths])
    return pa.table({
        STATE_KEY: _vector_column(states),
        ACTION_KEY: _vector_column(actions),
        "timestamp": pa.array((frame / fps).astype(np.float32)),
        "frame_index": pa.array(frame.astype(np.int64)),
        "episode_index": pa.array(np.repeat(np.arange(first, first + len(episodes)), lengths).astype(np.int64)),
        "index": pa.array(np.arange(sum(lengths), dtype=np.int64)),
        "task_index": pa.array(np.repeat([task_index[e.task] for e in episodes], lengths).astype(np.int64)),
    })


def _stats(x: np.ndarray) -> dict[str, list[float]]:
    return {
        "min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(), "count": [int(len(x))],
    }


def _features(s_dim: int, a_dim: int, state_names: list[str] | None, action_names: list[str] | None) -> dict:
    def f(dtype: str, shape: list[int], names: Any = None) -> dict:
        return {"dtype": dtype, "shape": shape, "names": names}

    return {
        STATE_KEY: f("float32", [s_dim], state_names),
        ACTION_KEY: f("float32", [a_dim], action_names),
        "timestamp": f("float32", [1]), "frame_index": f("int64", [1]), "episode_index": f("int64", [1]),
        "index": f("int64", [1]), "task_index": f("int64", [1]),
    }


def _check_episodes(episodes: Sequence[Episode]) -> None:
    if not episodes:
        raise ConfigError("no episodes to write (were all recordings unsuccessful?)")
    s, a = episodes[0].states.shape[1], episodes[0].actions.shape[1]
    for e in episodes:
        if e.states.shape[1] != s or e.actions.shape[1] != a:
            raise ConfigError(f"episode of task {e.task!r} has state/action dims {e.states.shape[1]}/{e.actions.shape[1]}, expected {s}/{a}")


def _write_info(root: Path, version: str, episodes: Sequence[Episode], n_tasks: int, fps: float,
                robot_type: str, data_path: str, state_names, action_names, extra: dict) -> None:
    info = {
        "codebase_version": version, "robot_type": robot_type,
        "total_episodes": len(episodes), "total_frames": int(sum(len(e.states) for e in episodes)),
        "total_tasks": n_tasks, "chunks_size": 1000, "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"}, "data_path": data_path, "video_path": None,
        "features": _features(episodes[0].states.shape[1], episodes[0].actions.shape[1], state_names, action_names),
        **extra,
    }
    if version == "v3.0":
        info.update(data_files_size_in_mb=100, video_files_size_in_mb=500)
    else:
        info.update(total_chunks=1, total_videos=0)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    states = np.concatenate([e.states for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    (root / "meta" / "stats.json").write_text(json.dumps({STATE_KEY: _stats(states), ACTION_KEY: _stats(actions)}, indent=2))


def _task_index(episodes: Sequence[Episode]) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in episodes:
        out.setdefault(e.task, len(out))
    return out


def write_lerobot_v3(
    root: str | Path, episodes: Sequence[Episode], fps: float = 80.0, robot_type: str = "sawyer",
    state_names: list[str] | None = None, action_names: list[str] | None = None, extra_info: dict | None = None,
) -> Path:
    """Write ``episodes`` as a LeRobot v3.0 dataset (one data file, one episodes file)."""
    _check_episodes(episodes)
    root = Path(root)
    tasks = _task_index(episodes)
    _write_info(root, "v3.0", episodes, len(tasks), fps, robot_type, _V3_DATA, state_names, action_names, extra_info or {})
    data = root / _V3_DATA.format(chunk_index=0, file_index=0)
    data.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(_frames_table(episodes, tasks, fps), data)
    pq.write_table(
        pa.table({"task_index": pa.array(list(tasks.values()), pa.int64())}, ).append_column("task", pa.array(list(tasks), pa.string()))
        .replace_schema_metadata({b"pandas": json.dumps({"index_columns": ["task"], "column_indexes": [], "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}).encode()}),
        root / "meta" / "tasks.parquet",
    )
    lengths = np.array([len(e.states) for e in episodes])
    ends = np.cumsum(lengths)
    ep_table = {
        "episode_index": pa.array(np.arange(len(episodes)), pa.int64()),
        "tasks": pa.array([[e.task] for e in episodes], pa.list_(pa.string())),
        "length": pa.array(lengths, pa.int64()),
        "data/chunk_index": pa.array(np.zeros(len(episodes), np.int64)),
        "data/file_index": pa.array(np.zeros(len(episodes), np.int64)),
        "dataset_from_index": pa.array(ends - lengths, pa.int64()),
        "dataset_to_index": pa.array(ends, pa.int64()),
        "meta/episodes/chunk_index": pa.array(np.zeros(len(episodes), np.int64)),
        "meta/episodes/file_index": pa.array(np.zeros(len(episodes), np.int64)),
        "meta_json": pa.array([json.dumps(e.meta) for e in episodes], pa.string()),
    }
    ep_path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_table), ep_path)
    return root


def write_lerobot_v21(root: str | Path, episodes: Sequence[Episode], fps: float = 20.0, robot_type: str = "unknown") -> Path:
    """Write ``episodes`` in the v2.1 layout (one parquet per episode); used for tests and exports."""
    _check_episodes(episodes)
    root = Path(root)
    tasks = _task_index(episodes)
    _write_info(root, "v2.1", episodes, len(tasks), fps, robot_type, _V21_DATA, None, None, {})
    with open(root / "meta" / "tasks.jsonl", "w") as f:
        for t, i in tasks.items():
            f.write(json.dumps({"task_index": i, "task": t}) + "\n")
    offset = 0
    with open(root / "meta" / "episodes.jsonl", "w") as f:
        for i, e in enumerate(episodes):
            f.write(json.dumps({"episode_index": i, "tasks": [e.task], "length": len(e.states)}) + "\n")
            table = _frames_table([e], tasks, fps, first=i)
            table = table.set_column(5, "index", pa.array(np.arange(offset, offset + len(e.states), dtype=np.int64)))
            offset += len(e.states)
            path = root / _V21_DATA.format(episode_chunk=i // 1000, episode_index=i)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
    return root


def _column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    if name not in table.column_names:
        raise ConfigError(f"{path}: the data has no column {name!r} (columns: {table.column_names})")
    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
        return flat.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False)


@dataclass(frozen=True)
class LeRobotData:
    """A LeRobot dataset read into memory (state and action columns only; no videos)."""

    root: Path
    # "v3.0" or "v2.1" (meta/info.json codebase_version).
    version: str
    info: dict
    # task_index → task string.
    tasks: dict[int, str]
    # Frame columns: observation.state (N, S), action (N, A), episode_index, frame_index, task_index (N,).
    frames: dict[str, np.ndarray]

    def episodes(self) -> Iterator[Episode]:
        """Episodes in index order; each with its task string, states and actions."""
        ep = self.frames["episode_index"]
        order = np.argsort(ep * 10**7 + self.frames["frame_index"], kind="stable")
        ep_sorted = ep[order]
        bounds = np.flatnonzero(np.diff(ep_sorted)) + 1
        for idx in np.split(order, bounds):
            if not len(idx):
                continue
            yield Episode(
                task=self.tasks.get(int(self.frames["task_index"][idx[0]]), str(int(self.frames["task_index"][idx[0]]))),
                states=self.frames[STATE_KEY][idx], actions=self.frames[ACTION_KEY][idx],
                meta={"episode_index": int(ep[idx[0]])},
            )

    @property
    def num_episodes(self) -> int:
        return int(len(np.unique(self.frames["episode_index"])))


def read_lerobot(root: str | Path, state_key: str = STATE_KEY, action_key: str = ACTION_KEY) -> LeRobotData:
    """Read a LeRobot dataset of either version (v3.0 or v2.1).

    Args:
        root: the dataset folder (with ``meta/info.json``).
        state_key: the observation column (GR00T data may name others).
        action_key: the action column.
    """
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise ConfigError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    version = str(info.get("codebase_version", ""))
    from moira.tasks.files import read_lerobot_tasks

    tasks = dict(read_lerobot_tasks(root))
    if (root / "meta" / "tasks.parquet").is_file():
        files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    else:
        files = sorted((root / "data").glob("chunk-*/episode_*.parquet"))
    if not files:
        raise ConfigError(f"{root}: no data parquet files under data/")
    tables = [pq.read_table(f) for f in files]
    frames: dict[str, list[np.ndarray]] = {k: [] for k in (state_key, action_key, "episode_index", "frame_index", "task_index")}
    for f, t in zip(files, tables, strict=True):
        for k in frames:
            frames[k].append(_column(t, k, f))
    out = {k: np.concatenate(v) for k, v in frames.items()}
    out[STATE_KEY], out[ACTION_KEY] = out.pop(state_key).astype(np.float32), out.pop(action_key).astype(np.float32)
    for k in ("episode_index", "frame_index", "task_index"):
        out[k] = out[k].astype(np.int64)
    return LeRobotData(root=root, version=version or ("v3.0" if files[0].name.startswith("file-") else "v2.1"),
                       info=info, tasks=tasks, frames=out)
