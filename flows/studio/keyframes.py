"""Tracking keyframes drawn on the page, kept in the ``tracks.keyframes`` file Grounded-SAM2 reads.

The file is the YAML list :mod:`tasks.tracks.keyframes` defines (``episode, frame, entity, camera,
box``). A save replaces the record with the same episode, camera, frame and entity, keeps every other
record as it was (including ones a person typed, with ``points``), checks the whole list with
:func:`tasks.tracks.keyframes.load_keyframes` (entities must be in ``tracks.entities``) and writes
it atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from tasks.errors import InputError
from tasks.schemas import atomic_path
from tasks.tracks.keyframes import Keyframe, load_keyframes


def read_records(path: Path) -> list[dict[str, Any]]:
    if not Path(path).is_file():
        return []
    try:
        raw = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if isinstance(raw, dict) and "keyframes" in raw:
        raw = raw["keyframes"]
    if raw is None:
        return []
    if not isinstance(raw, list):
        raise InputError(f"{path}: expected a list of keyframes, got {type(raw).__name__}")
    return [dict(r) for r in raw]


def _key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (_int(r.get("episode", -1)), r.get("camera"), _int(r.get("frame", -1)), r.get("entity"))


def _int(v: Any) -> int:
    """A record's episode or frame (one a person typed wrong sorts first; the file check names it)."""
    return v if isinstance(v, int) and not isinstance(v, bool) else -1


def write_records(path: Path, records: list[dict[str, Any]], entities: list[str]) -> list[dict[str, Any]]:
    """Validate ``records`` as a keyframe file and write it atomically; return them."""
    path = Path(path)
    records = sorted(records, key=lambda r: (_key(r)[0], _key(r)[2], str(r.get("entity"))))
    text = (
        "# Tracking keyframes (tracks.keyframes), written by espada studio; format: tasks/tracks/keyframes.py\n"
        + yaml.safe_dump(records, sort_keys=False, default_flow_style=None)
    )
    with atomic_path(path) as tmp:
        tmp.write_text(text)
        load_keyframes(tmp, entities)  # the check the tracks stage runs; raises naming the record
    return records


def save_box(
    path: Path,
    entities: list[str],
    episode: int,
    frame: int,
    entity: str,
    camera: str | None,
    box: list[float],
) -> list[dict[str, Any]]:
    rec = Keyframe(
        episode=episode, frame=frame, entity=entity, camera=camera, box=tuple(round(float(v), 1) for v in box)
    ).model_dump(exclude_none=True, mode="json")
    if entity not in entities:
        raise InputError(f"entity {entity!r} is not one of tracks.entities {entities}")
    records = [r for r in read_records(path) if _key(r) != _key(rec)]
    return write_records(path, [*records, rec], entities)


def delete_box(
    path: Path, entities: list[str], episode: int, frame: int, entity: str, camera: str | None
) -> list[dict[str, Any]]:
    key = (episode, camera, frame, entity)
    records = read_records(path)
    kept = [r for r in records if _key(r) != key]
    if len(kept) == len(records):
        raise InputError(f"{path}: no keyframe for {entity!r} at episode {episode}, frame {frame}")
    return write_records(path, kept, entities)
