from __future__ import annotations

import os
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq
import pytest

from tasks.schemas import SchemaError, TableWriter, read_frame, read_table, write_table


def _segments(**over: object) -> dict[str, list[object]]:
    d: dict[str, list[object]] = {
        "episode_index": [0, 0],
        "start": [0, 10],
        "end": [10, 30],
        "label": ["casual", "precision"],
        "source": ["truth", "truth"],
    }
    d.update(over)  # type: ignore[arg-type]
    return d


def test_roundtrip_fills_nullable_provenance(tmp_path: Path) -> None:
    path = tmp_path / "segments.parquet"
    write_table(_segments(), path, "segments")
    df = read_frame(path, "segments")
    assert df["end"].to_list() == [10, 30]
    assert df["dtw_cost"].null_count() == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary file left behind"


def test_write_rejects_bad_label_and_names_file(tmp_path: Path) -> None:
    with pytest.raises(SchemaError, match=r"segments\.parquet: column 'label' has value\(s\) \['fast'\]"):
        write_table(_segments(label=["casual", "fast"]), tmp_path / "segments.parquet", "segments")
    assert not (tmp_path / "segments.parquet").exists()


def test_write_rejects_missing_and_extra_columns(tmp_path: Path) -> None:
    d = _segments()
    del d["start"]
    with pytest.raises(SchemaError, match="missing required column 'start'"):
        write_table(d, tmp_path / "s.parquet", "segments")
    with pytest.raises(SchemaError, match=r"unexpected column\(s\) \['colour'\]"):
        write_table(_segments(colour=["r", "g"]), tmp_path / "s.parquet", "segments")


def test_write_rejects_nulls_in_required_column(tmp_path: Path) -> None:
    with pytest.raises(SchemaError, match="column 'start' has 1 null"):
        write_table(_segments(start=[0, None]), tmp_path / "s.parquet", "segments")


def test_read_names_file_and_column(tmp_path: Path) -> None:
    path = tmp_path / "bad.parquet"
    pl.DataFrame(
        {"episode_index": [0], "start": ["zero"], "end": [1], "label": ["casual"], "source": ["x"]}
    ).write_parquet(path)
    with pytest.raises(
        SchemaError, match=r"bad\.parquet: column 'start' has type (string|large_string), expected int64"
    ):
        read_table(path, "segments")
    with pytest.raises(FileNotFoundError, match=r"nothing\.parquet: expected a segments table"):
        read_table(tmp_path / "nothing.parquet", "segments")


def test_streamed_writer_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "labels.parquet"
    with pytest.raises(RuntimeError), TableWriter(path, "frame_labels") as w:
        w.write({"episode_index": [0], "frame_index": [0], "label": ["casual"], "forced": [False]})
        raise RuntimeError("killed mid-stage")
    assert not path.exists() and os.listdir(tmp_path) == []
    with TableWriter(path, "frame_labels") as w:
        for ep in range(3):
            w.write(
                {
                    "episode_index": [ep] * 2,
                    "frame_index": [0, 1],
                    "label": ["casual"] * 2,
                    "forced": [False] * 2,
                }
            )
    assert pq.ParquetFile(path).num_row_groups == 3 and w.rows == 6
