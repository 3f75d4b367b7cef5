"""The pipeline's stages, each declared once: inputs, outputs, parameter sections and entry point.

Everything else is generated from these declarations: the stage's code (the import closure of its
entry module, :mod:`tasks.code`), hence its cache key and its manifest's code hash; the ``espada stage
NAME`` command and its options; ``dvc.yaml`` (command, deps, params, outs); the Prefect tasks; and the
plan of which stages a run needs. ``tests/tasks/test_stages.py`` fails when any of them disagree.

    sample -> [tracks] -> relations -> seed_labels -> propagate -> compile

A stage function has one shape, ``fn(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult``
(:mod:`tasks.contract`): it writes into the empty staging folder it is given and returns what it
wrote; hashing, the manifest, publishing and the safety checks happen in :func:`tasks.contract.run_stage`.
Nothing here imports a stage's module: listing stages costs no torch or MuJoCo import.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasks import identity
from tasks.code import closure_files, files_sha256

if TYPE_CHECKING:
    from tasks.params import Params

CONTRACT_MODULES = ("tasks.contract",)
"""Code every stage runs besides its own: the contract writes the manifest inside each output folder."""


@dataclass(frozen=True)
class Input:
    """One input of a stage."""

    name: str
    """The key in :class:`~tasks.contract.StageInputs` (``dataset``, ``tracks``, ``labels``, ...)."""
    upstream: str | None
    """The pipeline stage whose output folder this is; ``None`` for the raw dataset."""
    help: str
    required: bool = True
    parts: tuple[str, ...] = ()
    """Sub-paths the stage reads (its identity hashes only those); ``()``: the whole file or folder."""
    default: str | None = None
    """Where a run finds this input when nothing names it: a path under the data folder (a person's
    input ``espada studio`` saves there), used by ``espada run`` and in ``dvc.yaml`` when it exists."""
    present: str | None = None
    """The file under ``default`` whose existence means the default is there (``None``: ``default``
    itself)."""
    param: str | None = None
    """``section.key`` of ``params.yaml`` naming this input's file; when set, it wins over ``default``."""

    @property
    def option(self) -> str:
        return "--" + self.name.replace("_", "-")

    def named_by(self, params: Params) -> str | None:
        """The file ``params`` names for this input (:attr:`param`), if any."""
        if self.param is None:
            return None
        section, key = self.param.split(".", 1)
        value = getattr(getattr(params, section), key)
        return None if value is None else str(value)

    def default_in(self, data: Path) -> Path | None:
        """``data/default`` when it is there (see :attr:`present`), else ``None``."""
        if self.default is None:
            return None
        path = Path(data) / self.default
        return path if (path / self.present if self.present else path).is_file() else None


@dataclass(frozen=True)
class Stage:
    name: str
    folder: str
    """Output folder under the data folder, numbered by layer (``05_propagate``)."""
    entry: str
    """``module:function`` of the stage function."""
    help: str
    inputs: tuple[Input, ...] = ()
    params: tuple[str, ...] = ()
    """``params.yaml`` sections the stage reads (it is handed only these, see ``Params.restrict``)."""
    outputs: tuple[str, ...] = ()
    """Main files of its folder (documentation; a manifest lists what was actually written)."""
    subset: bool = False
    """Takes an episode subset (``--episodes``)."""
    shardable: bool = False
    """A flow may fan it out over episode shards and merge the parts (``merge`` below)."""
    merge: str | None = None
    """``module:function`` merging shard folders into the staging folder (shardable stages). Its module
    may also define ``shard_part(inputs, params, out_dir, stage_episodes)``, run on each shard instead
    of the stage function (compile: a shard needs the whole stage's episode selection), and
    ``shard_refusal(params) -> str | None``, why a call cannot be sharded (it then runs whole)."""

    @property
    def module(self) -> str:
        return self.entry.split(":")[0]

    def resolve(self) -> Callable[..., Any]:
        module, fn = self.entry.split(":")
        return getattr(importlib.import_module(module), fn)

    def resolve_merge(self) -> Callable[..., Any]:
        if self.merge is None:
            raise ValueError(f"stage {self.name!r} cannot be sharded (no merge function)")
        module, fn = self.merge.split(":")
        return getattr(importlib.import_module(module), fn)

    def resolve_shard(self) -> Callable[..., Any]:
        """What a flow runs on each shard: ``fn(inputs, params, out_dir, stage_episodes)``."""
        module = importlib.import_module(self.resolve_merge().__module__)
        if hasattr(module, "shard_part"):
            return module.shard_part
        fn = self.resolve()
        return lambda inputs, params, out_dir, stage_episodes: fn(inputs, params, out_dir)

    def shard_refusal(self, params: Params) -> str | None:
        """Why this stage cannot be sharded with ``params`` (``None``: it can)."""
        if not self.shardable:
            return f"stage {self.name!r} is not shardable"
        refusal = getattr(importlib.import_module(self.resolve_merge().__module__), "shard_refusal", None)
        return None if refusal is None else refusal(params)

    @property
    def code_modules(self) -> tuple[str, ...]:
        """The modules whose import closures are the stage's code: its entry, the contract, its merge."""
        merge = (self.merge.split(":")[0],) if self.merge else ()
        return (self.module, *CONTRACT_MODULES, *merge)

    @cached_property
    def code_files(self) -> tuple[Path, ...]:
        """Source files (relative to the source root) hashed whole for the stage's code version (and its
        ``dvc.yaml`` code deps): its closure but the shared declarations, which count only in part
        (:attr:`interface_sha256`, :mod:`tasks.identity`)."""
        files = closure_files(*self.code_modules)
        return tuple(f for f in files if f not in identity.SHARED_FILES)

    @cached_property
    def interface_sha256(self) -> str:
        """Hash of what the stage depends on in ``tasks/params/`` and ``tasks/stages.py``: its params
        sections' schema and code, its declaration without help text, the contract version."""
        return identity.interface_sha256(self)

    @cached_property
    def code_sha256(self) -> str:
        return identity.code_sha256(files_sha256(self.code_files), self.interface_sha256)

    def input(self, name: str) -> Input:
        for i in self.inputs:
            if i.name == name:
                return i
        raise KeyError(name)


DATASET = "LeRobot dataset root (v2.1 or v3.0), or a hub repo id (user/name)."

STAGES: dict[str, Stage] = {
    s.name: s
    for s in (
        Stage(
            "sample",
            "01_sample",
            "tasks.sample.stage:generate_sample",
            "Simulated scripted ALOHA demonstrations (params.yaml's sample section) as a LeRobot dataset.",
            params=("sample",),
            outputs=("meta", "data", "sim/phases.parquet", "sim/oracle.parquet", "sim/cameras.json"),
        ),
        Stage(
            "tracks",
            "02_tracks",
            "tasks.tracks.build:build_tracks",
            "Per-frame entity masks per camera (backend from params: oracle = the simulator's masks).",
            inputs=(
                Input("dataset", None, DATASET, parts=("meta", "videos", "sim/oracle.parquet")),
                Input(
                    "keyframes",
                    None,
                    "YAML/JSON of user boxes or points at chosen frames (grounded_sam2 seeding and "
                    "correction; the pipeline passes tracks.keyframes, else DATA/labels/keyframes.yaml).",
                    required=False,
                    default="labels/keyframes.yaml",
                    param="tracks.keyframes",
                ),
            ),
            params=("tracks",),
            outputs=("tracks.parquet",),
            subset=True,
        ),
        Stage(
            "relations",
            "03_relations",
            "tasks.relations.compute:compute_relations",
            "center_3d per entity (Eq. 1) and gripper-object distances r_t (Eq. 2), per frame and camera.",
            inputs=(
                Input(
                    "dataset",
                    None,
                    DATASET,
                    parts=("meta", "sim/oracle.parquet", "sim/cameras.json"),
                ),
                Input("tracks", "tracks", "tracks stage folder (relations.source: camera).", required=False),
            ),
            params=("relations",),
            outputs=("centers.parquet", "relations.parquet"),
            subset=True,
        ),
        Stage(
            "seed_labels",
            "04_seed_labels",
            "tasks.seed_labels.stage:segment_seed",
            "Casual/precision segments of the seed episode (rules, or llm with a VLM summary).",
            inputs=(
                Input("dataset", None, DATASET, parts=("meta", "data", "videos")),
                Input(
                    "relations",
                    "relations",
                    "relations stage folder; omit for proprioception only.",
                    required=False,
                ),
                Input(
                    "manual",
                    None,
                    "a person's seed labels (an espada studio labels/seed folder, or a .csv/.json/.parquet "
                    "segments file): published as given instead of segmenting (espada run passes DATA/labels/seed).",
                    required=False,
                    default="labels/seed",
                    present="segments.parquet",
                ),
            ),
            params=("seed_labels", "gripper"),
            outputs=("segments.parquet",),
            subset=True,
        ),
        Stage(
            "propagate",
            "05_propagate",
            "tasks.propagate.stage:propagate_labels",
            "Carry seed labels to every episode by banded DTW, then force precision around gripper events.",
            inputs=(
                Input("dataset", None, DATASET, parts=("meta", "data")),
                Input(
                    "seed_labels",
                    "seed_labels",
                    "seed_labels stage folder, or a .parquet/.csv/.json segments file a person wrote.",
                ),
                Input(
                    "relations",
                    "relations",
                    "relations stage folder (r_t), for propagate.boundary_events: [relation]; optional.",
                    required=False,
                ),
            ),
            params=("propagate", "gripper"),
            outputs=("segments.parquet", "frame_labels.parquet"),
            subset=True,
            shardable=True,
            merge="tasks.propagate.stage:merge_parts",
        ),
        Stage(
            "compile",
            "06_compile",
            "tasks.compile.stage:compile_dataset",
            "The accelerated LeRobot dataset: RBD replicas, stride-end actions, Eq. 4 chunk horizon.",
            inputs=(
                Input("dataset", None, DATASET, parts=("meta", "data", "videos", "sim/oracle.parquet")),
                Input(
                    "labels",
                    "propagate",
                    "propagate stage folder (frame_labels.parquet or segments.parquet), or one such file.",
                ),
                Input(
                    "relations",
                    "relations",
                    "relations stage folder (gripper center_3d), for compile.contact_factor without a "
                    "simulator oracle (compile.contact_source); optional.",
                    required=False,
                ),
            ),
            params=("compile",),
            outputs=("replicas.parquet", "compile.json", "meta", "data"),
            subset=True,
            shardable=True,
            merge="tasks.compile.shards:merge_parts",
        ),
    )
}
ORDER: tuple[str, ...] = tuple(STAGES)


def plan_stages(params: Params, sample: bool, oracle: tuple[bool, bool]) -> dict[str, str | None]:
    """Each stage in order, with ``None`` when it runs or the reason it is skipped.

    ``sample``: whether the run generates the simulated sample (no user dataset); ``oracle``: whether
    the dataset has simulator world positions and per-camera masks (``sim/oracle.parquet``).
    """
    world, camera = oracle
    need_tracks = params.relations.source == "camera"
    plan: dict[str, str | None] = {"sample": None if sample else "a user dataset was given"}
    if not need_tracks:
        plan["tracks"] = "relations.source is 'world': simulator positions need no tracking"
    elif params.tracks.backend == "oracle" and not camera:
        plan["tracks"] = (
            "tracks.backend is 'oracle' but the dataset has no per-camera simulator masks "
            "(sim/oracle.parquet camera rows; sample with render: top) and no perception backend is set"
        )
    else:
        plan["tracks"] = None
    if params.relations.source == "world":
        plan["relations"] = None if world else "the dataset has no sim/oracle.parquet world positions"
    else:
        plan["relations"] = (
            None if plan["tracks"] is None else "relations.source is 'camera' and tracks are skipped"
        )
    plan["seed_labels"] = None
    plan["propagate"] = None
    plan["compile"] = None
    return plan


def oracle_rows(dataset: Path | None, params: Params) -> tuple[bool, bool]:
    """Whether the dataset's ``sim/oracle.parquet`` has (world rows, camera rows).

    For the sample not yet generated (``dataset=None``) the answer follows from ``params.sample``.
    """
    if dataset is None:
        return True, params.sample.render != "none"
    path = Path(dataset) / "sim" / "oracle.parquet"
    if not path.is_file():
        return False, False
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    cams = pq.read_table(path, columns=["camera"]).column("camera")
    world = pc.sum(pc.equal(cams, "world")).as_py() or 0
    return world > 0, world < len(cams)
