"""One declaration per stage: its code hash, dvc.yaml, the CLI and the modules it really runs agree."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

import tasks.code as code_mod
from flows.cli import app
from flows.dvc import STAGE_CODE, dvc_yaml
from tasks.code import closure_files, files_sha256
from tasks.params import Params, load_params
from tasks.stages import STAGES
from tests.factories import make_v3_dataset

ROOT = Path(__file__).resolve().parents[2]


def test_dvc_yaml_is_generated_from_the_declarations() -> None:
    doc = dvc_yaml(load_params(ROOT / "params.yaml"))
    assert list(doc["stages"])[-1] == "metrics", "the metrics stage (DVC metrics and plots) comes last"
    assert doc["stages"]["metrics"]["metrics"] == ["data/metrics.json"]
    for name, stage in doc["stages"].items():
        if name == "metrics":
            continue
        spec = STAGES[name]
        code = [p.as_posix() for p in spec.code_files]
        assert stage["deps"][: len(code)] == code, (
            f"{name}: dvc.yaml code deps differ from the import closure"
        )
        assert stage["params"] == [*spec.params, {STAGE_CODE: [name]}]
        assert stage["outs"] == [f"data/{spec.folder}"]
        assert stage["cmd"].startswith(f"espada stage {name} ")
    committed = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    assert committed == doc, "dvc.yaml is stale: run `espada dvc-yaml`"


def test_dataset_deps_are_the_parts_a_stage_reads() -> None:
    stages = dvc_yaml(Params())["stages"]
    assert "data/01_sample/data" in stages["propagate"]["deps"]
    assert "data/01_sample/meta" in stages["propagate"]["deps"]
    assert not any(d.startswith("data/01_sample/sim") for d in stages["propagate"]["deps"])
    assert "data/01_sample/sim/oracle.parquet" in stages["relations"]["deps"]


def test_cli_commands_come_from_the_declarations() -> None:
    runner = CliRunner()
    for name, spec in STAGES.items():
        res = runner.invoke(app, ["stage", name, "--help"], terminal_width=200)
        assert res.exit_code == 0, res.output
        for inp in spec.inputs:
            assert inp.option in res.output, f"espada stage {name}: no {inp.option} option"
        assert ("--episodes" in res.output) == spec.subset
        flow = runner.invoke(app, ["flow", name, "--help"], terminal_width=200)
        assert flow.exit_code == 0, flow.output
        for inp in spec.inputs:
            assert inp.option in flow.output, f"espada flow {name}: no {inp.option} option"
        assert ("--episodes" in flow.output) == spec.subset and "--shards" in flow.output


def test_espada_flow_hands_the_declared_inputs_to_the_stage_flow(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import flows.commands as commands

    calls: list[dict] = []
    monkeypatch.setattr(commands, "run_flow", lambda *a, **kw: calls.append({"args": a, **kw}))
    seed = tmp_path / "seed"
    args = ["flow", "propagate", "--dataset", "ds", "--seed-labels", str(seed), "--out", str(tmp_path / "p")]
    res = CliRunner().invoke(app, [*args, "--shards", "3", "--episodes", "0-2", "--propagate.rho=0.1"])
    assert res.exit_code == 0, res.output
    (call,) = calls
    assert call["args"][:2] == ("propagate", {"dataset": "ds", "seed_labels": seed, "relations": None})
    assert call["shards"] == 3 and call["episodes"] == "0-2" and call["overrides"] == ["--propagate.rho=0.1"]
    res = CliRunner().invoke(app, [*args, "--labels", str(seed)])
    assert res.exit_code == 2 and "--labels" in res.output, "an input propagate does not declare is refused"


def test_the_code_hash_follows_every_module_a_stage_imports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Edit a copy of the source: a module in a stage's closure changes its hash, one outside does not."""
    copy = tmp_path / "src"
    for pkg in ("tasks", "flows"):
        shutil.copytree(ROOT / pkg, copy / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(code_mod, "ROOT", copy)
    code_mod.closure.cache_clear()
    try:
        compile_files = closure_files("tasks.compile.stage", "tasks.contract")
        before = files_sha256(compile_files)
        assert Path("tasks/video.py") in compile_files and Path("tasks/dataset/writer.py") in compile_files
        assert Path("tasks/propagate/dtw.py") not in compile_files
        (copy / "tasks" / "propagate" / "dtw.py").write_text("# an unrelated edit\n", encoding="utf-8")
        assert files_sha256(compile_files) == before
        with open(copy / "tasks" / "video.py", "a") as f:
            f.write("\n# an edit in a module compile imports\n")
        assert files_sha256(compile_files) != before
    finally:
        code_mod.closure.cache_clear()


PROBE = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    from tasks.contract import run_stage
    from tasks.execution import execution
    from tasks.params import Params, CompileParams
    stage, out, inputs = sys.argv[1], Path(sys.argv[2]), json.loads(sys.argv[3])
    params = Params(compile=CompileParams(chunk_size=20))
    with execution(workers=1):
        run_stage(stage, {k: Path(v) for k, v in inputs.items()}, params, out)
    mods = sorted(m for m in sys.modules if m.split(".")[0] in ("tasks", "flows"))
    print(json.dumps(mods))
    """
)


def _imported(stage: str, out: Path, inputs: dict[str, Path]) -> set[str]:
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, stage, str(out), json.dumps({k: str(v) for k, v in inputs.items()})],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return set(json.loads(proc.stdout.strip().splitlines()[-1]))


@pytest.mark.slow
def test_a_running_stage_imports_only_modules_in_its_code_hash(tmp_path: Path) -> None:
    """Run stages in fresh interpreters; every project module they load is part of their declared code."""
    ds = make_v3_dataset(tmp_path / "raw", lengths=[40, 50], dim=4)
    runs = [
        ("seed_labels", tmp_path / "seed", {"dataset": ds}),
        ("propagate", tmp_path / "prop", {"dataset": ds, "seed_labels": tmp_path / "seed"}),
        ("compile", tmp_path / "compiled", {"dataset": ds, "labels": tmp_path / "prop"}),
    ]
    for stage, out, inputs in runs:
        loaded = _imported(stage, out, inputs)
        declared = set(code_mod.closure(STAGES[stage].module)) | set(code_mod.closure("tasks.contract"))
        merge = STAGES[stage].merge
        if merge:
            declared |= set(code_mod.closure(merge.split(":")[0]))
        assert loaded <= declared, (
            f"{stage} ran modules missing from its code hash: {sorted(loaded - declared)}"
        )
        assert not any(m.startswith("flows") for m in loaded)
