"""The pipeline's stages as data: name, data folder, code, params sections, inputs and how to call them.

One table serves the Prefect flows (:mod:`flows.pipeline`), ``dvc.yaml`` (generated from it by
``espada dvc-yaml``, so the two cannot disagree about a stage's code, params or inputs) and lineage.
Each stage function is imported only when it runs: the flows module loads without torch or MuJoCo.

    SPECS["propagate"].call(inputs={"dataset": d, "seed_labels": s}, out_dir=o, params=p, episodes=[0, 1])
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from tasks.manifest import StageManifest
from tasks.params import Params

SRC = Path(__file__).resolve().parents[1]
"""Source root of the ``tasks`` and ``flows`` packages (stage code paths are relative to it)."""

SHARED_CODE = ("tasks/schemas.py", "tasks/params.py", "tasks/dataset")
"""Code every stage depends on besides its own folder (table schemas, params defaults, the reader)."""


@dataclass(frozen=True)
class StageSpec:
    name: str
    folder: str
    """Output folder under the data folder, numbered by layer (``05_propagate``)."""
    function: str
    """``module:function`` of the stage."""
    code: tuple[str, ...]
    """Source files/folders (relative to :data:`SRC`) that make the stage's code version."""
    params: tuple[str, ...]
    """Dotted ``params.yaml`` keys the stage reads (its own section, plus e.g. ``propagate.gripper``)."""
    inputs: tuple[str, ...] = ()
    """Upstream artefacts: ``dataset`` (the raw dataset) or the name of an upstream stage."""
    optional: tuple[str, ...] = ()
    """Inputs the stage can run without (it is called with ``None``)."""
    outputs: tuple[str, ...] = ()
    """Files the stage publishes in its folder (besides ``manifest.json``)."""
    shardable: bool = False
    """The function takes ``episodes=`` and a flow may fan it out per episode shard."""
    cli_options: Mapping[str, str] | None = None
    """``espada stage NAME`` option for each input (default ``--<input>``)."""
    atomic: bool = False
    """The function publishes its folder whole itself (builds it aside, renames it into place). Such
    stages are called with their final folder: some record it (compile's ``lerobot-train`` root)."""

    def resolve(self) -> Callable[..., StageManifest]:
        module, fn = self.function.split(":")
        return getattr(importlib.import_module(module), fn)

    def code_paths(self) -> tuple[Path, ...]:
        return tuple(SRC / c for c in (*self.code, *SHARED_CODE))

    def sections(self, params: Params) -> dict[str, BaseModel]:
        """The params the stage reads, by dotted key (what its cache key and ``dvc.yaml`` cover)."""
        out: dict[str, BaseModel] = {}
        for key in self.params:
            value: Any = params
            for part in key.split("."):
                value = getattr(value, part)
            out[key] = value
        return out

    def call(
        self,
        inputs: Mapping[str, Path | None],
        out_dir: Path,
        sections: Mapping[str, BaseModel],
        episodes: Sequence[int] | None = None,
    ) -> StageManifest:
        fn = self.resolve()
        args = CALLS[self.name](inputs, Path(out_dir), sections)
        if episodes is not None:
            if not self.shardable:
                raise ValueError(f"stage {self.name!r} does not take an episode subset")
            args["episodes"] = list(episodes)
        return fn(**args)

    def option(self, name: str) -> str:
        return (self.cli_options or {}).get(name, f"--{name.replace('_', '-')}")


def _sample(inputs: Mapping[str, Path | None], out: Path, s: Mapping[str, BaseModel]) -> dict[str, Any]:
    return {"out_dir": out, "params": s["sample"], "progress": False, "overwrite": True}


def _tracks(inputs: Mapping[str, Path | None], out: Path, s: Mapping[str, BaseModel]) -> dict[str, Any]:
    return {"dataset": inputs["dataset"], "out_dir": out, "params": s["tracks"]}


def _relations(inputs: Mapping[str, Path | None], out: Path, s: Mapping[str, BaseModel]) -> dict[str, Any]:
    return {
        "dataset": inputs["dataset"],
        "tracks": inputs.get("tracks"),
        "out_dir": out,
        "params": s["relations"],
    }


def _seed_labels(inputs: Mapping[str, Path | None], out: Path, s: Mapping[str, BaseModel]) -> dict[str, Any]:
    return {
        "dataset": inputs["dataset"],
        "relations": inputs.get("relations"),
        "out_dir": out,
        "params": s["seed_labels"],
        "gripper": s["propagate.gripper"],
    }


def _propagate(inputs: Mapping[str, Path | None], out: Path, s: Mapping[str, BaseModel]) -> dict[str, Any]:
    return {
        "dataset": inputs["dataset"],
        "seed_labels": inputs["seed_labels"],
        "out_dir": out,
        "params": s["propagate"],
        "progress": False,
    }


def _compile(inputs: Mapping[str, Path | None], out: Path, s: Mapping[str, BaseModel]) -> dict[str, Any]:
    return {
        "dataset": inputs["dataset"],
        "labels": inputs["propagate"],
        "out_dir": out,
        "params": s["compile"],
        "progress": False,
    }


CALLS: dict[str, Callable[[Mapping[str, Path | None], Path, Mapping[str, BaseModel]], dict[str, Any]]] = {
    "sample": _sample,
    "tracks": _tracks,
    "relations": _relations,
    "seed_labels": _seed_labels,
    "propagate": _propagate,
    "compile": _compile,
}

SPECS: dict[str, StageSpec] = {
    s.name: s
    for s in (
        StageSpec(
            "sample",
            "01_sample",
            "tasks.sample.aloha:generate_aloha",
            ("tasks/sample",),
            ("sample",),
            outputs=("meta/info.json", "sim/oracle.parquet", "sim/phases.parquet"),
            atomic=True,
        ),
        StageSpec(
            "tracks",
            "02_tracks",
            "tasks.tracks.build:build_tracks",
            ("tasks/tracks",),
            ("tracks",),
            inputs=("dataset",),
            outputs=("tracks.parquet",),
        ),
        StageSpec(
            "relations",
            "03_relations",
            "tasks.relations.compute:compute_relations",
            ("tasks/relations", "tasks/tracks"),
            ("relations",),
            inputs=("dataset", "tracks"),
            optional=("tracks",),
            outputs=("centers.parquet", "relations.parquet"),
        ),
        StageSpec(
            "seed_labels",
            "04_seed_labels",
            "tasks.seed_labels.stage:segment_seed",
            ("tasks/seed_labels", "tasks/segments.py"),
            ("seed_labels", "propagate.gripper"),
            inputs=("dataset", "relations"),
            optional=("relations",),
            outputs=("segments.parquet",),
        ),
        StageSpec(
            "propagate",
            "05_propagate",
            "tasks.propagate.stage:propagate_labels",
            ("tasks/propagate", "tasks/segments.py"),
            ("propagate",),
            inputs=("dataset", "seed_labels"),
            outputs=("segments.parquet", "frame_labels.parquet"),
            shardable=True,
            atomic=True,
        ),
        StageSpec(
            "compile",
            "06_compile",
            "tasks.compile.stage:compile_dataset",
            ("tasks/compile", "tasks/segments.py"),
            ("compile",),
            inputs=("dataset", "propagate"),
            outputs=("replicas.parquet", "compile.json"),
            cli_options={"propagate": "--labels"},
            atomic=True,
        ),
    )
}
ORDER: tuple[str, ...] = tuple(SPECS)
