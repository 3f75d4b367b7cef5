"""``benchmarks/execution_options.py``: a finished matrix cell's policy rolled out again with execution
options, paired with the cell's own rollouts; with no option it reproduces them exactly."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml

from benchmarks.execution_options import main, parse_option
from tasks.errors import InputError, MissingInputError
from tests.factories import TINY_EVALUATE as TINY
from tests.tasks.test_evaluate_policy_matrix import espada


def test_options_are_evaluate_execution_keys_only() -> None:
    assert parse_option("ens=--evaluate.temporal_ensemble_coeff=0.01") == (
        "ens",
        {"temporal_ensemble_coeff": 0.01},
    )
    assert parse_option("r=--evaluate.precision_action_steps=4 --evaluate.temporal_ensemble_coeff=null") == (
        "r",
        {"precision_action_steps": 4, "temporal_ensemble_coeff": None},
    )
    for bad in ("ens", "x=--compile.contact_factor=1", "x=--evaluate.lr=0.1", "x=--evaluate.steps"):
        with pytest.raises(InputError, match="--option"):
            parse_option(bad)


def test_a_missing_cell_is_named(tmp_path: Path) -> None:
    with pytest.raises(MissingInputError, match="seed0/espada/cell.json"):
        main([str(tmp_path), "--task", "insertion", "--seeds", "0", "--cell", "espada",
              "--option", "e=--evaluate.temporal_ensemble_coeff=0.01", "--out", str(tmp_path / "o")])  # fmt: skip


@pytest.mark.slow
def test_a_trained_cell_is_rerolled_on_its_own_seeds(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"evaluate": {**TINY, "rollouts": 3}}))
    out = tmp_path / "m"
    espada(
        ["evaluate", "matrix", "--out", str(out), "--tasks", "insertion", "--seeds", "0", "--conditions",
         "espada", "--episodes", "2", "--rollouts", "3", "--frontier-task", "none", "--params", str(params),
         "--project", str(tmp_path)],
        tmp_path,
    )  # fmt: skip
    res = tmp_path / "res"
    assert main([str(out), "--task", "insertion", "--seeds", "0", "--cell", "espada", "--check",
                 "--option", "ens=--evaluate.temporal_ensemble_coeff=0.01",
                 "--option", "replan=--evaluate.precision_action_steps=2", "--out", str(res)]) == 0  # fmt: skip
    doc = json.loads((res / "summary.json").read_text())
    assert doc["reproduced"] == {"0": True}
    with (res / "rollouts.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    with (out / "insertion" / "seed0" / "espada" / "rollouts.csv").open() as fh:
        seeds = [r["env_seed"] for r in csv.DictReader(fh)]
    for name in ("espada", "ens", "replan"):
        assert [r["env_seed"] for r in rows if r["condition"] == name] == seeds
    by = {s["condition"]: s for s in doc["summary"]}
    assert by["ens"]["vs_cell"]["pairs"] == 3 and by["espada"]["rollouts"] == 3
    assert "as trained" in (res / "results.md").read_text()
