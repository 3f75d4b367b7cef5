"""Graded speed inside precision: the ``contact`` frames of a precision span keep their own factor.

A precision span covers an approach and its end (the descent onto an object and the grasp, the carry
to the socket and the push). ESPADA's two labels give the whole span one factor. ``contact_codes``
marks, inside precision runs only, the frames that are the *last centimetres*: where the grippers'
remaining tool-point path to the end of the run is below ``distance`` metres, plus the frames within
``window`` frames of a gripper event (a gripper command crossing halfway between its extremes). Those frames get code
:data:`CONTACT` (2), the rest of the run stays precision, casual frames are untouched, so a person's
labels still decide casual against precision and RBD's cover invariant holds (a third code is only a
third factor, every frame is still in some replica).

    codes2 = contact_codes(codes, tools, gripper_cmd, distance=0.02, window=5)
    plan_replicas(codes2, {0: 4, 1: 2, 2: 1})

``tools`` is ``(T, G, 3)`` positions of the grippers' tool points: a simulated sample's
``sim/oracle.parquet`` (:func:`oracle_tool_points`), or the relations stage's ``center_3d`` of the
gripper entities (:func:`relations_tool_points`, any dataset the relations stage ran on); which one
``compile.contact_source`` picks is :func:`load_tool_points`.

From the relations
    One camera per episode: the one where every gripper has a center on the most frames (ties: the
    camera's name). A path length does not change under a camera's rigid transform, so the camera's
    own frame is as good as the world's, and one camera is never mixed with another inside an episode
    (their centers differ by the extrinsics). Gaps of at most ``max_gap`` frames between two frames with
    a center are filled by linear interpolation (the straight line: the shortest path between the two,
    so a fill never lengthens a path); longer gaps and gaps at the start or end of an episode stay
    unknown (NaN).

No invented contact
    A frame is a contact frame *by distance* only when the tool points are known (measured or filled)
    on it and on every frame after it to the end of its precision run: an unknown frame makes the
    remaining path unknown for itself and every earlier frame of the run, and an unknown remaining path
    is never below ``distance``. Gripper events still mark their window (they come from the gripper
    command, not from the centers).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from tasks.compile.rbd import label_runs
from tasks.errors import EspadaError, MissingInputError

CONTACT = 2
"""Code of a contact frame (after casual 0 and precision 1 of :data:`tasks.schemas.LABELS`)."""
PRECISION = 1
GRIPPER_ENTITIES = ("left_gripper", "right_gripper")


class ContactError(EspadaError, ValueError):
    """The tool positions the contact refinement needs do not fit the dataset."""


class NoCentersWarning(UserWarning):
    """Some compiled episodes have no gripper center on any frame: no contact frame by distance there."""


def gripper_events(gripper: np.ndarray, level: float | None = None) -> np.ndarray:
    """Frames where any gripper command crosses ``level`` (the first frame on the new side), shape ``(k,)``.

    ``level`` ``None``: per gripper, halfway between its smallest and largest command in the episode (a
    gripper whose command never moves has no event)."""
    g = np.asarray(gripper, dtype=np.float64)
    if g.ndim == 1:
        g = g[:, None]
    if g.shape[0] < 2 or g.shape[1] == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = g.min(axis=0), g.max(axis=0)
    mid = (lo + hi) / 2 if level is None else np.full(g.shape[1], level)
    side = g > mid
    moving = (hi - lo) > 1e-6
    change = np.any((side[1:] != side[:-1]) & moving, axis=1)
    return np.flatnonzero(change) + 1


def contact_codes(
    codes: np.ndarray,
    tools: np.ndarray,
    gripper: np.ndarray,
    distance: float = 0.02,
    window: int = 5,
) -> np.ndarray:
    """``codes`` with the contact frames of every precision run set to :data:`CONTACT` (see module doc)."""
    codes = np.asarray(codes)
    tools = np.asarray(tools, dtype=np.float64)
    n = codes.size
    if tools.shape[0] != n:
        raise ValueError(f"tools has {tools.shape[0]} frames, labels {n}")
    if distance < 0 or window < 0:
        raise ValueError(f"contact distance {distance} and window {window} must be >= 0")
    out = codes.astype(np.int8, copy=True)
    # NaN (an unknown tool point) propagates: into its steps, the max over grippers and every remaining
    # path summed through it; NaN < distance is false, so an unknown path is never a contact
    step = np.linalg.norm(np.diff(tools, axis=0), axis=2).max(axis=1) if n > 1 else np.zeros(0)
    known = np.isfinite(tools).all(axis=(1, 2))
    near = np.zeros(n, dtype=bool)
    for e in gripper_events(gripper):
        near[max(0, e - window) : min(n, e + window + 1)] = True
    for run in label_runs(codes):
        if run.code != PRECISION:
            continue
        # remaining path of the faster-moving gripper from frame t to the run's last frame
        seg = step[run.start : run.end - 1]
        remaining = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0 if known[run.end - 1] else np.nan]])
        mark = (remaining < distance) | near[run.start : run.end]
        out[run.start : run.end][mark] = CONTACT
    return out


def oracle_tool_points(dataset: Path, lengths: Mapping[int, int]) -> dict[int, np.ndarray]:
    """Per episode, ``(T, 2, 3)`` world tool points of ``left_gripper`` / ``right_gripper`` from a simulated
    sample's ``sim/oracle.parquet``; raises naming the file and episode when they are missing."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from tasks.schemas import ORACLE_FILE, WORLD_CAMERA

    path = Path(dataset) / ORACLE_FILE
    if not path.is_file():
        raise MissingInputError(
            f"{path}: compile.contact_factor needs the grippers' 3D tool points; this dataset has no simulator "
            "oracle (only samples from `espada sample aloha` have one). Set compile.contact_factor: null"
        )
    t = pq.read_table(path, columns=["episode_index", "frame_index", "camera", "entity", "x", "y", "z"])
    t = t.filter(pc.equal(t["camera"], WORLD_CAMERA))
    ep = t["episode_index"].to_numpy()
    fr = t["frame_index"].to_numpy()
    ent = np.asarray(t["entity"].to_pylist(), dtype=object)
    xyz = np.stack([t[c].to_numpy(zero_copy_only=False) for c in ("x", "y", "z")], axis=1)
    out: dict[int, np.ndarray] = {}
    for e, n in lengths.items():
        tools = np.full((n, len(GRIPPER_ENTITIES), 3), np.nan)
        for g, name in enumerate(GRIPPER_ENTITIES):
            m = (ep == e) & (ent == name)
            f = fr[m]
            if f.size != n or f.min(initial=0) < 0 or f.max(initial=0) >= n:
                raise ContactError(
                    f"{path}: episode {e}: {int(f.size)} world rows for {name!r}, expected one per frame ({n})"
                )
            tools[f, g] = xyz[m]
        if np.isnan(tools).any():
            raise ContactError(f"{path}: episode {e}: null world positions for the grippers")
        out[e] = tools
    return out


# -- tool points from the relations stage ----------------------------------------------------------------
@dataclass(frozen=True)
class ToolPoints:
    """The tool points of the compiled episodes and where they came from (``compile.json``'s ``contact``)."""

    source: str
    """``oracle`` or ``relations``."""
    tools: dict[int, np.ndarray]
    """Per episode ``(T, G, 3)``, NaN where unknown (relations only)."""
    facts: dict[str, Any] = field(default_factory=dict)
    """What :func:`describe` reports: file, units, the camera per episode, frames measured / filled / unknown."""


def fill_gaps(xyz: np.ndarray, max_gap: int) -> tuple[np.ndarray, int]:
    """``(T, 3)`` positions with every run of at most ``max_gap`` NaN frames between two known frames
    filled by linear interpolation; the filled array and how many frames were filled. Runs at the start or
    end, and longer runs, stay NaN."""
    out = np.array(xyz, dtype=np.float64, copy=True)
    known = np.isfinite(out).all(axis=1)
    out[~known] = np.nan
    idx = np.flatnonzero(known)
    filled = 0
    if idx.size < 2 or max_gap <= 0:
        return out, 0
    for a, b in pairwise(idx):
        gap = int(b - a - 1)
        if 0 < gap <= max_gap:
            w = (np.arange(1, gap + 1) / (gap + 1))[:, None]
            out[a + 1 : b] = out[a] + w * (out[b] - out[a])
            filled += gap
    return out, filled


def _relations_folder(path: Path) -> Path:
    path = Path(path)
    return path if path.is_dir() else path.parent


def relations_grippers(folder: Path) -> list[str]:
    """The gripper entities of a relations stage output: its ``relations.parquet`` ``gripper`` column (the
    relations stage names them, ``relations.grippers``), else :data:`GRIPPER_ENTITIES`."""
    import pyarrow.compute as pc

    from tasks.schemas import RELATIONS_FILE, read_table

    file = folder / RELATIONS_FILE
    if not file.is_file():
        return list(GRIPPER_ENTITIES)
    return sorted(
        str(g) for g in pc.unique(read_table(file, "relations", ("gripper",)).column("gripper")).to_pylist()
    )


def relations_tool_points(relations: Path, lengths: Mapping[int, int], max_gap: int = 5) -> ToolPoints:
    """Per episode, ``(T, G, 3)`` tool points of the relations stage's gripper ``center_3d`` on one camera,
    short gaps filled, NaN where unknown (module docstring); raises naming the file, episode and column
    when the relations lack the grippers or an episode."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from tasks.hashing import MANIFEST
    from tasks.schemas import CENTERS_FILE, read_table

    folder = _relations_folder(relations)
    file = folder / CENTERS_FILE
    if not file.is_file():
        raise MissingInputError(
            f"{file}: not found; compile.contact_source: relations needs the relations stage's output folder "
            "(centers.parquet with the grippers' center_3d)"
        )
    grippers = relations_grippers(folder)
    t = read_table(file, "centers")
    present = set(pc.unique(t.column("entity")).to_pylist())
    lacking = [g for g in grippers if g not in present]
    if lacking or not grippers:
        raise ContactError(
            f"{file}: column entity has no rows for the gripper(s) {lacking or grippers} (entities: {sorted(present)}); "
            "compile.contact_factor needs each gripper's center_3d: track the grippers (tracks.entities) and rerun "
            "the relations stage"
        )
    t = t.filter(pc.is_in(t.column("entity"), pa.array(grippers, t.schema.field("entity").type)))
    eps = t.column("episode_index").to_numpy()
    have = set(np.unique(eps).tolist())
    missing = sorted(set(lengths) - have)
    if missing:
        raise ContactError(
            f"{file}: episode {missing[0]}: no gripper rows (column episode_index; {len(missing)} compiled "
            f"episode(s) lack them, the relations cover {len(have)}); run the relations stage over the compiled episodes"
        )
    frames = t.column("frame_index").to_numpy()
    cams = np.asarray(t.column("camera").to_pylist(), dtype=object)
    ents = np.asarray(t.column("entity").to_pylist(), dtype=object)
    xyz = np.stack([t.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in "xyz"], axis=1)
    tools: dict[int, np.ndarray] = {}
    per: dict[int, dict[str, Any]] = {}
    order = np.argsort(eps, kind="stable")
    bounds = np.flatnonzero(np.diff(eps[order])) + 1
    for part in np.split(order, bounds):
        e = int(eps[part[0]])
        if e not in lengths:
            continue
        n = lengths[e]
        f = frames[part]
        bad = (f < 0) | (f >= n)
        if bad.any():
            raise ContactError(
                f"{file}: episode {e}: frame_index {int(f[bad][0])} outside [0, {n}) (the dataset's episode length)"
            )
        best: tuple[int, str] | None = None
        arrays: dict[str, np.ndarray] = {}
        for cam in sorted(set(cams[part].tolist())):
            arr = np.full((n, len(grippers), 3), np.nan)
            for g, name in enumerate(grippers):
                m = (cams[part] == cam) & (ents[part] == name)
                arr[f[m], g] = xyz[part][m]
            arrays[cam] = arr
            valid = int(np.isfinite(arr).all(axis=(1, 2)).sum())
            if best is None or valid > best[0]:
                best = (valid, cam)
        assert best is not None
        cam = best[1]
        arr = arrays[cam]
        measured = best[0]
        for g in range(len(grippers)):
            arr[:, g] = fill_gaps(arr[:, g], max_gap)[0]
        known = int(np.isfinite(arr).all(axis=(1, 2)).sum())
        tools[e] = arr
        per[e] = {"camera": cam, "measured": measured, "filled": known - measured, "unknown": n - known}
    empty = sorted(e for e, d in per.items() if d["measured"] == 0)
    if empty:
        warnings.warn(
            f"{file}: episode(s) {empty} have no frame where every gripper {grippers} has a center on one camera; "
            "they get no contact frame by distance (gripper events only)",
            NoCentersWarning,
            stacklevel=2,
        )
    units = None
    manifest = folder / MANIFEST
    if manifest.is_file():
        units = json.loads(manifest.read_text()).get("backend", {}).get("units")
    facts = {"file": CENTERS_FILE, "grippers": grippers, "units": units, "max_gap": max_gap, "episodes": per}
    return ToolPoints("relations", tools, facts)


def load_tool_points(
    dataset: Path, relations: Path | None, source: str, lengths: Mapping[int, int], max_gap: int = 5
) -> ToolPoints:
    """The tool points ``compile.contact_source`` names: ``oracle`` (``sim/oracle.parquet``), ``relations``
    (the relations input) or ``auto`` (the oracle when the dataset has one, else the relations)."""
    from tasks.schemas import ORACLE_FILE

    has_oracle = (Path(dataset) / ORACLE_FILE).is_file()
    if source == "auto":
        if not has_oracle and relations is None:
            raise MissingInputError(
                f"{Path(dataset) / ORACLE_FILE}: not found and no relations were given; compile.contact_factor needs "
                "the grippers' 3D tool points: pass the relations stage's output (--relations DIR) or set "
                "compile.contact_factor: null"
            )
        source = "oracle" if has_oracle else "relations"
    if source == "relations":
        if relations is None:
            raise MissingInputError(
                "compile.contact_source is 'relations' but no relations were given: pass the relations stage's "
                "output folder (--relations DIR)"
            )
        return relations_tool_points(relations, lengths, max_gap)
    if source != "oracle":
        raise ContactError(f"compile.contact_source {source!r}: expected auto, oracle or relations")
    return ToolPoints("oracle", oracle_tool_points(dataset, lengths), {"file": ORACLE_FILE})


def describe(parts: Sequence[ToolPoints | Mapping[str, Any]]) -> dict[str, Any]:
    """``compile.json``'s account of the tool points (one :class:`ToolPoints`, or several shards' in order):
    the source and file, and for the relations the units, gap rule, cameras used and frame counts."""
    docs = [p if isinstance(p, Mapping) else {"source": p.source, **p.facts} for p in parts]
    if not docs:
        return {}
    first = docs[0]
    out: dict[str, Any] = {"source": first["source"], "file": first["file"]}
    if first["source"] != "relations":
        return out
    per: dict[str, dict[str, Any]] = {}
    for d in docs:
        per.update({str(e): v for e, v in d["episodes"].items()})
    cams: dict[str, int] = {}
    for v in per.values():
        cams[v["camera"]] = cams.get(v["camera"], 0) + 1
    return out | {
        "grippers": first["grippers"],
        "units": first["units"],
        "max_gap_frames": first["max_gap"],
        "cameras": dict(sorted(cams.items())),
        "frames_measured": sum(v["measured"] for v in per.values()),
        "frames_filled": sum(v["filled"] for v in per.values()),
        "frames_unknown": sum(v["unknown"] for v in per.values()),
        "episodes_without_centers": sorted(int(e) for e, v in per.items() if v["measured"] == 0),
    }


def shard_facts(points: ToolPoints) -> dict[str, Any]:
    """:class:`ToolPoints` without the arrays, as a shard's JSON carries it to the merge (:func:`describe`)."""
    return {"source": points.source, **points.facts}
