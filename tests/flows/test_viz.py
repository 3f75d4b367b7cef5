"""``espada viz``: an episode in rerun, the labels as a timeline. The recording is read back with rerun's
own dataframe API; the command run is the one ``espada stage compile`` printed."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from flows.cli import app
from tasks.schemas import write_table
from tests.flows.test_lerobot_commands import CAM, LENGTHS, _compile, _env, _printed, _video_dataset

rr_dataframe = pytest.importorskip("rerun.dataframe", reason="rerun-sdk (a lerobot dependency) is needed")


@pytest.fixture(scope="module")
def compiled(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    tmp = tmp_path_factory.mktemp("viz")
    out = tmp / "compiled"
    return out, _compile(_video_dataset(tmp / "raw"), LENGTHS, out)


def _relations(path: Path, episode: int, length: int) -> None:
    rows: dict[str, list[object]] = {
        "episode_index": [], "frame_index": [], "camera": [], "gripper": [], "object": [], "distance": [],
        "selected": [],
    }  # fmt: skip
    for t in range(length):
        for k, v in zip(rows, (episode, t, "world", "left", "cube", 0.01 * t, True), strict=True):
            rows[k].append(v)
    write_table(rows, path / "relations.parquet", "relations")


def test_the_printed_viz_command_logs_labels_source_frames_camera_and_r_t(
    compiled: tuple[Path, list[str]], tmp_path: Path
) -> None:
    _, lines = compiled
    cmd = shlex.split(_printed(lines, "see the labels in rerun: "))
    assert cmd[:2] == ["espada", "viz"]
    rrd = Path(cmd[cmd.index("--save") + 1])
    proc = subprocess.run(
        [str(Path(sys.executable).with_name("espada")), *cmd[1:]],
        capture_output=True, text=True, timeout=300, env=_env(tmp_path), check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rec = rr_dataframe.load_recording(rrd)
    schema = rec.schema()
    timelines = {c.name for c in schema.index_columns()}
    assert {"frame_index", "timestamp", "espada_label", "source_frame_index"} <= timelines
    entities = {c.entity_path for c in schema.component_columns()}
    assert {
        "/observation.state",
        "/action",
        "/espada_label",
        "/source_frame_index",
        f"/cameras/{CAM}",
    } <= entities
    # the label timeline holds the compiled episode's labels: casual (0) and precision (1) frames
    table = rec.view(index="espada_label", contents="/espada_label").select().read_all()
    assert set(table.column("espada_label").to_pylist()) == {0, 1}


def test_r_t_is_logged_from_a_relations_table(compiled: tuple[Path, list[str]], tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    out, _ = compiled
    first = pq.read_table(
        next((out / "data").rglob("*.parquet")), columns=["episode_index", "source_episode_index"]
    )
    source_episode = int(first.column("source_episode_index")[0].as_py())
    _relations(tmp_path / "rel", source_episode, max(LENGTHS))
    rrd = tmp_path / "ep0.rrd"
    res = CliRunner().invoke(
        app, ["viz", str(out), "--episode", "0", "--relations", str(tmp_path / "rel"), "--save", str(rrd)]
    )
    assert res.exit_code == 0, res.output
    rec = rr_dataframe.load_recording(rrd)
    table = rec.view(index="frame_index", contents="/r_t/**").select().read_all()
    values = [v[0] for v in table.column("/r_t/left-cube:Scalars:scalars").to_pylist() if v]
    frames = pq.read_table(next((out / "data").rglob("*.parquet"))).to_pydict()
    want = [
        0.01 * f for e, f in zip(frames["episode_index"], frames["source_frame_index"], strict=True) if e == 0
    ]
    assert np.allclose(values, want)


def test_viz_mistakes_are_one_line(compiled: tuple[Path, list[str]], tmp_path: Path) -> None:
    out, _ = compiled
    res = CliRunner().invoke(app, ["viz", str(out), "--episode", "999", "--save", str(tmp_path / "x.rrd")])
    assert res.exit_code == 2 and "no episode 999" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(app, ["viz", str(out), "--save", str(tmp_path / "x.txt")])
    assert res.exit_code == 2 and "ends in .rrd" in res.output


def test_the_printed_lerobot_dataset_viz_command_opens_the_compiled_video_dataset(
    compiled: tuple[Path, list[str]], tmp_path: Path
) -> None:
    """Stock lerobot-dataset-viz decodes the compiled videos where torchcodec loads (FFmpeg installed by
    `make setup`); espada prints the command only there."""
    from flows.video_backend import video_backend_here

    _, lines = compiled
    if video_backend_here() is not None:
        assert not any(ln.startswith("or lerobot's own viewer: ") for ln in lines)
        pytest.skip(
            "torchcodec cannot load here (no FFmpeg libraries): lerobot-dataset-viz cannot decode video"
        )
    cmd = shlex.split(_printed(lines, "or lerobot's own viewer: "))
    out_dir = Path(next(a for a in cmd if a.startswith("--output-dir=")).split("=", 1)[1])
    proc = subprocess.run(
        [str(Path(sys.executable).with_name(cmd[0])), *cmd[1:]],
        capture_output=True, text=True, timeout=300, env=_env(tmp_path), check=False, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    (rrd,) = out_dir.glob("*_episode_0.rrd")
    schema = rr_dataframe.load_recording(rrd).schema()
    assert any(CAM in c.entity_path for c in schema.component_columns())
