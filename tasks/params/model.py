"""The whole ``params.yaml`` (:class:`Params`), a stage's view of it, and strict validation of a document."""

from __future__ import annotations

import json
from typing import Any

from pydantic import ValidationError

from tasks.errors import EspadaError
from tasks.params.base import _Section
from tasks.params.compile import CompileParams
from tasks.params.dataset import DatasetParams
from tasks.params.evaluate import EvaluateParams
from tasks.params.gripper import GripperParams
from tasks.params.propagate import PropagateParams
from tasks.params.relations import RelationsParams
from tasks.params.sample import SampleParams
from tasks.params.seed_labels import SeedLabelsParams
from tasks.params.tracks import TracksParams


class Params(_Section):
    """The whole ``params.yaml``."""

    dataset: DatasetParams = DatasetParams()
    sample: SampleParams = SampleParams()
    tracks: TracksParams = TracksParams()
    relations: RelationsParams = RelationsParams()
    seed_labels: SeedLabelsParams = SeedLabelsParams()
    gripper: GripperParams = GripperParams()
    propagate: PropagateParams = PropagateParams()
    compile: CompileParams = CompileParams()
    evaluate: EvaluateParams = EvaluateParams()

    def section_dump(self, keys: tuple[str, ...]) -> dict[str, Any]:
        """The named sections as JSON-able values (what a stage's manifest and cache key record)."""
        return {key: getattr(self, key).model_dump(mode="json") for key in keys}

    def restrict(self, keys: tuple[str, ...], stage: str) -> Params:
        """A copy in which only the sections ``keys`` can be read; any other raises naming the stage.

        A stage is handed this view, so a stage reading a section it does not declare (whose changes
        would then not invalidate its cache or its DVC stage) fails loudly instead of going stale.
        """
        unknown = sorted(set(keys) - set(type(self).model_fields))
        if unknown:
            raise ValueError(f"stage {stage!r} declares unknown params section(s) {unknown}")
        values: dict[str, Any] = {
            name: getattr(self, name) if name in keys else Undeclared(stage, name, keys)
            for name in type(self).model_fields
        }
        return type(self).model_construct(None, **values)


class Undeclared:
    """Stands in for a params section a stage did not declare (see :meth:`Params.restrict`)."""

    def __init__(self, stage: str, section: str, declared: tuple[str, ...]) -> None:
        self._where = (stage, section, declared)

    def __getattr__(self, name: str) -> Any:
        stage, section, declared = object.__getattribute__(self, "_where")
        raise UndeclaredParamsError(
            f"stage {stage!r} read params section {section!r} ({section}.{name}) but declares only "
            f"{list(declared)}; add it to the stage's params in tasks/stages.py"
        )


class UndeclaredParamsError(RuntimeError):
    """A stage read a params section it does not declare: a bug in the stage table, not user input."""


class ParamsError(EspadaError, ValueError):
    """``params.yaml`` is invalid; the message names the file and the key."""


MOVED = {
    ("propagate", "gripper"): "gripper",
    ("propagate", "workers"): "is an execution option now (the --workers flag), not a parameter",
    ("sample", "workers"): "is an execution option now (the --workers flag), not a parameter",
    ("tracks", "episodes"): "is the --episodes option now (every stage and espada run take it)",
    ("compile", "require_video"): "is compile.missing_video now (drop_camera, drop_episodes or fail)",
}
"""Keys that moved or became execution options (``--workers``), with a message instead of 'extra input'."""


def _moved_keys(data: dict[str, Any], where: str) -> None:
    for (section, key), target in MOVED.items():
        if isinstance(data.get(section), dict) and key in data[section]:
            what = target if " " in target else f"moved to the top-level section {target!r}"
            raise ParamsError(f"{where}: {section}.{key} {what}")
    video = data.get("compile", {}).get("video") if isinstance(data.get("compile"), dict) else None
    if isinstance(video, bool):
        raise ParamsError(
            f"{where}: compile.video is {video!r}; it is one of reference, reencode or none now "
            "(true was reencode, false none)"
        )


def parse_params(data: dict[str, Any] | None, where: str = "params.yaml") -> Params:
    """Validate a params document strictly: types as written (``rho: true`` is not 1.0, ``episodes: "5"``
    is not 5), unknown keys rejected, each error naming the dotted key."""
    data = {k: v for k, v in (data or {}).items() if v is not None}  # an empty section: its defaults
    _moved_keys(data, where)
    try:
        doc = json.dumps(data)
    except (TypeError, ValueError) as exc:
        raise ParamsError(
            f"{where}: a value is not plain data (numbers, strings, lists, mappings): {exc}"
        ) from exc
    try:
        return Params.model_validate_json(doc, strict=True)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(
                str(p) for p in err["loc"] if not str(p).startswith(("function-", "json-or-python"))
            )
            lines.append(f"  {key}: {err['msg']} (got {err.get('input')!r})")
        raise ParamsError(f"{where}: invalid parameters\n" + "\n".join(lines)) from None
