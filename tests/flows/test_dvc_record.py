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


def test_the_lock_check_without_dvc_agrees_with_dvc_status(tmp_path: Path) -> None:
    """``lock_records_workspace`` (what a no-op ``espada run`` asks before starting ``dvc status``) says
    yes only when ``dvc status`` is clean, for each thing dvc.lock records: command, params, deps, outs."""
    import json
    import subprocess

    from flows.dvc_record import lock_records_workspace
    from tests.flows.conftest import run_dvc

    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    run_dvc("init", "-q", cwd=tmp_path)
    (tmp_path / "params.yaml").write_text("a:\n  n: 1\n  f: 0.5\nname: x\nother: 3\n")
    (tmp_path / "in.txt").write_text("input\n")
    cmd = "mkdir -p out/sub && cp in.txt out/a.txt && echo ${name} > out/sub/b.txt"
    stage: dict[str, object] = {
        "cmd": cmd,
        "deps": ["in.txt"],
        "params": ["a", "name"],
        "outs": ["out"],
    }
    (tmp_path / "dvc.yaml").write_text(yaml.safe_dump({"stages": {"s": stage}}))
    run_dvc("repro", "-q", cwd=tmp_path)

    def both() -> tuple[bool, bool]:
        clean = json.loads(run_dvc("status", "--json", cwd=tmp_path).stdout or "{}") == {}
        return lock_records_workspace(tmp_path, ["s"]), clean

    assert both() == (True, True)
    assert (tmp_path / ".espada-cache" / "dvc-md5.json").is_file(), "the md5s are memoised"
    edits = [
        (tmp_path / "out" / "sub" / "b.txt", "y\n"),  # an output file
        (tmp_path / "in.txt", "other input\n"),  # a dep
        (tmp_path / "params.yaml", "a:\n  n: 2\n  f: 0.5\nname: x\nother: 3\n"),  # a param it reads
        (tmp_path / "dvc.yaml", yaml.safe_dump({"stages": {"s": {**stage, "cmd": cmd + " "}}})),
    ]
    for path, text in edits:
        before = path.read_text()
        path.write_text(text)
        assert both() == (False, False), path.name
        path.write_text(before)
        assert both() == (True, True), path.name
    (tmp_path / "out" / "extra.txt").write_text("a file dvc.lock does not list\n")
    assert both() == (False, False)
    (tmp_path / "out" / "extra.txt").unlink()
    (tmp_path / "params.yaml").write_text("a:\n  n: 1\n  f: 0.5\nname: x\nother: 4\n")  # a key no stage reads
    assert both() == (True, True)
