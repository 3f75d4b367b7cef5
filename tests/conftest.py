from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
G1 = ROOT / "tests" / "data" / "g1_pick_bottle"
"""Episodes 0-9 of the real G1 dataset (videos of 1 and 2 only), shipped in the repository."""


@pytest.fixture(scope="session")
def g1_root() -> Path:
    """The real G1 subset (read-only); copy it before any step that writes beside its input."""
    assert (G1 / "meta" / "info.json").is_file(), f"{G1}: the G1 test subset is missing from the checkout"
    return G1


@pytest.fixture
def g1_copy(tmp_path: Path, g1_root: Path) -> Path:
    """A writable copy of the G1 dataset's metadata and data (videos left out)."""
    dst = tmp_path / "g1"
    shutil.copytree(g1_root / "meta", dst / "meta")
    shutil.copytree(g1_root / "data", dst / "data")
    return dst
