"""Typed ``params.yaml``: one frozen pydantic model per stage section, parsed once at the entry point.

Each section's model is a module of its own (``tasks/params/propagate.py`` holds ``PropagateParams``), so
a stage's code identity covers its own sections' definitions and nothing else (``tasks/identity.py``);
this package re-exports them all: ``from tasks.params import Params, PropagateParams, load_params``.

``load_params(path, overrides)`` rejects unknown keys, wrong types (strictly: ``rho: true`` is not
1.0, ``"5"`` is not 5), out-of-range values, duplicate YAML keys and non-UTF-8 files before any stage
runs, naming the offending key (``propagate.rho: ...``). ``overrides`` are lerobot-style
``--section.key=value`` flags. A stage is handed :meth:`Params.restrict` of the sections it declares
(``tasks/stages.py``), and ``dvc.yaml`` lists exactly those sections as the stage's params.
"""

from __future__ import annotations

from tasks.params.compile import CompileParams, VideoCodec
from tasks.params.dataset import DatasetParams
from tasks.params.evaluate import EvaluateParams
from tasks.params.gripper import GripperParams
from tasks.params.loading import MAX_YAML_NODES, YamlLoader, apply_overrides, load_params, read_yaml
from tasks.params.model import MOVED, Params, ParamsError, Undeclared, UndeclaredParamsError, parse_params
from tasks.params.propagate import PropagateParams
from tasks.params.relations import (
    DISTORTION_COUNTS,
    DISTORTION_NAMES,
    Distortion,
    RelationsParams,
    parse_distortion,
)
from tasks.params.sample import SampleParams
from tasks.params.seed_labels import LlmParams, RulesParams, SeedLabelsParams, VlmParams
from tasks.params.tracks import DepthParams, EntityPrompt, GroundedSam2Params, TracksParams

__all__ = [
    "DISTORTION_COUNTS",
    "DISTORTION_NAMES",
    "MAX_YAML_NODES",
    "MOVED",
    "CompileParams",
    "DatasetParams",
    "DepthParams",
    "Distortion",
    "EntityPrompt",
    "EvaluateParams",
    "GripperParams",
    "GroundedSam2Params",
    "LlmParams",
    "Params",
    "ParamsError",
    "PropagateParams",
    "RelationsParams",
    "RulesParams",
    "SampleParams",
    "SeedLabelsParams",
    "TracksParams",
    "Undeclared",
    "UndeclaredParamsError",
    "VideoCodec",
    "VlmParams",
    "YamlLoader",
    "apply_overrides",
    "load_params",
    "parse_distortion",
    "parse_params",
    "read_yaml",
]
