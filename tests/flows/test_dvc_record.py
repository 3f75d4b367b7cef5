"""Recording outputs with DVC: a params.yaml without a section dvc.yaml depends on is a clear reason."""

from __future__ import annotations

from pathlib import Path

import yaml

from flows.dvc import missing_param_sections


def test_missing_param_sections_names_each_stage_and_section(tmp_path: Path) -> None:
    (tmp_path / "dvc.yaml").write_text(
        yaml.safe_dump(
            {
                "stages": {
                    "sample": {"cmd": "x", "params": ["sample"]},
                    "propagate": {"cmd": "x", "params": ["propagate", "gripper"]},
                    "compile": {"cmd": "x", "params": ["compile"]},
                }
            }
        )
    )
    (tmp_path / "params.yaml").write_text("sample:\n  episodes: 2\ncompile: {}\n")
    assert missing_param_sections(tmp_path, ["sample", "propagate", "compile"]) == {
        "propagate": ["propagate", "gripper"]
    }
    (tmp_path / "params.yaml").write_text("sample: {}\npropagate: {}\ngripper: {}\ncompile: {}\n")
    assert missing_param_sections(tmp_path, ["sample", "propagate", "compile"]) == {}
