"""Segment utilities shared by every stage that reads or writes ``segments`` tables.

A segmentation of an episode of ``T`` frames is an ordered list of half-open spans
``[start, end)`` labelled ``casual`` or ``precision`` that together cover ``[0, T)`` exactly. Three
views of it are used across the pipeline, and this module converts between them:

* ``list[Segment]`` — what segmenters produce and what metrics compare;
* a per-frame ``int8`` code array (``0`` casual, ``1`` precision, ``-1`` not covered);
* rows of the ``segments`` table (:data:`tasks.schemas.SEGMENTS`), one per segment.

Gripper-event precision forcing lives in :mod:`tasks.gripper`.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from tasks.errors import EspadaError
from tasks.schemas import LABELS, SEGMENTS, conform

CASUAL, PRECISION, UNCOVERED = 0, 1, -1
"""Per-frame label codes (``LABELS[code]`` for the covered ones)."""


class SegmentError(EspadaError, ValueError):
    """A segmentation does not cover its episode exactly; the message names the episode and frames."""


class Segment(NamedTuple):
    """One labelled span ``[start, end)`` of an episode."""

    start: int
    end: int
    label: str

    @property
    def length(self) -> int:
        return self.end - self.start


# -- conversions --------------------------------------------------------------------------------------
def label_code(label: str) -> int:
    try:
        return LABELS.index(label)
    except ValueError:
        raise SegmentError(f"label {label!r} is not one of {LABELS}") from None


def segments_to_codes(segments: Iterable[Segment], length: int) -> np.ndarray:
    """Per-frame codes for ``segments`` over ``[0, length)``; frames no segment covers are ``-1``.

    Segments are clipped to ``[0, length)``; where segments overlap the later one wins (use
    :func:`check_cover` first when overlaps must be errors).
    """
    codes = np.full(length, UNCOVERED, dtype=np.int8)
    for s in segments:
        a, b = max(0, int(s.start)), min(length, int(s.end))
        if b > a:
            codes[a:b] = label_code(s.label)
    return codes


def codes_to_segments(codes: np.ndarray) -> list[Segment]:
    """Maximal runs of equal codes as segments; runs of ``-1`` (uncovered) are left out."""
    codes = np.asarray(codes)
    if codes.size == 0:
        return []
    change = np.flatnonzero(np.diff(codes)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [codes.size]])
    return [
        Segment(int(a), int(b), LABELS[int(codes[a])])
        for a, b in zip(starts, ends, strict=True)
        if codes[a] >= 0
    ]


def merge_adjacent(segments: Sequence[Segment]) -> list[Segment]:
    """Join touching segments that carry the same label (what 'one segment' means in the metrics)."""
    out: list[Segment] = []
    for s in sorted(segments, key=lambda s: s.start):
        if out and out[-1].label == s.label and out[-1].end == s.start:
            out[-1] = Segment(out[-1].start, s.end, s.label)
        else:
            out.append(Segment(int(s.start), int(s.end), s.label))
    return out


def check_cover(
    segments: Sequence[Segment], length: int, episode: int | str = "?", where: str = "segments"
) -> None:
    """Raise :class:`SegmentError` unless ``segments`` cover ``[0, length)`` exactly, without overlap."""
    if length <= 0:
        raise SegmentError(f"{where}: episode {episode} has length {length}; expected at least one frame")
    if not segments:
        raise SegmentError(
            f"{where}: episode {episode} has no segments; expected a cover of frames [0, {length})"
        )
    segs = sorted(segments, key=lambda s: (s.start, s.end))
    for s in segs:
        if s.end <= s.start:
            raise SegmentError(f"{where}: episode {episode}: empty or reversed segment [{s.start}, {s.end})")
        if s.start < 0 or s.end > length:
            raise SegmentError(
                f"{where}: episode {episode}: segment [{s.start}, {s.end}) is out of range; "
                f"the episode has frames [0, {length})"
            )
    if segs[0].start != 0:
        raise SegmentError(f"{where}: episode {episode}: gap, frames [0, {segs[0].start}) are not covered")
    for prev, cur in itertools.pairwise(segs):
        if cur.start < prev.end:
            raise SegmentError(
                f"{where}: episode {episode}: segments [{prev.start}, {prev.end}) and [{cur.start}, {cur.end}) "
                f"overlap on frames [{cur.start}, {min(prev.end, cur.end)})"
            )
        if cur.start > prev.end:
            raise SegmentError(
                f"{where}: episode {episode}: gap, frames [{prev.end}, {cur.start}) are not covered"
            )
    if segs[-1].end != length:
        raise SegmentError(
            f"{where}: episode {episode}: gap, frames [{segs[-1].end}, {length}) are not covered"
        )


# -- tables ---------------------------------------------------------------------------------------------
def segments_table(
    episode_index: int,
    segments: Sequence[Segment],
    source: str,
    seed_episode: int | None = None,
    note: str | Sequence[str | None] | None = None,
) -> pa.Table:
    """Rows of the ``segments`` schema for one episode (``note`` per segment or one for all)."""
    n = len(segments)
    notes = list(note) if isinstance(note, list | tuple) else [note] * n
    if len(notes) != n:
        raise ValueError(f"segments_table: {len(notes)} note(s) for {n} segment(s)")
    data = {
        "episode_index": pa.array([episode_index] * n, pa.int64()),
        "start": pa.array([s.start for s in segments], pa.int64()),
        "end": pa.array([s.end for s in segments], pa.int64()),
        "label": pa.array([s.label for s in segments], pa.string()),
        "source": pa.array([source] * n, pa.string()),
        "seed_episode": pa.array([seed_episode] * n, pa.int64()),
        "note": pa.array(notes, pa.string()),
    }
    return conform(pa.table(data), SEGMENTS, "segments_table")


def table_segments(table: pa.Table) -> dict[int, list[Segment]]:
    """Segments of every episode in a ``segments`` table, sorted by start."""
    cols = table.select(["episode_index", "start", "end", "label"]).to_pydict()
    out: dict[int, list[Segment]] = {}
    for ep, a, b, lab in zip(cols["episode_index"], cols["start"], cols["end"], cols["label"], strict=True):
        out.setdefault(int(ep), []).append(Segment(int(a), int(b), str(lab)))
    for segs in out.values():
        segs.sort(key=lambda s: (s.start, s.end))
    return out


def validate_segments(table: pa.Table, lengths: Mapping[int, int], where: str = "segments") -> None:
    """Check that ``table`` covers every episode of ``lengths`` exactly, and no other episode.

    Raises :class:`SegmentError` naming ``where``, the episode and the frames of the first overlap,
    gap, out-of-range segment, missing episode or unexpected episode.
    """
    by_ep = table_segments(table)
    extra = sorted(set(by_ep) - set(lengths))
    if extra:
        raise SegmentError(f"{where}: episode(s) {extra} have segments but are not in the dataset")
    for ep in sorted(lengths):
        if ep not in by_ep:
            raise SegmentError(
                f"{where}: episode {ep} has no segments; expected a cover of [0, {lengths[ep]})"
            )
        check_cover(by_ep[ep], int(lengths[ep]), ep, where)


# -- reading a segments table from wherever a person or a stage put it --------------------------------
PHASES_FILE = "sim/phases.parquet"
PERSON_LABELS = "labels.json"
"""Beside ``segments.parquet`` in a folder of a person's labels (written by ``espada studio``): who wrote
them, which episodes, when. Such a folder is an input of the pipeline, not a stage output."""
REQUIRED = ("episode_index", "start", "end", "label")


def segments_path(path: Path) -> Path:
    """The file behind ``path``: itself, ``DIR/segments.parquet`` (a stage output) or ``DIR/sim/phases.parquet``
    (a simulated sample's ground truth)."""
    from tasks.errors import MissingInputError
    from tasks.schemas import SEGMENTS_FILE

    path = Path(path)
    if path.is_file():
        return path
    for candidate in (path / SEGMENTS_FILE, path / PHASES_FILE):
        if candidate.is_file():
            return candidate
    if path.is_dir():
        raise MissingInputError(
            f"{path}: no segments table here; expected {path / SEGMENTS_FILE} or {path / PHASES_FILE}"
        )
    raise MissingInputError(
        f"{path}: segments not found (a .parquet, .csv or .json file, or a folder with segments.parquet)"
    )


def _frame_to_arrow(df: Any, file: Path) -> pa.Table:
    """A polars frame read from a person's CSV/JSON as Arrow; an integer beyond 64 bits (which polars
    reads as ``Int128`` and Arrow cannot hold) is named instead of failing on ``'_pli128'``."""
    import polars as pl

    for name, dtype in df.schema.items():
        if dtype in (pl.Int128, getattr(pl, "UInt128", pl.Int128)):
            big = df.get_column(name).abs().max()
            raise SegmentError(
                f"{file}: column {name!r} holds {big}, beyond a 64-bit integer; expected episode and frame numbers"
            )
    return df.to_arrow()


def read_segments(path: Path) -> pa.Table:
    """A ``segments`` table from Parquet, CSV or JSON (a list of records or ``{"segments": [...]}``), or a
    folder holding one (:func:`segments_path`), checked against the declared schema: the one reader for
    seed labels, truth and predictions. Only ``episode_index, start, end, label`` are required; the other
    columns of the schema are filled with nulls (``source`` with ``manual``)."""
    import polars as pl

    file = segments_path(path)
    suffix = file.suffix.lower()
    try:
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(file)
        elif suffix == ".csv":
            table = _frame_to_arrow(pl.read_csv(file), file)
        elif suffix == ".json":
            data = json.loads(file.read_text())
            if isinstance(data, Mapping):
                data = data.get("segments")
            if not isinstance(data, list):
                raise SegmentError(f'{file}: expected a list of segments or {{"segments": [...]}}')
            table = _frame_to_arrow(pl.DataFrame(data), file) if data else pa.table({c: [] for c in REQUIRED})
        else:
            raise SegmentError(
                f"{file}: segments must be .parquet, .csv or .json (or a folder with segments.parquet)"
            )
    except (
        pl.exceptions.PolarsError,
        json.JSONDecodeError,
        OSError,
        pa.ArrowInvalid,
        UnicodeDecodeError,
    ) as exc:
        raise SegmentError(f"{file}: cannot read segments ({' '.join(str(exc).split())})") from exc
    missing = [c for c in REQUIRED if c not in table.column_names]
    if missing:
        raise SegmentError(f"{file}: missing column(s) {missing}; segments need {list(REQUIRED)}")
    if table.num_rows == 0 and suffix in (".csv", ".json"):
        raise SegmentError(
            f"{file}: no segments (the file has no rows); expected one row per segment: {', '.join(REQUIRED)}"
        )
    for col in ("episode_index", "start", "end"):
        typ = table.column(col).type
        if not pa.types.is_integer(typ):
            raise SegmentError(f"{file}: column {col!r} has type {typ}, expected integers")
    bad = sorted({str(v) for v in table.column("label").to_pylist()} - set(LABELS))
    if bad:
        raise SegmentError(f"{file}: column 'label' has value(s) {bad}; expected one of {list(LABELS)}")
    if "source" not in table.column_names:
        table = table.append_column("source", pa.array(["manual"] * table.num_rows, pa.string()))
    return conform(table, SEGMENTS, str(file))
