"""Where the studio reads and writes, and the label tables it shows.

Folders (``--labels DIR`` defaults to ``DATA/labels``, ``DATA`` being the data folder ``espada run``
uses for the dataset: ``data/`` for the project's sample ``data/01_sample``, else
``data/<dataset name>/``)::

    LABELS/seed/segments.parquet + labels.json         a person's seed labels (espada run's seed_labels
                                                       stage takes them as its ``manual`` input)
    LABELS/reviewed/segments.parquet + labels.json     a person's corrected labels of other episodes
    LABELS/propagated/                                 propagate runs started from the page
    LABELS/keyframes.yaml                              tracking keyframes (unless tracks.keyframes names a file)

Read-only, from the pipeline's data folder: ``04_seed_labels`` (the seed when no person's seed exists),
``05_propagate`` (propagated labels, when newer than ``LABELS/propagated``), ``03_relations`` (``r_t``),
``06_compile`` (the compiled frames' labels and factors, ``replicas.parquet`` + ``compile.json``: contact
frames, see :func:`load_compiled`); from the dataset: ``sim/phases.parquet`` (ground truth of simulated data). The studio never writes
into a stage folder the pipeline wrote.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.errors import EspadaError, MissingInputError
from tasks.params import Params, load_params
from tasks.schemas import LABELS, read_table
from tasks.segments import Segment, codes_to_segments, merge_adjacent, table_segments
from tasks.stages import STAGES

SEED_DIR = "seed"
REVIEWED_DIR = "reviewed"
PROPAGATED_DIR = "propagated"
KEYFRAMES_FILE = "keyframes.yaml"
SEGMENTS_FILE = "segments.parquet"
FRAME_LABELS_FILE = "frame_labels.parquet"
READ_STAGES = ("tracks", "relations", "seed_labels", "propagate", "compile")
"""The pipeline stages whose folders the studio reads (or must never write into)."""
PIPELINE_FOLDERS = {name: STAGES[name].folder for name in READ_STAGES}
SAMPLE_FOLDER = STAGES["sample"].folder


class StudioPathsError(EspadaError, ValueError):
    """``--labels``, ``--truth`` or the dataset cannot serve as the studio's folders."""


def resolve_dataset(spec: str | Path) -> Path:
    """The dataset root behind ``--dataset``: a folder, or a hub repo id resolved the way lerobot does
    (:func:`tasks.dataset.hub.resolve_dataset`)."""
    from tasks.dataset.hub import require_info
    from tasks.dataset.hub import resolve_dataset as resolve

    root, _ = resolve(spec)
    return require_info(root, error=DatasetError)


def default_data_dir(project: Path, dataset: Path) -> Path:
    """The data folder ``espada run`` uses for ``dataset`` (see :class:`flows.pipeline.RunConfig`)."""
    project = Path(project).resolve()
    dataset = Path(dataset).resolve()
    if dataset == project / "data" / SAMPLE_FOLDER:
        return project / "data"
    return project / "data" / dataset.name


@dataclass(frozen=True)
class StudioPaths:
    dataset: Path
    labels: Path
    data: Path
    """The pipeline's data folder (read-only for the studio)."""
    project: Path
    params_path: Path | None
    keyframes: Path
    """The ``tracks.keyframes`` file the studio edits."""
    truth: Path | None = None
    """Reference labels to show as ground truth (default: the dataset's ``sim/phases.parquet``)."""

    @classmethod
    def make(
        cls,
        dataset: str | Path,
        labels: Path | None = None,
        data: Path | None = None,
        project: Path = Path("."),
        params_path: Path | None = None,
        truth: Path | None = None,
    ) -> StudioPaths:
        root = Path(project).resolve()
        ds = resolve_dataset(dataset)
        if params_path is None and (root / "params.yaml").is_file():
            params_path = root / "params.yaml"
        data_dir = Path(data).resolve() if data is not None else default_data_dir(root, ds)
        labels_dir = Path(labels).resolve() if labels is not None else data_dir / "labels"
        if labels_dir == ds or ds in labels_dir.parents:
            raise StudioPathsError(f"{labels_dir}: the labels folder must not be inside the dataset {ds}")
        for stage, folder in PIPELINE_FOLDERS.items():
            inside = data_dir / folder
            if labels_dir == inside or inside in labels_dir.parents:
                raise StudioPathsError(
                    f"{labels_dir}: that is inside the pipeline's {stage} folder {inside}; pick another --labels"
                )
        params = load_params(params_path)
        kf = params.tracks.keyframes
        keyframes = (Path(kf) if Path(kf).is_absolute() else root / kf) if kf else labels_dir / KEYFRAMES_FILE
        phases = ds / "sim" / "phases.parquet"
        truth_path = Path(truth).resolve() if truth is not None else (phases if phases.is_file() else None)
        if truth_path is not None and not truth_path.exists():
            raise MissingInputError(f"{truth_path}: --truth labels not found")
        params_file = Path(params_path).resolve() if params_path else None
        return cls(ds, labels_dir, data_dir, root, params_file, keyframes, truth_path)

    def pipeline(self, stage: str) -> Path:
        return self.data / PIPELINE_FOLDERS[stage]

    @property
    def seed_dir(self) -> Path:
        return self.labels / SEED_DIR

    @property
    def reviewed_dir(self) -> Path:
        return self.labels / REVIEWED_DIR

    @property
    def propagated_dir(self) -> Path:
        return self.labels / PROPAGATED_DIR

    def seed_source(self) -> Path | None:
        """The seed labels propagate reads: a person's (``LABELS/seed``), else the pipeline's seed stage."""
        for folder in (self.seed_dir, self.pipeline("seed_labels")):
            if (folder / SEGMENTS_FILE).is_file():
                return folder
        return None

    def propagated_source(self) -> Path | None:
        """The newest propagate output: the page's (``LABELS/propagated``) or the pipeline's."""
        found = []
        for folder in (self.propagated_dir, self.pipeline("propagate")):
            if (folder / FRAME_LABELS_FILE).is_file():
                found.append((_finished(folder), folder))
        return max(found)[1] if found else None


def _finished(folder: Path) -> float:
    """When a propagate output was written (its table's mtime survives the publishing rename)."""
    return (folder / FRAME_LABELS_FILE).stat().st_mtime


def runs(segments: list[Segment]) -> list[int]:
    """Segments as a flat ``[start, end, code, ...]`` list (what the pages draw)."""
    out: list[int] = []
    for s in segments:
        out += [int(s.start), int(s.end), LABELS.index(s.label)]
    return out


def spans(mask: np.ndarray) -> list[int]:
    """True runs of a boolean mask as a flat ``[start, end, ...]`` list."""
    m = np.asarray(mask, dtype=np.int8)
    if m.size == 0 or not m.any():
        return []
    d = np.diff(np.concatenate([[0], m, [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [int(v) for pair in zip(starts, ends, strict=True) for v in pair]


def _segments(path: Path) -> dict[int, list[Segment]]:
    return table_segments(read_table(path, "segments")) if path.is_file() else {}


@dataclass
class Propagated:
    folder: Path
    segments: dict[int, list[Segment]]
    forced: dict[int, list[int]]
    seed_episode: dict[int, int]
    dtw_cost: dict[int, float | None]
    codes: dict[int, np.ndarray]
    confidence: dict[int, np.ndarray] = field(default_factory=dict)
    """Per-frame confidence of the episodes that have one (the propagate stage's column; an older
    table, or a writer that has none, leaves it null and the episode out)."""

    @property
    def seeds(self) -> set[int]:
        """The seed episodes of the run (a seed's own ``seed_episode`` is itself)."""
        return {ep for ep, s in self.seed_episode.items() if s == ep}


def load_propagated(folder: Path | None) -> Propagated | None:
    if folder is None:
        return None
    labels = read_table(folder / FRAME_LABELS_FILE, "frame_labels")
    ep_col = labels.column("episode_index").to_numpy()
    order = np.argsort(ep_col, kind="stable")
    ep_sorted = ep_col[order]
    codes_all = np.asarray(
        pc.equal(labels.column("label"), LABELS[1]).to_numpy(zero_copy_only=False), np.int8
    )
    forced_all = labels.column("forced").to_numpy(zero_copy_only=False)
    frames_all = labels.column("frame_index").to_numpy()
    conf_col = labels.column("confidence")
    conf_all = (
        conf_col.to_numpy(zero_copy_only=False).astype(np.float64)
        if conf_col.null_count < len(conf_col)
        else None
    )
    codes: dict[int, np.ndarray] = {}
    forced: dict[int, list[int]] = {}
    segments: dict[int, list[Segment]] = {}
    confidence: dict[int, np.ndarray] = {}
    bounds = np.flatnonzero(np.diff(ep_sorted)) + 1
    for part in np.split(order, bounds) if order.size else []:
        ep = int(ep_col[part[0]])
        idx = part[np.argsort(frames_all[part], kind="stable")]
        c = codes_all[idx]
        codes[ep] = c
        forced[ep] = spans(forced_all[idx])
        segments[ep] = codes_to_segments(c)
        if conf_all is not None and np.isfinite(conf_all[idx]).any():
            confidence[ep] = conf_all[idx]
    seed_episode: dict[int, int] = {}
    dtw_cost: dict[int, float | None] = {}
    seg_path = folder / SEGMENTS_FILE
    if seg_path.is_file():
        t = pq.read_table(seg_path, columns=["episode_index", "seed_episode", "dtw_cost"]).to_pydict()
        for ep, s, c in zip(t["episode_index"], t["seed_episode"], t["dtw_cost"], strict=True):
            if s is not None:
                seed_episode[int(ep)] = int(s)
            dtw_cost[int(ep)] = None if c is None else float(c)
    return Propagated(folder, segments, forced, seed_episode, dtw_cost, codes, confidence)


COMPILED_CONTACT = 2
"""Code of a compiled contact frame in :func:`load_compiled`'s runs (after casual 0 and precision 1)."""


@dataclass(frozen=True)
class Compiled:
    """What the compile stage wrote about each source frame: its label, and contact frames apart."""

    folder: Path
    runs: dict[int, list[int]]
    """Per source episode, ``[start, end, code, ...]``: 0 casual, 1 precision, 2 contact (a precision
    frame compiled at ``compile.contact_factor``); frames in no replica are left out."""
    factors: dict[str, int]
    """The factors compile used, ``contact`` included when it refined precision."""


def load_compiled(folder: Path) -> Compiled | None:
    """The compile output's per-frame labels, from ``replicas.parquet`` (``label``, ``factor``) and
    ``compile.json`` (``factors``, ``contact.factor``); None when there is no compile output.

    A contact frame is one ``replicas.parquet`` labels precision with the contact factor; when that
    factor equals the precision factor compile changed nothing and there are no contact frames.
    """
    import json

    from tasks.compile.stage import COMPILE_JSON
    from tasks.schemas import REPLICAS_FILE

    rep, doc = Path(folder) / REPLICAS_FILE, Path(folder) / COMPILE_JSON
    if not rep.is_file() or not doc.is_file():
        return None
    info = json.loads(doc.read_text())
    factors = {str(k): int(v) for k, v in (info.get("factors") or {}).items()}
    contact = (info.get("contact") or {}).get("factor")
    if contact is not None:
        factors["contact"] = int(contact)
    t = pq.read_table(rep, columns=["source_episode", "source_frame", "label", "factor"]).to_pydict()
    eps = np.asarray(t["source_episode"], dtype=np.int64)
    frames = np.asarray(t["source_frame"], dtype=np.int64)
    prec = np.asarray([lab == "precision" for lab in t["label"]], dtype=bool)
    factor = np.asarray(t["factor"], dtype=np.int64)
    is_contact = (
        prec & (factor == int(contact))
        if contact is not None and int(contact) != factors.get("precision")
        else np.zeros(prec.size, bool)
    )
    code = np.where(is_contact, COMPILED_CONTACT, prec.astype(np.int64))
    out: dict[int, list[int]] = {}
    for ep in np.unique(eps):
        m = eps == ep
        n = int(frames[m].max()) + 1
        per = np.full(n, -1, dtype=np.int64)
        per[frames[m]] = np.maximum(per[frames[m]], code[m])  # a frame is contact if any row says so
        out[int(ep)] = _code_runs(per)
    return Compiled(Path(folder), out, factors)


def _code_runs(codes: np.ndarray) -> list[int]:
    """``[start, end, code, ...]`` of the runs of ``codes``, runs of -1 (no frame) left out."""
    if codes.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(codes)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [codes.size]])
    return [int(v) for a, b in zip(starts, ends, strict=True) if codes[a] >= 0 for v in (a, b, codes[a])]


@dataclass
class LabelTables:
    """Every label table the studio shows, keyed by episode."""

    seed: dict[int, list[Segment]] = field(default_factory=dict)
    seed_folder: Path | None = None
    reviewed: dict[int, list[Segment]] = field(default_factory=dict)
    truth: dict[int, list[Segment]] = field(default_factory=dict)
    propagated: Propagated | None = None
    compiled: Compiled | None = None

    @classmethod
    def load(cls, paths: StudioPaths, lengths: dict[int, int]) -> LabelTables:
        seed_folder = paths.seed_source()
        truth: dict[int, list[Segment]] = {}
        if paths.truth is not None:
            # any segments file a person wrote (CSV/JSON/Parquet), checked like seed labels
            from tasks.propagate.seeds import read_seed_labels

            truth = {ep: merge_adjacent(s) for ep, s in read_seed_labels(paths.truth, lengths).items()}
        return cls(
            seed=_segments(seed_folder / SEGMENTS_FILE) if seed_folder else {},
            seed_folder=seed_folder,
            reviewed=_segments(paths.reviewed_dir / SEGMENTS_FILE),
            truth=truth,
            propagated=load_propagated(paths.propagated_source()),
            compiled=load_compiled(paths.pipeline("compile")),
        )


def speedup(codes: np.ndarray, factors: dict[str, int]) -> float | None:
    """Speed-up of one episode under RBD: its length over the mean length of its replicas."""
    from tasks.compile.rbd import plan_replicas

    if codes.size == 0:
        return None
    reps = plan_replicas(codes, [factors[name] for name in LABELS])
    mean_len = float(np.mean([len(r.frames) for r in reps])) if reps else 0.0
    return codes.size / mean_len if mean_len else None


def load_relations(paths: StudioPaths, episode: int) -> list[dict[str, Any]]:
    """``r_t`` on the selected camera for every gripper–object pair of one episode (empty without relations)."""
    path = paths.pipeline("relations") / "relations.parquet"
    if not path.is_file():
        return []
    t = pq.read_table(path, filters=[("episode_index", "=", episode)])
    if t.num_rows == 0:
        return []
    t = t.filter(t.column("selected"))
    out = []
    pairs = sorted(set(zip(t.column("gripper").to_pylist(), t.column("object").to_pylist(), strict=True)))
    for g, o in pairs:
        rr = t.filter(pc.and_(pc.equal(t.column("gripper"), g), pc.equal(t.column("object"), o)))
        out.append(
            {
                "name": f"r({g}, {o})",
                "frames": rr.column("frame_index").to_pylist(),
                "values": [
                    None if v is None else round(float(v), 5) for v in rr.column("distance").to_pylist()
                ],
            }
        )
    return out


def open_reader(paths: StudioPaths) -> tuple[DatasetReader, Params]:
    return DatasetReader(paths.dataset), load_params(paths.params_path)
