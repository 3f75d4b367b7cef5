"""``benchmarks/execution_options.py``: a finished matrix cell's policy rolled out again with execution
options, paired with the cell's own rollouts; with no option it reproduces them exactly."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from benchmarks import execution_options as eo
from benchmarks.execution_options import CHECK, check_reproduced, main, parse_option, summarise
from tasks.errors import InputError, MissingInputError
from tasks.schemas import write_table
from tests.factories import TINY_EVALUATE as TINY
from tests.factories import frame_labels, make_v3_dataset


def test_options_are_evaluate_execution_keys_only() -> None:
    assert parse_option("ens=--evaluate.temporal_ensemble_coeff=0.01") == (
        "ens",
        {"temporal_ensemble_coeff": 0.01},
    )
    assert parse_option("r=--evaluate.precision_action_steps=4 --evaluate.temporal_ensemble_coeff=null") == (
        "r",
        {"precision_action_steps": 4, "temporal_ensemble_coeff": None},
    )
    bad = ("ens", "x=--compile.contact_factor=1", "x=--evaluate.lr=0.1", "x=--evaluate.steps", f"{CHECK}=--evaluate.precision_action_steps=2")  # fmt: skip
    for text in bad:
        with pytest.raises(InputError, match="--option"):
            parse_option(text)


def test_a_missing_cell_is_named(tmp_path: Path) -> None:
    with pytest.raises(MissingInputError, match=r"seed0/espada/cell\.json"):
        main([str(tmp_path), "--task", "insertion", "--seeds", "0", "--cell", "espada",
              "--option", "e=--evaluate.temporal_ensemble_coeff=0.01", "--out", str(tmp_path / "o")])  # fmt: skip


def _row(seed: int, cond: str, i: int, ok: bool, length: int) -> dict[str, Any]:
    return {"task": "insertion", "seed": seed, "condition": cond, "rollout": i, "env_seed": 100 + i,
            "success": ok, "length": length, "max_reward": 4 if ok else 3, "seconds": 0.5, "policy_seconds": 0.1}  # fmt: skip


def test_the_summary_pairs_each_option_with_the_cell_on_its_env_seeds() -> None:
    cell = [(True, 200), (True, 300), (False, 600), (False, 600)]
    opt = [(True, 180), (False, 600), (True, 250), (True, 400)]  # loses pair 1, wins pairs 2 and 3
    # the cell's rows as read back from its rollouts.csv (strings), the re-rolls' as rolled out
    rows = [{k: str(v) for k, v in _row(0, "c", i, ok, n).items()} for i, (ok, n) in enumerate(cell)]
    rows += [_row(0, CHECK, i, ok, n) for i, (ok, n) in enumerate(cell)]
    rows += [{k: str(v) for k, v in _row(0, "original", i, True, 400).items()} for i in range(4)]
    rows += [_row(0, "o", i, ok, n) for i, (ok, n) in enumerate(opt)]
    by = {s["condition"]: s for s in summarise(rows, "insertion", "c", ["o"])}
    assert [by["c"]["successes"], by["o"]["successes"]] == [2, 3]
    assert by["c"]["mean_success_length"] == 250 and by["o"]["mean_success_length"] == pytest.approx(830 / 3)
    d = by["o"]["vs_cell"]
    assert (d["pairs"], d["b"], d["c"], d["diff"]) == (4, 1, 2, 0.25)
    assert by["o"]["pairs_both_succeed"] == 1 and by["o"]["length_diff"] == -20  # pair 0 only
    assert by["o"]["vs_cell_per_seed"]["0"]["diff"] == 0.25
    assert by["o"]["vs_original"]["diff"] == -0.25 and by["c"]["vs_original"]["diff"] == -0.5
    assert (
        by["o"]["speedup_vs_original"] == pytest.approx(400 / (830 / 3))
        and by["c"]["speedup_vs_original"] == 1.6
    )
    # the cell's cost is its no-option re-roll's: 4 rollouts of 0.5 s, 0.4 s of policy over 1700 steps
    assert by["c"]["seconds_per_rollout"] == 0.5
    assert by["c"]["policy_ms_per_step"] == pytest.approx(1000 * 0.4 / 1700)
    md = eo.markdown("insertion", "c", list(by.values()), {"o": {"precision_action_steps": 8}}, "cmd")
    assert "| as trained (chunks open loop) | 50.0" in md and "+25.0" in md and "Against `original`" in md


def test_a_reroll_that_differs_from_the_cell_is_named() -> None:
    cell = [{k: str(v) for k, v in _row(0, "c", i, i == 0, 200 if i == 0 else 600).items()} for i in range(3)]
    same = [_row(0, CHECK, i, i == 0, 200 if i == 0 else 600) for i in range(3)]
    check_reproduced(Path("cell"), same, cell)
    longer = [dict(r) for r in same]
    longer[0]["length"] = 201  # the same success, one step later: not the same rollout
    with pytest.raises(InputError, match=r"cell/rollouts.csv: rollout 0 \(env seed 100\).*length=201"):
        check_reproduced(Path("cell"), longer, cell)
    with pytest.raises(InputError, match="3 rollouts, the re-roll ran 2"):
        check_reproduced(Path("cell"), same[:2], cell)


def _published_cell(tmp: Path) -> Path:
    """A trained ``espada`` insertion cell as the matrix publishes it, from the matrix's own ``run_cell``
    in this process (compile, train, roll out, publish the folder with its manifest): a tiny dataset with
    insertion's dimensions (14 joints, 14 object-pose values) and a labels folder stand in for the sample
    and labels stages, so no Prefect server and no worker process are started."""
    from tasks.evaluate.matrix import run_cell
    from tasks.evaluate.matrix_plan import Cell, MatrixSpec, cell_params
    from tasks.params import EvaluateParams, Params

    lengths = [60, 70]
    ds = make_v3_dataset(tmp / "raw", lengths=lengths, dim=14, env_dim=14)
    write_table(frame_labels(lengths), tmp / "labels" / "frame_labels.parquet", "frame_labels")
    spec = MatrixSpec(tasks=("insertion",), seeds=(0,), conditions=("espada",), rollouts=3, max_steps=40, frontier_task=None)  # fmt: skip
    cell = Cell("insertion", 0, "espada")
    p = cell_params(Params(evaluate=EvaluateParams(**TINY)), spec, cell)
    run_cell(cell, ds, tmp / "labels", None, cell.path(tmp / "m"), p, spec, "evaluate-cell-test", [])
    return tmp / "m"


def test_a_trained_cell_is_rerolled_on_its_own_seeds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = _published_cell(tmp_path)
    res = tmp_path / "res"
    args = [str(out), "--task", "insertion", "--seeds", "0", "--cell", "espada", "--check",
            "--option", "ens=--evaluate.temporal_ensemble_coeff=0.01", "--out", str(res)]  # fmt: skip
    assert main(args) == 0
    doc = json.loads((res / "summary.json").read_text())
    assert doc["reproduced"] == {"0": True}
    with (res / "rollouts.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    cell = out / "insertion" / "seed0" / "espada"
    with (cell / "rollouts.csv").open() as fh:
        mine = list(csv.DictReader(fh))
    for name in ("espada", CHECK, "ens"):
        assert [r["env_seed"] for r in rows if r["condition"] == name] == [r["env_seed"] for r in mine]
    by = {s["condition"]: s for s in doc["summary"]}
    assert by["ens"]["vs_cell"]["pairs"] == 3 and by["espada"]["rollouts"] == 3
    assert "as trained" in (res / "results.md").read_text() and (res / "success.png").stat().st_size > 0

    # --resume re-rolls only the new option; the check and ens rows are kept as they were
    calls: list[str] = []
    real = eo.reroll

    def counted(*args: Any) -> list[dict[str, Any]]:
        calls.append(args[3])  # the option's name
        return real(*args)

    monkeypatch.setattr(eo, "reroll", counted)
    assert main([*args, "--option", "replan=--evaluate.precision_action_steps=2", "--resume"]) == 0
    assert calls == ["replan"]
    with (res / "rollouts.csv").open() as fh:
        again = list(csv.DictReader(fh))
    assert [r for r in again if r["condition"] != "replan"] == rows

    # --report merges earlier runs without rolling anything out
    calls.clear()
    merged = tmp_path / "merged"
    assert main([*args[:-2], "--option", "replan=--evaluate.precision_action_steps=2", "--from", str(res), "--report", "--out", str(merged)]) == 0  # fmt: skip
    assert calls == [] and (merged / "rollouts.csv").read_text() == (res / "rollouts.csv").read_text()
    assert json.loads((merged / "summary.json").read_text())["reproduced"] == {"0": True}

    # a cell whose rollouts the policy does not give back is refused, naming the rollout
    mine[1]["max_reward"] = str(int(mine[1]["max_reward"]) + 1)
    with (cell / "rollouts.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(mine[0]))
        w.writeheader()
        w.writerows(mine)
    with pytest.raises(InputError, match=r"rollout 1 \(env seed 100001\): re-rolled with no option"):
        main([*args[:-2], "--out", str(tmp_path / "res2")])
