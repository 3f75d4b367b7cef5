"""The studio's request bodies: strict, bounded pydantic models, read the way the CLI reads its inputs.

A body must be ``application/json``, at most :data:`MAX_BODY_BYTES`, nested at most :data:`MAX_DEPTH`
deep (checked on the raw bytes before parsing, so a 100,000-deep document never reaches the parser),
and hold only finite numbers (``1e999``, ``NaN`` and ``Infinity`` are refused). Integers are strict, as
in ``params.yaml`` (:mod:`tasks.params`): ``0.7``, ``false`` and ``"0"`` are not frame numbers. Every
refusal is a :class:`BodyError` naming the route, the field and what was expected.

    body = read_body(LabelsBody, raw, content_type, "POST /api/labels/1")
"""

from __future__ import annotations

import json
import math
import re
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tasks.errors import EspadaError
from tasks.schemas import LABELS

MAX_BODY_BYTES = 1 << 20
MAX_DEPTH = 8
MAX_SEGMENTS = 10_000
MAX_NAME = 256
MAX_INDEX = 10**9

Index = Annotated[int, Field(ge=0, le=MAX_INDEX)]
Name = Annotated[str, Field(min_length=1, max_length=MAX_NAME)]
Coord = Annotated[float, Field(allow_inf_nan=False)]


class StudioRequestError(EspadaError, ValueError):
    """A request the studio refuses; ``status`` is the HTTP status it answers with."""

    status = 400

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        if status is not None:
            self.status = status


class BodyError(StudioRequestError):
    """A request body that is not what the route expects."""


class _Body(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)


class SegmentBody(_Body):
    start: Index
    end: Index
    label: Literal[LABELS]  # type: ignore[valid-type]


class LabelsBody(_Body):
    mode: Literal["seed", "add_seed", "reviewed", "remove_seed"]
    segments: Annotated[list[SegmentBody], Field(max_length=MAX_SEGMENTS)] | None = None


class KeyframeKey(_Body):
    episode: Index
    frame: Index
    entity: Name
    camera: Name | None = None


class KeyframeBody(KeyframeKey):
    box: Annotated[list[Coord], Field(min_length=4, max_length=4)]
    """``[x0, y0, x1, y1]`` in pixels of the camera's frame."""


class EmptyBody(_Body):
    """Routes that take no parameters (``POST /api/propagate``, ``POST /api/coverage``)."""


B = TypeVar("B", bound=_Body)
_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)


def json_depth(raw: bytes) -> int:
    """How deep arrays and objects nest in ``raw`` (strings ignored), without parsing it."""
    bare = np.frombuffer(_STRING.sub(b'""', raw), dtype=np.uint8)
    if bare.size == 0:
        return 0
    step = np.isin(bare, (ord("["), ord("{"))).astype(np.int64) - np.isin(bare, (ord("]"), ord("}")))
    return int(np.cumsum(step).max(initial=0))


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise BodyError(f"the number {text[:40]} is not finite")
    return value


def _constant(name: str) -> Any:
    raise BodyError(f"{name} is not a number JSON bodies may hold")


def parse_json(raw: bytes, content_type: str | None, where: str) -> Any:
    """``raw`` as JSON, refused (naming ``where``) unless it is bounded, finite ``application/json``."""
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if media != "application/json":
        raise BodyError(f"{where}: the body must be application/json (got {media or 'no type'!r})", 415)
    if len(raw) > MAX_BODY_BYTES:
        raise BodyError(f"{where}: the body has {len(raw)} bytes; at most {MAX_BODY_BYTES} are read", 413)
    if not raw.strip():
        return {}
    depth = json_depth(raw)
    if depth > MAX_DEPTH:
        raise BodyError(f"{where}: the body nests {depth} deep; at most {MAX_DEPTH} levels are read")
    try:
        return json.loads(raw, parse_float=_finite, parse_constant=_constant)
    except BodyError as exc:
        raise BodyError(f"{where}: {exc}") from None
    except (ValueError, RecursionError) as exc:
        raise BodyError(f"{where}: the body is not JSON ({str(exc)[:120]})") from None


def _loc(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "body"


def validate_body(model: type[B], doc: Any, where: str) -> B:
    """``doc`` as ``model``; the first problem as one line: route, field, expectation, what was sent."""
    if not isinstance(doc, dict):
        raise BodyError(f"{where}: the body must be a JSON object, got {type(doc).__name__}")
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        got = repr(err.get("input"))
        got = got if len(got) <= 60 else got[:57] + "..."
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise BodyError(
            f"{where}: {_loc(tuple(err['loc']))}: {err['msg'].lower()}, got {got}{more}"
        ) from None


def read_body(model: type[B], raw: bytes, content_type: str | None, where: str) -> B:
    return validate_body(model, parse_json(raw, content_type, where), where)
