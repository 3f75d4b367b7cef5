from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from tasks.params import EntityPrompt, RelationsParams, TracksParams
from tasks.relations.compute import back_project, camera_matrices, camera_order, select_camera
from tasks.schemas import read_frame
from tests.factories import relations_stage, tracks_stage
from tests.tasks.sim_fixtures import CAMERA, K, project, write_oracle

ENTITIES = (
    EntityPrompt(name="right_gripper", prompt="right gripper", role="gripper"),
    EntityPrompt(name="cube", prompt="red cube", role="object"),
    EntityPrompt(name="box", prompt="box", role="object"),
)


def test_back_projection_inverts_a_known_camera() -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform([-0.5, -0.4, 0.5], [0.5, 0.4, 2.0], size=(50, 3))
    u, v, z = project(p)
    np.testing.assert_allclose(back_project(u, v, z, K), p, atol=1e-12)
    # Eq. 1 by hand for one pixel: the principal point at depth 2 is (0, 0, 2); (460, 120) is 1 m right.
    np.testing.assert_allclose(
        back_project([160.0, 460.0], [120.0, 120.0], [2.0, 1.0], K), [[0, 0, 2], [1, 0, 1]]
    )
    np.testing.assert_allclose(back_project(u, v, z, K, z_scale=2.0), 2 * p, atol=1e-12)
    bad = back_project([1.0, np.nan, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 0.0, -1.0], K)
    assert np.isfinite(bad[0]).all() and np.isnan(bad[1:]).all()


def _rel(out: Path) -> pl.DataFrame:
    return read_frame(out / "relations.parquet", "relations")


def test_world_relations_are_eq2_distances(tmp_path: Path) -> None:
    world = write_oracle(tmp_path / "ds", length=60)
    man = relations_stage(tmp_path / "ds", None, tmp_path / "rel", RelationsParams(source="world"))
    rel = _rel(tmp_path / "rel")
    assert set(rel["camera"]) == {"world"} and rel["selected"].all()
    assert rel.height == 60 * 2  # one gripper x two objects
    cube = rel.filter(pl.col("object") == "cube").sort("frame_index")["distance"].to_numpy()
    np.testing.assert_allclose(cube, np.linalg.norm(world["right_gripper"] - world["cube"], axis=1))
    centers = read_frame(tmp_path / "rel" / "centers.parquet", "centers")
    g = (
        centers.filter(pl.col("entity") == "right_gripper")
        .sort("frame_index")
        .select(["x", "y", "z"])
        .to_numpy()
    )
    np.testing.assert_allclose(g, world["right_gripper"])
    assert man.backend["grippers"] == ["right_gripper"] and man.backend["objects"] == ["box", "cube"]


def test_camera_relations_back_project_tracks_with_nulls_for_missing(tmp_path: Path) -> None:
    world = write_oracle(tmp_path / "ds", length=60, hidden={"cube": (20, 30)})
    tracks_stage(tmp_path / "ds", tmp_path / "tracks", TracksParams(entities=ENTITIES))
    man = relations_stage(
        tmp_path / "ds", tmp_path / "tracks", tmp_path / "rel", RelationsParams(source="camera")
    )
    rel = _rel(tmp_path / "rel").filter(pl.col("object") == "cube").sort("frame_index")
    assert set(rel["camera"]) == {CAMERA}
    d = rel["distance"].to_numpy()
    expected = np.linalg.norm(world["right_gripper"] - world["cube"], axis=1)
    seen = np.r_[0:20, 30:60]
    np.testing.assert_allclose(d[seen], expected[seen], atol=1e-4)  # float32 pixels
    assert rel["distance"].is_null().to_numpy()[20:30].all()  # explicit nulls, never zeros
    centers = read_frame(tmp_path / "rel" / "centers.parquet", "centers").filter(pl.col("entity") == "cube")
    assert centers.filter(pl.col("frame_index").is_between(20, 29))["x"].null_count() == 10
    assert man.metrics["valid_frame_fraction"]["0"] == 1.0  # the box relation stays valid
    # explicit intrinsics give the same answer as sim/cameras.json
    (tmp_path / "ds" / "sim" / "cameras.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"cameras.json: no camera intrinsics.*relations.intrinsics"):
        relations_stage(
            tmp_path / "ds", tmp_path / "tracks", tmp_path / "rel2", RelationsParams(source="camera")
        )
    params = RelationsParams(source="camera", intrinsics=tuple(tuple(r) for r in K.tolist()))
    relations_stage(tmp_path / "ds", tmp_path / "tracks", tmp_path / "rel2", params)
    assert _rel(tmp_path / "rel2").equals(_rel(tmp_path / "rel"))


def test_camera_matrix_formats(tmp_path: Path) -> None:
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "cameras.json").write_text(
        json.dumps(
            {
                "top": {"fx": 300, "fy": 300, "cx": 160, "cy": 120},
                "observation.images.side": {"fovy": 90.0, "width": 641, "height": 481},
            }
        )
    )
    mats = camera_matrices(tmp_path, ["observation.images.top", "side"], RelationsParams())
    np.testing.assert_allclose(mats["observation.images.top"], K)
    np.testing.assert_allclose(mats["side"], np.array([[240.5, 0, 320], [0, 240.5, 240], [0, 0, 1]]))
    with pytest.raises(ValueError, match=r"no entry for camera 'wrist'"):
        camera_matrices(tmp_path, ["wrist"], RelationsParams())
    (tmp_path / "sim" / "cameras.json").write_text(
        json.dumps({"top": {"K": [[1, 0, 0], [0, 0, 0], [0, 0, 1]]}})
    )
    with pytest.raises(ValueError, match="invertible 3x3"):
        camera_matrices(tmp_path, ["top"], RelationsParams())


def test_camera_selection_prefers_the_head_camera_when_valid() -> None:
    order = camera_order(
        ["observation.images.wrist", "observation.images.cam_high", "side"],
        ("observation.images.top", "observation.images.cam_high"),
    )
    assert order == ["observation.images.cam_high", "observation.images.wrist", "side"]
    # cameras in preference order (one preferred); valid relations per frame
    valid = np.array(
        [
            [2, 0, 1, 0],  # preferred camera
            [1, 2, 2, 0],
            [0, 1, 3, 0],
        ]
    )
    assert select_camera(valid, 1).tolist() == [0, 1, 0, 0]
    assert select_camera(valid, 0).tolist() == [0, 1, 2, 0]


def test_bad_relations_inputs(tmp_path: Path) -> None:
    write_oracle(tmp_path / "ds", length=20, hidden={"right_gripper": (0, 20)})
    tracks_stage(tmp_path / "ds", tmp_path / "tracks", TracksParams(entities=ENTITIES))
    with pytest.raises(ValueError, match="no frame of any episode has a valid gripper–object distance"):
        relations_stage(
            tmp_path / "ds", tmp_path / "tracks", tmp_path / "rel", RelationsParams(source="camera")
        )
    assert not (tmp_path / "rel" / "relations.parquet").exists()  # nothing published
    with pytest.raises(ValueError, match="no tracks were given"):
        relations_stage(tmp_path / "ds", None, tmp_path / "rel", RelationsParams(source="camera"))
    with pytest.raises(ValueError, match=r"none of the gripper entities \['left_gripper'\]"):
        relations_stage(tmp_path / "ds", None, tmp_path / "rel", RelationsParams(grippers=("left_gripper",)))
    with pytest.raises(ValueError, match=r"object\(s\) \['peg'\] \(relations.objects\) absent"):
        relations_stage(tmp_path / "ds", None, tmp_path / "rel", RelationsParams(objects=("peg",)))
