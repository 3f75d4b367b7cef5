"""Running the evaluation matrix's steps on the stage contract: a sample, its labels and one cell.

    refs = step_inputs(CELL_STEP, {"sample": sample, "labels": labels}, root)
    key = cell_fingerprint(cell, params, spec, refs)
    run_cell(cell, sample, labels, None, cell.path(root), params, spec, key, refs)

The plan (spec, cells, each cell's parameters) is :mod:`tasks.evaluate.matrix_plan`. Each step is
declared as a :class:`~tasks.stages.Stage` (:data:`LABELS_STEP`, :data:`CELL_STEP`; the sample is the
pipeline's own ``sample`` stage), so it gets what a pipeline stage gets from the contract: its code
version is its entry module's import closure (:mod:`tasks.code`, :mod:`tasks.identity`) together with
the code of the pipeline stages it runs (:data:`RUNS`); its cache key is the contract's
:func:`~tasks.manifest.fingerprint` over that code, the parameters it depends on and its inputs by
content; it is built in the contract's :func:`~tasks.contract.staging` folder beside its destination,
published whole, and its manifest names its inputs (sample, labels, the policy it reads) with their
hashes. A cell folder (``<root>/<task>/seed<k>/<cell name>/``) holds:

* ``rollouts.csv``: one row per rollout (environment seed, success, length, max reward);
* ``train.csv``: the training loss, averaged over every 10 steps;
* ``cell.json``: what was run (the compile summary and ``K'``, the labels' frame accuracy against the
  simulator's phases, the cache key it was made under);
* ``policy.pt`` (the trained ACT; the ``entropy`` cell of the same seed uses ``original``'s as proxy),
  ``compiled/`` (the compiled training set) and ``manifest.json``.

Nothing timed is in the folder, so nothing timed is hashed: what a cell cost (seconds per training
step and its split, per rollout and per rollout step, physics vs policy, CPU seconds, load) goes to its
run record, the contract's ``<task>/seed<k>/.runs/<cell>/<sha256[:16]>.json`` beside the folder
(:func:`cell_cost` reads it back, or the ``cost`` of ``cell.json`` of cells made before).

The matrix trains the state ACT of the ``cpu`` profile; on a machine with a GPU it trains there.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import resource
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from tasks.atomic import atomic_path, write_json, write_text
from tasks.contract import (  # noqa: F401  (current: re-exported)
    current,
    input_refs,
    project_root,
    read_run_record,
    record_path,
    run_stage,
    staging,
    write_record,
)
from tasks.evaluate.conditions import policy_specs, prepare_condition, save_trained
from tasks.evaluate.execution_options import executor
from tasks.evaluate.matrix_plan import (  # noqa: F401  (re-exported: the matrix's one import)
    CAMERA_OPTIONS,
    CELL_FILES,
    CELL_STAGE,
    EXECUTION_KEYS,
    MATRIX_ORDER,
    PAPER_FACTORS,
    ROLLOUT_COLUMNS,
    TASKS,
    Cell,
    MatrixSpec,
    Variant,
    cell_factors,
    cell_params,
    compile_section,
    frontier_cells,
    key_sections,
    parse_variants,
    plan_cells,
    proxy_cell,
    reused_cell,
    sample_params,
)
from tasks.execution import execution
from tasks.hashing import MANIFEST, FileHasher, hasher, tree_sha256
from tasks.manifest import InputRef, ManifestError, OutputFile, StageManifest, fingerprint, read_manifest
from tasks.params import Params
from tasks.stages import STAGES, Input, Stage

LABELS_STEP = Stage(
    name="evaluate_labels",
    folder="labels",
    entry="tasks.evaluate.matrix:make_labels",
    help="ESPADA's labels of a matrix sample: relations (world) -> rules seed -> propagate.",
    inputs=(Input("sample", "sample", "the data seed's sample"),),
    params=("relations", "seed_labels", "propagate"),
    outputs=("propagate/",),
)
CELL_STEP = Stage(
    name=CELL_STAGE,
    folder="<cell>",
    entry="tasks.evaluate.matrix:run_cell",
    help="One cell of the matrix: prepare its condition's data, train the ACT, roll it out.",
    inputs=(
        Input("sample", "sample", "the data seed's sample"),
        Input("labels", "evaluate_labels", "ESPADA's labels (espada, uniform2x)", required=False),
        Input("proxy", CELL_STAGE, "original's policy.pt (entropy's proxy)", required=False),
        Input("base", CELL_STAGE, "the cell an execution-only variant re-rolls", required=False),
    ),
    params=("sample", "compile", "evaluate"),
    outputs=CELL_FILES,
)
RUNS = {LABELS_STEP.name: ("relations", "seed_labels", "propagate"), CELL_STEP.name: ("compile",)}
"""The pipeline stages each step runs through :func:`~tasks.contract.run_stage` (their code is part of
the step's; ``tests/tasks/test_evaluate_matrix_contract.py`` checks this against the step's source)."""


def step_code_sha256(step: Stage) -> str:
    """A step's code version: its own (closure and params interface) and that of the stages it runs."""
    parts = [step.code_sha256, *(f"{s}:{STAGES[s].code_sha256}" for s in RUNS.get(step.name, ()))]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def step_inputs(
    step: Stage, paths: Mapping[str, Path | None], root: Path, files: FileHasher | None = None
) -> list[InputRef]:
    """The step's inputs by content, as a stage's manifest records them (paths relative to ``root``)."""
    given = {k: Path(v).resolve() for k, v in paths.items() if v is not None}
    unknown = sorted(set(given) - {i.name for i in step.inputs})
    if unknown:
        raise ValueError(f"step {step.name!r} takes inputs {[i.name for i in step.inputs]}; got {unknown}")
    return input_refs(step, given, project_root(root), files or hasher(None))


def labels_fingerprint(p: Params, refs: list[InputRef]) -> str:
    return fingerprint(
        LABELS_STEP.name, step_code_sha256(LABELS_STEP), p.section_dump(LABELS_STEP.params), refs, None
    )


def cell_fingerprint(cell: Cell, p: Params, spec: MatrixSpec, refs: list[InputRef]) -> str:
    """A cell's cache key: its code, :func:`key_sections` and its inputs by content (never a timing)."""
    sections = _plain(key_sections(cell, p, spec))
    return fingerprint(CELL_STEP.name, step_code_sha256(CELL_STEP), sections, refs, None)


def write_folder_manifest(
    folder: Path,
    step: Stage,
    files: list[Path],
    params: dict[str, Any],
    key: str,
    refs: list[InputRef],
    backend: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
) -> StageManifest:
    """Write ``folder/manifest.json`` for a folder a step built (labels or a cell): the stage manifest's
    shape, with ``key`` (the step's fingerprint) and its inputs, so its files are checked the way every
    stage output's are. Deterministic: timings go to the run record (:func:`write_cell_record`)."""
    folder = Path(folder)
    outputs = [
        OutputFile(Path(f).relative_to(folder).as_posix(), tree_sha256(Path(f)), None) for f in sorted(files)
    ]
    man = StageManifest(
        stage=step.name,
        fingerprint=key,
        code=step_code_sha256(step),
        params=json.loads(json.dumps(params, default=_json_default)),
        inputs=list(refs),
        outputs=outputs,
        sha256=tree_sha256(folder),
        backend=json.loads(json.dumps(backend or {}, default=_json_default)),
        metrics=json.loads(json.dumps(metrics or {}, default=_json_default)),
    )
    write_text(folder / MANIFEST, man.dumps())
    return man


def make_sample(out_dir: Path, p: Params) -> Path:
    """Generate the sample of ``p.sample`` into ``out_dir`` through the ``sample`` stage (published
    whole; an up to date sample is kept); returns it."""
    with execution(workers=1, progress=False):
        run_stage("sample", {}, p, Path(out_dir))
    return Path(out_dir)


def make_labels(dataset: Path, out_dir: Path, p: Params, key: str, refs: list[InputRef]) -> Path:
    """ESPADA's labels of a sample (relations -> rules seed -> propagate, each through its stage) built
    beside ``out_dir`` and published whole there; returns its ``propagate`` folder (compile's input)."""
    from tasks.evaluate.conditions import espada_labels

    with staging(Path(out_dir)) as tmp:
        espada_labels(Path(dataset), tmp, p)
        files = sorted((tmp / "propagate").glob("*.parquet"))
        write_folder_manifest(tmp, LABELS_STEP, files, p.section_dump(LABELS_STEP.params), key, refs)
    return Path(out_dir) / "propagate"


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def label_accuracy(labels: Path | None, dataset: Path) -> float | None:
    """Frame accuracy of a labels folder against the sample's ``sim/phases.parquet`` (None without)."""
    if labels is None or not (Path(dataset) / "sim" / "phases.parquet").is_file():
        return None
    from tasks.evaluate.segments import evaluate_segments

    return float(evaluate_segments(labels, dataset)["overall"]["frame_accuracy"])


def run_cell(
    cell: Cell,
    dataset: Path,
    labels: Path | None,
    proxy: Path | None,
    out_dir: Path,
    p: Params,
    spec: MatrixSpec,
    key: str,
    refs: list[InputRef],
) -> dict[str, Any]:
    """Prepare, train, roll out one cell and publish its folder whole (see the module doc); ``key`` is
    its :func:`cell_fingerprint` over ``refs``. Its timings go to its run record."""
    import torch

    from tasks.evaluate.policy_rollout import make_env, rollout
    from tasks.evaluate.policy_train import DEVICE, load_training_data, train_policy

    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    ev = p.evaluate
    load0 = os.getloadavg()[0]
    dataset = Path(dataset)
    reuse = reused_cell(cell, spec)
    started = time.time()
    times: list[tuple[float, float]] = []
    with staging(Path(out_dir)) as tmp:
        if reuse is not None:  # an execution-only variant: the base cell's policy, rolled out again
            prep, trained, spec_act, data, base = _reuse_base(reuse, dataset, proxy, tmp, ev)
            acc_labels = {"espada": labels}.get(cell.condition)
            env = make_env(cell.task, ev.max_steps)
            train_s = 0.0
            losses = np.asarray(base["losses"])
        else:
            prep = prepare_condition(
                cell.condition,
                dataset,
                tmp,
                p,
                labels=labels,
                proxy_file=proxy,
                factors={str(k): int(v) for k, v in p.compile.factors.items()},
                name="data",
            )
            acc_labels = {"entropy": tmp / "labels" / "entropy", "espada": labels}.get(cell.condition)
            data = load_training_data(prep.train_root)
            (spec_act,) = policy_specs(ev, prep.horizon)
            env = make_env(cell.task, ev.max_steps)
            t_train = time.perf_counter()
            trained = train_policy(
                data,
                spec_act,
                ev,
                name=f"{cell.task}/seed{cell.seed}/{cell.name}",
                log_every=max(1, ev.steps // 10),
                precision=spec.precision,
            )
            train_s = time.perf_counter() - t_train
            save_trained(tmp / "policy.pt", trained)
            losses = np.asarray(trained.losses)
        rows: list[dict[str, Any]] = []
        t_roll = time.perf_counter()
        act, reset = executor(trained, data, ev)
        with torch.no_grad():
            for i in range(spec.rollouts):
                r = rollout(env, act, reset, ev.eval_seed + i)
                rows.append(
                    {
                        "task": cell.task,
                        "seed": cell.seed,
                        "condition": cell.name,
                        "rollout": i,
                        "env_seed": r.seed,
                        "success": r.success,
                        "length": r.length,
                        "max_reward": r.max_reward,
                    }
                )
                times.append((round(r.seconds, 4), round(r.policy_seconds, 4)))
        roll_s = time.perf_counter() - t_roll
        env.close()
        _write_csv(tmp / "rollouts.csv", rows, ROLLOUT_COLUMNS)
        every = 10
        if reuse is None:
            _write_csv(
                tmp / "train.csv",
                [
                    {"step": min(i + every, losses.size), "loss": float(losses[i : i + every].mean())}
                    for i in range(0, losses.size, every)
                ],
                ("step", "loss"),
            )
        steps_run = sum(r["length"] for r in rows)
        policy_s = sum(t[1] for t in times)
        pr, ca = cell_factors(cell, p)
        summary: dict[str, Any] = {
            **cell.as_dict(),
            "name": cell.name,
            "key": key,
            "factors_used": (
                {"precision": 1, "casual": 1}
                if cell.condition == "original"
                else {"precision": 2, "casual": 2}
                if cell.condition == "uniform2x"
                else {"precision": pr, "casual": ca}
            ),
            "chunk_size": spec_act.chunk_size,
            "n_action_steps": spec_act.n_action_steps,
            "train_frames": data.frames,
            "train_episodes": len(data.action),
            "train_steps": trained.steps,
            "train_seed": ev.seed,
            "env_seeds": [ev.eval_seed, ev.eval_seed + spec.rollouts - 1],
            "rollouts": len(rows),
            "successes": int(sum(r["success"] for r in rows)),
            "final_loss": float(losses[-max(1, losses.size // 20) :].mean()) if losses.size else None,
            "label_frame_accuracy": label_accuracy(acc_labels, dataset),
            "compile": prep.compile,
            "entropy": {k: v for k, v in prep.entropy.items() if k != "seconds"} if prep.entropy else None,
            **_variant_record(cell, spec, reuse),
        }
        cost = {
            "device": DEVICE,
            "precision": spec.precision,
            "torch_threads": torch.get_num_threads(),
            "prepare_seconds": round(prep.seconds, 2),
            "entropy_label_seconds": (prep.entropy or {}).get("seconds"),
            "train_seconds": round(train_s, 2),
            "seconds_per_step": train_s / max(trained.steps, 1),
            "step_split": trained.timing,
            "rollout_seconds": round(roll_s, 2),
            "seconds_per_rollout": roll_s / max(len(rows), 1),
            "control_steps": steps_run,
            "env_ms_per_step": 1000 * (roll_s - policy_s) / max(steps_run, 1),
            "policy_ms_per_step": 1000 * policy_s / max(steps_run, 1),
            "seconds": round(time.perf_counter() - t0, 2),
            "cpu_seconds": round(_cpu_seconds() - cpu0, 2),
            "load_average": [round(load0, 2), round(os.getloadavg()[0], 2)],
            "per_rollout_seconds": [t[0] for t in times],
            "per_rollout_policy_seconds": [t[1] for t in times],
        }
        write_json(tmp / "cell.json", summary, default=_json_default)
        man = write_folder_manifest(
            tmp,
            CELL_STEP,
            [tmp / f for f in CELL_FILES],
            _plain(key_sections(cell, p, spec)),
            key,
            refs,
            backend={"device": DEVICE, "precision": spec.precision},
            metrics={"success_rate": summary["successes"] / max(len(rows), 1)},
        )
    write_cell_record(Path(out_dir), man, cost, started, refs)
    return summary


def _reuse_base(
    base: Cell, dataset: Path, policy: Path | None, tmp: Path, ev: Any
) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
    """What an execution-only variant rolls out: its base cell's published policy and training data
    (``policy.pt`` and ``train.csv`` copied into the variant's folder); ``base`` also holds its losses."""
    from tasks.errors import MissingInputError
    from tasks.evaluate.conditions import Prepared, load_trained
    from tasks.evaluate.policy_train import load_training_data

    if policy is None or not Path(policy).is_file():
        raise MissingInputError(
            f"{policy}: an execution-only variant re-rolls its base cell's policy; none there"
        )
    folder = Path(policy).parent
    info = read_cell(folder)
    root = Path(dataset) if base.condition == "original" else folder / "compiled" / "data"
    if info is None or not root.is_dir():
        raise MissingInputError(f"{folder}: the base cell {base.name!r} has no cell.json or no compiled/data")
    data = load_training_data(root)
    trained = load_trained(Path(policy), data, ev)
    shutil.copyfile(policy, tmp / "policy.pt")
    shutil.copyfile(folder / "train.csv", tmp / "train.csv")
    with (folder / "train.csv").open() as fh:
        losses = [float(r["loss"]) for r in csv.DictReader(fh)]
    prep = Prepared(
        base.condition, root, int(info["chunk_size"]), info.get("compile"), [], 0.0, info.get("entropy")
    )
    (spec_act,) = policy_specs(ev, prep.horizon)
    return prep, trained, spec_act, data, {"losses": losses, "key": info.get("key")}


def _variant_record(cell: Cell, spec: MatrixSpec, reuse: Cell | None) -> dict[str, Any]:
    """``cell.json``'s record of a variant: its base, overrides and (execution-only) the reused cell."""
    v = spec.variant(cell.variant) if cell.variant else None
    if v is None:
        return {}
    return {
        "variant_spec": {
            "name": v.name,
            "base": v.base,
            "overrides": list(v.overrides),
            "execution_only": v.execution_only,
            "spec": v.spec_text(),
            "reuses_policy_of": reuse.name if reuse is not None else None,
        }
    }


def _plain(sections: dict[str, Any]) -> dict[str, Any]:
    return {k: v.model_dump(mode="json") if isinstance(v, BaseModel) else v for k, v in sections.items()}


def read_cell(path: Path) -> dict[str, Any] | None:
    """``cell.json`` of a published cell folder, or None when there is none."""
    f = Path(path) / "cell.json"
    return dict(json.loads(f.read_text())) if f.is_file() else None


def read_rollouts(path: Path) -> list[dict[str, Any]]:
    with (Path(path) / "rollouts.csv").open() as fh:
        return list(csv.DictReader(fh))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer | np.floating):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} to cell.json")


def _write_csv(path: Path, rows: list[dict[str, Any]], cols: tuple[str, ...]) -> None:
    with atomic_path(Path(path)) as tmp, tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, list(cols), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def write_cell_record(
    out_dir: Path, man: StageManifest, cost: dict[str, Any], started: float, refs: list[InputRef]
) -> Path:
    """The cell's run record (what it cost; outside its folder, so outside its hash)."""
    return write_record(
        CELL_STEP.name,
        Path(out_dir),
        man,
        json.loads(json.dumps(cost, default=_json_default)),
        started,
        time.time(),
        {r.name: str(resolve(r.path, Path(out_dir))) for r in refs},
    )


def resolve(recorded: str, out_dir: Path) -> Path:
    p = Path(recorded)
    return p if p.is_absolute() else (project_root(out_dir.parent) / p).resolve()


def cell_cost(path: Path) -> dict[str, Any] | None:
    """What a cell cost: its run record's timings (the ``cost`` of ``cell.json`` for cells made before
    timings left the folder), or None when neither is there (a copied folder without its record)."""
    info = read_cell(path)
    if info is not None and isinstance(info.get("cost"), dict):
        return dict(info["cost"])
    try:
        sha = read_manifest(Path(path)).sha256
    except ManifestError:
        return None
    rec = read_run_record(Path(path), sha)
    return dict(rec["timings"]) if rec and isinstance(rec.get("timings"), dict) else None


def cell_record_path(path: Path) -> Path | None:
    """Where a cell folder's run record is (None: no manifest)."""
    try:
        return record_path(Path(path), read_manifest(Path(path)).sha256)
    except ManifestError:
        return None
