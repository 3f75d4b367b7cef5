from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
G1 = SHARED / "datasets" / "g1_pick_bottle"


@pytest.fixture(scope="session")
def g1_root() -> Path:
    """The real G1 dataset (read-only); copy it before any step that writes beside its input."""
    if not (G1 / "meta" / "info.json").is_file():
        pytest.fail(f"{G1}: the shared G1 dataset is required by the test suite and is missing")
    return G1


@pytest.fixture
def g1_copy(tmp_path: Path, g1_root: Path) -> Path:
    """A writable copy of the G1 dataset's metadata and data (videos left out)."""
    dst = tmp_path / "g1"
    shutil.copytree(g1_root / "meta", dst / "meta")
    shutil.copytree(g1_root / "data", dst / "data")
    return dst
