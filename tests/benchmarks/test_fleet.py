"""``benchmarks/fleet.py`` at a tiny N: the four-camera dataset runs propagate and compile by reference
as ``espada stage`` processes, the output loads in stock ``LeRobotDataset``, and its frames are the
source frames (a check that fails when they are not)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from benchmarks.fleet import CAMERAS, check_frames, run_fleet

pytestmark = pytest.mark.slow


def test_tiny_fleet_compiles_by_reference_to_the_source_frames(tmp_path: Path) -> None:
    result = run_fleet(4, 120, tmp_path)
    assert result["frames_equal_source"] == {"rows_checked": 100, "frames_checked": 400}
    for stage in ("propagate", "compile"):
        figures = result["stages"][stage]
        assert figures["wall_s"] > 0 and figures["cpu_s"] > 0 and figures["peak_rss_mib"] > 50
    compiled = tmp_path / "data" / "06_compile"
    info = json.loads((compiled / "meta" / "info.json").read_text())
    assert sorted(k for k, f in info["features"].items() if f["dtype"] == "video") == sorted(CAMERAS)
    # the videos are shared by reference: one file per camera, not one per episode; each its own file
    # (a reflink or a copy, never a hard link to the source: docs/compile-safety.md)
    videos = sorted((compiled / "videos").rglob("*.mp4"))
    assert len(videos) == len(CAMERAS) and all(v.stat().st_nlink == 1 for v in videos)

    # the check fails when a compiled row's source frame is not the one it shows
    rep = pq.read_table(compiled / "replicas.parquet")
    shifted = pa.compute.add(rep["source_frame"], 1)
    pq.write_table(rep.set_column(rep.schema.get_field_index("source_frame"), "source_frame", shifted),
                   compiled / "replicas.parquet")  # fmt: skip
    with pytest.raises(SystemExit, match="is not source episode"):
        check_frames(tmp_path / "dataset", compiled)
