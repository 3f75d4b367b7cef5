"""Per-frame labels for the compile stage, from a ``frame_labels`` or a ``segments`` table.

``load_frame_codes(labels, lengths)`` accepts a folder (the propagate stage's output: its
``frame_labels.parquet`` is preferred, else its ``segments.parquet``) or a single Parquet file of
either schema (e.g. the simulator's ground truth ``DIR/sim/phases.parquet``, schema ``segments``). It
returns one ``int8`` code array per labelled episode (``0`` casual, ``1`` precision, see
:data:`tasks.schemas.LABELS`) and checks that each labelled episode is labelled on every frame, exactly
once, and that no label names an episode the dataset does not have (which episodes are compiled is the
compile stage's choice: :func:`tasks.compile.stage.select_episodes`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tasks.errors import EspadaError, MissingInputError
from tasks.schemas import FRAME_LABELS_FILE, LABELS, SEGMENTS_FILE, read_table
from tasks.segments import read_segments


class LabelsError(EspadaError, ValueError):
    """Labels do not fit the dataset; the message names the file, the episode and the frames."""


def labels_file(labels: Path) -> tuple[Path, str]:
    """The table to read and its schema name (``frame_labels`` or ``segments``)."""
    labels = Path(labels)
    if labels.is_dir():
        for name, schema in ((FRAME_LABELS_FILE, "frame_labels"), (SEGMENTS_FILE, "segments")):
            if (labels / name).is_file():
                return labels / name, schema
        raise LabelsError(
            f"{labels}: expected {FRAME_LABELS_FILE} or {SEGMENTS_FILE} in this folder (a propagate stage "
            "output), found neither"
        )
    if not labels.is_file():
        raise MissingInputError(
            f"{labels}: labels not found; pass a propagate output folder or a Parquet file"
        )
    if labels.suffix.lower() in (".csv", ".json"):
        return labels, "segments"  # a person's segments table (tasks.segments.read_segments)
    try:
        names = set(pq.read_schema(labels).names)
    except Exception as exc:
        raise LabelsError(f"{labels}: not a readable Parquet file ({exc})") from exc
    if "frame_index" in names:
        return labels, "frame_labels"
    if {"start", "end"} <= names:
        return labels, "segments"
    raise LabelsError(
        f"{labels}: columns {sorted(names)} match neither schema frame_labels (episode_index, frame_index, "
        "label, forced) nor segments (episode_index, start, end, label, ...)"
    )


def _ranges(frames: np.ndarray, limit: int = 6) -> str:
    """'3-7, 12, 40-41' for sorted frame indices (half-open runs printed inclusive), truncated."""
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size == 0:
        return "(none)"
    cut = np.flatnonzero(np.diff(frames) != 1) + 1
    parts = [f"{int(r[0])}-{int(r[-1])}" if r.size > 1 else f"{int(r[0])}" for r in np.split(frames, cut)]
    more = f", ... ({len(parts) - limit} more runs)" if len(parts) > limit else ""
    return ", ".join(parts[:limit]) + more


def _check_episodes(found: Sequence[int], lengths: Mapping[int, int], where: Path) -> None:
    extra = sorted(set(found) - set(lengths))
    if extra:
        raise LabelsError(
            f"{where}: labels name episode(s) {extra[:20]} that the dataset does not have "
            f"(dataset episodes: {min(lengths)}..{max(lengths)}, {len(lengths)} in all)"
        )
    if not found:
        raise LabelsError(f"{where}: no labelled episode")


def _codes_from_frame_labels(path: Path, lengths: Mapping[int, int]) -> dict[int, np.ndarray]:
    t = read_table(path, "frame_labels", columns=["episode_index", "frame_index", "label"])
    ep = t.column("episode_index").to_numpy()
    fr = t.column("frame_index").to_numpy()
    # each label's index in LABELS, computed in Arrow: no Python string per frame (10 M frames were
    # 10 M strings, 1.6 GiB); read_table has checked every value is one of LABELS
    index = pc.index_in(t.column("label"), value_set=pa.array(LABELS, pa.string()))
    if index.null_count:
        row = int(np.flatnonzero(index.is_null().to_numpy(zero_copy_only=False))[0])
        raise LabelsError(
            f"{path}: row {row} (episode {ep[row]}, frame {fr[row]}) has label "
            f"{t.column('label')[row].as_py()!r}; expected one of {list(LABELS)}"
        )
    code = index.to_numpy(zero_copy_only=False).astype(np.int8)
    del t, index
    # propagate writes its rows in (episode, frame) order: sort only a table that is not
    in_order = ep.size < 2 or bool(np.all((ep[1:] > ep[:-1]) | ((ep[1:] == ep[:-1]) & (fr[1:] > fr[:-1]))))
    if not in_order:
        order = np.lexsort((fr, ep))
        ep, fr, code = ep[order], fr[order], code[order]
    uniq, starts = np.unique(ep, return_index=True)
    _check_episodes(uniq.tolist(), lengths, path)
    out: dict[int, np.ndarray] = {}
    bounds = np.append(starts, ep.size)
    for i, e in enumerate(uniq.tolist()):
        f = fr[bounds[i] : bounds[i + 1]]
        n = lengths[e]
        dup = f[1:][f[1:] == f[:-1]]
        if dup.size:
            raise LabelsError(
                f"{path}: episode {e}: frame(s) {_ranges(np.unique(dup))} are labelled more than once"
            )
        bad = f[(f < 0) | (f >= n)]
        if bad.size:
            raise LabelsError(
                f"{path}: episode {e}: frame(s) {_ranges(bad)} are outside the episode's frames [0, {n})"
            )
        if f.size != n:
            missing = np.setdiff1d(np.arange(n), f)
            raise LabelsError(
                f"{path}: episode {e}: frame(s) {_ranges(missing)} have no label; expected every frame of [0, {n})"
            )
        out[e] = code[bounds[i] : bounds[i + 1]].copy()
    return out


def _codes_from_segments(path: Path, lengths: Mapping[int, int]) -> dict[int, np.ndarray]:
    t = read_segments(path).select(["episode_index", "start", "end", "label"]).to_pydict()
    by_ep: dict[int, list[tuple[int, int, str]]] = {}
    for e, a, b, lab in zip(t["episode_index"], t["start"], t["end"], t["label"], strict=True):
        by_ep.setdefault(int(e), []).append((int(a), int(b), str(lab)))
    _check_episodes(list(by_ep), lengths, path)
    out: dict[int, np.ndarray] = {}
    for e, segs in by_ep.items():
        n = lengths[e]
        codes = np.full(n, -1, dtype=np.int8)
        count = np.zeros(n + 1, dtype=np.int32)
        for a, b, lab in segs:
            if b <= a:
                raise LabelsError(f"{path}: episode {e}: empty or reversed segment [{a}, {b})")
            if a < 0 or b > n:
                raise LabelsError(
                    f"{path}: episode {e}: segment [{a}, {b}) is outside the episode's frames [0, {n})"
                )
            codes[a:b] = LABELS.index(lab)
            count[a] += 1
            count[b] -= 1
        cover = np.cumsum(count)[:n]
        over = np.flatnonzero(cover > 1)
        if over.size:
            raise LabelsError(f"{path}: episode {e}: segments overlap on frame(s) {_ranges(over)}")
        gap = np.flatnonzero(cover == 0)
        if gap.size:
            raise LabelsError(
                f"{path}: episode {e}: frame(s) {_ranges(gap)} are not covered by any segment; segments "
                f"must cover every frame of [0, {n})"
            )
        out[e] = codes
    return out


def load_frame_codes(labels: Path, lengths: Mapping[int, int]) -> tuple[dict[int, np.ndarray], Path, str]:
    """Per-episode label codes for every episode of ``lengths`` (episode index -> frame count).

    Returns ``(codes, table_path, schema_name)``. Raises :class:`LabelsError` naming the file, episode
    and frames when the labels do not cover the dataset exactly.
    """
    path, schema = labels_file(labels)
    if not lengths:
        raise LabelsError(f"{path}: the dataset has no episodes to label")
    if schema == "frame_labels":
        return _codes_from_frame_labels(path, lengths), path, schema
    return _codes_from_segments(path, lengths), path, schema
