"""Seed labels for propagation: from a stage output or from a file a person wrote.

Accepted: a folder holding ``segments.parquet`` (the seed_labels stage's output), or a ``.parquet``,
``.csv`` or ``.json`` file with columns ``episode_index, start, end, label`` (half-open ``[start, end)``
frame ranges, ``label`` in ``casual`` / ``precision``). JSON may be a list of records or
``{"segments": [...]}``. Every seed episode's segments must cover it exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from tasks.segments import Segment, SegmentError, check_cover, read_segments, segments_path, table_segments


def read_seed_labels(path: Path, lengths: Mapping[int, int]) -> dict[int, list[Segment]]:
    """Seed segments per episode (:func:`tasks.segments.read_segments`), checked against the dataset's
    episode ``lengths``."""
    path = Path(path)
    table = read_segments(path)
    if table.num_rows == 0:
        raise SegmentError(f"{segments_path(path)}: no seed segments")
    out = table_segments(table)
    for ep, segs in out.items():
        if ep not in lengths:
            raise SegmentError(f"{segments_path(path)}: seed episode {ep} is not in the dataset")
        check_cover(segs, int(lengths[ep]), ep, str(segments_path(path)))
    return out
