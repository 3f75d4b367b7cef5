"""tasks.sample: scripted ALOHA demonstrations, their ground truth and the files the stage writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from tasks.contract import OutputError
from tasks.dataset.reader import DatasetReader, gripper_dims
from tasks.execution import execution
from tasks.manifest import read_manifest
from tasks.params import SampleParams
from tasks.sample import policies
from tasks.sample import sim as aloha
from tasks.sample.camera import CameraModel, back_project
from tasks.sample.policies import KEYS, Task, episode_rngs, jitter_key_times
from tasks.schemas import read_frame
from tests.factories import sample_stage

T = policies.EPISODE_LEN
# The labelling rules of the brief, written out independently of the code under test.
EXPECTED_LABELS = {
    "transfer_cube": {
        "approach": "casual",
        "descend": "precision",
        "grasp": "precision",
        "lift_carry": "casual",
        "meet": "precision",
        "handover": "precision",
        "retreat": "casual",
        "rest": "casual",
    },
    "insertion": {
        "approach": "casual",
        "descend": "precision",
        "grasp": "precision",
        "lift_carry": "casual",
        "insert": "precision",
        "hold": "precision",
    },
}


def _generate(tmp_path_factory: pytest.TempPathFactory, **kw: object) -> Path:
    out = tmp_path_factory.mktemp("sample") / "out"
    params = SampleParams(**{"episodes": 2, "seed": 3, "jitter": 0.3, **kw})
    with execution(workers=1):
        sample_stage(out, params)
    return out


@pytest.fixture(scope="module")
def transfer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generate(tmp_path_factory, task="transfer_cube", episodes=3)


@pytest.fixture(scope="module")
def insertion(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generate(tmp_path_factory, task="insertion", episodes=2, seed=1)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generate(
        tmp_path_factory, task="transfer_cube", episodes=1, render="top", image_height=120, image_width=160
    )


def _episodes(root: Path) -> dict:
    return json.loads((root / "sim" / "episodes.json").read_text())


# -- the LeRobot data set --------------------------------------------------------------------------
def test_dataset_reloads_with_stock_lerobot(transfer: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(aloha.REPO_ID["transfer_cube"], root=transfer, video_backend="pyav")
    assert ds.fps == 50 and ds.num_episodes == 3 and ds.num_frames == 3 * T
    assert ds.meta.info["codebase_version"] == "v3.0" and ds.meta.robot_type == "aloha"
    feats = ds.meta.features
    assert feats["observation.state"]["shape"] == (14,) and feats["action"]["shape"] == (14,)
    assert feats["observation.environment_state"]["shape"] == (7,)
    assert feats["action"]["names"] == list(aloha.JOINT_NAMES)
    assert "observation.images.top" not in feats
    assert list(ds.meta.episodes["length"]) == [T] * 3
    item = ds[T + 5]
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 5
    assert item["observation.state"].shape == (14,)


def test_project_reader_reads_v3_output(transfer: Path) -> None:
    reader = DatasetReader(transfer)
    assert reader.info.codebase_version == "v3.0"
    assert gripper_dims(reader.info) == (6, 13)
    eps = list(reader.iter_episodes())
    assert [e.index for e in eps] == [0, 1, 2]
    for e in eps:
        assert (
            len(e) == T
            and e.action.shape == (T, 14)
            and e.env_state is not None
            and e.env_state.shape == (T, 7)
        )
        np.testing.assert_allclose(np.diff(e.timestamp), 1 / 50, atol=1e-6)
        # the recorded object pose at frame 0 is the sampled initial pose of that attempt
        np.testing.assert_allclose(
            e.env_state[0], _episodes(transfer)["episodes"][e.index]["object_pose"], atol=1e-6
        )


def test_manifest_lists_outputs(transfer: Path) -> None:
    man = read_manifest(transfer)
    paths = {o.path: o for o in man.outputs}
    assert set(paths) == {"meta", "data", "sim"}
    import pyarrow.parquet as pq

    assert pq.read_metadata(transfer / "sim" / "oracle.parquet").num_rows == 3 * T * 3
    assert all((transfer / "sim" / f).is_file() for f in ("phases.parquet", "cameras.json", "episodes.json"))
    assert man.stage == "sample" and man.params["sample"]["episodes"] == 3
    assert man.metrics["episodes"] == 3 and 0 < man.metrics["success_rate"] <= 1


# -- ground truth -----------------------------------------------------------------------------------
@pytest.mark.parametrize("fixture", ["transfer", "insertion"])
def test_phases_are_the_jittered_schedule(fixture: str, request: pytest.FixtureRequest) -> None:
    root: Path = request.getfixturevalue(fixture)
    meta = _episodes(root)
    task = meta["task"]
    seg = read_frame(root / "sim" / "phases.parquet", "segments").sort("episode_index", "start")
    assert set(seg["source"]) == {"truth"}
    assert sorted(set(seg["episode_index"])) == list(range(len(meta["episodes"])))
    for ep in meta["episodes"]:
        rows = seg.filter(pl.col("episode_index") == ep["episode_index"])
        times = jitter_key_times(task, episode_rngs(meta["seed"], ep["attempt"]).timing, meta["jitter"])
        assert times == ep["key_times"]
        # contiguous, no gaps or overlaps, covering [0, T)
        assert rows["start"][0] == 0 and rows["end"][-1] == T
        assert (rows["start"][1:].to_numpy() == rows["end"][:-1].to_numpy()).all()
        assert (rows["end"] > rows["start"]).all()
        # boundaries are exactly jittered waypoint times
        assert set(rows["start"]) | set(rows["end"]) <= set(times.values())
        assert [EXPECTED_LABELS[task][n] for n in rows["note"]] == rows["label"].to_list()
        assert rows["note"].to_list() == list(EXPECTED_LABELS[task])


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_jitter_zero_is_nominal_and_seeds_differ(task: Task) -> None:
    assert jitter_key_times(task, episode_rngs(0, 0).timing, 0.0) == KEYS[task]
    a = jitter_key_times(task, episode_rngs(0, 0).timing, 0.3)
    b = jitter_key_times(task, episode_rngs(1, 0).timing, 0.3)
    assert a != b and a != KEYS[task]
    assert a == jitter_key_times(task, episode_rngs(0, 0).timing, 0.3)  # deterministic


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
@pytest.mark.parametrize("jitter", [0.1, 0.3, 0.6])
def test_jittered_intervals_stay_in_range(task: Task, jitter: float) -> None:
    nominal = np.array(sorted(KEYS[task].values()))
    gaps = np.diff(nominal)
    for seed in range(40):
        t = np.array(sorted(jitter_key_times(task, episode_rngs(seed, 0).timing, jitter).values()))
        assert t[0] == 0 and t[-1] == T and (np.diff(t) >= 1).all()
        g = np.diff(t)
        ratio = g[:-1] / gaps[:-1]
        # each motion interval is scaled by at most 1 +- jitter (plus rounding); compression only shrinks
        assert (ratio <= 1 + jitter + 2 / gaps[:-1]).all()
        compressed = g[-1] == np.ceil(policies.MIN_FINAL_FRACTION * gaps[-1])
        if not compressed:
            assert (ratio >= 1 - jitter - 2 / gaps[:-1]).all()
        assert g[-1] >= np.ceil(policies.MIN_FINAL_FRACTION * gaps[-1]) - 1


def test_kept_episodes_succeed_and_are_renumbered(insertion: Path) -> None:
    meta = _episodes(insertion)
    kept = meta["episodes"]
    assert [e["episode_index"] for e in kept] == list(range(len(kept)))
    ok = [a["attempt"] for a in meta["attempts"] if a["success"]]
    assert [e["attempt"] for e in kept] == ok
    assert all(e["reward"] == 4 for e in kept)


def test_attempts_are_reproducible_regardless_of_order(transfer: Path) -> None:
    """An attempt depends only on (seed, attempt): re-simulating one later, in a reused environment,
    reproduces the stored episode exactly (so worker count and order do not matter)."""
    meta = _episodes(transfer)
    ep = meta["episodes"][1]
    rec = aloha.simulate_episode(
        aloha.EpisodeJob("transfer_cube", meta["seed"], ep["attempt"], meta["jitter"], 0.02)
    )
    stored = DatasetReader(transfer).read_episode(1)
    assert rec.success and rec.key_times == ep["key_times"]
    np.testing.assert_array_equal(rec.state, stored.state)
    np.testing.assert_array_equal(rec.action, stored.action)


# -- oracle ------------------------------------------------------------------------------------------
def _world(root: Path, entity: str, episode: int) -> np.ndarray:
    o = read_frame(root / "sim" / "oracle.parquet", "oracle")
    rows = o.filter(
        (pl.col("camera") == "world") & (pl.col("entity") == entity) & (pl.col("episode_index") == episode)
    )
    rows = rows.sort("frame_index")
    assert rows["frame_index"].to_list() == list(range(T))
    return rows.select("x", "y", "z").to_numpy()


def test_oracle_transfer_cube_is_physically_consistent(transfer: Path) -> None:
    for ep in _episodes(transfer)["episodes"]:
        k = ep["key_times"]
        i = ep["episode_index"]
        cube, right, left = (_world(transfer, e, i) for e in ("cube", "right_gripper", "left_gripper"))
        # at rest on the table before the grasp, lifted after the carry
        assert cube[k["right_at_cube"], 2] == pytest.approx(0.02, abs=0.005)
        assert cube[k["right_near_meet"], 2] > cube[k["right_closed"], 2] + 0.1
        # the right tool point holds the cube at the end of the grasp, the left one after the hand-over
        assert np.linalg.norm(right[k["right_closed"]] - cube[k["right_closed"]]) < 0.03
        assert np.linalg.norm(left[k["handed_over"]] - cube[k["handed_over"]]) < 0.04
        assert np.linalg.norm(left[T - 1] - cube[T - 1]) < 0.04
        assert np.linalg.norm(right[T - 1] - cube[T - 1]) > 0.06


def test_oracle_insertion_is_physically_consistent(insertion: Path) -> None:
    for ep in _episodes(insertion)["episodes"]:
        k = ep["key_times"]
        i = ep["episode_index"]
        peg, socket = _world(insertion, "peg", i), _world(insertion, "socket", i)
        right, left = _world(insertion, "right_gripper", i), _world(insertion, "left_gripper", i)
        assert np.linalg.norm(right[k["closed"]] - peg[k["closed"]]) < 0.04
        assert np.linalg.norm(left[k["closed"]] - socket[k["closed"]]) < 0.04
        assert peg[k["near_meet"], 2] > peg[k["closed"], 2] + 0.05
        assert socket[k["near_meet"], 2] > socket[k["closed"], 2] + 0.05
        # inserted: the peg (12 cm) touches the pin at the socket's centre, 10 cm between the centres
        assert np.linalg.norm(peg[T - 1] - socket[T - 1]) == pytest.approx(0.10, abs=0.01)


# -- rendering ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_render_camera_rows_back_project_onto_world(rendered: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(aloha.REPO_ID["transfer_cube"], root=rendered, video_backend="pyav")
    assert ds.meta.features["observation.images.top"]["shape"] == (120, 160, 3)
    assert tuple(ds[10]["observation.images.top"].shape) == (3, 120, 160)
    assert DatasetReader(rendered).missing_videos() == {}

    spec = json.loads((rendered / "sim" / "cameras.json").read_text())["cameras"]["observation.images.top"]
    cam = CameraModel(
        "top", spec["width"], spec["height"], np.array(spec["K"]), np.array(spec["world_to_camera"])
    )
    o = read_frame(rendered / "sim" / "oracle.parquet", "oracle")
    world = o.filter(pl.col("camera") == "world").select("frame_index", "entity", "x", "y", "z")
    rows = (
        o.filter(pl.col("camera") == "observation.images.top")
        .drop("x", "y", "z")
        .join(world, on=["frame_index", "entity"])
    )
    assert set(rows["entity"]) == {"left_gripper", "right_gripper", "cube"}
    assert rows.height == T * 3
    vis = rows.drop_nulls(["centroid_u", "depth"])
    p = back_project(vis["centroid_u"].to_numpy(), vis["centroid_v"].to_numpy(), vis["depth"].to_numpy(), cam)
    err = np.linalg.norm(p - vis.select("x", "y", "z").to_numpy(), axis=1)
    cube = (vis["entity"] == "cube").to_numpy()
    assert cube.sum() > 0.9 * T
    # the mask's median depth is the cube's visible top face, 2 cm above its centre
    assert np.median(err[cube]) < 0.03
    p_center = back_project(
        vis["centroid_u"].to_numpy()[cube],
        vis["centroid_v"].to_numpy()[cube],
        vis["depth"].to_numpy()[cube] + 0.02,
        cam,
    )
    assert np.median(np.linalg.norm(p_center - vis.select("x", "y", "z").to_numpy()[cube], axis=1)) < 0.01
    # gripper masks are the fingers, whose visible surface lies a few cm from the tool point
    assert np.median(err[~cube]) < 0.08
    b = vis.select("bbox_x0", "bbox_y0", "bbox_x1", "bbox_y1", "centroid_u", "centroid_v", "area").to_numpy()
    assert ((b[:, 0] <= b[:, 4]) & (b[:, 4] < b[:, 2]) & (b[:, 1] <= b[:, 5]) & (b[:, 5] < b[:, 3])).all()
    assert (b[:, 6] <= (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])).all()


# -- publishing and errors ---------------------------------------------------------------------------
def test_existing_output_is_refused_and_failures_publish_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    with pytest.raises(OutputError, match="not an espada stage output"):
        sample_stage(busy, SampleParams(episodes=1))
    assert (busy / "keep.txt").read_text() == "x"

    def boom(job: aloha.EpisodeJob) -> aloha.EpisodeRecord:
        raise RuntimeError("simulator exploded")

    monkeypatch.setattr(aloha, "simulate_episode", boom)
    with execution(workers=1), pytest.raises(RuntimeError, match="exploded"):
        sample_stage(tmp_path / "new", SampleParams(episodes=1))
    assert not (tmp_path / "new").exists() and not list(tmp_path.glob(".new.*"))


def test_cli_rejects_bad_input(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from flows.cli import app

    res = CliRunner().invoke(app, ["sample", "aloha", "--task", "stacking", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "task" in res.output
    res = CliRunner().invoke(app, ["sample", "aloha", "--jitter", "1.5", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "jitter" in res.output
    assert not (tmp_path / "o").exists()
