"""Saving a person's labels from the page: the seed labels table, additional seeds, reviewed episodes.

Each is a folder published whole (:func:`tasks.publish.staging`): ``segments.parquet`` in the
``segments`` schema (``source = manual``) and ``labels.json`` (:data:`tasks.segments.PERSON_LABELS`),
which names the tool, the kind (``seed_labels`` or ``reviewed_labels``) and, per episode, when it was
saved. It is not a stage manifest: a person's labels are an input of the pipeline, never an output.
The seed folder is checked with the very function ``espada stage propagate --seed-labels`` reads it
with (:func:`tasks.propagate.seeds.read_seed_labels`) before it is published. ``espada run`` hands
``DATA/labels/seed`` to the seed_labels stage as its ``manual`` input, which then uses those labels as
they are (:mod:`tasks.seed_labels.stage`).

A folder the studio did not write (no ``labels.json`` naming ``espada studio``) is never replaced: a
person's or the pipeline's file is the truth.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import pyarrow as pa

from tasks.contract import staging
from tasks.errors import EspadaError
from tasks.propagate.seeds import read_seed_labels
from tasks.schemas import LABELS, write_table
from tasks.segments import PERSON_LABELS, Segment, SegmentError, check_cover, merge_adjacent, segments_table

TOOL = "espada studio"
SaveMode = Literal["seed", "add_seed", "reviewed", "remove_seed"]


class LabelsWriteError(EspadaError, ValueError):
    """The labels cannot be saved; the message names the folder or the episode."""


def parse_segments(raw: Any, episode: int, length: int) -> list[Segment]:
    """Segments sent by the page (``[{start, end, label}, ...]``), merged and checked to cover the episode."""
    if not isinstance(raw, list) or not raw:
        raise SegmentError(f"episode {episode}: expected a non-empty list of segments {{start, end, label}}")
    segs = []
    for i, item in enumerate(raw):
        start, end, label = (
            (item.get(k) for k in ("start", "end", "label")) if isinstance(item, dict) else [None] * 3
        )
        if not (_strict_int(start) and _strict_int(end) and isinstance(label, str)):
            raise SegmentError(
                f"episode {episode}: segment {i} is {item!r}; expected {{start: int, end: int, label}}"
            )
        assert isinstance(start, int) and isinstance(end, int)
        if label not in LABELS:
            raise SegmentError(
                f"episode {episode}: segment {i} has label {label!r}; expected one of {LABELS}"
            )
        segs.append(Segment(start, end, label))
    segs = merge_adjacent(segs)
    check_cover(segs, length, episode, "labels from the page")
    return segs


def _strict_int(v: Any) -> bool:
    """An integer as the CLI's readers take one: ``0.7``, ``false`` and ``"0"`` are not."""
    return isinstance(v, int) and not isinstance(v, bool)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_leftovers(folders: Sequence[Path]) -> list[Path]:
    """Remove what a studio killed mid-save left beside ``folders`` (``.NAME.tmp-PID-*`` staging folders and
    ``.NAME.old-PID-*`` set-aside ones, the names :func:`tasks.publish.staging` gives them); return them.

    A leftover of a process still running (another studio on the same labels) is left alone. When the
    folder itself is gone (killed between the two renames of a non-atomic publish), the newest set-aside
    copy the studio wrote is put back first: it is complete.
    """
    removed: list[Path] = []
    for folder in folders:
        folder = Path(folder)
        if not folder.parent.is_dir():
            continue
        found = []
        for kind in ("tmp", "old"):
            for p in folder.parent.glob(f".{folder.name}.{kind}-*"):
                pid = p.name.rsplit(f".{kind}-", 1)[1].split("-", 1)[0]
                if p.is_dir() and not (pid.isdigit() and _pid_alive(int(pid)) and int(pid) != os.getpid()):
                    found.append(p)
        if not folder.exists():
            aside = [p for p in found if ".old-" in p.name and _written_by_studio(p)]
            if aside:
                back = max(aside, key=lambda p: p.stat().st_mtime_ns)
                os.replace(back, folder)
                found.remove(back)
        for p in found:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _written_by_studio(folder: Path) -> bool:
    try:
        doc = json.loads((folder / PERSON_LABELS).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("tool") == TOOL


def _check_ours(folder: Path) -> dict[str, Any]:
    """The folder's manifest when the studio wrote it (``{}`` when it does not exist); else an error."""
    if not folder.exists():
        return {}
    try:
        doc = json.loads((folder / PERSON_LABELS).read_text())
    except (OSError, ValueError):
        doc = {}
    if not isinstance(doc, dict) or doc.get("tool") != TOOL:
        raise LabelsWriteError(
            f"{folder}: exists and was not written by {TOOL} (no {PERSON_LABELS} naming it); "
            "move it away or pass another --labels folder"
        )
    return dict(doc)


def save_table(
    folder: Path,
    stage: str,
    episodes: Mapping[int, Sequence[Segment]],
    dataset: Path,
    lengths: Mapping[int, int],
    saved: Mapping[int, str],
    validate_seed: bool,
) -> Path:
    """Write ``episodes`` as ``folder/segments.parquet`` + ``labels.json``, whole; return ``folder``."""
    tables = [
        segments_table(ep, list(segs), "manual", seed_episode=ep if validate_seed else None)
        for ep, segs in sorted(episodes.items())
    ]
    with staging(folder) as tmp:
        write_table(pa.concat_tables(tables), tmp / "segments.parquet", "segments")
        if validate_seed:
            read_seed_labels(tmp, lengths)  # what `espada stage propagate --seed-labels` runs
        doc = {
            "tool": TOOL,
            "kind": stage,
            "dataset": Path(dataset).name,
            "episodes": sorted(int(e) for e in episodes),
            "saved": {str(ep): saved[ep] for ep in sorted(episodes)},
            "segments": sum(len(s) for s in episodes.values()),
            "frames": sum(int(lengths[ep]) for ep in episodes),
        }
        (tmp / PERSON_LABELS).write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return folder


def update_labels(
    folder: Path,
    mode: SaveMode,
    episode: int,
    segments: Sequence[Segment] | None,
    current: Mapping[int, Sequence[Segment]],
    dataset: Path,
    lengths: Mapping[int, int],
) -> Path:
    """Apply one save from the page to a labels folder; return the folder.

    ``seed``: the seed table becomes this episode alone. ``add_seed``: this episode joins the current
    seeds (``current``: the seeds propagate reads now, a person's or the pipeline's). ``reviewed``:
    this episode's row set in the reviewed table is replaced. ``remove_seed``: the episode leaves
    the seed table.
    """
    doc = _check_ours(folder)
    previous = {int(k): str(v) for k, v in doc.get("saved", {}).items()}
    now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if mode == "remove_seed":
        table = {ep: list(s) for ep, s in current.items() if ep != episode}
        if episode not in current:
            raise LabelsWriteError(f"episode {episode} is not a seed (seeds: {sorted(current)})")
        if not table:
            raise LabelsWriteError(f"episode {episode} is the only seed; save another seed first")
    else:
        assert segments is not None
        table = {} if mode == "seed" else {ep: list(s) for ep, s in current.items()}
        table[episode] = list(segments)
    saved = {ep: previous.get(ep, now) for ep in table}
    if mode != "remove_seed":
        saved[episode] = now
    stage = "reviewed_labels" if mode == "reviewed" else "seed_labels"
    return save_table(folder, stage, table, dataset, lengths, saved, validate_seed=mode != "reviewed")
