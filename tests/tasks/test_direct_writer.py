"""The direct v3.0 writer (tasks.dataset.direct_writer) against lerobot's own writer.

The same episodes written both ways must give the same files, byte for byte: the data and
meta/episodes Parquet files (schema, schema metadata, row groups, values), meta/tasks.parquet,
meta/info.json and meta/stats.json. The statistics must equal lerobot's ``compute_episode_stats`` and
its running ``aggregate_stats`` bit for bit. These tests are the guard on the lerobot (and numpy,
pyarrow, datasets) behaviour the direct writer reproduces: an upgrade that changes what lerobot writes
fails here, and ``CHECKED_LEROBOT`` must name the lerobot version they last passed with.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.dataset import direct_writer
from tasks.dataset.direct_stats import StatsFold, episode_stats
from tasks.dataset.direct_writer import CHECKED_LEROBOT
from tasks.dataset.writer import EpisodeWriter

ROOT = Path(__file__).resolve().parents[2]
TASKS = ("pick the cube", "place the cube")


def _features(dim: int) -> dict[str, dict[str, Any]]:
    names = [f"j{i}" for i in range(dim)]
    return {
        "observation.state": {"dtype": "float32", "shape": (dim,), "names": names},
        "action": {"dtype": "float32", "shape": (dim,), "names": names},
        "observation.environment_state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "source_episode_index": {"dtype": "int64", "shape": (1,), "names": None},
        "espada_label": {"dtype": "int64", "shape": (1,), "names": None},
    }


Episode = tuple[str, dict[str, np.ndarray], "np.ndarray | None"]


def _episodes(count: int, dim: int, lengths: tuple[int, int], seed: int = 0) -> list[Episode]:
    """Episodes as compile writes them, with what makes statistics awkward: a one-frame episode,
    constant columns, zeros of both signs, repeated values, source timestamps (not ``frame / fps``)."""
    rng = np.random.default_rng(seed)
    out: list[Episode] = []
    for e in range(count):
        n = 1 if e == 3 else int(rng.integers(*lengths))
        state = rng.normal(size=(n, dim)).astype(np.float32)
        state[:, 0] = 0.5  # constant
        if e % 4 == 1:
            state[:, -1] = -0.0
        action = np.round(rng.normal(size=(n, dim)), 1).astype(np.float32)  # many ties
        action[: n // 2, -1] = 0.0
        env = (1000 + rng.normal(size=(n, 3)) * 1e-3).astype(np.float32)  # edges coarser than a bin
        cols: dict[str, np.ndarray] = {
            "observation.state": state,
            "action": action,
            "observation.environment_state": env,
            "source_episode_index": np.full((n, 1), e // 3, dtype=np.int64),
            "espada_label": rng.integers(0, 2, (n, 1)).astype(np.int64),
        }
        timestamps = np.sort(rng.choice(4 * n, n, replace=False)) / 50 if e % 2 else None
        out.append((TASKS[(e // 5) % 2], cols, timestamps))
    return out


def _write(
    root: Path,
    episodes: list[Episode],
    direct: bool,
    dim: int,
    chunks_size: int | None = None,
    data_files_size_in_mb: int | None = None,
) -> None:
    with EpisodeWriter(
        root,
        "espada/direct",
        50,
        _features(dim),
        robot_type="test",
        direct=direct,
        chunks_size=chunks_size,
        data_files_size_in_mb=data_files_size_in_mb,
    ) as w:
        assert w.direct == direct
        for task, cols, ts in episodes:
            w.write_episode(task, cols, timestamps=ts)


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _assert_same_files(a: Path, b: Path) -> None:
    assert _files(a) == _files(b)
    for rel in _files(a):
        if rel.suffix == ".parquet":  # tables first: a clearer failure than differing bytes
            ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
            assert ta.schema.equals(tb.schema, check_metadata=True), (
                f"{rel}: schema\n{ta.schema}\n{tb.schema}"
            )
            for name in ta.column_names:
                assert repr(ta[name].to_pylist()) == repr(tb[name].to_pylist()), f"{rel}: column {name}"
            fa, fb = pq.ParquetFile(a / rel), pq.ParquetFile(b / rel)
            assert fa.metadata.num_row_groups == fb.metadata.num_row_groups, f"{rel}: row groups"
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), f"{rel} differs"


@pytest.mark.parametrize(
    ("count", "dim", "lengths", "chunks"),
    [
        (23, 4, (2, 80), {}),  # meta/episodes: three row groups (10, 10, 3)
        (40, 32, (300, 400), {"chunks_size": 2, "data_files_size_in_mb": 1}),  # new files and chunks
    ],
    ids=["default", "rotation"],
)
def test_direct_writer_writes_lerobots_files_byte_for_byte(
    tmp_path: Path, count: int, dim: int, lengths: tuple[int, int], chunks: dict[str, int]
) -> None:
    episodes = _episodes(count, dim, lengths)
    _write(tmp_path / "direct", episodes, True, dim, **chunks)
    _write(tmp_path / "lerobot", episodes, False, dim, **chunks)
    _assert_same_files(tmp_path / "direct", tmp_path / "lerobot")
    if chunks:  # the case must really start new data and meta/episodes files in several chunks
        data = _files(tmp_path / "direct" / "data")
        meta = _files(tmp_path / "direct" / "meta" / "episodes")
        assert len(data) > 2 and len({p.parent for p in data}) > 1, data
        assert len(meta) > 1 and len({p.parent for p in meta}) > 1, meta


def test_direct_writer_streaming_rows_in_small_batches_writes_lerobots_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """meta/episodes rows written batch by batch while the data files are still being written (here
    batches of 6 episodes, across new data and meta/episodes files): still lerobot's bytes."""
    monkeypatch.setattr(direct_writer, "STATS_BATCH", 6)
    episodes = _episodes(40, 32, (300, 400))
    chunks = {"chunks_size": 2, "data_files_size_in_mb": 1}
    _write(tmp_path / "direct", episodes, True, 32, **chunks)
    _write(tmp_path / "lerobot", episodes, False, 32, **chunks)
    _assert_same_files(tmp_path / "direct", tmp_path / "lerobot")
    assert len(_files(tmp_path / "direct" / "meta" / "episodes")) > 1


def test_direct_dataset_loads_in_stock_lerobot_like_lerobots_own(tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    episodes = _episodes(12, 4, (2, 60))
    _write(tmp_path / "direct", episodes, True, 4)
    _write(tmp_path / "lerobot", episodes, False, 4)
    a = LeRobotDataset("espada/direct", root=tmp_path / "direct")
    b = LeRobotDataset("espada/lerobot", root=tmp_path / "lerobot")
    assert a.num_episodes == b.num_episodes == 12
    assert a.num_frames == b.num_frames == sum(len(c["action"]) for _, c, _ in episodes)
    for i in range(a.num_frames):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for key, value in x.items():
            if hasattr(value, "shape"):
                assert np.array_equal(np.asarray(value), np.asarray(y[key])), (i, key)
            else:
                assert value == y[key], (i, key)
    starts = np.cumsum([0] + [len(c["action"]) for _, c, _ in episodes])
    for e, (task, cols, ts) in enumerate(episodes):
        item = a[int(starts[e])]
        assert item["task"] == task
        np.testing.assert_array_equal(item["observation.state"].numpy(), cols["observation.state"][0])
        want = 0.0 if ts is None else np.float32(ts[0])
        assert float(item["timestamp"]) == pytest.approx(want, abs=1e-6)
    for key in a.meta.stats:
        for stat in a.meta.stats[key]:
            np.testing.assert_array_equal(a.meta.stats[key][stat], b.meta.stats[key][stat])


def _write_sample(root: Path) -> None:
    """One dataset written by the direct path (the determinism test runs this in fresh interpreters)."""
    _write(root, _episodes(14, 4, (2, 60), seed=3), True, 4)


@pytest.mark.slow
def test_direct_writer_output_is_byte_identical_across_runs_and_hash_seeds(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for seed in ("1", "2"):
        subprocess.run(
            [
                sys.executable,
                "-c",
                "import sys; from pathlib import Path; "
                "from tests.tasks.test_direct_writer import _write_sample; _write_sample(Path(sys.argv[1]))",
                str(tmp_path / f"seed{seed}"),
            ],
            check=True,
            env={**env, "PYTHONHASHSEED": seed},
            cwd=ROOT,
        )
    _write_sample(tmp_path / "here")
    for other in ("seed2", "here"):
        assert _files(tmp_path / "seed1") == _files(tmp_path / other)
        for rel in _files(tmp_path / "seed1"):
            assert (tmp_path / "seed1" / rel).read_bytes() == (tmp_path / other / rel).read_bytes(), rel


# -- statistics, bit for bit -------------------------------------------------------------------------
@st.composite
def columns(draw: st.DrawFn) -> np.ndarray:
    """A numeric column of an episode: random values, ties, constants, zeros of both signs, a large
    offset over a tiny range (edges coarser than a bin), 1-D or 2-D, float32, float64 or int64."""
    n = draw(st.integers(1, 150))
    d = draw(st.integers(1, 4))
    dtype = draw(st.sampled_from(["float32", "float64", "int64"]))
    kind = draw(st.sampled_from(["normal", "ties", "constant", "zeros", "offset", "wide"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "normal":
        x = rng.normal(size=(n, d)) * draw(st.sampled_from([1e-3, 1.0, 1e3]))
    elif kind == "ties":
        x = rng.integers(-2, 3, size=(n, d)).astype(np.float64)
    elif kind == "constant":
        x = np.full((n, d), draw(st.sampled_from([0.0, -0.0, 1.0, -3.5, 1e-12, 7.0])))
    elif kind == "zeros":
        x = rng.choice([0.0, -0.0, 1.0], size=(n, d))
    elif kind == "offset":
        x = 1000 + rng.normal(size=(n, d)) * 1e-3
    else:
        x = rng.normal(size=(n, d)) * 1e30
    if dtype == "int64":
        x = np.clip(np.round(x), -(2**40), 2**40)
    x = x.astype(dtype)
    return x[:, 0].copy() if draw(st.booleans()) and d == 1 else x


def _assert_same_stats(got: dict[str, Any], want: dict[str, Any], where: str) -> None:
    assert list(got) == list(want), where
    for key in want:
        assert list(got[key]) == list(want[key]), (where, key)
        for stat, w in want[key].items():
            g = got[key][stat]
            assert g.dtype == w.dtype and g.shape == w.shape, (where, key, stat, g.dtype, w.dtype)
            assert np.array_equal(g, w, equal_nan=True), (where, key, stat, g, w)
            assert np.array_equal(np.signbit(g), np.signbit(w)), (where, key, stat, "sign of zero")


@settings(max_examples=400, deadline=None)
@given(st.lists(columns(), min_size=1, max_size=4))
def test_episode_stats_equal_lerobots_compute_episode_stats(cols: list[np.ndarray]) -> None:
    import warnings

    from lerobot.datasets.compute_stats import compute_episode_stats

    buffers = [{f"c{i}": c} for i, c in enumerate(cols)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # overflowing squares, in both
        got = episode_stats(buffers)
        for b, g in zip(buffers, got, strict=True):
            want = compute_episode_stats(b, {k: {"dtype": str(v.dtype)} for k, v in b.items()})
            _assert_same_stats(g, want, "episode")


def test_stats_fold_equals_lerobots_running_aggregate(monkeypatch: pytest.MonkeyPatch) -> None:
    import lerobot.datasets.compute_stats as cs

    import tasks.dataset.lerobot_v3 as ours  # lerobot's aggregate_stats, which the fold calls

    aggregate_stats = cs.aggregate_stats
    calls: list[int] = []

    def counted(stats_list: list[dict[str, dict]]) -> dict[str, dict[str, np.ndarray]]:
        calls.append(len(stats_list))
        return ours_aggregate(stats_list)

    ours_aggregate = ours.aggregate_stats
    monkeypatch.setattr(ours, "aggregate_stats", counted)
    for dim in (1, 5):
        calls.clear()
        episodes = [cols for _, cols, _ in _episodes(24, dim, (2, 90), seed=dim)]
        # the first two episodes' action extrema are -0.0 and 0.0, and the last has a NaN: there
        # lerobot's own fold decides (a NaN stays in the running mean: every later fold is lerobot's)
        episodes[0]["action"][:] = -0.0
        episodes[1]["action"][:] = 0.0
        episodes[-1]["observation.environment_state"][0, 0] = np.nan
        stats = episode_stats(episodes)
        fold, want = StatsFold(), None
        for i, s in enumerate(stats):
            fold.add(s)
            want = s if want is None else aggregate_stats([want, s])
            got = fold.result()
            assert got is not None
            _assert_same_stats({k: got[k] for k in want}, want, f"after episode {i}")
        assert len(calls) == 2, "lerobot's fold for the zeros and for the NaN, the vectors otherwise"


# -- the switch ------------------------------------------------------------------------------------
def test_the_installed_lerobot_is_one_the_direct_writer_was_checked_against() -> None:
    import lerobot

    assert lerobot.__version__ in CHECKED_LEROBOT, (
        f"lerobot {lerobot.__version__}: run tests/tasks/test_direct_writer.py with it and add it to "
        "tasks.dataset.direct_writer.CHECKED_LEROBOT once the files are still equal (else compile "
        "writes through lerobot's slower writer)"
    )


def test_another_lerobot_version_falls_back_to_lerobots_writer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(direct_writer, "lerobot_checked", lambda: False)
    with caplog.at_level(logging.WARNING, logger="tasks.dataset.writer"):
        _write(tmp_path / "fallback", _episodes(3, 2, (2, 20)), False, 2)
        w = EpisodeWriter(tmp_path / "asked", "espada/x", 50, _features(2), direct=True)
    assert not w.direct and w.dataset is not None
    assert any("lerobot's own" in r.getMessage() for r in caplog.records)


def test_cameras_and_add_frame_mode_keep_lerobots_writer(tmp_path: Path) -> None:
    camera = {"cam": {"dtype": "video", "shape": (8, 8, 3), "names": ["height", "width", "channels"]}}
    assert not EpisodeWriter(tmp_path / "v", "espada/v", 50, {**_features(2), **camera}, direct=True).direct
    assert not EpisodeWriter(
        tmp_path / "a", "espada/a", 50, _features(2), mode="add_frame", direct=True
    ).direct


def test_extra_episode_columns_come_with_every_episode_under_the_same_names(tmp_path: Path) -> None:
    with EpisodeWriter(tmp_path / "d", "espada/d", 50, _features(2), direct=True) as w:
        for i, (task, cols, ts) in enumerate(_episodes(2, 2, (2, 10))):
            w.write_episode(task, cols, timestamps=ts, episode_columns={"videos/cam/chunk_index": i})
        task, cols, ts = _episodes(1, 2, (2, 10))[0]
        with pytest.raises(ValueError, match=r"episode 2: extra episode columns \['other'\]"):
            w.write_episode(task, cols, timestamps=ts, episode_columns={"other": 0})
    table = pq.read_table(next((tmp_path / "d" / "meta" / "episodes").rglob("*.parquet")))
    assert table.column_names[-1] == "videos/cam/chunk_index"
    assert table["videos/cam/chunk_index"].to_pylist() == [0, 1]


def test_meta_episodes_rows_are_written_batch_by_batch(tmp_path: Path) -> None:
    """The rows (and their statistics) of a batch of episodes leave the writer's memory once the batch's
    statistics are computed: what it holds stays bounded however many episodes are written."""
    n = direct_writer.STATS_BATCH + 3
    w = direct_writer.DirectWriter(tmp_path / "d", "espada/d", 50, _features(2))
    for task, cols, ts in _episodes(n, 2, (2, 5)):
        w.write_episode(task, cols, ts)
    assert len(w._episodes) == len(w._pending) == 3
    assert w._latest_meta is not None and w._latest_meta["episode_index"] == direct_writer.STATS_BATCH - 1
    w.finalize()
    eps = pq.read_table(next((tmp_path / "d" / "meta" / "episodes").rglob("*.parquet")))
    assert eps["episode_index"].to_pylist() == list(range(n))
