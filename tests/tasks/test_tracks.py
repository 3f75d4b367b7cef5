from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pytest

from tasks.dataset.cameras import camera_matches
from tasks.manifest import read_manifest
from tasks.params import EntityPrompt, TracksParams
from tasks.schemas import read_table, write_table
from tests.factories import tracks_stage
from tests.tasks.sim_fixtures import CAMERA, write_oracle

ENTITIES = (
    EntityPrompt(name="right_gripper", prompt="right gripper", role="gripper"),
    EntityPrompt(name="cube", prompt="red cube", role="object"),
    EntityPrompt(name="peg", prompt="red peg", role="object"),
)


def test_oracle_tracks_keep_missing_detections_as_nulls(tmp_path: Path) -> None:
    write_oracle(tmp_path / "ds", episodes=2, length=40, hidden={"cube": (10, 15)})
    man = tracks_stage(tmp_path / "ds", tmp_path / "out", TracksParams(entities=ENTITIES))
    t = read_table(tmp_path / "out" / "tracks.parquet", "tracks")
    assert t.num_rows == 2 * 40 * 2  # episodes x frames x found entities (peg is absent), one camera
    assert set(t.column("camera").to_pylist()) == {CAMERA}
    assert set(t.column("source").to_pylist()) == {"oracle"}
    hidden = t.filter(
        pc.and_(
            pc.equal(t.column("entity"), "cube"),
            pc.and_(pc.greater_equal(t.column("frame_index"), 10), pc.less(t.column("frame_index"), 15)),
        )
    )
    assert hidden.num_rows == 2 * 5
    for col in ("centroid_u", "bbox_x0", "area", "depth", "score"):
        assert hidden.column(col).null_count == hidden.num_rows
    seen = t.filter(pc.is_valid(t.column("score")))
    assert set(seen.column("score").to_pylist()) == {1.0} and seen.num_rows == t.num_rows - 10
    assert dict(zip(t.column("entity").to_pylist(), t.column("track_id").to_pylist(), strict=True)) == {
        "right_gripper": 0,
        "cube": 1,
    }
    assert man.backend["missing_entities"] == ["peg"] and man.backend["entities"] == ["right_gripper", "cube"]
    assert read_manifest(tmp_path / "out").outputs[0].rows == t.num_rows
    # one row group per episode
    import pyarrow.parquet as pq

    assert pq.ParquetFile(tmp_path / "out" / "tracks.parquet").num_row_groups == 2


def test_camera_names_match_lerobot_keys() -> None:
    assert camera_matches("observation.images.top", "top")
    assert camera_matches("top", "observation.images.top")
    assert not camera_matches("observation.images.top", "observation.images.cam_high")


def test_world_only_oracle_is_a_clear_error(tmp_path: Path) -> None:
    write_oracle(tmp_path / "ds", length=10)
    t = read_table(tmp_path / "ds" / "sim" / "oracle.parquet", "oracle")
    write_table(
        t.filter(pc.equal(t.column("camera"), "world")), tmp_path / "ds" / "sim" / "oracle.parquet", "oracle"
    )
    with pytest.raises(ValueError, match=r"only camera='world' rows.*--render top"):
        tracks_stage(tmp_path / "ds", tmp_path / "out", TracksParams(entities=ENTITIES))
    assert not (tmp_path / "out" / "tracks.parquet").exists()


def test_bad_backend_camera_and_entities(tmp_path: Path) -> None:
    write_oracle(tmp_path / "ds", length=10)
    # grounded_sam2 reads the camera videos of a LeRobot dataset (tests/tasks/test_perception.py)
    with pytest.raises(ValueError, match=r"meta/info.json: missing; expected a LeRobot dataset root"):
        tracks_stage(tmp_path / "ds", tmp_path / "out", TracksParams(backend="grounded_sam2"))
    with pytest.raises(
        ValueError,
        match=r"cameras \['observation.images.wrist'\].*available cameras: \['observation.images.top'\]",
    ):
        tracks_stage(
            tmp_path / "ds",
            tmp_path / "out",
            TracksParams(entities=ENTITIES, cameras=("observation.images.wrist",)),
        )
    only_peg = (EntityPrompt(name="peg", prompt="peg", role="object"),)
    with pytest.raises(
        ValueError,
        match=r"none of the entities \['peg'\].*entities present: \['box', 'cube', 'right_gripper'\]",
    ):
        tracks_stage(tmp_path / "ds", tmp_path / "out", TracksParams(entities=only_peg))
    with pytest.raises(FileNotFoundError, match=r"--dataset .*nowhere: no such file or folder"):
        tracks_stage(tmp_path / "nowhere", tmp_path / "out", TracksParams())
    (tmp_path / "bare" / "meta").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"oracle.parquet: expected a oracle table"):
        tracks_stage(tmp_path / "bare", tmp_path / "out", TracksParams())


def test_oracle_table_with_wrong_schema_names_the_column(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    (tmp_path / "ds" / "sim").mkdir(parents=True)
    pq.write_table(
        pa.table({"episode_index": [0], "frame_index": [0], "camera": ["top"]}),
        tmp_path / "ds" / "sim" / "oracle.parquet",
    )
    with pytest.raises(ValueError, match=r"oracle.parquet: missing required column 'entity'"):
        tracks_stage(tmp_path / "ds", tmp_path / "out", TracksParams())
