"""The evaluation matrix on the stage contract: a cell's key is its code closure, its parameters and its
inputs by content (never a timing); its manifest names those inputs; its timings are in its run record."""

from __future__ import annotations

import ast
import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from flows.evaluate_matrix import cell_inputs
from tasks import code, identity
from tasks.evaluate import matrix
from tasks.evaluate.matrix import (
    CELL_STEP,
    LABELS_STEP,
    RUNS,
    Cell,
    MatrixSpec,
    cell_cost,
    cell_fingerprint,
    cell_params,
    parse_variants,
    step_code_sha256,
    step_inputs,
    write_cell_record,
    write_folder_manifest,
)
from tasks.params import Params

ENSEMBLE = "ens=espada --evaluate.temporal_ensemble_coeff=0.01"
SPEC = MatrixSpec(
    tasks=("transfer_cube",),
    seeds=(0,),
    conditions=("original", "espada", "entropy"),
    frontier_task=None,
    variants=parse_variants([ENSEMBLE]),
)


def _folder(path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_text(text)
    return path


def _cell(root: Path, c: Cell, loss: str = "0.5") -> Path:
    """A published cell folder: its files, its manifest (with inputs) and its run record."""
    d = _folder(
        c.path(root),
        {
            "rollouts.csv": "task,seed,condition,rollout,env_seed,success,length,max_reward\n",
            "train.csv": f"step,loss\n10,{loss}\n",
            "cell.json": json.dumps({"successes": 0, "rollouts": 0, "chunk_size": 8}),
            "policy.pt": f"weights {c.name} {loss}",
        },
    )
    refs = step_inputs(CELL_STEP, cell_inputs(c, SPEC, root), root)
    key = cell_fingerprint(c, cell_params(Params(), SPEC, c), SPEC, refs)
    man = write_folder_manifest(d, CELL_STEP, [d / f for f in matrix.CELL_FILES], {}, key, refs)
    write_cell_record(d, man, {"seconds": 12.5, "seconds_per_step": 0.1}, 0.0, refs)
    return d


@pytest.fixture
def root(tmp_path: Path) -> Path:
    seed = tmp_path / "transfer_cube" / "seed0"
    _folder(seed / "sample", {"data/chunk-000/episode_000000.parquet": "episodes", "meta/info.json": "{}"})
    _folder(seed / "labels" / "propagate", {"frame_labels.parquet": "labels"})
    return tmp_path


def key_of(root: Path, c: Cell) -> str:
    refs = step_inputs(CELL_STEP, cell_inputs(c, SPEC, root), root)
    return cell_fingerprint(c, cell_params(Params(), SPEC, c), SPEC, refs)


def test_a_cell_manifest_names_its_inputs_by_content(root: Path) -> None:
    original = _cell(root, Cell("transfer_cube", 0, "original"))
    espada = _cell(root, Cell("transfer_cube", 0, "espada"))
    entropy = _cell(root, Cell("transfer_cube", 0, "entropy"))
    ens = _cell(root, Cell("transfer_cube", 0, "espada", None, "ens"))

    def inputs(d: Path) -> dict[str, dict[str, str]]:
        return {i["name"]: i for i in json.loads((d / "manifest.json").read_text())["inputs"]}

    assert set(inputs(original)) == {"sample"}
    assert set(inputs(espada)) == {"sample", "labels"}
    assert set(inputs(entropy)) == {"sample", "proxy"}  # original's policy
    assert inputs(entropy)["proxy"]["path"].endswith("seed0/original/policy.pt")
    assert set(inputs(ens)) == {"sample", "labels", "base"}  # an execution-only variant: its base cell
    assert inputs(ens)["base"]["path"].endswith("seed0/espada")
    from tasks.hashing import tree_sha256

    assert inputs(espada)["sample"]["sha256"] == tree_sha256(root / "transfer_cube/seed0/sample")
    man = json.loads((espada / "manifest.json").read_text())
    assert man["stage"] == CELL_STEP.name and man["code"] == step_code_sha256(CELL_STEP)
    assert man["fingerprint"] == key_of(root, Cell("transfer_cube", 0, "espada"))


def test_the_key_follows_the_inputs_content(root: Path) -> None:
    _cell(root, Cell("transfer_cube", 0, "original"))
    entropy = Cell("transfer_cube", 0, "entropy")
    before = key_of(root, entropy)
    (root / "transfer_cube/seed0/original/policy.pt").write_text("other weights")
    assert key_of(root, entropy) != before  # another proxy policy: another entropy cell
    espada = Cell("transfer_cube", 0, "espada")
    before = key_of(root, espada)
    (root / "transfer_cube/seed0/labels/propagate/frame_labels.parquet").write_text("other labels")
    assert key_of(root, espada) != before


def test_a_timing_change_changes_no_key(root: Path) -> None:
    """Timings are in the run record beside the folder, outside the manifest and the folder's hash: a
    cell that ran slower has the same key, its folder the same hash, and what reads it the same key."""
    base = _cell(root, Cell("transfer_cube", 0, "espada"))
    original = _cell(root, Cell("transfer_cube", 0, "original"))
    ens, entropy = Cell("transfer_cube", 0, "espada", None, "ens"), Cell("transfer_cube", 0, "entropy")
    keys = {c: key_of(root, c) for c in (Cell("transfer_cube", 0, "espada"), ens, entropy)}
    sha = json.loads((base / "manifest.json").read_text())["sha256"]
    assert cell_cost(base) == {"seconds": 12.5, "seconds_per_step": 0.1}
    for d in (base, original):  # the same cells again, twice as slow
        man = matrix.read_manifest(d)
        write_cell_record(d, man, {"seconds": 25.0, "seconds_per_step": 0.2}, 1.0, [])
    assert cell_cost(base) == {"seconds": 25.0, "seconds_per_step": 0.2}
    assert {c: key_of(root, c) for c in keys} == keys
    assert matrix.current(base, CELL_STEP.name, keys[Cell("transfer_cube", 0, "espada")]) is not None
    assert json.loads((base / "manifest.json").read_text())["sha256"] == sha
    (base / "train.csv").write_text("step,loss\n10,0.4\n")  # a result that differs is another input
    assert key_of(root, ens) != keys[ens]


def _code_copy(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The project's code in ``tmp``, with the code-version machinery pointed at it."""
    for pkg in ("tasks", "flows"):
        shutil.copytree(code.ROOT / pkg, tmp / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(code, "ROOT", tmp)
    monkeypatch.setattr(identity, "ROOT", tmp, raising=False)
    return tmp


def _cell_code(monkeypatch: pytest.MonkeyPatch) -> str:
    code.closure.cache_clear()
    step = dataclasses.replace(CELL_STEP)  # a fresh declaration: nothing cached
    monkeypatch.setattr(matrix, "CELL_STEP", step)
    return step_code_sha256(step)


def test_an_edit_in_the_cells_closure_changes_its_key_and_an_unrelated_edit_does_not(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = _code_copy(tmp_path / "src", monkeypatch)
    cell = Cell("transfer_cube", 0, "espada")
    try:
        first = _cell_code(monkeypatch)
        key = key_of(root, cell)
        assert "tasks/evaluate/policy_train.py" in {
            f.as_posix() for f in code.closure_files(CELL_STEP.module)
        }
        # the report, its statistics and plots are not a cell's code: editing them retrains nothing
        for unrelated in (
            "tasks/evaluate/matrix_report.py",
            "tasks/evaluate/matrix_plots.py",
            "flows/cli.py",
        ):
            with (src / unrelated).open("a") as fh:
                fh.write("\n# an edit\n")
        assert _cell_code(monkeypatch) == first and key_of(root, cell) == key
        with (src / "tasks/evaluate/policy_train.py").open("a") as fh:  # in the closure: a new cell
            fh.write("\n# an edit\n")
        assert _cell_code(monkeypatch) != first and key_of(root, cell) != key
    finally:
        code.closure.cache_clear()


def _run_stage_calls(module: str) -> set[str]:
    found = set()
    for name in code.closure(module):
        path = code.module_file(name)
        assert path is not None
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and getattr(node.func, "id", getattr(node.func, "attr", None)) == "run_stage"
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                found.add(str(node.args[0].value))
    return found


def test_the_stages_a_step_runs_are_declared() -> None:
    """Every ``run_stage("NAME", ...)`` in the steps' code is in :data:`RUNS` (or is the sample, which
    the flow runs as the contract's own stage), so those stages' code is part of the steps' keys."""
    declared = {s for stages in RUNS.values() for s in stages}
    assert _run_stage_calls(CELL_STEP.module) == declared | {"sample"}
    assert LABELS_STEP.module == CELL_STEP.module
