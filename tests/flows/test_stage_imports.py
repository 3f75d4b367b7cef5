"""A stage process that needs no torch imports none (issue 28, small fixed costs).

Each stage runs as ``espada stage NAME`` under ``python -X importtime``, which lists every module the
process imports; torch alone costs seconds of a process that does a fraction of a second of work.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.flows.conftest import ESPADA, project_env

HEAVY = {"torch", "torchvision", "transformers"}
REFERENCE_COMPILE_HEAVY = HEAVY | {"datasets", "huggingface_hub", "polars"}
"""What a compile by reference does without as well: Hugging Face ``datasets`` (and ``huggingface_hub``,
which it imports) cost a second of its start for one Arrow schema; polars is for frames it never makes."""


def imported_packages(stderr: str) -> set[str]:
    """Top-level packages a ``-X importtime`` process imported."""
    return {
        line.split("|")[-1].strip().split(".")[0]
        for line in stderr.splitlines()
        if line.startswith("import time:") and "|" in line
    }


def run_stage_process(stage: str, *args: str, cwd: Path) -> set[str]:
    """``espada stage STAGE ARGS`` under ``-X importtime``; the top-level packages it imported."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", ESPADA, "stage", stage, *args],
        cwd=cwd,
        env=project_env(cwd),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return imported_packages(proc.stderr)


@pytest.mark.slow
def test_seed_labels_propagate_and_reference_compile_processes_import_no_torch(
    tmp_path: Path, g1_root: Path
) -> None:
    seed = tmp_path / "seed"
    imported = run_stage_process("seed_labels", "--dataset", str(g1_root), "--out", str(seed), cwd=tmp_path)
    assert "tasks" in imported and not HEAVY & imported, sorted(HEAVY & imported)
    prop = tmp_path / "prop"
    imported = run_stage_process(
        "propagate",
        "--dataset",
        str(g1_root),
        "--seed-labels",
        str(seed),
        "--episodes",
        "0-2",
        "--out",
        str(prop),
        cwd=tmp_path,
    )
    assert (prop / "frame_labels.parquet").is_file()
    assert "tasks" in imported and not HEAVY & imported, sorted(HEAVY & imported)
    # compile by reference, writing the whole LeRobot dataset (the direct writer: no LeRobotDataset)
    (tmp_path / "params.yaml").write_text("compile:\n  video: reference\n")
    out = tmp_path / "compiled"
    imported = run_stage_process(
        "compile",
        "--dataset",
        str(g1_root),
        "--labels",
        str(prop),
        "--params",
        str(tmp_path / "params.yaml"),
        "--out",
        str(out),
        cwd=tmp_path,
    )
    assert (out / "meta" / "info.json").is_file() and (out / "data").is_dir()
    unexpected = REFERENCE_COMPILE_HEAVY & imported
    assert "tasks" in imported and not unexpected, sorted(unexpected)
