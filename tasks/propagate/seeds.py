"""Seed labels for propagation: from a stage output or from a file a person wrote.

Accepted: a folder holding ``segments.parquet`` (the seed_labels stage's output), or a ``.parquet``,
``.csv`` or ``.json`` file with columns ``episode_index, start, end, label`` (half-open ``[start, end)``
frame ranges, ``label`` in ``casual`` / ``precision``). JSON may be a list of records or
``{"segments": [...]}``. Every seed episode's segments must cover it exactly.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import polars as pl

from tasks.errors import MissingInputError
from tasks.schemas import LABELS
from tasks.segments import Segment, SegmentError, check_cover

REQUIRED = ("episode_index", "start", "end", "label")


def _read_any(path: Path) -> pl.DataFrame:
    if path.is_dir():
        path = path / "segments.parquet"
        if not path.is_file():
            raise MissingInputError(f"{path}: the seed-labels folder has no segments.parquet")
    suffix = path.suffix.lower()
    if not path.is_file():
        raise MissingInputError(f"{path}: seed labels not found")
    try:
        if suffix == ".parquet":
            return pl.read_parquet(path)
        if suffix == ".csv":
            return pl.read_csv(path)
        if suffix == ".json":
            data = json.loads(path.read_text())
            if isinstance(data, Mapping):
                data = data.get("segments")
            if not isinstance(data, list):
                raise SegmentError(f'{path}: expected a list of segments or {{"segments": [...]}}')
            return pl.DataFrame(data)
    except (pl.exceptions.PolarsError, json.JSONDecodeError, OSError) as exc:
        raise SegmentError(f"{path}: cannot read seed labels ({exc})") from exc
    raise SegmentError(
        f"{path}: seed labels must be .parquet, .csv or .json (or a folder with segments.parquet)"
    )


def read_seed_labels(path: Path, lengths: Mapping[int, int]) -> dict[int, list[Segment]]:
    """Seed segments per episode, checked against the dataset's episode ``lengths``."""
    path = Path(path)
    df = _read_any(path)
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise SegmentError(f"{path}: missing column(s) {missing}; seed labels need {list(REQUIRED)}")
    for col in ("episode_index", "start", "end"):
        if not df[col].dtype.is_integer():
            raise SegmentError(f"{path}: column {col!r} has type {df[col].dtype}, expected integers")
    bad = sorted(set(df["label"].cast(pl.Utf8).to_list()) - set(LABELS))
    if bad:
        raise SegmentError(f"{path}: column 'label' has value(s) {bad}; expected one of {list(LABELS)}")
    if df.height == 0:
        raise SegmentError(f"{path}: no seed segments")
    out: dict[int, list[Segment]] = {}
    for ep, a, b, lab in df.select(REQUIRED).sort(["episode_index", "start"]).iter_rows():
        out.setdefault(int(ep), []).append(Segment(int(a), int(b), str(lab)))
    for ep, segs in out.items():
        if ep not in lengths:
            raise SegmentError(f"{path}: seed episode {ep} is not in the dataset")
        check_cover(segs, int(lengths[ep]), ep, str(path))
    return out
