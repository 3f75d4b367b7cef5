"""compile.action_target (command / reached / lead) and the contact refinement (graded speed inside precision)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tasks.compile.contact import CONTACT, contact_codes, gripper_events
from tasks.compile.rbd import plan_replicas
from tasks.compile.stage import COMPILE_JSON, REPLICAS_FILE
from tasks.compile.targets import compiled_actions, measured_lag
from tasks.dataset.reader import DatasetReader
from tasks.errors import InputError, MissingInputError
from tasks.params import CompileParams
from tasks.schemas import WORLD_CAMERA, read_table, write_table
from tests.factories import frame_labels, make_v3_dataset, params_with, run

LENGTHS = [60, 75]


# -- action targets ----------------------------------------------------------------------------------
def _traj(n: int = 30, d: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    action = np.cumsum(rng.normal(size=(n, d)), axis=0)
    state = np.vstack([action[:1], action[:-1]]) + 0.01  # the arm one frame behind, with an offset
    return action, state


def test_command_is_the_source_action_and_reached_the_pose_k_frames_later() -> None:
    action, state = _traj()
    frames = np.array([1, 5, 9, 28, 29])
    np.testing.assert_array_equal(compiled_actions(action, state, frames, "command", 3, (3,)), action[frames])
    got = compiled_actions(action, state, frames, "reached", 3, (3,))
    src = np.minimum(frames + 3, 29)
    np.testing.assert_array_equal(got[:, :3], state[src][:, :3])
    np.testing.assert_array_equal(got[:, 3], action[frames, 3])  # the gripper keeps its command
    lead = compiled_actions(action, state, frames, "lead", 2, (3,))
    np.testing.assert_array_equal(lead[:, :3], action[np.minimum(frames + 2, 29)][:, :3])
    np.testing.assert_array_equal(lead[:, 3], action[frames, 3])


def test_bad_targets_are_refused() -> None:
    action, state = _traj()
    with pytest.raises(InputError, match="expected one of"):
        compiled_actions(action, state, np.array([0]), "fast", 1, ())
    with pytest.raises(InputError, match="same width"):
        compiled_actions(action, state[:, :3], np.array([0]), "reached", 1, ())


def test_measured_lag_finds_the_shift_of_a_lagging_arm() -> None:
    rng = np.random.default_rng(1)
    action = np.cumsum(rng.normal(size=(200, 3)), axis=0)
    state = np.vstack([np.repeat(action[:1], 3, axis=0), action[:-3]])  # state[t] = action[t - 3]
    k, errs = measured_lag([(action, state)], grippers=(), max_lag=8)
    assert k == 3 and errs[3] == pytest.approx(0.0) and errs[0] > 0


# -- contact refinement --------------------------------------------------------------------------------
def _approach(n: int = 50) -> np.ndarray:
    """Two tool points: one moves 1 cm per frame for 20 frames then stops; the other stands still."""
    tools = np.zeros((n, 2, 3))
    x = np.minimum(np.arange(n), 20) * 0.01
    tools[:, 0, 0] = x
    return tools


def test_contact_marks_the_last_centimetres_of_precision_runs_only() -> None:
    codes = np.array([0] * 10 + [1] * 15 + [0] * 25, dtype=np.int8)  # precision [10, 25): moving until 20
    grip = np.ones((50, 1))
    out = contact_codes(codes, _approach(), grip, distance=0.035, window=0)
    # remaining path inside [10, 25): frame t has 20 - t cm left up to frame 20 (then 0)
    expected = codes.copy()
    expected[17:25] = CONTACT  # 20 - t cm left: below 3.5 cm from frame 17 on
    np.testing.assert_array_equal(out, expected)
    assert set(np.unique(out[codes == 0])) == {0}, "casual frames are never refined"


def test_gripper_events_mark_a_window_inside_precision() -> None:
    codes = np.array([1] * 40, dtype=np.int8)
    tools = np.cumsum(np.full((40, 2, 3), 0.01), axis=0)  # always moving: no frame is near the end but 39
    grip = np.ones((40, 1))
    grip[15:] = 0.0
    assert gripper_events(grip).tolist() == [15]
    out = contact_codes(codes, tools, grip, distance=0.0, window=2)
    assert np.flatnonzero(out == CONTACT).tolist() == [13, 14, 15, 16, 17]


def test_three_codes_keep_rbds_cover() -> None:
    rng = np.random.default_rng(2)
    codes = rng.choice([0, 1, 2], size=97).astype(np.int8)
    reps = plan_replicas(codes, {0: 4, 1: 2, CONTACT: 1})
    covered = np.zeros(97, bool)
    for r in reps:
        covered[r.frames] = True
    assert covered.all()


# -- through the stage ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("targets")
    ds = make_v3_dataset(root / "raw", lengths=LENGTHS, dim=4, env_state=True)
    write_table(
        frame_labels(LENGTHS, precision=(20, 40)), root / "labels" / "frame_labels.parquet", "frame_labels"
    )
    return ds, root / "labels"


def _compile(ds: Path, labels: Path, out: Path, cp: CompileParams) -> None:
    run("compile", out, params_with(compile=cp), None, dataset=ds, labels=labels)


def test_reached_targets_through_the_stage(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    ds, labels = tiny
    out = tmp_path / "reached"
    _compile(ds, labels, out, CompileParams(chunk_size=10, action_target="reached", reached_lag=2))
    summary = json.loads((out / COMPILE_JSON).read_text())
    assert summary["action_target"] == {"mode": "reached", "reached_lag": 2}
    man = json.loads((out / "manifest.json").read_text())
    assert man["params"]["compile"]["action_target"] == "reached"
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    loaded = LeRobotDataset("espada/reached", root=out)
    action = np.stack([loaded.hf_dataset[i]["action"] for i in range(len(rep))])
    src = {e: DatasetReader(ds).read_episode(e) for e in range(len(LENGTHS))}
    for i, r in enumerate(rep.itertuples()):
        e = src[r.source_episode]
        k = min(r.action_frame + 2, LENGTHS[r.source_episode] - 1)
        np.testing.assert_array_equal(action[i, :3], e.state[k, :3])
        np.testing.assert_array_equal(action[i, 3], e.action[r.action_frame, 3])


def _write_oracle(ds: Path) -> None:
    rows: dict[str, list] = {
        k: [] for k in ("episode_index", "frame_index", "camera", "entity", "x", "y", "z")
    }
    for e, n in enumerate(LENGTHS):
        for t in range(n):
            for g, name in enumerate(("left_gripper", "right_gripper")):
                rows["episode_index"].append(e)
                rows["frame_index"].append(t)
                rows["camera"].append(WORLD_CAMERA)
                rows["entity"].append(name)
                rows["x"].append(0.01 * min(t, 35) * (g + 1))  # moving until frame 35, then still
                rows["y"].append(0.0)
                rows["z"].append(0.0)
    write_table(rows, ds / "sim" / "oracle.parquet", "oracle")


def test_contact_factor_through_the_stage(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    ds, labels = tiny
    out = tmp_path / "contact"
    cp = CompileParams(chunk_size=10, contact_factor=1, contact_distance=0.05, contact_window=0)
    with pytest.raises(MissingInputError, match="oracle"):
        _compile(ds, labels, out, cp)
    _write_oracle(ds)
    try:
        _compile(ds, labels, out, cp)
    finally:
        (ds / "sim" / "oracle.parquet").unlink()
    summary = json.loads((out / COMPILE_JSON).read_text())
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    # right gripper moves 2 cm/frame until 35: < 5 cm left from frame 33 on; precision run is [20, 40)
    contact = rep[(rep.source_frame >= 33) & (rep.source_frame < 40)]
    assert (contact.factor == 1).all() and set(contact.label) == {"precision"}
    # the synthetic gripper command wanders: its crossings of mid-range are gripper events (window 0)
    reader = DatasetReader(ds)
    events = {
        e: set(gripper_events(reader.read_episode(e).action[:, 3:]).tolist()) for e in range(len(LENGTHS))
    }
    other = rep[(rep.source_frame >= 20) & (rep.source_frame < 33)]
    is_event = np.array(
        [f in events[e] for e, f in zip(other.source_episode, other.source_frame, strict=True)]
    )
    assert (other.factor[~is_event] == 2).all() and (other.factor[is_event] == 1).all()
    n_events = sum(len([f for f in ev if 20 <= f < 33]) for ev in events.values())
    assert summary["contact"]["factor"] == 1
    assert summary["contact"]["frames_in"] == 7 * len(LENGTHS) + n_events
    assert summary["frames_uncovered"] == 0
    for e, n in enumerate(LENGTHS):
        assert set(rep[rep.source_episode == e].source_frame) == set(range(n))
