"""What ``espada run`` would do, decided without Prefect: which stages apply, with which inputs, and
which are already up to date.

``plan_run(cfg, params)`` walks the stages in order (:data:`tasks.stages.ORDER`), prepares each one
whose inputs exist (:func:`tasks.contract.prepare`: output checks, input hashes, fingerprint) and stops
preparing at the first stage that must run, since the stages after it read what it will write. When
every stage is up to date the run is a no-op: ``espada run`` says so and exits without starting a
Prefect server, the way ``dvc repro`` says "nothing to do".

    cfg = RunConfig.make(".")
    plan = plan_run(cfg, load_params(cfg.params_path))
    plan.up_to_date, [s.state for s in plan.stages]
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tasks.contract import Prepared, prepare
from tasks.errors import InputError
from tasks.params import Params
from tasks.stages import ORDER, STAGES, oracle_rows, plan_stages

DEFAULT_SHARDS = 2
PERSON_SEED = str(STAGES["seed_labels"].input("manual").default)
"""A person's seed labels inside the data folder (``espada studio`` saves them here): when present, the
seed_labels stage publishes them as they are instead of segmenting (declared as ``Input.default``)."""
PERSON_KEYFRAMES = str(STAGES["tracks"].input("keyframes").default)
"""Tracking keyframes a person drew in ``espada studio`` (its default file, inside the data folder): the
tracks stage's ``keyframes`` input when ``tracks.keyframes`` names no file (``Input.default``)."""


@dataclass(frozen=True)
class RunConfig:
    """Where a run reads and writes. Relative paths are taken from ``project``."""

    project: Path
    data: Path
    params_path: Path | None
    dataset: Path | None = None
    """A user dataset; ``None`` runs the sample stage."""
    origin: Mapping[str, str] = field(default_factory=dict)
    """Where ``dataset`` came from when named by hub repo id (``repo_id``, ``revision``)."""
    episodes: tuple[int, ...] | None = None
    overrides: tuple[str, ...] = ()
    """``--section.key=value`` parameter overrides."""
    shards: int = DEFAULT_SHARDS
    workers: int = 2
    record_dvc: bool = True
    wait: float | None = 0.0
    """Seconds to wait for another run holding the data folder (``None``: forever)."""
    project_dataset: bool = False
    """The dataset and episodes are those ``params.yaml``'s ``dataset`` section names (``espada init``),
    so this run is the project's ``dvc.yaml`` pipeline, under ``data/<name>/``."""

    @classmethod
    def make(
        cls,
        project: str | Path = ".",
        data: str | Path | None = None,
        params: str | Path | None = "params.yaml",
        dataset: str | Path | None = None,
        shards: int = DEFAULT_SHARDS,
        record_dvc: bool = True,
        wait: float | None = 0.0,
        episodes: Sequence[int] | None = None,
        overrides: Sequence[str] = (),
        workers: int = 2,
        origin: Mapping[str, str] | None = None,
        project_dataset: bool = False,
    ) -> RunConfig:
        root = Path(project).resolve()
        ds = under(root, dataset) if dataset else None
        if data is None:
            data_dir = root / "data" if ds is None else root / "data" / ds.name
        else:
            data_dir = under(root, data)
        params_path = under(root, params) if params else None
        if params_path is not None and not params_path.is_file() and params == "params.yaml":
            params_path = None  # no project params.yaml: the defaults
        return cls(
            root,
            data_dir,
            params_path,
            ds,
            dict(origin or {}),
            tuple(episodes) if episodes is not None else None,
            tuple(overrides),
            max(1, shards),
            max(1, workers),
            record_dvc,
            wait,
            project_dataset,
        )

    @property
    def cache(self) -> Path:
        return Path(os.environ.get("ESPADA_CACHE", self.project / ".espada-cache"))

    def out(self, stage: str) -> Path:
        return self.data / STAGES[stage].folder

    @property
    def raw(self) -> Path:
        return self.dataset if self.dataset is not None else self.out("sample")

    @property
    def is_dvc_pipeline(self) -> bool:
        """True when this run produces exactly what ``dvc.yaml`` describes (so DVC may record it)."""
        sample = self.dataset is None and self.episodes is None and self.data == self.project / "data"
        return (
            (sample or self.project_dataset)
            and not self.overrides
            and self.params_path == self.project / "params.yaml"
            and (self.project / "dvc.yaml").is_file()
        )


def under(root: Path, p: str | Path) -> Path:
    p = Path(p).expanduser()
    return (p if p.is_absolute() else root / p).resolve()


@dataclass
class PlannedStage:
    stage: str
    reason: str | None = None
    """Why the stage is skipped (``None``: it applies)."""
    prepared: Prepared | None = None
    """Set when its inputs exist; ``prepared.up_to_date`` says whether it needs to run."""

    @property
    def state(self) -> str:
        if self.reason is not None:
            return "Skipped"
        if self.prepared is not None and self.prepared.up_to_date:
            return "Cached"
        return "Pending"


@dataclass
class RunPlan:
    stages: list[PlannedStage]

    @property
    def up_to_date(self) -> bool:
        return all(s.state in ("Cached", "Skipped") for s in self.stages)


def stage_inputs(cfg: RunConfig, params: Params, stage: str, ran: Sequence[str]) -> dict[str, Path | None]:
    """The inputs of ``stage`` in a run: the raw dataset, the folders of upstream stages that apply,
    and the declared person inputs (``Input.param``, else ``Input.default`` when it exists: the tracks
    stage's keyframes, the seed_labels stage's manual seed)."""
    inputs: dict[str, Path | None] = {}
    for inp in STAGES[stage].inputs:
        if inp.upstream is None and inp.name == "dataset":
            inputs[inp.name] = cfg.raw
        elif inp.param is not None or inp.default is not None:
            named = inp.named_by(params)
            inputs[inp.name] = under(cfg.project, named) if named else inp.default_in(cfg.data)
        elif inp.upstream is not None and inp.upstream in ran:
            inputs[inp.name] = cfg.out(inp.upstream)
        elif not inp.required:
            inputs[inp.name] = None
        else:
            raise InputError(f"stage {stage!r} needs the output of {inp.upstream!r}, which does not run")
    return inputs


def stage_episodes(cfg: RunConfig, params: Params, stage: str) -> list[int] | None:
    """The run's ``--episodes`` as the stage takes them. seed_labels segments the seed episode: the
    configured one, which must be in the subset, or the subset's first."""
    if cfg.episodes is None or not STAGES[stage].subset:
        return None
    if stage != "seed_labels":
        return list(cfg.episodes)
    return [seed_episode_of(cfg.episodes, params)]


def seed_episode_of(episodes: Sequence[int], params: Params) -> int:
    """The episode seed_labels segments in a run of the subset ``episodes``: the configured one, which
    must be in the subset, or the subset's first (``dvc.yaml`` of a project dataset names it too)."""
    seed = params.seed_labels.seed_episode
    if seed is None:
        return min(episodes)
    if seed not in episodes:
        raise InputError(
            f"seed_labels.seed_episode {seed} is not among --episodes {list(episodes)}; pass "
            f"--seed_labels.seed_episode=N for one of them"
        )
    return seed


def plan_run(cfg: RunConfig, params: Params) -> RunPlan:
    """Which stages apply, and which of them are up to date (see the module docstring)."""
    sample = cfg.dataset is None
    reasons = plan_stages(params, sample, oracle_rows(None if sample else cfg.dataset, params))
    planned: list[PlannedStage] = []
    ran: list[str] = []
    blocked = False
    for name in ORDER:
        reason = reasons[name]
        if reason is not None:
            planned.append(PlannedStage(name, reason))
            continue
        step = PlannedStage(name)
        planned.append(step)
        ran.append(name)
        if blocked:
            continue
        inputs = stage_inputs(cfg, params, name, ran[:-1])
        if any(p is not None and not Path(p).exists() for p in inputs.values()):
            blocked = True  # an upstream output that does not exist yet: this stage must run after it
            continue
        step.prepared = prepare(
            name,
            inputs,
            params,
            cfg.out(name),
            stage_episodes(cfg, params, name),
            origins={"dataset": dict(cfg.origin)} if cfg.origin else None,
        )
        if not step.prepared.up_to_date:
            blocked = True
    return RunPlan(planned)


def check_data_folder(data: Path, dataset: Path | None) -> None:
    """Refuse a ``--data`` folder that is the dataset or lies inside it, or cannot be written, before
    anything is written (the run's lock, ``.runs``, a stage folder would otherwise land in the person's
    dataset, or fail with a traceback)."""
    from tasks.contract import OutputError

    d = Path(data).resolve()
    if dataset is not None:
        ds = Path(dataset).resolve()
        if d == ds or ds in d.parents:
            how = "is" if d == ds else "lies inside"
            raise OutputError(
                f"--data {d} {how} the dataset {ds}; refusing to write the run's stage folders and lock "
                "there. Choose a data folder outside the dataset"
            )
    existing = d
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(
            f"--data {d}: {existing} is not writable; a run writes its stage folders, lock and .runs/ there. "
            "Choose a writable data folder"
        )
