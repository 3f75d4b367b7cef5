from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tasks.dataset.reader import DatasetError, DatasetReader, MissingVideoWarning, gripper_dims
from tests.factories import make_v3_dataset


def test_g1_v21_summary(g1_root: Path) -> None:
    reader = DatasetReader(g1_root)
    s = reader.summary()
    assert s["codebase_version"] == "v2.1"
    assert s["episodes"] == 10  # the repository's subset of the real dataset (episodes 0-9)
    assert s["frames"] == 4_236
    assert s["fps"] == 30
    assert s["features"]["action"]["shape"] == [26]
    assert s["cameras"] == ["observation.images.cam_high"]
    # Only episodes 1 and 2 have their video on disk; the others are listed but absent.
    missing = s["missing_videos"]["observation.images.cam_high"]
    assert missing == [0, 3, 4, 5, 6, 7, 8, 9]


def test_g1_streams_every_episode(g1_root: Path) -> None:
    reader = DatasetReader(g1_root)
    total = 0
    for ep in reader.iter_episodes():
        assert ep.action.shape == (len(ep), 26) and ep.action.dtype == np.float32
        assert ep.state.shape == (len(ep), 26)
        assert np.array_equal(ep.frame_index, np.arange(len(ep)))
        assert len(ep) == reader.episode(ep.index).length
        total += len(ep)
    assert total == 4_236
    ep0 = pq.read_table(g1_root / "data/chunk-000/episode_000000.parquet").column("action").to_pylist()
    np.testing.assert_array_equal(reader.read_episode(0).action, np.asarray(ep0, dtype=np.float32))


def test_g1_gripper_dims_are_the_hand_joints(g1_root: Path) -> None:
    info = DatasetReader(g1_root).info
    assert gripper_dims(info) == tuple(range(14, 26))
    assert gripper_dims(info, (14, 20)) == (14, 20)
    with pytest.raises(
        DatasetError, match=r"gripper dimension\(s\) \[26\] out of range; column 'action' has 26"
    ):
        gripper_dims(info, (26,))


def test_missing_video_is_a_warning_until_needed(g1_root: Path) -> None:
    reader = DatasetReader(g1_root)
    with pytest.warns(MissingVideoWarning, match="8 video file"):
        reader.warn_missing_videos()
    assert reader.video(1, "observation.images.cam_high").exists
    with pytest.raises(
        DatasetError,
        match=r"episode_000000\.mp4: video of episode 0, camera 'observation\.images\.cam_high' is listed",
    ):
        reader.video(0, "observation.images.cam_high")


def test_v30_written_by_lerobot(tmp_path: Path) -> None:
    root = make_v3_dataset(tmp_path / "ds", lengths=[30, 45, 38])
    reader = DatasetReader(root)
    assert reader.info.codebase_version == "v3.0"
    assert reader.episode_indices == [0, 1, 2]
    eps = list(reader.iter_episodes())
    assert [len(e) for e in eps] == [30, 45, 38]
    assert eps[1].env_state is not None and eps[1].env_state.shape == (45, 3)
    # Matches lerobot's own reader, frame by frame.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ref = LeRobotDataset("test/synthetic", root=root, video_backend="pyav")
    item = ref[30 + 7]
    np.testing.assert_allclose(eps[1].action[7], item["action"].numpy())
    np.testing.assert_allclose(eps[1].state[7], item["observation.state"].numpy())
    assert reader.read_episode(2).action.shape == (38, 4)
    assert gripper_dims(reader.info) == (3,)


# -- bad input ---------------------------------------------------------------------------------------


def test_missing_info_json(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"meta/info\.json: missing"):
        DatasetReader(tmp_path)


def test_unknown_codebase_version(g1_copy: Path) -> None:
    info = json.loads((g1_copy / "meta/info.json").read_text())
    info["codebase_version"] = "v9.9"
    (g1_copy / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"codebase_version 'v9\.9' is not supported"):
        DatasetReader(g1_copy)


def test_listed_episode_file_absent(g1_copy: Path) -> None:
    (g1_copy / "data/chunk-000/episode_000003.parquet").unlink()
    reader = DatasetReader(g1_copy)
    with pytest.raises(DatasetError, match=r"episode_000003\.parquet: data file of episode 3 is listed"):
        list(reader.iter_episodes())


def _rewrite_action(path: Path, fn: Callable[[np.ndarray], np.ndarray]) -> None:
    table = pq.read_table(path)
    action = np.asarray(table.column("action").to_pylist(), dtype=np.float32)
    new = fn(action)
    arr = pa.array(list(new), type=pa.list_(pa.float32()))
    pq.write_table(table.set_column(table.column_names.index("action"), "action", arr), path)


def test_wrong_feature_shape(g1_copy: Path) -> None:
    _rewrite_action(g1_copy / "data/chunk-000/episode_000002.parquet", lambda a: a[:, :20])
    with pytest.raises(
        DatasetError, match=r"episode 2, column 'action': rows have \[20\] values, expected shape \[26\]"
    ):
        DatasetReader(g1_copy).read_episode(2)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_action(g1_copy: Path, bad: float) -> None:
    def poison(a: np.ndarray) -> np.ndarray:
        a = a.copy()
        a[17, 5] = bad
        return a

    _rewrite_action(g1_copy / "data/chunk-000/episode_000004.parquet", poison)
    with pytest.raises(
        DatasetError, match=r"episode 4, column 'action' has non-finite values \(first at frame 17, dim 5\)"
    ):
        DatasetReader(g1_copy).read_episode(4)


def test_unknown_episode(g1_root: Path) -> None:
    with pytest.raises(DatasetError, match=r"episode 100 does not exist; the dataset has episodes 0-9$"):
        DatasetReader(g1_root).read_episode(100)


def test_missing_required_feature(g1_copy: Path) -> None:
    info = json.loads((g1_copy / "meta/info.json").read_text())
    del info["features"]["action"]
    (g1_copy / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"feature 'action' is required"):
        DatasetReader(g1_copy)


def test_no_warning_when_videos_present(tmp_path: Path) -> None:
    root = make_v3_dataset(tmp_path / "ds", lengths=[10])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DatasetReader(root).warn_missing_videos()
