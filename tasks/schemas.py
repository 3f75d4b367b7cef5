"""The one place that declares every table the pipeline writes, and the only way tables are written/read.

Every stage writes its Parquet tables through :func:`write_table` (or :class:`TableWriter` for streamed,
one-row-group-per-episode output) and reads them through :func:`read_table`. Both check the table
against its declared pyarrow schema and name the file and the column when something is off. Writes go
to a temporary file beside the target and are renamed into place only once complete, so a killed stage
never publishes a half-written table.

Frame ranges are half-open ``[start, end)`` in the episode's own ``frame_index`` numbering.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import pyarrow as pa
import pyarrow.parquet as pq

from tasks.atomic import atomic_path
from tasks.errors import EspadaError

if TYPE_CHECKING:  # polars is imported where a frame is made: a stage that never makes one starts faster
    import polars as pl

LABELS = ("casual", "precision")
"""Segment labels, in the order used for integer codes (0 = casual, 1 = precision)."""

TRACKS_FILE = "tracks.parquet"
CENTERS_FILE = "centers.parquet"
RELATIONS_FILE = "relations.parquet"
SEGMENTS_FILE = "segments.parquet"
FRAME_LABELS_FILE = "frame_labels.parquet"
REPLICAS_FILE = "replicas.parquet"
ORACLE_FILE = "sim/oracle.parquet"
"""The simulator's ground truth for the oracle backends, inside a sample dataset."""
CAMERAS_FILE = "sim/cameras.json"
"""A sample dataset's camera models (intrinsics and extrinsics)."""

WORLD_CAMERA = "world"
"""Camera name used for rows expressed in the simulator's world frame rather than a camera frame."""


class SchemaError(EspadaError, ValueError):
    """A table does not match its declared schema; the message names the file and the column."""


def _f(name: str, typ: pa.DataType, nullable: bool = False, doc: str = "") -> pa.Field:
    return pa.field(name, typ, nullable=nullable, metadata={"doc": doc} if doc else None)


TRACKS = pa.schema(
    [
        _f("episode_index", pa.int64()),
        _f("frame_index", pa.int64()),
        _f("camera", pa.string(), doc="camera key, e.g. observation.images.top"),
        _f("entity", pa.string(), doc="entity label from params (left_gripper, right_gripper, objects)"),
        _f("track_id", pa.int32(), doc="tracker id the entity label is associated with"),
        _f("bbox_x0", pa.float32(), True),
        _f("bbox_y0", pa.float32(), True),
        _f("bbox_x1", pa.float32(), True),
        _f("bbox_y1", pa.float32(), True),
        _f("centroid_u", pa.float32(), True, "mask centroid, pixel column"),
        _f("centroid_v", pa.float32(), True, "mask centroid, pixel row"),
        _f("area", pa.float32(), True, "mask area in pixels"),
        _f("depth", pa.float32(), True, "depth sampled at the mask (metres or relative units)"),
        _f("score", pa.float32(), True, "detector / tracker confidence in [0, 1]"),
        _f("mask_rle", pa.string(), True, "COCO RLE of the mask (compressed counts), if stored"),
        _f("source", pa.string(), doc="backend that produced the row: oracle, grounded_sam2, keyframe"),
    ]
)

CENTERS = pa.schema(
    [
        _f("episode_index", pa.int64()),
        _f("frame_index", pa.int64()),
        _f("camera", pa.string(), doc="camera key, or 'world' for simulator world coordinates"),
        _f("entity", pa.string()),
        _f("x", pa.float64(), True),
        _f("y", pa.float64(), True),
        _f("z", pa.float64(), True),
    ]
)
"""``center_3d`` per entity, frame and camera (paper Eq. 1); null where the entity was not seen."""

RELATIONS = pa.schema(
    [
        _f("episode_index", pa.int64()),
        _f("frame_index", pa.int64()),
        _f("camera", pa.string(), doc="camera key, or 'world'"),
        _f("gripper", pa.string()),
        _f("object", pa.string()),
        _f("distance", pa.float64(), True, "r_t(g, o) = ||p_g - p_o|| (paper Eq. 2); null if invalid"),
        _f("selected", pa.bool_(), doc="true on the camera chosen for this frame"),
    ]
)

SEGMENTS = pa.schema(
    [
        _f("episode_index", pa.int64()),
        _f("start", pa.int64(), doc="first frame, inclusive"),
        _f("end", pa.int64(), doc="last frame, exclusive"),
        _f("label", pa.string(), doc="'casual' or 'precision'"),
        _f("source", pa.string(), doc="truth, rules, llm, manual, propagate, forced"),
        _f("seed_episode", pa.int64(), True, "seed episode the labels came from"),
        _f(
            "dtw_cost",
            pa.float64(),
            True,
            "length-normalised DTW cost to the seed, cost^2 / len(path) (propagate picks the seed by it)",
        ),
        _f("snap_start", pa.int32(), True, "boundary snap offset applied to start, frames"),
        _f("snap_end", pa.int32(), True, "boundary snap offset applied to end, frames"),
        _f("rho", pa.float64(), True, "band half-width fraction the alignment used (propagate)"),
        _f("note", pa.string(), True, "free provenance, e.g. the simulator phase name"),
    ]
)
"""Segments: seed labels, propagated labels and ground truth alike."""

FRAME_LABELS = pa.schema(
    [
        _f("episode_index", pa.int64()),
        _f("frame_index", pa.int64()),
        _f("label", pa.string()),
        _f("forced", pa.bool_(), doc="true where gripper-event forcing set precision"),
        _f(
            "confidence",
            pa.float32(),
            True,
            "propagate: per-frame label confidence in [0, 1] (1 on seeds and forced frames; "
            "tasks.propagate.vote); null from writers that have none",
        ),
    ]
)

REPLICAS = pa.schema(
    [
        _f("replica_episode", pa.int64(), doc="episode index in the compiled dataset"),
        _f("replica_frame", pa.int64(), doc="frame index in the compiled episode"),
        _f("source_episode", pa.int64()),
        _f("source_frame", pa.int64(), doc="source frame whose observation is kept"),
        _f("action_frame", pa.int64(), doc="source frame whose action is used (end of the stride)"),
        _f("replica", pa.int32(), doc="RBD offset m"),
        _f("label", pa.string()),
        _f("factor", pa.int32(), doc="downsampling factor N of the segment"),
        _f("chunk_horizon", pa.int32(), True, "geometric-consistency horizon K' at this frame"),
    ]
)

ORACLE = pa.schema(
    [
        _f("episode_index", pa.int64()),
        _f("frame_index", pa.int64()),
        _f("camera", pa.string(), doc="'world' for simulator positions, else the camera name"),
        _f("entity", pa.string()),
        _f("x", pa.float64(), True, "world-frame position (camera == 'world')"),
        _f("y", pa.float64(), True),
        _f("z", pa.float64(), True),
        _f("centroid_u", pa.float32(), True, "mask centroid (camera rows)"),
        _f("centroid_v", pa.float32(), True),
        _f("bbox_x0", pa.float32(), True),
        _f("bbox_y0", pa.float32(), True),
        _f("bbox_x1", pa.float32(), True),
        _f("bbox_y1", pa.float32(), True),
        _f("area", pa.float32(), True),
        _f("depth", pa.float32(), True, "median depth over the mask, metres"),
    ]
)
"""Simulator ground truth for the oracle perception backend (``DIR/sim/oracle.parquet``)."""

SCHEMAS: dict[str, pa.Schema] = {
    "tracks": TRACKS,
    "centers": CENTERS,
    "relations": RELATIONS,
    "segments": SEGMENTS,
    "frame_labels": FRAME_LABELS,
    "replicas": REPLICAS,
    "oracle": ORACLE,
}

_CHECKS: dict[str, list[tuple[str, Any]]] = {}


def _as_arrow(data: pa.Table | pl.DataFrame | Mapping[str, Any], schema: pa.Schema, where: str) -> pa.Table:
    polars = sys.modules.get("polars")  # a polars DataFrame exists only once polars is imported
    if polars is not None and isinstance(data, polars.DataFrame):
        table = data.to_arrow()
    elif isinstance(data, pa.Table):
        table = data
    else:
        table = pa.table(dict(cast("Mapping[str, Any]", data)))
    return conform(table, schema, where)


def conform(table: pa.Table, schema: pa.Schema, where: str) -> pa.Table:
    """Return ``table`` with exactly ``schema``'s columns and types, or raise :class:`SchemaError`.

    Missing nullable columns are filled with nulls; a missing required column, an extra column, a
    type that cannot be cast safely or a null in a required column is an error naming ``where``.
    """
    names = set(table.column_names)
    extra = names - set(schema.names)
    if extra:
        raise SchemaError(f"{where}: unexpected column(s) {sorted(extra)}; expected {schema.names}")
    columns = []
    for field in schema:
        if field.name not in names:
            if not field.nullable:
                raise SchemaError(f"{where}: missing required column {field.name!r} ({field.type})")
            columns.append(pa.nulls(table.num_rows, field.type))
            continue
        col = table.column(field.name)
        if col.type != field.type:
            try:
                col = col.cast(field.type, safe=True)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise SchemaError(
                    f"{where}: column {field.name!r} has type {col.type}, expected {field.type} ({exc})"
                ) from exc
        if not field.nullable and col.null_count:
            raise SchemaError(f"{where}: column {field.name!r} has {col.null_count} null value(s)")
        columns.append(col)
    out = pa.Table.from_arrays(columns, schema=schema)
    if "label" in schema.names:
        bad = set(out.column("label").unique().to_pylist()) - set(LABELS) - {None}
        if bad:
            raise SchemaError(f"{where}: column 'label' has value(s) {sorted(bad)}; expected one of {LABELS}")
    return out


def write_table(data: pa.Table | pl.DataFrame | Mapping[str, Any], path: Path, schema: str) -> pa.Table:
    """Validate ``data`` against the named schema and write it atomically to ``path``."""
    table = _as_arrow(data, SCHEMAS[schema], str(path))
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return table


class TableWriter:
    """Stream a table to Parquet one row group at a time (one per episode), published atomically.

    Use as a context manager; on an exception the temporary file is removed and nothing is published::

        with TableWriter(out / "relations.parquet", "relations") as w:
            for ep in episodes:
                w.write(rows_of(ep))
    """

    def __init__(self, path: Path, schema: str) -> None:
        self.path = Path(path)
        self.schema = SCHEMAS[schema]
        self.rows = 0
        self._ctx = atomic_path(self.path)
        self._writer: pq.ParquetWriter | None = None

    def __enter__(self) -> TableWriter:
        tmp = self._ctx.__enter__()
        self._writer = pq.ParquetWriter(tmp, self.schema, compression="zstd")
        return self

    def write(self, data: pa.Table | pl.DataFrame | Mapping[str, Any]) -> None:
        assert self._writer is not None, "TableWriter used outside its context"
        table = _as_arrow(data, self.schema, str(self.path))
        if table.num_rows:
            self._writer.write_table(table)
            self.rows += table.num_rows

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        assert self._writer is not None
        self._writer.close()
        self._ctx.__exit__(exc_type, exc, tb)


def read_table(path: Path, schema: str, columns: Iterable[str] | None = None) -> pa.Table:
    """Read a pipeline table, checking it against the named schema.

    Raises :class:`SchemaError` naming the file and the offending column; ``FileNotFoundError`` with
    the path when the file is absent.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: expected a {schema} table (Parquet) here, found nothing")
    try:
        table = pq.read_table(path)
    except pa.ArrowInvalid as exc:
        raise SchemaError(f"{path}: not a readable Parquet file ({exc})") from exc
    table = conform(table, SCHEMAS[schema], str(path))
    if columns is not None:
        table = table.select(list(columns))
    return table


def read_frame(path: Path, schema: str) -> pl.DataFrame:
    """:func:`read_table` as a polars DataFrame."""
    import polars as pl

    df = pl.from_arrow(read_table(path, schema))
    assert isinstance(df, pl.DataFrame)
    return df
