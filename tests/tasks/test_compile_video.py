"""compile.video: reference: the compiled cameras are the source videos, every frame the source frame.

These tests are also the guard on the lerobot behaviour the mode relies on (tasks.compile.reference):
stock ``LeRobotDataset`` decoding a row's frame at ``from_timestamp + timestamp`` and a delta query
through the queried rows' timestamps. If an upgrade changes that, the pixel comparisons fail.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tasks.compile.stage import COMPILE_JSON, REPLICAS_FILE, MissingCameraWarning
from tasks.dataset.reader import DatasetReader
from tasks.params import CompileParams
from tasks.schemas import read_table
from tasks.video import sample_frames
from tests.factories import TINY_ACT_TRAIN, make_noise_video_dataset, params_with, run

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasks.manifest import StageManifest

CAM = "observation.images.top"
G1_CAM = "observation.images.cam_high"
LENGTHS = [24, 18]
HAND_LABELS = Path(__file__).resolve().parents[2] / "benchmarks" / "data" / "g1_hand_labels.csv"


def _load(root: Path, **kwargs: Any) -> LeRobotDataset:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"espada/{root.name}", root=root, video_backend="pyav", **kwargs)


@pytest.fixture(scope="module")
def v3(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A v3.0 dataset (both episodes in one MP4) whose frames differ from one another (noise)."""
    return make_noise_video_dataset(
        tmp_path_factory.mktemp("v3"), "test/v3video", LENGTHS, seed=0, camera=CAM
    )


@pytest.fixture(scope="module")
def compiled_v3(v3: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    ds, labels = v3
    out = tmp_path_factory.mktemp("c3") / "compiled"
    run("compile", out, params_with(compile=CompileParams(chunk_size=10)), dataset=ds, labels=labels)
    return out


def test_every_frame_is_the_source_frame_bit_for_bit(v3: tuple[Path, Path], compiled_v3: Path) -> None:
    ds, _ = v3
    source, compiled = _load(ds), _load(compiled_v3)
    rep = read_table(compiled_v3 / REPLICAS_FILE, "replicas").to_pandas()
    assert compiled.num_frames == len(rep) and compiled.meta.video_keys == [CAM]
    starts = np.cumsum([0, *LENGTHS])
    for i, r in enumerate(rep.itertuples()):
        item = compiled[i]
        want = source[int(starts[r.source_episode] + r.source_frame)][CAM]
        assert np.array_equal(item[CAM].numpy(), want.numpy()), f"row {i}: not the source frame"
        assert int(item["source_episode_index"]) == r.source_episode
        assert int(item["source_frame_index"]) == r.source_frame
        assert int(item["espada_label"]) == (r.label == "precision")
        assert float(item["timestamp"]) == pytest.approx(r.source_frame / 50, abs=1e-6)


def test_a_delta_timestamp_query_returns_the_previous_kept_source_frame(
    v3: tuple[Path, Path], compiled_v3: Path
) -> None:
    """n_obs_steps = 2 (Diffusion Policy): the camera at the previous compiled frame and this one."""
    ds, _ = v3
    source = _load(ds)
    compiled = _load(compiled_v3, delta_timestamps={CAM: [-1 / 50, 0.0]})
    rep = read_table(compiled_v3 / REPLICAS_FILE, "replicas").to_pandas()
    starts = np.cumsum([0, *LENGTHS])
    for i, r in enumerate(rep.itertuples()):
        item = compiled[i]
        prev = i - 1 if r.replica_frame > 0 else i  # lerobot clamps to the episode's first frame
        for k, row in enumerate((rep.iloc[prev], r)):
            want = source[int(starts[row.source_episode] + row.source_frame)][CAM]
            assert np.array_equal(item[CAM][k].numpy(), want.numpy()), f"row {i}, step {k}"
        assert bool(item[f"{CAM}_is_pad"][0]) == (r.replica_frame == 0)


def test_videos_are_independent_files_and_the_folder_is_self_contained(
    v3: tuple[Path, Path], compiled_v3: Path
) -> None:
    ds, _ = v3
    src = sorted((ds / "videos").rglob("*.mp4"))
    dst = sorted((compiled_v3 / "videos").rglob("*.mp4"))
    assert len(dst) == len(src) == 1
    assert not dst[0].is_symlink() and os.stat(dst[0]).st_ino != os.stat(src[0]).st_ino, "never a hard link"
    assert dst[0].read_bytes() == src[0].read_bytes()
    assert sum(f.stat().st_size for f in dst) <= 1.01 * sum(f.stat().st_size for f in src)
    stats = json.loads((compiled_v3 / "meta" / "stats.json").read_text())
    assert CAM in stats and np.asarray(stats[CAM]["mean"]).shape == (3, 1, 1)
    summary = json.loads((compiled_v3 / COMPILE_JSON).read_text())
    assert summary["cameras"] == [CAM] and summary["video"] == "reference"


def test_writing_into_a_compiled_video_never_changes_the_source(
    v3: tuple[Path, Path], tmp_path: Path
) -> None:
    """The probe's data-loss case: a byte flipped in place, and a truncating rewrite (``ffmpeg -y``)."""
    ds, labels = v3
    out = tmp_path / "c"
    run("compile", out, params_with(compile=CompileParams(chunk_size=10)), dataset=ds, labels=labels)
    (src,) = sorted((ds / "videos").rglob("*.mp4"))
    (dst,) = sorted((out / "videos").rglob("*.mp4"))
    before, mode = src.read_bytes(), src.stat().st_mode
    with open(dst, "r+b") as f:  # root may open any file for writing: the test must not rely on modes
        f.seek(100)
        f.write(bytes([before[100] ^ 0xFF]))
    assert dst.read_bytes() != before
    with open(dst, "wb") as f:
        f.write(b"re-encoded")
    assert src.read_bytes() == before and src.stat().st_mode == mode, "the source's bytes and mode unchanged"


def test_videos_are_copied_where_the_file_system_has_no_reflink(
    v3: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No ``FICLONE`` (ext4, tmpfs, another file system): a plain copy, and still every frame."""
    import errno
    import fcntl

    tried: list[object] = []

    def no_reflink(*args: object) -> None:
        tried.append(args[1])
        raise OSError(errno.EOPNOTSUPP, "Operation not supported")

    monkeypatch.setattr(fcntl, "ioctl", no_reflink)
    ds, labels = v3
    out = tmp_path / "copied"
    run("compile", out, params_with(compile=CompileParams(chunk_size=10)), dataset=ds, labels=labels)
    (src,) = sorted((ds / "videos").rglob("*.mp4"))
    (dst,) = sorted((out / "videos").rglob("*.mp4"))
    assert not dst.is_symlink() and os.stat(dst).st_ino != os.stat(src).st_ino
    assert dst.read_bytes() == src.read_bytes()
    assert tried == [fcntl.FICLONE if hasattr(fcntl, "FICLONE") else 0x40049409], "a reflink was tried first"
    source, compiled = _load(ds), _load(out)
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    starts = np.cumsum([0, *LENGTHS])
    for i in (0, len(rep) // 2, len(rep) - 1):
        r = rep.iloc[i]
        want = source[int(starts[r.source_episode] + r.source_frame)][CAM]
        assert np.array_equal(compiled[i][CAM].numpy(), want.numpy()), f"row {i}"


def test_a_reflink_is_used_where_the_file_system_has_one(tmp_path: Path) -> None:
    """On btrfs/XFS the copy shares extents (``FICLONE``); elsewhere this test says why it cannot run."""
    from tasks.compile.reference import clone_or_copy

    src = tmp_path / "a.bin"
    orig = os.urandom(1 << 16)
    src.write_bytes(orig)
    how = clone_or_copy(src, tmp_path / "b.bin")
    if how != "reflink":
        pytest.skip(f"{tmp_path} has no reflink (FICLONE); the copy fallback is tested above")
    with open(tmp_path / "b.bin", "r+b") as f:
        f.write(b"x")
    assert src.read_bytes() == orig


def test_video_none_drops_the_cameras_and_keeps_the_rest(v3: tuple[Path, Path], tmp_path: Path) -> None:
    ds, labels = v3
    out = tmp_path / "none"
    compile_with(ds, labels, out, CompileParams(chunk_size=10, video="none"))
    compiled = _load(out)
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    assert compiled.meta.video_keys == [] and not (out / "videos").exists()
    assert CAM not in compiled.meta.features and compiled.num_frames == len(rep)
    assert json.loads((out / COMPILE_JSON).read_text())["cameras"] == []
    assert int(compiled[0]["observation.state"][0]) == rep.iloc[0].source_frame


def test_reencode_keeps_the_old_behaviour_and_is_lossy(v3: tuple[Path, Path], tmp_path: Path) -> None:
    ds, labels = v3
    out = tmp_path / "re"
    compile_with(ds, labels, out, CompileParams(chunk_size=10, video="reencode"))
    compiled, source = _load(out), _load(ds)
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    starts = np.cumsum([0, *LENGTHS])
    err = [
        float((compiled[i][CAM] - source[int(starts[r.source_episode] + r.source_frame)][CAM]).abs().mean())
        for i, r in enumerate(rep.itertuples())
    ]
    assert 0 < np.mean(err) < 0.5, "re-encoding changes pixels"
    ts = pq.read_table(next((out / "data").rglob("*.parquet")), columns=["timestamp", "frame_index"])
    np.testing.assert_allclose(ts["timestamp"].to_numpy(), ts["frame_index"].to_numpy() / 50, atol=1e-6)


def compile_with(ds: Path, labels: Path, out: Path, cp: CompileParams, **run_kwargs: Any) -> StageManifest:
    """Compile ``ds`` with ``labels`` into ``out`` under compile parameters ``cp`` (the rest default)."""
    return run("compile", out, params_with(compile=cp), dataset=ds, labels=labels, **run_kwargs)


def camera_warnings(ds: Path, labels: Path, out: Path, cp: CompileParams, episodes: list[int]) -> list[str]:
    """Compile ``episodes`` as :func:`compile_with` does; the :class:`MissingCameraWarning` lines it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compile_with(ds, labels, out, cp, episodes=episodes)
    return [str(w.message) for w in caught if issubclass(w.category, MissingCameraWarning)]


def _plain(t: pa.DataType) -> pa.DataType:
    """``t`` with every list's item field named alike (a Parquet round trip renames them)."""
    return pa.list_(_plain(t.value_type)) if pa.types.is_list(t) else t


def _compile_both_ways(
    ds: Path, labels: Path, out: Path, monkeypatch: pytest.MonkeyPatch, **run_kwargs: Any
) -> tuple[Path, Path]:
    """Compile with the direct writer (the default) and with lerobot's writer plus the step that used to
    append the video columns to meta/episodes afterwards."""
    from tasks.dataset import direct_writer

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        compile_with(ds, labels, out / "direct", CompileParams(), **run_kwargs)
        with monkeypatch.context() as m:
            m.setattr(direct_writer, "lerobot_checked", lambda: False)
            compile_with(ds, labels, out / "lerobot", CompileParams(), **run_kwargs)
    return out / "direct", out / "lerobot"


@pytest.mark.parametrize("source", ["v3", "g1_two"])
def test_reference_compile_equals_lerobots_writer_and_the_old_attach_step(
    source: str, request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every file as lerobot's writer wrote it; meta/episodes equal column by column (the direct writer
    writes the video columns with the rows: one pass, row groups of 10 episodes, no rewrite)."""
    ds, labels = request.getfixturevalue(source)
    kwargs: dict[str, Any] = {"episodes": [1, 2]} if source == "g1_two" else {}
    a, b = _compile_both_ways(ds, labels, tmp_path, monkeypatch, **kwargs)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    episodes = [f for f in files if f.parts[:2] == ("meta", "episodes")]
    assert episodes
    for rel in files:
        if rel in episodes or rel.name == "manifest.json":  # the manifest hashes meta/episodes
            continue
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    for rel in episodes:
        x, y = pq.read_table(a / rel), pq.read_table(b / rel)
        assert x.column_names == y.column_names
        assert any(c.startswith("videos/") for c in x.column_names)
        for name in x.column_names:
            assert _plain(x.schema.field(name).type) == _plain(y.schema.field(name).type), name
            assert repr(x[name].to_pylist()) == repr(y[name].to_pylist()), name
    ma, mb = (json.loads((p / "manifest.json").read_text()) for p in (a, b))
    assert ma["backend"] == mb["backend"] and ma["metrics"] == mb["metrics"]


def test_the_planner_gives_each_compiled_episode_its_columns_of_the_whole_plan(v3: tuple[Path, Path]) -> None:
    """What the direct writer puts in each row as it writes it (:class:`ReferencePlanner`) is what the
    plan of all compiled episodes at once gives, column by column, in the same order."""
    from tasks.compile.reference import ReferencePlanner, plan_reference_videos

    reader = DatasetReader(v3[0])
    sources, lengths = [0, 0, 1, 1, 1], [5, 7, 3, 4, 6]
    planner = ReferencePlanner(reader, [CAM], 1000, candidates=[0, 1])
    rows = [planner.add(s, n) for s, n in zip(sources, lengths, strict=True)]
    whole = plan_reference_videos(reader, [CAM], sources, lengths)
    columns = whole.episode_columns()
    assert f"stats/{CAM}/q50" in columns and f"videos/{CAM}/from_timestamp" in columns
    assert all(list(r) == list(columns) for r in rows)
    assert {k: [r[k] for r in rows] for k in columns} == columns
    streamed = planner.plan(columns=False)
    assert streamed.links == whole.links and streamed.features == whole.features
    assert repr(streamed.stats) == repr(whole.stats)


@pytest.fixture(scope="module")
def g1_two(tmp_path_factory: pytest.TempPathFactory, g1_root: Path) -> tuple[Path, Path]:
    """The G1 subset (v2.1, one MP4 per episode, AV1) and hand labels of episodes 1 and 2 (with video)."""
    root = tmp_path_factory.mktemp("g1v")
    ds = root / "g1"
    for part in ("meta", "data", "videos"):
        shutil.copytree(g1_root / part, ds / part)
    labels = root / "hand.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index").is_in([1, 2])).write_csv(labels)
    return ds, labels


@pytest.mark.slow
def test_v21_source_episodes_with_video_compile_with_their_camera(
    g1_two: tuple[Path, Path], tmp_path: Path
) -> None:
    ds, labels = g1_two
    out = tmp_path / "g1c"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the 8 other episodes have no labels: named in one warning
        run("compile", out, params_with(compile=CompileParams()), episodes=[1, 2], dataset=ds, labels=labels)
    compiled = _load(out)
    assert compiled.meta.video_keys == [G1_CAM]
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    reader = DatasetReader(ds)
    fps = reader.info.fps
    for ep in (1, 2):
        rows = rep[rep.source_episode == ep]
        pick = rows.iloc[:: max(1, len(rows) // 12)]  # a dozen frames per episode, decoded from the source
        want = sample_frames(
            reader.video(ep, G1_CAM), fps, reader.episode(ep).length, pick.source_frame.tolist()
        )
        for r in pick.itertuples():
            got = (compiled[int(r.Index)][G1_CAM].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
            assert np.array_equal(got, want[r.source_frame]), f"source episode {ep}, frame {r.source_frame}"
    assert len(list((out / "videos").rglob("*.mp4"))) == 2


def test_missing_videos_drop_the_camera_or_the_episodes(g1_two: tuple[Path, Path], tmp_path: Path) -> None:
    ds, _ = g1_two
    labels = tmp_path / "all.csv"
    pl.DataFrame(
        [
            {"episode_index": e, "start": 0, "end": m.length, "label": "casual"}
            for e, m in DatasetReader(ds).episodes.items()
        ]
    ).write_csv(labels)
    lines = camera_warnings(ds, labels, tmp_path / "nocam", CompileParams(), [0, 1, 2])
    assert len(lines) == 1 and "left out of the compiled dataset" in lines[0] and "episodes 0" in lines[0]
    assert _load(tmp_path / "nocam").meta.video_keys == []
    keep = CompileParams(missing_video="drop_episodes")
    lines = camera_warnings(ds, labels, tmp_path / "some", keep, [0, 1, 2])
    assert len(lines) == 1 and "those episodes are left out" in lines[0]
    summary = json.loads((tmp_path / "some" / COMPILE_JSON).read_text())
    assert summary["episodes"] == [1, 2] and summary["cameras"] == [G1_CAM]


@pytest.mark.parametrize("damage", ["truncated", "random bytes"])
def test_a_broken_source_video_follows_missing_video(
    g1_two: tuple[Path, Path], tmp_path: Path, damage: str
) -> None:
    """A truncated or random-byte MP4 is never linked with its camera kept; the message names the file."""
    from tasks.dataset.reader import DatasetError

    src, _ = g1_two
    ds = tmp_path / "g1"
    shutil.copytree(src, ds)
    bad = DatasetReader(ds).video(1, G1_CAM).path
    data = bad.read_bytes()
    bad.write_bytes(
        data[: len(data) // 2] if damage == "truncated" else np.random.default_rng(0).bytes(len(data))
    )
    labels = tmp_path / "l.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index").is_in([1, 2])).write_csv(labels)
    name = bad.relative_to(ds).as_posix()
    with pytest.raises(DatasetError, match=f"unreadable.*{name}"):
        run(
            "compile",
            tmp_path / "f",
            params_with(compile=CompileParams(missing_video="fail")),
            episodes=[1, 2],
            dataset=ds,
            labels=labels,
        )
    assert not (tmp_path / "f").exists()
    lines = camera_warnings(ds, labels, tmp_path / "cam", CompileParams(), [1, 2])
    assert len(lines) == 1 and "left out of the compiled dataset" in lines[0] and name in lines[0], lines
    assert _load(tmp_path / "cam").meta.video_keys == []
    assert not list((tmp_path / "cam").rglob("*.mp4"))
    keep = CompileParams(missing_video="drop_episodes")
    lines = camera_warnings(ds, labels, tmp_path / "eps", keep, [1, 2])
    assert len(lines) == 1 and "those episodes are left out" in lines[0] and name in lines[0], lines
    summary = json.loads((tmp_path / "eps" / COMPILE_JSON).read_text())
    assert summary["episodes"] == [2] and summary["cameras"] == [G1_CAM]
    assert len(list((tmp_path / "eps").rglob("*.mp4"))) == 1


@pytest.mark.slow
def test_stock_lerobot_train_runs_an_image_act_on_the_compiled_dataset(
    compiled_v3: Path, tmp_path: Path
) -> None:
    """The training command compile recommends, as printed, with a tiny image ACT for two CPU steps."""
    import shlex

    from flows.lerobot_commands import train_commands

    train = Path(sys.executable).with_name("lerobot-train")
    printed = shlex.split(train_commands(compiled_v3, "pyav")["act"])
    cmd = [str(train), *printed[1:], *TINY_ACT_TRAIN, f"--output_dir={tmp_path / 'train'}"]
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(tmp_path / "home"))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert (
        "step:2" in (proc.stdout + proc.stderr).replace(" ", "")
        or "End of training" in proc.stdout + proc.stderr
    )
