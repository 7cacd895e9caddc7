"""LeRobot datasets: the v3.0 layout we write, and reading both v3.0 and v2.1 back."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from moira.data.lerobot import Episode, read_lerobot, write_lerobot_v21, write_lerobot_v3
from moira.errors import ConfigError


def _episodes():
    rng = np.random.default_rng(0)
    return [
        Episode("push the puck", rng.random((5, 3), dtype=np.float32), rng.random((5, 2), dtype=np.float32)),
        Episode("open the door", rng.random((4, 3), dtype=np.float32), rng.random((4, 2), dtype=np.float32)),
        Episode("push the puck", rng.random((3, 3), dtype=np.float32), rng.random((3, 2), dtype=np.float32)),
    ]


def test_v3_layout_and_metadata(tmp_path):
    root = write_lerobot_v3(tmp_path / "ds", _episodes(), fps=10)
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet",
                "meta/episodes/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet"):
        assert (root / rel).is_file(), rel
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 12, 2)
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert {"observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(data.column_names)
    assert data.column("index").to_pylist() == list(range(12))
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert dict(zip(tasks.column("task").to_pylist(), tasks.column("task_index").to_pylist())) == {"push the puck": 0, "open the door": 1}
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert eps.column("dataset_to_index").to_pylist() == [5, 9, 12]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert len(stats["observation.state"]["mean"]) == 3


@pytest.mark.parametrize("writer", [write_lerobot_v3, write_lerobot_v21])
def test_round_trip(tmp_path, writer):
    src = _episodes()
    ds = read_lerobot(writer(tmp_path / "ds", src))
    back = list(ds.episodes())
    assert ds.num_episodes == 3
    assert [e.task for e in back] == [e.task for e in src]
    for a, b in zip(src, back):
        np.testing.assert_allclose(a.states, b.states)
        np.testing.assert_allclose(a.actions, b.actions)


def test_v21_layout(tmp_path):
    root = write_lerobot_v21(tmp_path / "ds", _episodes())
    assert (root / "meta/tasks.jsonl").is_file() and (root / "meta/episodes.jsonl").is_file()
    assert (root / "data/chunk-000/episode_000002.parquet").is_file()
    assert read_lerobot(root).version == "v2.1"


def test_bad_inputs(tmp_path):
    with pytest.raises(ConfigError, match="no meta/info.json"):
        read_lerobot(tmp_path)
    with pytest.raises(ConfigError, match="no episodes"):
        write_lerobot_v3(tmp_path / "x", [])
    with pytest.raises(ConfigError, match="same T"):
        Episode("t", np.zeros((3, 2)), np.zeros((4, 2)))
