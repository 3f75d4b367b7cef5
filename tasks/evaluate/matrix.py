"""The policy evaluation matrix: tasks x data seeds x conditions, one self-contained cell at a time.

    spec = MatrixSpec(tasks=("transfer_cube", "insertion"), seeds=(0, 1, 2))
    for cell in plan_cells(spec, params):            # original, espada, ... then the frontier
        ...                                          # flows/evaluate_matrix.py runs them as cached tasks
    summary = run_cell(cell, dataset, labels, proxy, cell.path(root), cell_params(params, spec, cell), spec)

A **cell** is (task, data seed, condition[, RBD factors]). Data seed ``k`` is a freshly generated
sample (``sample.seed = k``, ``spec.episodes`` scripted episodes); within it every condition trains
from ``evaluate.seed + k`` and rolls out from the same environment seeds ``eval_seed + 1000 k + i``,
``i < spec.rollouts``, so conditions of one seed are paired rollout by rollout. Conditions are those of
:mod:`tasks.evaluate.policy` (``espada-truth`` compiles from the simulator's ground-truth phases). The
**frontier** cells are ``espada`` with other factor pairs (``precision`` x ``casual``), each with the
``K'`` of its own compile; the pair equal to ``compile.factors`` is the ``espada`` cell itself.
A **variant** (:class:`Variant`, ``--variants 'NAME=BASE --section.key=value ...'``) is a base condition
with parameter overrides, a cell of its own named ``NAME`` on every task and data seed of the matrix; one
that overrides only :data:`EXECUTION_KEYS` is not trained: it rolls out its base cell's ``policy.pt``
again on the same environment seeds (the base cell is a dependency, as ``original`` is of ``entropy``).

:func:`run_cell` builds everything inside a temporary folder and publishes it whole at
``<root>/<task>/seed<k>/<cell name>/``:

* ``rollouts.csv``: one row per rollout (environment seed, success, length, seconds, of which policy);
* ``train.csv``: the training loss, averaged over every 10 steps;
* ``cell.json``: what was run and what it cost (seconds per training step and its split, per rollout,
  physics vs policy, CPU seconds of the process), the compile summary and ``K'``, the labels' frame
  accuracy against the simulator's phases, and the cache key it was made under;
* ``policy.pt`` (the trained ACT; the ``entropy`` cell of the same seed uses ``original``'s as proxy),
  ``data/`` (the compiled training set) and ``manifest.json``.

The matrix trains the state ACT of the ``cpu`` profile; on a machine with a GPU it trains there.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import resource
import shlex
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasks.code import ROOT, files_sha256
from tasks.contract import run_stage, staging
from tasks.evaluate.execution_options import executor
from tasks.evaluate.policy import CONDITIONS, policy_specs, prepare_condition, save_trained
from tasks.execution import execution
from tasks.hashing import MANIFEST, tree_sha256
from tasks.manifest import OutputFile, StageManifest
from tasks.params import Params, ParamsError, apply_overrides, parse_params

CELL_STAGE = "evaluate_cell"
TASKS = ("transfer_cube", "insertion")
MATRIX_ORDER = ("original", "espada", "espada-truth", "uniform2x", "entropy")
"""Order in which a seed's cells run (``entropy`` needs ``original``'s policy)."""
PAPER_FACTORS = ((1, 3), (2, 4))
"""The paper's settings (precision, casual): 1/3 and 2/4 (its Table of BiGym results; 2/4 in ALOHA)."""
CELL_FILES = ("rollouts.csv", "train.csv", "cell.json", "policy.pt")
CELL_CODE = (
    "tasks/evaluate/matrix.py",
    "tasks/evaluate/policy.py",
    "tasks/evaluate/policy_train.py",
    "tasks/evaluate/policy_rollout.py",
    "tasks/evaluate/entropy_labels.py",
    "tasks/evaluate/policy_metrics.py",
    "tasks/evaluate/execution_options.py",
)
CELL_STAGES = ("compile",)
"""Code whose version is part of a cell's cache key: the files of :data:`CELL_CODE` (relative to the
source root) and the code of the pipeline stages in :data:`CELL_STAGES`. Reports, statistics and plots
are not: editing them never retrains a cell."""
ROLLOUT_COLUMNS = (
    "task",
    "seed",
    "condition",
    "rollout",
    "env_seed",
    "success",
    "length",
    "max_reward",
    "seconds",
    "policy_seconds",
)


EXECUTION_KEYS = ("evaluate.temporal_ensemble_coeff", "evaluate.precision_action_steps")
"""Rollout-only options (:mod:`tasks.evaluate.execution_options`): a variant overriding nothing else
re-rolls its base cell's trained policy instead of training one."""
VARIANT_SECTIONS = ("compile", "evaluate")
"""The sections a variant may override: what a cell's result depends on besides the data and labels."""
MATRIX_KEYS = tuple(
    f"evaluate.{k}" for k in ("seed", "eval_seed", "rollouts", "steps", "max_steps", "profile")
)
"""Keys the matrix sets for every cell alike (pairing, budget): a variant may not override them."""
_VARIANT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
_FRONTIER_NAME = re.compile(r"-p\d+c\d+$")


def override_key(item: str) -> str:
    """``--compile.factors.casual=3`` -> ``compile.factors.casual``."""
    return item.removeprefix("--").partition("=")[0]


class Variant(BaseModel):
    """A base condition with parameter overrides: one more row of the matrix, named ``name``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    base: str
    overrides: tuple[str, ...] = ()
    """``--section.key=value`` items, the syntax of ``espada run`` (``compile`` and ``evaluate`` only)."""

    @field_validator("overrides")
    @classmethod
    def _dashes(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(x if x.startswith("--") else f"--{x}" for x in v)

    @model_validator(mode="after")
    def _check(self) -> Variant:
        where = f"variant {self.name!r}"
        if not _VARIANT_NAME.match(self.name):
            raise ValueError(f"{where}: a name is letters, digits and _.+- (it is a folder name)")
        if self.name in CONDITIONS or _FRONTIER_NAME.search(self.name):
            raise ValueError(f"{where}: the name is a condition's or a frontier cell's; pick another")
        if self.base not in CONDITIONS:
            raise ValueError(f"{where}: unknown base {self.base!r}, expected one of {', '.join(CONDITIONS)}")
        for item in self.overrides:
            key = override_key(item)
            if key.split(".")[0] not in VARIANT_SECTIONS:
                raise ValueError(
                    f"{where}: {item}: a variant overrides {' and '.join(s + '.*' for s in VARIANT_SECTIONS)} "
                    "only (the labels and the sample are the matrix's)"
                )
            if key in MATRIX_KEYS:
                raise ValueError(f"{where}: {item}: {key} is set by the matrix for every cell alike")
        try:
            parse_params(
                apply_overrides(Params().model_dump(mode="json"), self.overrides, f"{where}: --"), where
            )
        except ParamsError as exc:
            raise ValueError(" ".join(str(exc).split())) from None
        return self

    @property
    def execution_only(self) -> bool:
        """Only rollout options are overridden: the base cell's policy is re-rolled, not retrained."""
        return bool(self.overrides) and all(override_key(o) in EXECUTION_KEYS for o in self.overrides)

    def apply(self, p: Params) -> Params:
        """``p`` with this variant's overrides."""
        if not self.overrides:
            return p
        return parse_params(
            apply_overrides(p.model_dump(mode="json"), self.overrides), f"variant {self.name!r}"
        )

    def spec_text(self) -> str:
        """``NAME=BASE --k=v ...``, as ``--variants`` reads it."""
        return " ".join([f"{self.name}={self.base}", *(shlex.quote(o) for o in self.overrides)])

    @classmethod
    def parse(cls, text: str) -> Variant:
        """``'NAME=BASE --section.key=value ...'`` (shell-style quoting inside); errors name the spec."""
        try:
            words = shlex.split(text)
        except ValueError as exc:
            raise ValueError(f"--variants {text!r}: {exc}") from None
        head = words[0] if words else ""
        name, sep, base = head.partition("=")
        if not sep or not name or not base or base.startswith("-"):
            raise ValueError(
                f"--variants {text!r}: expected 'NAME=BASE --section.key=value ...', e.g. "
                "'contact=espada --compile.contact_factor=1'"
            )
        try:
            return cls(name=name, base=base, overrides=tuple(words[1:]))
        except ValidationError as exc:  # one line, naming the variant
            raise ValueError(
                "; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())
            ) from None


def parse_variants(texts: list[str] | tuple[str, ...]) -> tuple[Variant, ...]:
    """Every ``--variants`` value (each may hold several specs separated by ``;``) as variants."""
    return tuple(Variant.parse(t) for text in texts for t in text.split(";") if t.strip())


class MatrixSpec(BaseModel):
    """What ``espada evaluate matrix`` runs (the command's options; ``params.yaml`` gives the rest)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    tasks: tuple[str, ...] = TASKS
    seeds: tuple[int, ...] = (0, 1, 2)
    conditions: tuple[str, ...] = MATRIX_ORDER
    episodes: int = Field(50, ge=2)
    """Scripted episodes per freshly generated sample."""
    rollouts: int = Field(100, ge=1)
    """Rollouts per cell, from environment seeds ``eval_seed + seed_stride * seed + i``."""
    steps: int | None = Field(None, ge=1)
    """Training steps per cell (default ``evaluate.steps``)."""
    max_steps: int | None = Field(600, ge=1)
    """Rollout step limit (``None``: ``evaluate.max_steps``). 600 = 1.5x the demonstrations' 400 steps: at
    400 (ACT's protocol) the ``original`` insertion policy, which needs about 350 steps, is cut off
    before it finishes, and its success rate would measure its slowness as well as its skill."""
    precision: Literal["fp32", "bf16"] = "bf16"
    """Forward pass under bf16 autocast (weights and optimizer float32); see ``benchmarks/policy_cost.py``."""
    seed_stride: int = Field(1000, ge=1)
    frontier_task: str | None = "transfer_cube"
    """The task of the factor sweep (``None``: no frontier)."""
    frontier_seeds: tuple[int, ...] = (0, 1, 2)
    frontier_precision: tuple[int, ...] = (1, 2, 3)
    frontier_casual: tuple[int, ...] = (3, 4, 6)
    variants: tuple[Variant, ...] = ()
    """Named variants (:class:`Variant`): a cell each on every task and seed of the matrix."""

    @model_validator(mode="after")
    def _check(self) -> MatrixSpec:
        for t in (*self.tasks, *([self.frontier_task] if self.frontier_task else [])):
            if t not in TASKS:
                raise ValueError(f"task {t!r}: expected one of {', '.join(TASKS)}")
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad:
            raise ValueError(f"conditions {bad}: expected a subset of {', '.join(CONDITIONS)}")
        if "entropy" in self.conditions and "original" not in self.conditions:
            raise ValueError("conditions: 'entropy' needs 'original' (its proxy policy is the original ACT)")
        if any(s < 0 for s in (*self.seeds, *self.frontier_seeds)):
            raise ValueError("seeds must be >= 0")
        if any(f < 1 for f in (*self.frontier_precision, *self.frontier_casual)):
            raise ValueError("frontier factors must be >= 1")
        if not self.seeds and not (self.frontier_task and self.frontier_seeds):
            raise ValueError("nothing to run: no seeds and no frontier")
        names = [v.name for v in self.variants]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"variants {dup}: each name once")
        return self

    def variant(self, name: str) -> Variant | None:
        return next((v for v in self.variants if v.name == name), None)


@dataclass(frozen=True, order=True)
class Cell:
    """One (task, data seed, condition[, factors]) of the matrix."""

    task: str
    seed: int
    condition: str
    factors: tuple[int, int] | None = None
    """(precision, casual) of a frontier cell; ``None``: the condition's own (``compile.factors``)."""
    variant: str = ""
    """The variant's name (its ``condition`` is the variant's base); empty: not a variant."""

    @property
    def name(self) -> str:
        if self.variant:
            return self.variant
        if self.factors is None:
            return self.condition
        return f"{self.condition}-p{self.factors[0]}c{self.factors[1]}"

    def path(self, root: Path) -> Path:
        return Path(root) / self.task / f"seed{self.seed}" / self.name

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "task": self.task,
            "seed": self.seed,
            "condition": self.condition,
            "factors": list(self.factors) if self.factors else None,
        }
        if self.variant:  # only then: the cache keys of the other cells stay what they were
            d["variant"] = self.variant
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Cell:
        f = d.get("factors")
        return cls(
            str(d["task"]),
            int(d["seed"]),
            str(d["condition"]),
            (int(f[0]), int(f[1])) if f else None,
            str(d.get("variant") or ""),
        )


def variant_cell(task: str, seed: int, v: Variant) -> Cell:
    return Cell(task, seed, v.base, None, v.name)


def reused_cell(cell: Cell, spec: MatrixSpec) -> Cell | None:
    """The base cell whose trained policy an execution-only variant re-rolls (None: it trains its own)."""
    v = spec.variant(cell.variant) if cell.variant else None
    return Cell(cell.task, cell.seed, v.base) if v is not None and v.execution_only else None


def proxy_cell(cell: Cell, spec: MatrixSpec) -> Cell | None:
    """The cell whose ``policy.pt`` this cell reads: the base of an execution-only variant, or (for
    ``entropy`` and a variant of it) the ``original`` proxy; None for the rest."""
    reuse = reused_cell(cell, spec)
    if reuse is not None:
        return reuse
    return Cell(cell.task, cell.seed, "original") if cell.condition == "entropy" else None


def default_factors(p: Params) -> tuple[int, int]:
    f = p.compile.factors
    return (int(f["precision"]), int(f["casual"]))


def frontier_cell(task: str, seed: int, factors: tuple[int, int], p: Params) -> Cell:
    """The cell of factor pair ``factors``: the ``espada`` cell itself when they are ``compile.factors``."""
    return Cell(task, seed, "espada", None if factors == default_factors(p) else factors)


def cell_factors(cell: Cell, p: Params) -> tuple[int, int]:
    return cell.factors if cell.factors is not None else default_factors(p)


def plan_cells(spec: MatrixSpec, p: Params) -> list[Cell]:
    """Every cell, in the order they should run: the matrix seed by seed (both tasks), each seed's
    variants after its conditions, then the frontier (paper settings first); ``original`` is added
    wherever a frontier seed lacks it. A variant brings what it needs: the base cell an execution-only
    variant re-rolls, ``original`` for a variant of ``entropy``; its paired ``original`` is the
    matrix's (``--conditions original``, or the cells of the folder it is published to)."""
    cells: list[Cell] = []
    for seed in spec.seeds:
        for task in spec.tasks:
            cells += [Cell(task, seed, c) for c in MATRIX_ORDER if c in spec.conditions]
            for v in spec.variants:  # after the conditions, with the cells they need
                need = [Cell(task, seed, "original")] if v.base == "entropy" else []  # entropy's proxy
                if v.execution_only:
                    need.append(Cell(task, seed, v.base))  # the policy it re-rolls
                cells += [c for c in dict.fromkeys(need) if c not in cells]
                cells.append(variant_cell(task, seed, v))
    if spec.frontier_task:
        grid = [(pr, ca) for pr in spec.frontier_precision for ca in spec.frontier_casual]
        grid.sort(key=lambda f: (f not in PAPER_FACTORS, f))
        for seed in spec.frontier_seeds:
            base = Cell(spec.frontier_task, seed, "original")
            if base not in cells:
                cells.append(base)
            for f in grid:
                c = frontier_cell(spec.frontier_task, seed, f, p)
                if c not in cells:
                    cells.append(c)
    return cells


def frontier_cells(spec: MatrixSpec, p: Params) -> dict[tuple[int, int], list[Cell]]:
    """Per factor pair of the sweep, its cells (one per frontier seed)."""
    if not spec.frontier_task:
        return {}
    return {
        (pr, ca): [frontier_cell(spec.frontier_task, s, (pr, ca), p) for s in spec.frontier_seeds]
        for pr in spec.frontier_precision
        for ca in spec.frontier_casual
    }


def sample_params(p: Params, spec: MatrixSpec, task: str, seed: int) -> Params:
    """Params of data seed ``seed`` of ``task``: its own sample, state only, one simulation process."""
    sp = p.sample.model_copy(update={"task": task, "seed": seed, "episodes": spec.episodes, "render": "none"})
    return p.model_copy(update={"sample": sp})


def cell_params(p: Params, spec: MatrixSpec, cell: Cell) -> Params:
    """Params a cell trains and rolls out with (training seed and environment seeds follow the data seed)."""
    if p.evaluate.profile != "cpu":
        raise ValueError(
            "espada evaluate matrix trains the state ACT (evaluate.profile: cpu); it runs on the GPU when "
            f"there is one. Got evaluate.profile: {p.evaluate.profile}"
        )
    ev = p.evaluate.model_copy(
        update={
            "seed": p.evaluate.seed + cell.seed,
            "eval_seed": p.evaluate.eval_seed + spec.seed_stride * cell.seed,
            "rollouts": spec.rollouts,
            **({"steps": spec.steps} if spec.steps else {}),
            **({"max_steps": spec.max_steps} if spec.max_steps else {}),
        }
    )
    pr, ca = cell_factors(cell, p)
    cp = p.compile.model_copy(update={"factors": {"precision": pr, "casual": ca}})
    out = sample_params(p, spec, cell.task, cell.seed).model_copy(update={"evaluate": ev, "compile": cp})
    v = spec.variant(cell.variant) if cell.variant else None
    if cell.variant and v is None:
        raise ValueError(
            f"cell {cell.task}/seed{cell.seed}/{cell.name}: no variant {cell.variant!r} in this matrix"
        )
    return v.apply(out) if v is not None else out


def key_sections(cell: Cell, p: Params, spec: MatrixSpec) -> dict[str, Any]:
    """The parameters a cell's result depends on (its cache key; the data enter by content)."""
    sections: dict[str, Any] = {
        "cell": cell.as_dict(),
        "evaluate": p.evaluate,
        "precision": spec.precision,
    }
    if cell.condition != "original":
        sections["compile"] = compile_section(p)
    v = spec.variant(cell.variant) if cell.variant else None
    if v is not None:
        sections["variant"] = {**v.model_dump(mode="json"), "execution_only": v.execution_only}
    return sections


CAMERA_OPTIONS = ("video", "vcodec", "missing_video", "require_video")
"""Compile options that cannot change a compile of a sample without cameras (the matrix's samples are
never rendered): left out of a cell's key, so changing them for a real dataset retrains nothing."""


def compile_section(p: Params) -> dict[str, Any]:
    """The ``compile`` parameters a matrix cell depends on (all but :data:`CAMERA_OPTIONS`)."""
    return {k: v for k, v in p.compile.model_dump(mode="json").items() if k not in CAMERA_OPTIONS}


def source_files(entries: tuple[str, ...]) -> tuple[Path, ...]:
    """The ``.py`` files of ``entries`` (files or folders relative to the source root), sorted, relative."""
    found: set[Path] = set()
    for e in entries:
        path = ROOT / e
        found.update(path.rglob("*.py") if path.is_dir() else [path])
    return tuple(sorted((f.relative_to(ROOT) for f in found), key=lambda f: f.as_posix()))


def code_version(entries: tuple[str, ...], stages: tuple[str, ...] = ()) -> str:
    """SHA-256 over the source of ``entries`` (files or folders) and of the pipeline ``stages`` (each its
    import closure, as its own manifests record it)."""
    from tasks.stages import STAGES

    files = set(source_files(entries)) | {f for name in stages for f in STAGES[name].code_files}
    digest = files_sha256(tuple(sorted(files, key=lambda f: f.as_posix())))
    if not stages:
        return digest
    # a stage's code files leave out the shared declarations; its interface hash covers its part of them
    parts = [digest, *(f"{name}:{STAGES[name].interface_sha256}" for name in stages)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


LABEL_STAGES = ("relations", "seed_labels", "propagate")
LABELS_CODE = ("tasks/evaluate/matrix.py", "tasks/evaluate/policy.py")
"""Besides :data:`LABEL_STAGES`' own code: the code that runs them for the matrix (:func:`make_labels`)."""


def write_folder_manifest(
    folder: Path,
    stage: str,
    files: list[Path],
    params: dict[str, Any],
    code: str,
    key: str,
    backend: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
) -> StageManifest:
    """Write ``folder/manifest.json`` for a folder the matrix built (a sample, labels or a cell): the
    stage manifest's shape, so the files' hashes are checked the way every stage output's are, with
    ``key`` (the cache key it was made under) as its fingerprint. Deterministic: no timings (those are
    in ``cell.json``)."""
    folder = Path(folder)
    outputs = [
        OutputFile(Path(f).relative_to(folder).as_posix(), tree_sha256(Path(f)), None) for f in sorted(files)
    ]
    man = StageManifest(
        stage=stage,
        fingerprint=key,
        code=code,
        params=json.loads(json.dumps(params, default=_json_default)),
        inputs=[],
        outputs=outputs,
        sha256=tree_sha256(folder),
        backend=json.loads(json.dumps(backend or {}, default=_json_default)),
        metrics=json.loads(json.dumps(metrics or {}, default=_json_default)),
    )
    (folder / MANIFEST).write_text(man.dumps())
    return man


def make_sample(out_dir: Path, p: Params) -> Path:
    """Generate the sample of ``p.sample`` into ``out_dir`` through the ``sample`` stage (published
    whole; an up to date sample is kept); returns it."""
    with execution(workers=1, progress=False):
        run_stage("sample", {}, p, Path(out_dir))
    return Path(out_dir)


def make_labels(dataset: Path, out_dir: Path, p: Params, key: str = "") -> Path:
    """ESPADA's labels of a sample (relations -> rules seed -> propagate, each through its stage) built
    beside ``out_dir`` and published whole there; returns its ``propagate`` folder (compile's input)."""
    from tasks.evaluate.policy import espada_labels

    with staging(Path(out_dir)) as tmp:
        espada_labels(Path(dataset), tmp, p)
        write_folder_manifest(
            tmp,
            "evaluate_labels",
            sorted((tmp / "propagate").glob("*.parquet")),
            {k: getattr(p, k).model_dump(mode="json") for k in ("relations", "seed_labels", "propagate")},
            code_version(LABELS_CODE, LABEL_STAGES),
            key,
        )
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
    key: str = "",
) -> dict[str, Any]:
    """Prepare, train, roll out one cell and publish its folder whole (see the module doc)."""
    import torch

    from tasks.evaluate.policy_rollout import make_env, rollout
    from tasks.evaluate.policy_train import DEVICE, load_training_data, train_policy

    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    ev = p.evaluate
    load0 = os.getloadavg()[0]
    dataset = Path(dataset)
    reuse = reused_cell(cell, spec)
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
                        "seconds": round(r.seconds, 4),
                        "policy_seconds": round(r.policy_seconds, 4),
                    }
                )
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
        policy_s = sum(r["policy_seconds"] for r in rows)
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
            "entropy": prep.entropy,
            **_variant_record(cell, spec, reuse),
            "cost": {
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
            },
        }
        (tmp / "cell.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        write_folder_manifest(
            tmp,
            CELL_STAGE,
            [tmp / f for f in CELL_FILES],
            {"key": key, **_plain(key_sections(cell, p, spec))},
            code_version(CELL_CODE, CELL_STAGES),
            key,
            backend={"device": DEVICE, "precision": spec.precision},
            metrics={"success_rate": summary["successes"] / max(len(rows), 1)},
        )
    return summary


def _reuse_base(
    base: Cell, dataset: Path, policy: Path | None, tmp: Path, ev: Any
) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
    """What an execution-only variant rolls out: its base cell's published policy and training data
    (``policy.pt`` and ``train.csv`` copied into the variant's folder); ``base`` also holds its losses."""
    from tasks.errors import MissingInputError
    from tasks.evaluate.policy import Prepared, load_trained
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
    with Path(path).open("w", newline="") as fh:
        w = csv.DictWriter(fh, list(cols), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
