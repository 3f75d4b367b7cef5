"""A stage's code hash covers the code it runs: help text, docstrings and other stages' parameters do not
count (``tasks/identity.py``). Every edit is made in a copy of the source tree, hashed in a fresh
interpreter that imports the copy."""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from flows.dvc import STAGE_CODE, dvc_yaml, render_stage_code
from tasks import identity
from tasks.params import Params
from tasks.stages import STAGES

ROOT = Path(__file__).resolve().parents[2]

PROBE = (
    "import json, tasks; from tasks.stages import STAGES; "
    "print(json.dumps({'root': tasks.__file__, "
    "'code': {n: s.code_sha256 for n, s in STAGES.items()}, "
    "'interface': {n: s.interface_sha256 for n, s in STAGES.items()}}))"
)


def source_copy(dest: Path) -> Path:
    for pkg in ("tasks", "flows"):
        shutil.copytree(ROOT / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def hashes(src: Path) -> dict[str, dict[str, str]]:
    """Every stage's code and interface hash, computed by an interpreter importing ``src``'s packages."""
    env = dict(os.environ, PYTHONPATH=str(src))
    proc = subprocess.run(
        [sys.executable, "-c", PROBE],
        cwd=src,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(doc["root"]).resolve().is_relative_to(src.resolve()), f"the probe imported {doc['root']}"
    return {"code": doc["code"], "interface": doc["interface"]}


def edit(path: Path, change: Callable[[str, ast.Module], list[tuple[ast.AST, str]]]) -> None:
    """Replace source nodes of ``path``: ``change`` returns (node, new source) pairs."""
    text = path.read_text(encoding="utf-8")
    lines = text.encode().splitlines(keepends=True)
    starts = [0]
    for line in lines:
        starts.append(starts[-1] + len(line))
    data = text.encode()
    edits = sorted(
        (
            (starts[n.lineno - 1] + n.col_offset, starts[n.end_lineno - 1] + n.end_col_offset, new)  # type: ignore[attr-defined]
            for n, new in change(text, ast.parse(text))
        ),
        reverse=True,
    )
    assert edits, f"{path}: nothing to edit"
    for a, b, new in edits:
        data = data[:a] + new.encode() + data[b:]
    path.write_text(data.decode(), encoding="utf-8")
    ast.parse(path.read_text(encoding="utf-8"))  # still Python


def cls(tree: ast.Module, name: str) -> ast.ClassDef:
    return next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == name)


def add_evaluate_option(text: str, tree: ast.Module) -> list[tuple[ast.AST, str]]:
    last = cls(tree, "EvaluateParams").body[-1]
    src = ast.get_source_segment(text, last) or ""
    return [(last, src + '\n    new_option: int = Field(3, ge=1)\n    """An option only evaluate reads."""')]


def reword_docstrings(text: str, tree: ast.Module) -> list[tuple[ast.AST, str]]:
    """Every class docstring and attribute docstring of a ``tasks/params/`` module, reworded."""
    out: list[tuple[ast.AST, str]] = []
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            for stmt in node.body:
                if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant):
                    out.append((stmt.value, repr(f"Reworded: {stmt.value.value!s}")))
    return out


def reword_help(text: str, tree: ast.Module) -> list[tuple[ast.AST, str]]:
    """Every ``help`` of ``tasks/stages.py``'s declarations (``Stage``'s 4th, ``Input``'s 3rd argument)."""
    out: list[tuple[ast.AST, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            pos = {"Stage": 3, "Input": 2}.get(node.func.id)
            if pos is not None and len(node.args) > pos:
                arg = node.args[pos]
                if isinstance(arg, ast.Constant):
                    out.append((arg, repr(f"Reworded: {arg.value!s}")))
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "DATASET" for t in node.targets
        ):
            out.append((node.value, repr("A reworded dataset help.")))
    return out


def add_a_description(text: str, tree: ast.Module) -> list[tuple[ast.AST, str]]:
    """``Field(12, ge=0)`` -> ``Field(12, ge=0, description="...")`` on every Field of PropagateParams."""
    out: list[tuple[ast.AST, str]] = []
    for stmt in cls(tree, "PropagateParams").body:
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.value, ast.Call):
            src = ast.get_source_segment(text, stmt.value) or ""
            out.append((stmt.value, src[:-1] + ', description="Text for people.")'))
    return out


def change_a_propagate_default(text: str, tree: ast.Module) -> list[tuple[ast.AST, str]]:
    """The first ``Field(<int>, ...)`` default of PropagateParams, plus one."""
    for stmt in cls(tree, "PropagateParams").body:
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.value, ast.Call) and stmt.value.args:
            arg = stmt.value.args[0]
            if isinstance(arg, ast.Constant) and type(arg.value) is int:
                return [(arg, str(arg.value + 1))]
    raise AssertionError("PropagateParams has no Field(<int>, ...) default to change")


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, str]]:
    return hashes(source_copy(tmp_path_factory.mktemp("base") / "src"))


def test_the_copy_hashes_like_the_tree(base: dict[str, dict[str, str]]) -> None:
    assert base["code"] == {n: s.code_sha256 for n, s in STAGES.items()}


@pytest.mark.parametrize(
    ("module", "change"),
    [
        ("tasks/params/evaluate.py", add_evaluate_option),
        ("tasks/params/*.py", reword_docstrings),
        ("tasks/params/propagate.py", add_a_description),
        ("tasks/stages.py", reword_help),
    ],
    ids=["evaluate-option", "params-docstrings", "field-descriptions", "stage-help"],
)
def test_edits_no_stage_runs_change_no_stage_hash(
    tmp_path: Path, base: dict[str, dict[str, str]], module: str, change: Callable
) -> None:
    src = source_copy(tmp_path / "src")
    edited = 0
    for path in sorted(src.glob(module)):  # a glob: every module of tasks/params/ with something to edit
        before = path.read_text()
        if change(before, ast.parse(before)):
            edit(path, change)
            assert path.read_text() != before
            edited += 1
    assert edited >= (len(list(src.glob(module))) + 1) // 2, f"{module}: most files had nothing to edit"
    assert hashes(src) == base


def test_a_propagate_default_changes_only_propagate(tmp_path: Path, base: dict[str, dict[str, str]]) -> None:
    src = source_copy(tmp_path / "src")
    edit(src / "tasks" / "params" / "propagate.py", change_a_propagate_default)
    after = hashes(src)
    changed = sorted(n for n in base["code"] if after["code"][n] != base["code"][n])
    assert changed == ["propagate"]
    assert sorted(n for n in base["interface"] if after["interface"][n] != base["interface"][n]) == [
        "propagate"
    ]


def test_a_stage_module_edit_changes_its_files_not_its_interface(
    tmp_path: Path, base: dict[str, dict[str, str]]
) -> None:
    src = source_copy(tmp_path / "src")
    with open(src / "tasks" / "propagate" / "dtw.py", "a") as f:
        f.write("\nBAND_NOTE = 1\n")
    after = hashes(src)
    assert after["interface"] == base["interface"]
    assert sorted(n for n in base["code"] if after["code"][n] != base["code"][n]) == ["propagate"]


def test_the_contract_version_changes_every_stage(monkeypatch: pytest.MonkeyPatch) -> None:
    before = {n: identity.interface_sha256(s) for n, s in STAGES.items()}
    monkeypatch.setattr(identity, "CONTRACT_VERSION", identity.CONTRACT_VERSION + 1)
    after = {n: identity.interface_sha256(s) for n, s in STAGES.items()}
    assert all(before[n] != after[n] for n in STAGES)


def test_a_section_module_is_shared_not_hashed_whole() -> None:
    """Every module of ``tasks/params/`` counts only in part (its sliced definitions), never whole."""
    shared = {p.as_posix() for p in identity.SHARED_FILES}
    assert {"tasks/params/propagate.py", "tasks/params/evaluate.py", "tasks/params/__init__.py"} <= shared
    for stage in STAGES.values():
        assert not {f.as_posix() for f in stage.code_files} & shared, stage.name


def test_an_import_from_a_params_module_counts_like_one_from_the_package(
    tmp_path: Path, base: dict[str, dict[str, str]]
) -> None:
    """``from tasks.params.evaluate import X`` in propagate's code brings X into propagate's interface
    (and only propagate's), as ``from tasks.params import X`` would."""
    src = source_copy(tmp_path / "src")
    with open(src / "tasks" / "propagate" / "stage.py", "a") as f:
        f.write("\n\ndef _evaluate_defaults() -> object:\n")
        f.write("    from tasks.params.evaluate import EvaluateParams\n\n    return EvaluateParams()\n")
    after = hashes(src)
    assert sorted(n for n in base["interface"] if after["interface"][n] != base["interface"][n]) == [
        "propagate"
    ]
    names = identity.imported_names(["tasks.propagate.stage"], "tasks.params")
    assert names is not None and "PropagateParams" in names


def test_a_stage_reads_its_own_sections_and_imports_of_params() -> None:
    code = identity.interface(STAGES["relations"])["params"]["code"]
    assert {"RelationsParams", "Distortion", "parse_distortion", "Params"} <= set(code)
    assert "EvaluateParams" not in code and "PropagateParams" not in code
    assert "evaluate" not in code["Params"] and "relations: RelationsParams" in code["Params"]
    assert "Reworded" not in json.dumps(identity.interface(STAGES["propagate"]))
    assert "help" not in identity.interface(STAGES["compile"])["declaration"]


def test_dvc_depends_on_the_stage_code_file_not_the_shared_modules() -> None:
    stages = dvc_yaml(Params())["stages"]
    assert set(STAGES) & set(stages), "no pipeline stage in dvc.yaml"
    for name, stage in stages.items():
        assert not {p.as_posix() for p in identity.SHARED_FILES} & set(stage.get("deps", [])), name
        if name in STAGES:  # the project's own steps (the dataset's identity, the metrics) run no stage code
            assert {STAGE_CODE: [name]} in stage["params"]
    committed = (ROOT / STAGE_CODE).read_text()
    assert committed == render_stage_code(), f"{STAGE_CODE} is stale: run `espada dvc-yaml`"
    assert yaml.safe_load(committed) == {n: s.interface_sha256 for n, s in STAGES.items()}
