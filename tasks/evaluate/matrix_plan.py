"""The evaluation matrix's plan: its spec, its cells and the parameters each cell runs with.

    spec = MatrixSpec(tasks=("transfer_cube", "insertion"), seeds=(0, 1, 2))
    for cell in plan_cells(spec, params):            # original, espada, ... then the frontier
        cell_params(params, spec, cell), key_sections(cell, params, spec)

A **cell** is (task, data seed, condition[, RBD factors]). Data seed ``k`` is a freshly generated
sample (``sample.seed = k``, ``spec.episodes`` scripted episodes); within it every condition trains
from ``evaluate.seed + k`` and rolls out from the same environment seeds ``eval_seed + 1000 k + i``,
``i < spec.rollouts``, so conditions of one seed are paired rollout by rollout. Conditions are those of
:mod:`tasks.evaluate.conditions` (``espada-truth`` compiles from the simulator's ground-truth phases).
The **frontier** cells are ``espada`` with other factor pairs (``precision`` x ``casual``), each with
the ``K'`` of its own compile; the pair equal to ``compile.factors`` is the ``espada`` cell itself.
A **variant** (:class:`Variant`, ``--variants 'NAME=BASE --section.key=value ...'``) is a base condition
with parameter overrides, a cell of its own named ``NAME`` on every task and data seed of the matrix; one
that overrides only :data:`EXECUTION_KEYS` is not trained: it rolls out its base cell's ``policy.pt``
again on the same environment seeds (the base cell is a dependency, as ``original`` is of ``entropy``).
Running a cell is :mod:`tasks.evaluate.matrix`.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasks.evaluate.conditions import CONDITIONS
from tasks.params import Params, ParamsError, apply_overrides, parse_params

CELL_STAGE = "evaluate_cell"
TASKS = ("transfer_cube", "insertion")
MATRIX_ORDER = ("original", "espada", "espada-truth", "uniform2x", "entropy")
"""Order in which a seed's cells run (``entropy`` needs ``original``'s policy)."""
PAPER_FACTORS = ((1, 3), (2, 4))
"""The paper's settings (precision, casual): 1/3 and 2/4 (its Table of BiGym results; 2/4 in ALOHA)."""
CELL_FILES = ("rollouts.csv", "train.csv", "cell.json", "policy.pt")
ROLLOUT_COLUMNS = (
    "task",
    "seed",
    "condition",
    "rollout",
    "env_seed",
    "success",
    "length",
    "max_reward",
)
"""``rollouts.csv``: what a rollout did (deterministic). Its seconds go to the cell's run record."""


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
