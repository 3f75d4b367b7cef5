"""``benchmarks/compile_startup.py``: the import report it parses, and a tiny run end to end."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.compile_startup import parse_importtime, run

IMPORTTIME = """\
import time: self [us] | cumulative | imported package
import time:      9000 |      90000 | tasks.compile.stage
import time:       120 |        120 |   _io
import time:       466 |    2290790 |     datasets.arrow_dataset
import time:       466 |    2300000 |   datasets
import time:     21000 |    2500000 | flows.cli
noise that is not an import line
"""


def test_importtime_report_names_heavy_packages_and_the_slowest_top_level_imports() -> None:
    report = parse_importtime(IMPORTTIME)
    assert report["heavy_imported"] == ["datasets"]
    # only depth-0 imports (the program's own) are top level: datasets came in under flows.cli
    assert report["slowest_top_level_s"] == {"flows.cli": 2.5, "tasks.compile.stage": 0.09}
    assert parse_importtime("")["heavy_imported"] == []


@pytest.mark.slow
def test_a_tiny_run_reports_medians_imports_and_one_output_hash(tmp_path: Path) -> None:
    result = run(episodes=2, frames=60, runs=2, work=tmp_path / "work")
    assert len(result["compile_runs"]) == 2 and result["compile"]["median_wall_s"] > 0
    assert result["compile"]["median_cpu_s"] > result["cli_startup"]["median_cpu_s"] > 0
    # a compile by reference imports none of these (tests/flows/test_stage_imports.py as well)
    assert not {"torch", "datasets", "polars"} & set(result["imports"]["heavy_imported"])
    assert len(result["output_sha256"]) == 64
