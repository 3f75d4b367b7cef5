"""End to end: an edit that changes no stage's code re-runs nothing, for `espada run` and for DVC alike;
an edit of propagate's parameter code re-runs propagate and what reads its output (``tasks/identity.py``).

Each test edits its own copy of project A (code and outputs), never the tree or project A itself."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.flows.conftest import run_cli, run_dvc
from tests.tasks.test_code_hash import add_evaluate_option, change_a_propagate_default, edit, reword_help

pytestmark = pytest.mark.slow


def states(root: Path) -> dict[str, str]:
    record = json.loads(run_cli("run", "--json", cwd=root, timeout=600).stdout)
    return {s["stage"]: s["state"] for s in record["stages"]}


def dvc_changed(root: Path) -> list[str]:
    return sorted(json.loads(run_dvc("status", "--json", cwd=root).stdout or "{}"))


def test_a_new_evaluate_option_and_reworded_help_rerun_nothing(project_a_copy: tuple[Path, dict]) -> None:
    root = project_a_copy[0]
    assert dvc_changed(root) == []
    edit(root / "tasks" / "params" / "evaluate.py", add_evaluate_option)
    edit(root / "tasks" / "stages.py", reword_help)
    run_cli("dvc-yaml", cwd=root)
    assert dvc_changed(root) == [], "dvc sees a stage changed by an evaluate option or help text"
    got = states(root)
    assert got == {**dict.fromkeys(got, "Cached"), "tracks": "Skipped"}, got


def test_a_propagate_default_reruns_propagate_and_what_reads_it(
    project_a_copy: tuple[Path, dict], project_a: tuple[Path, dict]
) -> None:
    root = project_a_copy[0]
    edit(root / "tasks" / "params" / "propagate.py", change_a_propagate_default)
    run_cli("dvc-yaml", cwd=root)
    assert dvc_changed(root) == ["propagate"]
    got = states(root)
    assert {k: got[k] for k in ("sample", "relations", "seed_labels", "propagate")} == {
        "sample": "Cached",
        "relations": "Cached",
        "seed_labels": "Cached",
        "propagate": "Completed",
    }, got

    # compile reads propagate's output: it runs again exactly when what it reads of that output changed
    def labels_sha(project: Path) -> str:
        man = json.loads((project / "data" / "06_compile" / "manifest.json").read_text())
        return next(i["sha256"] for i in man["inputs"] if i["name"] == "labels")

    unchanged = labels_sha(root) == labels_sha(project_a[0])
    assert got["compile"] == ("Cached" if unchanged else "Completed"), got
    assert dvc_changed(root) == [], "espada run left dvc.lock behind the code"
