"""Named matrix variants (``espada evaluate matrix --variants 'NAME=BASE --section.key=value ...'``): the
spec and its errors, the plan and the cache key, the report and publishing, and (slow) the flow end to end
at toy size, with an execution-only variant that re-rolls its base cell's policy instead of training."""

from __future__ import annotations

import csv
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tasks.evaluate.matrix import (
    Cell,
    MatrixSpec,
    Variant,
    cell_cost,
    cell_params,
    key_sections,
    parse_variants,
    plan_cells,
    proxy_cell,
    reused_cell,
)
from tasks.params import Params
from tests.factories import TINY_EVALUATE as TINY
from tests.tasks.test_evaluate_policy_matrix import ROOT, _fake_cell, espada

CONTACT = "contact=espada --compile.contact_factor=1 --compile.contact_distance=0.05"
ENSEMBLE = "ens=espada --evaluate.temporal_ensemble_coeff=0.01"


def spec_of(*variants: str, **kw: object) -> MatrixSpec:
    base: dict[str, object] = {
        "tasks": ("insertion",),
        "seeds": (0,),
        "conditions": ("original",),
        "frontier_task": None,
    }
    return MatrixSpec.model_validate({**base, **kw, "variants": parse_variants(list(variants))})


def test_variant_specs_parse_repeated_or_semicolon_separated() -> None:
    one = parse_variants([f"{CONTACT}; {ENSEMBLE}"])
    assert one == parse_variants([CONTACT, ENSEMBLE])
    contact, ens = one
    assert (contact.name, contact.base) == ("contact", "espada")
    assert contact.overrides == ("--compile.contact_factor=1", "--compile.contact_distance=0.05")
    assert not contact.execution_only and ens.execution_only
    # Execution options mixed with a training option: trained.
    mixed = Variant.parse("m=espada --evaluate.precision_action_steps=5 --compile.contact_factor=1")
    assert not mixed.execution_only
    assert Variant.parse(contact.spec_text()) == contact  # what a recorded command passes back
    quoted = Variant.parse("q=espada '--compile.factors={precision: 1, casual: 3}'")
    assert Variant.parse(quoted.spec_text()) == quoted


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("x=fast", "variant 'x': unknown base 'fast', expected one of original"),
        ("x=espada --compile.nope=1", "variant 'x': invalid parameters compile.nope: Extra inputs"),
        ("x=espada --compile.contact_factor=0", "compile.contact_factor: Input should be greater"),
        ("espada=espada --compile.contact_factor=1", "variant 'espada': the name is a condition's"),
        ("fast-p1c3=espada", "variant 'fast-p1c3': the name is a condition's or a frontier cell's"),
        ("x=espada --propagate.rho=0.1", "overrides compile.* and evaluate.* only"),
        ("x=espada --evaluate.eval_seed=3", "evaluate.eval_seed is set by the matrix"),
        ("x", "expected 'NAME=BASE --section.key=value ...'"),
        ("x/y=espada", "a name is letters, digits"),
    ],
)
def test_bad_variant_specs_fail_in_one_line(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=None) as err:
        parse_variants([text])
    assert message in str(err.value) and "\n" not in str(err.value)


def test_two_variants_of_one_name_are_refused() -> None:
    with pytest.raises(ValueError, match=r"variants \['a'\]: each name once"):
        spec_of("a=espada", "a=uniform2x")


def test_variant_cells_are_planned_with_the_cells_they_need() -> None:
    p = Params()
    spec = spec_of(CONTACT, ENSEMBLE, tasks=("transfer_cube", "insertion"))
    names = [(c.task, c.name) for c in plan_cells(spec, p)]
    assert names == [
        (t, n) for t in ("transfer_cube", "insertion") for n in ("original", "contact", "espada", "ens")
    ]
    ens = Cell("insertion", 0, "espada", None, "ens")
    assert ens.path(Path("m")) == Path("m/insertion/seed0/ens")
    assert reused_cell(ens, spec) == proxy_cell(ens, spec) == Cell("insertion", 0, "espada")
    contact = Cell("insertion", 0, "espada", None, "contact")
    assert reused_cell(contact, spec) is None and proxy_cell(contact, spec) is None
    # Without original in the conditions a variant is paired with the original of the folder it is
    # published to: nothing else is planned. A variant of entropy brings original as its proxy.
    assert [c.name for c in plan_cells(spec_of(CONTACT, conditions=()), p)] == ["contact"]
    ent = spec_of("e2=entropy --evaluate.lr=0.001", conditions=())
    assert proxy_cell(Cell("insertion", 0, "entropy", None, "e2"), ent) == Cell("insertion", 0, "original")
    assert [c.name for c in plan_cells(ent, p)] == ["original", "e2"]
    rerolled = spec_of("e3=entropy --evaluate.precision_action_steps=4", conditions=())
    assert [c.name for c in plan_cells(rerolled, p)] == ["original", "entropy", "e3"]


def test_a_variant_runs_with_its_overrides_and_its_key_covers_them() -> None:
    p = Params()
    spec = spec_of(CONTACT, ENSEMBLE, seeds=(2,), rollouts=7)
    contact = Cell("insertion", 2, "espada", None, "contact")
    cp = cell_params(p, spec, contact)
    assert cp.compile.contact_factor == 1 and cp.compile.contact_distance == 0.05
    # The matrix's own settings still apply (pairing: the same environment seeds as every condition).
    plain = cell_params(p, spec, Cell("insertion", 2, "espada"))
    assert cp.evaluate.eval_seed == plain.evaluate.eval_seed == p.evaluate.eval_seed + 2000
    assert cp.evaluate.rollouts == 7 and plain.compile.contact_factor is None
    ks = key_sections(contact, cp, spec)
    assert ks["cell"]["variant"] == "contact" and ks["compile"]["contact_factor"] == 1
    assert ks["variant"]["overrides"] == list(parse_variants([CONTACT])[0].overrides)
    # The other cells' keys are what they were before variants existed: no "variant" in them.
    assert "variant" not in key_sections(Cell("insertion", 2, "espada"), plain, spec)["cell"]
    assert "variant" not in key_sections(Cell("insertion", 2, "espada"), plain, spec)
    other = spec_of("contact=espada --compile.contact_factor=2", seeds=(2,), rollouts=7)
    assert key_sections(contact, cell_params(p, other, contact), other) != ks
    ens = Cell("insertion", 2, "espada", None, "ens")
    assert cell_params(p, spec, ens).evaluate.temporal_ensemble_coeff == 0.01
    with pytest.raises(ValueError, match="no variant 'gone' in this matrix"):
        cell_params(p, spec, Cell("insertion", 2, "espada", None, "gone"))


def test_an_execution_only_variant_depends_on_its_base_cell() -> None:
    from flows.evaluate_matrix import build_nodes

    spec = spec_of(ENSEMBLE, CONTACT)
    nodes = {n.id: n for n in build_nodes(plan_cells(spec, Params()), spec)}
    assert "insertion/seed0/espada" in nodes["insertion/seed0/ens"].deps
    assert not any(d.endswith("/espada") for d in nodes["insertion/seed0/contact"].deps)
    assert "labels:insertion/seed0" in nodes["insertion/seed0/contact"].deps


def test_old_specs_and_cells_still_load() -> None:
    """A parts.json written before variants (no "variants" key) and a cell.json without a variant."""
    old = {k: v for k, v in MatrixSpec().model_dump(mode="json").items() if k != "variants"}
    assert MatrixSpec.model_validate(old).variants == ()
    d = {"task": "insertion", "seed": 1, "condition": "espada", "factors": None}
    assert Cell.from_dict(d) == Cell("insertion", 1, "espada") and Cell.from_dict(d).as_dict() == d


def test_report_shows_each_variant_as_a_row_paired_against_original(tmp_path: Path) -> None:
    from tasks.evaluate.matrix_report import publish_results, write_report

    p = Params()
    spec = spec_of(CONTACT, ENSEMBLE, conditions=("original", "uniform2x"))
    successes = {"original": 2, "uniform2x": 1, "espada": 1, "contact": 2, "ens": 0}
    for c in plan_cells(spec, p):
        _fake_cell(tmp_path / "run", c, spec, p, successes=successes[c.name])
    doc = write_report(tmp_path / "run", spec, p)
    rows = {s["condition"]: s for s in doc["tasks"]["insertion"]["conditions"]}
    # espada is planned (ens re-rolls its policy), so it has its row too; the variants come last.
    assert list(rows) == ["original", "uniform2x", "espada", "contact", "ens"]
    assert rows["contact"]["vs_original"]["diff"] == 0.0 and rows["ens"]["vs_original"]["diff"] == -1.0
    assert rows["contact"]["vs_original"]["pairs"] == 2 and rows["ens"]["execution_only"] is True
    assert set(doc["tasks"]["insertion"]["variant_targets"]) == {"contact", "ens"}
    assert doc["tasks"]["insertion"]["variant_targets"]["contact"]["success_drop_at_most_5_points"] is True
    md = (tmp_path / "run" / "matrix.md").read_text()
    assert "| contact | 1 | 100.0 [" in md and "| ens | 1 | 0.0 [" in md
    assert "Targets of variant contact (in place of espada): " in md
    assert "`ens=espada --evaluate.temporal_ensemble_coeff=0.01` (re-rolls its base's policy" in md
    assert "--variants 'contact=espada --compile.contact_factor=1 --compile.contact_distance=0.05'" in md
    with (tmp_path / "run" / "cells.csv").open() as fh:
        cells = {r["name"]: r for r in csv.DictReader(fh)}
    assert cells["contact"]["variant"] == parse_variants([CONTACT])[0].spec_text()
    assert cells["original"]["variant"] == ""
    cmd = shlex.split(cells["ens"]["command"])
    assert cmd[cmd.index("--variants") + 1] == ENSEMBLE and cmd[cmd.index("--conditions") + 1] == "original"

    # Published into a folder that already holds a matrix part without variants: beside its cells.
    main = MatrixSpec(tasks=("insertion",), seeds=(0,), conditions=("original", "espada"), frontier_task=None)
    for c in plan_cells(main, p):
        _fake_cell(tmp_path / "main", c, main, p, successes=2)
    dest = tmp_path / "pub"
    publish_results(tmp_path / "main", dest, main, p)
    parts = json.loads((dest / "cells" / "parts.json").read_text())
    for part in parts:  # as a published matrix recorded before variants existed
        part.pop("variants")
    (dest / "cells" / "parts.json").write_text(json.dumps(parts))
    doc = publish_results(tmp_path / "run", dest, spec, p)
    assert (dest / "cells" / "insertion" / "seed0" / "contact" / "rollouts.csv").is_file()
    names = [c["name"] for c in doc["cells"]]
    assert sorted(names) == ["contact", "ens", "espada", "original", "uniform2x"]
    assert {c["state"] for c in doc["cells"]} == {"done"}
    assert len(json.loads((dest / "cells" / "parts.json").read_text())) == 2


def test_publish_script_is_the_cli_publish_in_a_loop(tmp_path: Path) -> None:
    """benchmarks/policy_matrix_publish.py runs ``espada evaluate matrix --report-only --publish`` with the
    run's own options (its variants included): one publish path."""
    p = Params()
    spec = spec_of(CONTACT)
    for c in plan_cells(spec, p):
        _fake_cell(tmp_path / "run", c, spec, p, successes=1)
    (tmp_path / "params.yaml").write_text("{}\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT), PREFECT_HOME=str(tmp_path / ".prefect"), HF_HUB_OFFLINE="1")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "policy_matrix_publish.py"), "--",
         "--out", str(tmp_path / "run"), "--publish", str(tmp_path / "pub"), "--params", str(tmp_path / "params.yaml"),
         "--tasks", "insertion", "--seeds", "0", "--conditions", "original", "--frontier-task", "none",
         "--variants", CONTACT],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "pub" / "summary.json").read_text())
    assert [c["name"] for c in summary["cells"]] == ["original", "contact"]
    assert {c["state"] for c in summary["cells"]} == {"done"}
    parts = json.loads((tmp_path / "pub" / "cells" / "parts.json").read_text())
    assert [v["name"] for v in parts[0]["variants"]] == ["contact"]
    missing = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "policy_matrix_publish.py"), "--", "--out", str(tmp_path / "run")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert missing.returncode == 2 and "--publish DIR" in missing.stderr


def _cli(args: list[str], tmp: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), PREFECT_HOME=str(tmp / ".prefect"), HF_HUB_OFFLINE="1")
    cmd = [str(Path(sys.executable).parent / "espada"), *args]
    return subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=300, check=False)


def test_cli_refuses_a_bad_variant_before_anything_runs(tmp_path: Path) -> None:
    out = tmp_path / "m"
    proc = _cli(
        ["evaluate", "matrix", "--out", str(out), "--variants", "x=espada --compile.nope=1"], tmp_path
    )
    assert proc.returncode == 2
    err = proc.stderr.strip() + proc.stdout.strip()
    assert "variant 'x': invalid parameters compile.nope" in err and len(err.splitlines()) == 1
    assert not out.exists() and not (tmp_path / ".prefect").exists()


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.glob("*/seed*/*/cell.json")}


@pytest.mark.slow
def test_matrix_flow_runs_variants_and_rerolls_without_training(tmp_path: Path) -> None:
    """original, espada, a trained variant (contact frames at factor 1) and an execution-only variant
    (temporal ensembling) on one toy seed: the execution-only cell rolls out espada's very policy on the
    same environment seeds; a second run and each variant's own command (cells.csv) train nothing."""
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"evaluate": TINY}))
    out = tmp_path / "m"
    args = [
        "evaluate", "matrix", "--out", str(out), "--tasks", "insertion", "--seeds", "0",
        "--conditions", "original", "--episodes", "2", "--rollouts", "2", "--frontier-task", "none",
        "--variants", f"{CONTACT};{ENSEMBLE}", "--params", str(params), "--project", str(tmp_path),
    ]  # fmt: skip
    espada(args, tmp_path)
    seed = out / "insertion" / "seed0"
    assert sorted(_mtimes(out)) == sorted(
        f"insertion/seed0/{c}/cell.json" for c in ("original", "espada", "contact", "ens")
    )
    info = {c: json.loads((seed / c / "cell.json").read_text()) for c in ("espada", "contact", "ens")}
    assert info["contact"]["variant_spec"]["overrides"] == [
        "--compile.contact_factor=1",
        "--compile.contact_distance=0.05",
    ]
    assert info["contact"]["compile"]["contact"]["factor"] == 1
    assert info["contact"]["variant"] == "contact" and info["contact"]["name"] == "contact"
    man = json.loads((seed / "contact" / "manifest.json").read_text())
    assert man["params"]["compile"]["contact_factor"] == 1 and man["params"]["variant"]["base"] == "espada"
    ens = info["ens"]
    assert ens["variant_spec"]["execution_only"] and ens["variant_spec"]["reuses_policy_of"] == "espada"
    ens_cost = cell_cost(seed / "ens")
    assert ens_cost is not None and ens_cost["train_seconds"] == 0
    assert ens["train_steps"] == info["espada"]["train_steps"] == 3
    ens_inputs = {i["name"]: i for i in json.loads((seed / "ens" / "manifest.json").read_text())["inputs"]}
    assert ens_inputs["base"]["path"].endswith("insertion/seed0/espada") and "proxy" not in ens_inputs
    assert (seed / "ens" / "policy.pt").read_bytes() == (seed / "espada" / "policy.pt").read_bytes()
    assert (
        ens["chunk_size"] == info["espada"]["chunk_size"]
        and ens["n_action_steps"] == info["espada"]["n_action_steps"]
    )
    seeds = {}
    for c in ("original", "espada", "contact", "ens"):
        with (seed / c / "rollouts.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        seeds[c] = [int(r["env_seed"]) for r in rows]
        assert {r["condition"] for r in rows} == {c}
    assert len({tuple(s) for s in seeds.values()}) == 1  # paired
    md = (out / "matrix.md").read_text()
    assert "| contact | 1 |" in md and "| ens | 1 |" in md

    first = _mtimes(out)
    espada(args, tmp_path)
    assert _mtimes(out) == first  # every cell a cache hit
    with (out / "cells.csv").open() as fh:
        commands = {r["name"]: r["command"] for r in csv.DictReader(fh)}
    for name in ("contact", "ens"):
        cmd = shlex.split(commands[name])[1:]
        cmd = [
            *cmd[: cmd.index("--out")],
            "--out",
            str(out),
            "--params",
            str(params),
            "--project",
            str(tmp_path),
        ]
        espada(cmd, tmp_path)
        assert _mtimes(out) == first, name  # the recorded command is the same cell: not trained again
    # Another value of a variant's override is another cell: retrained, the others kept.
    import shutil

    espada([a.replace("contact_distance=0.05", "contact_distance=0.03") for a in args], tmp_path)
    now = _mtimes(out)
    assert {k for k in now if now[k] != first[k]} == {"insertion/seed0/contact/cell.json"}
    shutil.rmtree(seed / "espada")  # a re-rolled variant needs its base: rebuilt first, then the variant
    espada(args, tmp_path)
    assert (seed / "ens" / "policy.pt").read_bytes() == (seed / "espada" / "policy.pt").read_bytes()


def test_a_parts_command_without_conditions_keeps_its_empty_value() -> None:
    """A variants-only part (``--conditions ''``) records a command whose ``--conditions`` is still empty,
    not swallowing the next option as its value."""
    from tasks.evaluate.matrix_cells import full_command

    words = shlex.split(full_command(spec_of(CONTACT, conditions=())))
    assert words[words.index("--conditions") + 1] == ""
    words = shlex.split(full_command(spec_of(CONTACT)))
    assert words[words.index("--conditions") + 1] == "original"
