"""The evaluation matrix: the plan, cell parameters, the report of unfinished cells, and the Prefect flow
end to end at toy size (resume, no retraining, refresh of a deleted cell, a new key for new params)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tasks.evaluate.matrix import Cell, MatrixSpec, cell_cost, cell_params, frontier_cells, plan_cells
from tasks.params import Params
from tests.factories import TINY_EVALUATE as TINY


def test_plan_orders_cells_and_folds_the_default_pair_into_espada() -> None:
    p = Params()
    spec = MatrixSpec(tasks=("transfer_cube", "insertion"), seeds=(0,), frontier_seeds=(0, 3))
    cells = plan_cells(spec, p)
    names = [(c.task, c.seed, c.name) for c in cells]
    assert names[:5] == [
        ("transfer_cube", 0, c) for c in ("original", "espada", "espada-truth", "uniform2x", "entropy")
    ]
    assert names[5:10] == [
        ("insertion", 0, c) for c in ("original", "espada", "espada-truth", "uniform2x", "entropy")
    ]
    # Frontier: paper settings first; 2/4 is compile.factors, i.e. the espada cell itself (not repeated).
    assert names[10] == ("transfer_cube", 0, "espada-p1c3")
    assert ("transfer_cube", 0, "espada-p2c4") not in names
    assert len(names) == len(set(names))
    # Seed 3 is only in the frontier: its original is added before its factor cells.
    i3 = names.index(("transfer_cube", 3, "original"))
    assert all(n[1] != 3 for n in names[:i3]) and ("transfer_cube", 3, "espada") in names[i3:]
    grid = frontier_cells(spec, p)
    assert len(grid) == 9 and grid[(2, 4)][0] == Cell("transfer_cube", 0, "espada")
    assert len(cells) == 10 + 8 + (1 + 9)


def test_cell_params_follow_the_data_seed() -> None:
    p = Params()
    spec = MatrixSpec(seeds=(0, 2), rollouts=7, steps=11)
    cp = cell_params(p, spec, Cell("insertion", 2, "espada", (1, 3)))
    assert cp.sample.seed == 2 and cp.sample.task == "insertion" and cp.sample.episodes == 50
    assert cp.evaluate.seed == p.evaluate.seed + 2 and cp.evaluate.eval_seed == p.evaluate.eval_seed + 2000
    assert cp.evaluate.rollouts == 7 and cp.evaluate.steps == 11
    assert cp.compile.factors == {"precision": 1, "casual": 3}
    assert cell_params(p, spec, Cell("insertion", 2, "espada")).compile.factors == dict(p.compile.factors)
    gpu = p.model_copy(update={"evaluate": p.evaluate.model_copy(update={"profile": "gpu"})})
    with pytest.raises(ValueError, match=r"evaluate\.profile: cpu"):
        cell_params(gpu, spec, Cell("insertion", 2, "espada"))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tasks": ("stack",)}, "task 'stack'"),
        ({"conditions": ("entropy",)}, "needs 'original'"),
        ({"conditions": ("original", "fast")}, "conditions \\['fast'\\]"),
        ({"frontier_casual": (0,)}, "factors must be >= 1"),
    ],
)
def test_spec_rejects_bad_input(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MatrixSpec(**kwargs)


ROOT = Path(__file__).resolve().parents[2]
CELL_COST = {
    "seconds": 1,
    "cpu_seconds": 1,
    "seconds_per_step": 0.1,
    "seconds_per_rollout": 0.1,
    "env_ms_per_step": 0.4,
    "policy_ms_per_step": 0.1,
    "step_split": {},
}
"""A finished cell's ``cost`` record, as the report reads it (the figures do not matter here)."""


def espada(args: list[str], tmp: Path) -> None:
    """``espada ARGS`` in a subprocess (its own temporary Prefect server), this worktree's code first."""
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        PREFECT_HOME=str(tmp / ".prefect"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        MUJOCO_GL="egl",
        HF_HUB_OFFLINE="1",
    )
    env.pop("PREFECT_API_URL", None)
    cmd = [str(Path(sys.executable).parent / "espada"), *args]
    proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=900, check=False)
    assert proc.returncode == 0, (
        f"{' '.join(args)} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    )


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.glob("*/seed*/*/cell.json")}


@pytest.mark.slow
def test_matrix_flow_toy_run_resumes_and_never_retrains(tmp_path: Path) -> None:
    """4 cells (original, espada, entropy on one seed; one frontier pair), then: a second run trains
    nothing; without Prefect's records still nothing (the published keys match); a deleted cell is the
    only one rebuilt; more training steps give new keys and retrain."""
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"evaluate": TINY}))
    out = tmp_path / "m"
    args = [
        "evaluate", "matrix", "--out", str(out), "--tasks", "transfer_cube", "--seeds", "0",
        "--conditions", "original,espada,entropy", "--episodes", "2", "--rollouts", "2",
        "--frontier-seeds", "0", "--frontier-precision", "1", "--frontier-casual", "3,4",
        "--params", str(params), "--project", str(tmp_path), "--publish", str(tmp_path / "pub"),
    ]  # fmt: skip
    espada(args, tmp_path)
    cells = sorted(_mtimes(out))
    assert cells == sorted(
        f"transfer_cube/seed0/{c}/cell.json"
        for c in ("original", "espada", "entropy", "espada-p1c3", "espada-p1c4")
    )
    for c in ("original", "espada", "entropy", "espada-p1c3"):
        d = out / "transfer_cube" / "seed0" / c
        assert {"rollouts.csv", "train.csv", "cell.json", "policy.pt", "manifest.json"} <= {
            f.name for f in d.iterdir()
        }
        with (d / "rollouts.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        assert [int(r["env_seed"]) for r in rows] == [100_000, 100_001]  # the same for every condition
        info = json.loads((d / "cell.json").read_text())
        assert info["train_steps"] == 3 and info["key"] and "cost" not in info  # nothing timed in the folder
        man = json.loads((d / "manifest.json").read_text())
        assert man["fingerprint"] == info["key"] and "sample" in {i["name"] for i in man["inputs"]}
        cost = cell_cost(d)  # the run record beside the folder
        assert cost is not None and cost["seconds_per_step"] > 0 and len(cost["per_rollout_seconds"]) == 2
    e = json.loads((out / "transfer_cube/seed0/espada/cell.json").read_text())
    assert e["factors_used"] == {"precision": 2, "casual": 4} and 0 < e["label_frame_accuracy"] <= 1
    p13 = json.loads((out / "transfer_cube/seed0/espada-p1c3/cell.json").read_text())
    assert p13["compile"]["factors"] == {"casual": 3, "precision": 1}
    md = (out / "matrix.md").read_text()
    assert "| espada | 1 |" in md and "(pairs)" in md and (out / "matrix.png").stat().st_size > 5000
    assert (out / "frontier.png").stat().st_size > 5000
    pub = tmp_path / "pub"
    assert (pub / "matrix.md").is_file() and (pub / "cells/transfer_cube/seed0/espada/rollouts.csv").is_file()
    assert not (pub / "cells/transfer_cube/seed0/espada/policy.pt").exists()
    assert cell_cost(pub / "cells/transfer_cube/seed0/espada") == cell_cost(
        out / "transfer_cube/seed0/espada"
    )

    first = _mtimes(out)
    espada(args, tmp_path)
    assert _mtimes(out) == first  # every cell a cache hit
    # The same cells planned by other matrices: one cell's own command (cells.csv), a frontier of
    # one pair with only `original` besides. None is trained again.
    with (out / "cells.csv").open() as fh:
        one = next(r["command"] for r in csv.DictReader(fh) if r["name"] == "espada-p1c3")
    assert "--frontier-casual 3 " in one
    espada([*args[:-6], "--frontier-casual", "3", "--conditions", "original", *args[-6:]], tmp_path)
    assert _mtimes(out) == first

    import shutil

    shutil.rmtree(tmp_path / ".espada-cache" / "results")
    espada(args, tmp_path)
    assert _mtimes(out) == first  # no Prefect record, but the published keys match: not retrained

    shutil.rmtree(out / "transfer_cube/seed0/espada-p1c4")
    espada(args, tmp_path)
    now = _mtimes(out)
    changed = {k for k in now if now[k] != first.get(k)}
    assert changed == {"transfer_cube/seed0/espada-p1c4/cell.json"}

    params.write_text(yaml.safe_dump({"evaluate": {**TINY, "steps": 4}}))
    espada([*args[:-6], "--conditions", "original", "--frontier-task", "none", *args[-6:]], tmp_path)
    info = json.loads((out / "transfer_cube/seed0/original/cell.json").read_text())
    assert info["train_steps"] == 4


def test_report_lists_unfinished_cells_and_fills_nothing_in(tmp_path: Path) -> None:
    from tasks.evaluate.matrix_report import write_report

    p = Params()
    spec = MatrixSpec(
        tasks=("transfer_cube",), seeds=(0, 1), conditions=("original", "espada"), frontier_task=None
    )
    (tmp_path / "status.json").write_text(
        json.dumps({"cells": {"transfer_cube/seed1/espada": {"state": "failed", "reason": "boom"}}})
    )
    doc = write_report(tmp_path, spec, p)
    states = {f"{c['task']}/seed{c['seed']}/{c['name']}": c["state"] for c in doc["cells"]}
    assert states == {
        "transfer_cube/seed0/original": "not run",
        "transfer_cube/seed0/espada": "not run",
        "transfer_cube/seed1/original": "not run",
        "transfer_cube/seed1/espada": "failed",
    }
    md = (tmp_path / "matrix.md").read_text()
    assert "No finished cells." in md and "failed (boom)" in md and "0 of 4 cells finished" in md
    assert "espada evaluate matrix --tasks transfer_cube --seeds 0,1 --conditions original,espada" in md
    with (tmp_path / "cells.csv").open() as fh:
        commands = {r["name"] + str(r["seed"]): r["command"] for r in csv.DictReader(fh)}
    assert commands["espada1"].startswith(
        "espada evaluate matrix --tasks transfer_cube --seeds 1 --conditions espada"
    )


def test_run_order_is_seed_by_seed_with_each_seeds_frontier_after_its_matrix() -> None:
    from flows.evaluate_matrix import build_nodes, run_order

    p = Params()
    spec = MatrixSpec(seeds=(0, 1), frontier_seeds=(0, 1), frontier_precision=(1,), frontier_casual=(3,))
    order = [(c.seed, c.factors is not None) for c in run_order(plan_cells(spec, p), spec)]
    assert order == sorted(order) and order[0] == (0, False) and (0, True) in order
    assert order.index((0, True)) < order.index((1, False))
    ids = [n.id for n in build_nodes(plan_cells(spec, p), spec)]
    for task in ("transfer_cube", "insertion"):  # inputs come before the cells that need them
        assert ids.index(f"sample:{task}/seed0") < ids.index(f"{task}/seed0/original")
        assert ids.index(f"labels:{task}/seed0") < ids.index(f"{task}/seed0/espada")
    entropy = next(n for n in build_nodes(plan_cells(spec, p), spec) if n.id == "insertion/seed1/entropy")
    assert "insertion/seed1/original" in entropy.deps


def test_sweep_is_the_contracts_own_beside_each_planned_folder(tmp_path: Path) -> None:
    """A killed run's staging folders beside a planned cell or sample are removed by the contract's sweep;
    a folder it had set aside while the cell was gone is put back; published folders and anything
    beside an unplanned name are left alone."""
    from flows.evaluate_matrix import build_nodes, sweep_leftovers
    from tasks.publish import _tmp_name

    spec = MatrixSpec(
        tasks=("transfer_cube",), seeds=(0,), conditions=("original", "espada"), frontier_task=None
    )
    nodes = build_nodes(plan_cells(spec, Params()), spec)
    seed = tmp_path / "transfer_cube" / "seed0"
    espada_cell = seed / "espada"
    espada_cell.mkdir(parents=True)
    (espada_cell / "cell.json").write_text("{}")
    staged = _tmp_name(espada_cell, "tmp")
    staged.mkdir()
    sample_tmp = _tmp_name(seed / "sample", "tmp")
    sample_tmp.mkdir()
    aside = _tmp_name(seed / "original", "old")  # original's previous folder, set aside by a killed publish
    aside.mkdir()
    (aside / "manifest.json").write_text("{}")
    other = seed / ".notes.tmp-1-0123abcd"
    other.mkdir()
    removed = sweep_leftovers(tmp_path, nodes)
    assert sorted(removed) == sorted([staged, sample_tmp, aside])
    assert (seed / "original" / "manifest.json").is_file() and not aside.exists()
    assert (espada_cell / "cell.json").is_file() and other.is_dir()


def test_report_leaves_out_cells_made_with_other_parameters(tmp_path: Path) -> None:
    """A cell folder from a run with another step limit is not this matrix's cell: listed, not counted."""
    from tasks.evaluate.matrix_report import write_report

    p = Params()
    spec = MatrixSpec(tasks=("transfer_cube",), seeds=(0,), conditions=("original",), frontier_task=None)
    cell = Cell("transfer_cube", 0, "original")
    d = cell.path(tmp_path)
    d.mkdir(parents=True)
    ev = cell_params(p, spec, cell).evaluate.model_dump(mode="json")
    (d / "manifest.json").write_text(
        json.dumps({"params": {"precision": "bf16", "evaluate": {**ev, "max_steps": 400}}})
    )
    info = {"successes": 1, "rollouts": 1, "chunk_size": 50, "train_frames": 10, "cost": CELL_COST}
    (d / "cell.json").write_text(json.dumps(info))
    (d / "rollouts.csv").write_text(
        "task,seed,condition,rollout,env_seed,success,length\ntransfer_cube,0,original,0,100000,True,200\n"
    )
    doc = write_report(tmp_path, spec, p)
    (c,) = doc["cells"]
    assert c["state"] == "not run" and "max_steps 400 (this matrix 600)" in c["reason"]
    assert not doc["tasks"]["transfer_cube"]["conditions"]
    # The same folder with this matrix's parameters is counted.
    (d / "manifest.json").write_text(json.dumps({"params": {"precision": "bf16", "evaluate": ev}}))
    assert write_report(tmp_path, spec, p)["cells"][0]["state"] == "done"


def test_options_added_or_removed_since_a_cell_do_not_make_it_stale(tmp_path: Path) -> None:
    """A cell recorded before an option existed (and with an option since removed) is this matrix's
    cell while the new option keeps its default; setting it otherwise makes it stale."""
    from tasks.evaluate.matrix_report import stale_reason

    p = Params()
    spec = MatrixSpec(tasks=("transfer_cube",), seeds=(0,), conditions=("espada",), frontier_task=None)
    cell = Cell("transfer_cube", 0, "espada")
    d = cell.path(tmp_path)
    d.mkdir(parents=True)
    cp = cell_params(p, spec, cell)
    old_compile = {k: v for k, v in cp.compile.model_dump(mode="json").items() if k != "val_fraction"}
    old_compile["require_video"] = False  # an option this version no longer has
    doc = {"precision": "bf16", "evaluate": cp.evaluate.model_dump(mode="json"), "compile": old_compile}
    (d / "manifest.json").write_text(json.dumps({"params": doc}))
    assert stale_reason(d, cell, spec, p) is None
    # Camera options cannot change a state-only compile: not part of what the cell depends on.
    cams = p.model_copy(
        update={"compile": p.compile.model_copy(update={"missing_video": "fail", "video": "none"})}
    )
    assert stale_reason(d, cell, spec, cams) is None
    other = p.model_copy(update={"compile": p.compile.model_copy(update={"val_fraction": 0.2})})
    reason = stale_reason(d, cell, spec, other)
    assert reason is not None and "compile.val_fraction not recorded, i.e. 0.0 (this matrix 0.2)" in reason
    old_compile["factors"] = {"precision": 1, "casual": 3}
    (d / "manifest.json").write_text(json.dumps({"params": {**doc, "compile": old_compile}}))
    reason = stale_reason(d, cell, spec, p)
    assert reason is not None and reason.startswith("compile.factors")


def _fake_cell(root: Path, cell: Cell, spec: MatrixSpec, p: Params, successes: int) -> None:
    """A finished cell folder as the flow publishes it (its manifest records the cell's parameters)."""
    d = cell.path(root)
    d.mkdir(parents=True)
    cp = cell_params(p, spec, cell)
    params = {k: getattr(cp, k).model_dump(mode="json") for k in ("evaluate", "compile")}
    (d / "manifest.json").write_text(json.dumps({"params": {"precision": spec.precision, **params}}))
    info = {"successes": successes, "rollouts": 2, "chunk_size": 50, "train_frames": 10, "cost": CELL_COST}
    (d / "cell.json").write_text(json.dumps(info))
    (d / "train.csv").write_text("step,loss\n1,0.5\n")
    rows = [
        f"{cell.task},{cell.seed},{cell.name},{i},{cp.evaluate.eval_seed + i},{i < successes},200"
        for i in range(2)
    ]
    (d / "rollouts.csv").write_text(
        "task,seed,condition,rollout,env_seed,success,length\n" + "\n".join(rows) + "\n"
    )


def test_publishing_one_part_keeps_the_others_and_reports_the_whole_matrix(tmp_path: Path) -> None:
    """Seed 0 published from one matrix folder, then seed 1 from another (its first folder gone): the
    results folder holds both, status.json keeps seed 0's states, the report counts all four cells."""
    from tasks.evaluate.matrix_report import publish_results

    p = Params()
    conditions = ("original", "espada")

    def spec(*seeds: int) -> MatrixSpec:
        return MatrixSpec(tasks=("transfer_cube",), seeds=seeds, conditions=conditions, frontier_task=None)

    whole, part0, part1 = spec(0, 1), spec(0), spec(1)
    dest = tmp_path / "pub"
    for k, part in enumerate((part0, part1)):
        run = tmp_path / f"run{k}"
        for c in plan_cells(part, p):
            _fake_cell(run, c, part, p, successes=1 + k)
        (run / "status.json").write_text(
            json.dumps(
                {
                    "pid": k,
                    "cells": {f"transfer_cube/seed{k}/{c}": {"state": "done"} for c in conditions},
                    "inputs": {f"sample:transfer_cube/seed{k}": {"state": "done"}},
                }
            )
        )
        doc = publish_results(run, dest, part, p, report_spec=whole)
    states = {f"{c['task']}/seed{c['seed']}/{c['name']}": c["state"] for c in doc["cells"]}
    assert set(states) == {f"transfer_cube/seed{s}/{c}" for s in (0, 1) for c in conditions}
    assert set(states.values()) == {"done"}
    assert sorted(p.name for p in (dest / "cells" / "transfer_cube").iterdir()) == ["seed0", "seed1"]
    status = json.loads((dest / "cells" / "status.json").read_text())
    assert status["pid"] == 1 and len(status["cells"]) == 4 and len(status["inputs"]) == 2
    assert "4 of 4 cells finished" in (dest / "matrix.md").read_text()
    # Without report_spec: the parts recorded in the folder (cells/parts.json) and the run's own.
    assert len(publish_results(tmp_path / "run1", dest, part1, p)["cells"]) == 4
    assert len(json.loads((dest / "cells" / "parts.json").read_text())) == 2
    # Into an empty folder: the run's own part alone.
    assert len(publish_results(tmp_path / "run1", tmp_path / "pub2", part1, p)["cells"]) == 2
    # A part made with other settings is refused there, naming what differs and what to do.
    other = part1.model_copy(update={"rollouts": 7})
    before = {f: f.read_bytes() for f in dest.rglob("*") if f.is_file()}
    with pytest.raises(ValueError, match=r"rollouts 7 \(part 0: 100\).*publish elsewhere"):
        publish_results(tmp_path / "run1", dest, other, p)
    assert {f: f.read_bytes() for f in dest.rglob("*") if f.is_file()} == before


def test_a_report_of_two_parts_has_a_frontier_per_task_and_each_cell_once(tmp_path: Path) -> None:
    """The five-condition matrix with its transfer-cube frontier, then a frontier on insertion run as a
    part of its own: one report with both frontiers, each cell once (insertion's original is in both
    parts), one command per part; parts made with other rollouts cannot share a report."""
    from tasks.evaluate.matrix_report import write_report

    p = Params()
    main = MatrixSpec(
        tasks=("transfer_cube", "insertion"),
        seeds=(0,),
        conditions=("original", "espada"),
        frontier_seeds=(0,),
        frontier_precision=(2,),
        frontier_casual=(3, 4),
    )
    ins = MatrixSpec(
        tasks=("insertion",),
        seeds=(0,),
        conditions=("original",),
        frontier_task="insertion",
        frontier_seeds=(0,),
        frontier_precision=(1, 2),
        frontier_casual=(3,),
    )
    for c in dict.fromkeys([*plan_cells(main, p), *plan_cells(ins, p)]):
        _fake_cell(tmp_path, c, main, p, successes=2 if c.name in ("original", "espada-p1c3") else 1)
    doc = write_report(tmp_path, [main, ins], p, out=tmp_path / "out")
    names = [f"{c['task']}/{c['name']}" for c in doc["cells"]]
    assert len(names) == len(set(names)) == 4 + 1 + 2
    assert {c["state"] for c in doc["cells"]} == {"done"}
    fronts = {fr["task"]: fr for fr in doc["frontiers"]}
    assert list(fronts) == ["transfer_cube", "insertion"]
    assert [(f["precision"], f["casual"]) for f in fronts["insertion"]["pairs"]] == [(1, 3), (2, 3)]
    # Each pair is paired with insertion's own original (2 of 2): 1/3 loses nothing, 2/3 half.
    assert [f["vs_original"]["diff"] for f in fronts["insertion"]["pairs"]] == [0.0, -0.5]
    rec = fronts["insertion"]["recommended"]
    assert (rec["precision"], rec["casual"]) == (1, 3)
    # Judged at 1/3: no faster (every rollout is 200 steps), no loss, and no espada-truth to compare.
    tg = fronts["insertion"]["targets_at_recommended"]
    assert tg["speedup_at_least_1.8"] is False and tg["success_drop_at_most_5_points"] is True
    assert tg["within_3_points_of_truth"] is None
    assert fronts["transfer_cube"]["recommended"] is None  # its only pairs lose half the successes
    md = (tmp_path / "out" / "matrix.md").read_text()
    assert "## Frontier: espada labels, factor pairs (insertion)" in md
    assert "Recommended for insertion (rule: highest throughput" in md and "Targets at this pair: " in md
    assert "No recommendation for transfer_cube: every factor pair loses more than 5 points" in md
    assert "in 2 parts:" in md and md.count("    espada evaluate matrix ") == 2
    assert "--frontier-task insertion --frontier-seeds 0 --frontier-precision 1,2 --frontier-casual 3" in md
    assert (tmp_path / "out" / "frontier.png").stat().st_size > 5000
    with pytest.raises(ValueError, match=r"part 1 differs from part 0 in rollouts 7 \(part 0: 100\)"):
        write_report(tmp_path, [main, ins.model_copy(update={"rollouts": 7})], p, out=tmp_path / "bad")


def test_publishing_a_part_never_removes_a_cell_it_has_not_finished(tmp_path: Path) -> None:
    """A frontier part plans its task's `original` too; published while that cell is still training,
    the copy the main part published stays (and is counted), and the part's finished cell is added."""
    from tasks.evaluate.matrix_report import publish_results

    p = Params()
    main = MatrixSpec(tasks=("insertion",), seeds=(0,), conditions=("original", "espada"), frontier_task=None)
    part = MatrixSpec(
        tasks=("insertion",),
        seeds=(0,),
        conditions=("original",),
        frontier_task="insertion",
        frontier_seeds=(0,),
        frontier_precision=(1,),
        frontier_casual=(3,),
    )
    dest = tmp_path / "pub"
    for c in plan_cells(main, p):
        _fake_cell(tmp_path / "run0", c, main, p, successes=2)
    publish_results(tmp_path / "run0", dest, main, p)
    original = dest / "cells" / "insertion" / "seed0" / "original" / "rollouts.csv"
    before = original.read_bytes()
    _fake_cell(tmp_path / "run1", Cell("insertion", 0, "espada", (1, 3)), part, p, successes=1)
    doc = publish_results(tmp_path / "run1", dest, part, p, report_spec=[main, part])
    assert original.read_bytes() == before
    states = {c["name"]: c["state"] for c in doc["cells"]}
    assert states == {"original": "done", "espada": "done", "espada-p1c3": "done"}
    front = doc["frontiers"][0]["pairs"][0]
    assert front["vs_original"]["diff"] == -0.5
