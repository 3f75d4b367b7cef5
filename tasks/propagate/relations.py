"""The relations stage's ``r_t`` per episode, for relation-crossing boundary events.

    distances = read_distances(RELATIONS_DIR, lengths)   # {episode: {"left|cube": r_t (T,), ...}}

Only the selected camera's rows (``selected``, one camera per frame, :mod:`tasks.relations.compute`)
are read; a frame without a valid distance is NaN (never zero). An episode the relations were not
computed for has no entry: its boundaries get no relation events.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from tasks.errors import InputError
from tasks.schemas import RELATIONS_FILE, read_table

COLUMNS = ("episode_index", "frame_index", "gripper", "object", "distance", "selected")


def relations_file(path: Path) -> Path:
    """``relations.parquet`` of a relations stage folder, or the file itself."""
    path = Path(path)
    return path / RELATIONS_FILE if path.is_dir() else path


def read_distances(path: Path, lengths: Mapping[int, int]) -> dict[int, dict[str, np.ndarray]]:
    """``r_t`` of every gripper–object pair on the selected camera, per episode (module docstring).

    Raises :class:`~tasks.errors.InputError` naming the file and episode for an episode the dataset
    does not have, or a frame outside it."""
    file = relations_file(path)
    t = read_table(file, "relations", COLUMNS)
    t = t.filter(pc.fill_null(t.column("selected"), False))
    eps = t.column("episode_index").to_numpy()
    frames = t.column("frame_index").to_numpy()
    pairs = np.asarray(
        [
            f"{g}|{o}"
            for g, o in zip(t.column("gripper").to_pylist(), t.column("object").to_pylist(), strict=True)
        ],
        dtype=object,
    )
    dist = t.column("distance").to_numpy(zero_copy_only=False).astype(np.float64)  # nulls become NaN
    out: dict[int, dict[str, np.ndarray]] = {}
    order = np.argsort(eps, kind="stable")
    bounds = np.flatnonzero(np.diff(eps[order])) + 1
    for part in np.split(order, bounds) if order.size else []:
        e = int(eps[part[0]])
        if e not in lengths:
            raise InputError(
                f"{file}: episode {e} is not in the dataset (episodes 0-{max(lengths, default=-1)})"
            )
        f = frames[part]
        bad = (f < 0) | (f >= lengths[e])
        if bad.any():
            raise InputError(
                f"{file}: episode {e} has frame_index {int(f[bad][0])} outside [0, {lengths[e]}) "
                "(the dataset's episode length)"
            )
        p = pairs[part]
        per: dict[str, np.ndarray] = {}
        for pair in sorted(set(p.tolist())):
            sel = p == pair
            r = np.full(lengths[e], np.nan)
            r[f[sel]] = dist[part][sel]
            per[str(pair)] = r
        out[e] = per
    return out
