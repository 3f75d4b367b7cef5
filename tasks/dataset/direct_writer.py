"""Write a state-only LeRobot v3.0 dataset straight to its files: the files lerobot's
``save_episode`` and ``finalize`` write, byte for byte, without their per-episode cost.

:class:`tasks.dataset.writer.EpisodeWriter` takes this path when asked (``direct=True``, what compile
asks for) for a ``bulk`` dataset without cameras: compile's ``video: reference`` and ``none``. Everything
else (cameras to encode, ``add_frame`` mode, another lerobot version) still goes through lerobot.

Why: for a compiled replica of ~150 frames lerobot 0.4.4's ``save_episode`` spends ~50 ms in
``datasets.Dataset.from_dict`` and feature encoding, quantile histograms (``compute_episode_stats``: a
``np.histogram`` and five ``cumsum`` of 5,000 bins per dimension), rewriting ``info.json`` and
``stats.json`` after every episode, and deep copies. Here an episode costs about 1 ms.

What is written, mirroring lerobot 0.4.4 (``LeRobotDataset._save_episode_data``,
``LeRobotDatasetMetadata._save_episode_metadata`` / ``_flush_metadata_buffer``, ``finalize``):

``data/chunk-XXX/file-YYY.parquet``
    The frames, with ``get_hf_features_from_features``' Arrow schema and its ``huggingface`` schema
    metadata (what ``datasets`` writes), through one ``ParquetWriter`` (snappy, dictionary), one row
    group per episode; a new file where lerobot's size rule starts one (``data_files_size_in_mb``,
    measured on the open file as lerobot measures it).
``meta/episodes/chunk-XXX/file-YYY.parquet``
    One row per episode (``episode_index, tasks, length, data/*, dataset_from_index,
    dataset_to_index, stats/<feature>/<stat>..., meta/episodes/*``, then any
    :meth:`DirectWriter.add_episode_columns`), typed as ``pyarrow.Table.from_pydict`` types lerobot's
    Python lists, a row group per 10 episodes, and lerobot's own rule for a new file.
``meta/tasks.parquet``, ``meta/info.json``, ``meta/stats.json``
    lerobot's ``write_tasks`` and ``write_info``; the statistics folded episode by episode as
    ``save_episode`` folds them (:class:`StatsFold`) and written with sorted keys, as
    :func:`tasks.dataset.writer.canonical_stats` leaves lerobot's file.

Per-episode statistics (:func:`episode_stats`) are lerobot's ``get_feature_stats(axis=0)``: the mean,
std, minimum and maximum by the same numpy calls on the same arrays; the quantiles, which lerobot
interpolates in a 5,000-bin histogram per dimension, from the one bin that matters (the one holding the
``ceil(q * n)``-th smallest value), with numpy's ``linspace`` arithmetic for its edges, for all
columns of a batch of episodes at once. Where the arithmetic could depend on more than was checked (a
single frame, NaN or infinite values, a sign of zero in a sum), lerobot's own functions compute it.

``tests/tasks/test_direct_writer.py`` writes the same episodes through both paths and requires the same
bytes in every file; it fails if a lerobot (or numpy, pyarrow, datasets) upgrade changes any of them.
:data:`CHECKED_LEROBOT` lists the lerobot versions it passed with; with another one installed,
``EpisodeWriter`` warns and uses lerobot's own writer.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

log = logging.getLogger(__name__)

CHECKED_LEROBOT = ("0.4.4",)
"""lerobot versions whose writer output this module reproduces (``tests/tasks/test_direct_writer.py``)."""

NUMERIC_DTYPES = ("float32", "float64", "int64")
"""Feature dtypes written here (compile writes float32 and int64); others go to lerobot's writer."""

BINS = 5000
"""``RunningQuantileStats``' default ``num_quantile_bins``, which ``get_feature_stats`` uses."""

STATS_BATCH = 64
STATS_BATCH_FRAMES = 1 << 16
"""Episodes (or frames) whose quantiles are computed together, bounding the columns held meanwhile."""

METADATA_BUFFER_SIZE = 10
"""``LeRobotDataset.create``'s default ``metadata_buffer_size``: episodes per meta/episodes row group."""


def lerobot_checked() -> bool:
    """Whether the installed lerobot is one whose files this writer reproduces."""
    import lerobot

    return lerobot.__version__ in CHECKED_LEROBOT


def supports(features: Mapping[str, Mapping[str, Any]]) -> bool:
    """Whether a dataset of these lerobot features is written here: numeric 1-D features only (no
    camera), of :data:`NUMERIC_DTYPES`."""
    for f in features.values():
        shape = tuple(f["shape"])
        if f["dtype"] not in NUMERIC_DTYPES or len(shape) != 1 or int(shape[0]) < 1:
            return False
    return True


# -- statistics -------------------------------------------------------------------------------------


def _edge(start: np.ndarray, stop: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``np.linspace(start[i], stop[i], BINS + 1)[k[i, j]]`` with numpy's own arithmetic (numpy 2.2,
    ``numpy/_core/function_base.py``, one call per dimension as lerobot makes it): in the edges' dtype,
    ``step = (stop - start) / BINS``, edge ``k * step + start`` (``k / BINS * delta + start`` where
    the step underflows to zero), and the last edge exactly ``stop``. ``start``/``stop`` are ``(d, 1)``."""
    dt = start.dtype
    delta = np.subtract(stop, start, dtype=dt)
    step = delta / BINS
    kf = k.astype(dt)
    y = np.where(step == 0, (kf / BINS) * delta, kf * step) + start
    return np.where(k == BINS, stop, y).astype(dt, copy=False)


WINDOW = 8
"""Edges evaluated around the arithmetic guess of a value's bin (:func:`_bin_index`)."""


def _bin_index(start: np.ndarray, stop: np.ndarray, value: np.ndarray) -> np.ndarray:
    """For each ``value[i, j]``, the largest ``k`` in ``1..BINS-1`` with ``edge_i[k] <= value[i, j]``,
    or 0 (edges of :func:`_edge`; ``start``/``stop`` are ``(d, 1)``). The edges are non-decreasing in
    ``k``, so a window of :data:`WINDOW` edges around ``(value - start) / step`` holds the answer when
    its first edge is ``<= value`` (or is edge 0) and its last ``> value`` (or is edge ``BINS``);
    where rounding puts it outside (edges coarser than the step, a zero step), bisection decides."""
    dt = start.dtype
    step = np.subtract(stop, start, dtype=dt) / BINS
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        guess = (value - start.astype(np.float64)) / step.astype(np.float64)
        guess = np.where(np.isfinite(guess), guess, 0.0)
    base = np.clip(np.floor(guess).astype(np.int64) - (WINDOW // 2 - 1), 0, BINS - WINDOW + 1)
    window = _edge(start[:, :, None], stop[:, :, None], base[:, :, None] + np.arange(WINDOW))
    top = base + WINDOW - 1
    found = ((base == 0) | (window[:, :, 0] <= value)) & ((top == BINS) | (window[:, :, -1] > value))
    inside = (window[:, :, 1:] <= value[:, :, None]) & (base[:, :, None] + np.arange(1, WINDOW) <= BINS - 1)
    idx = base + inside.sum(axis=2)
    if not found.all():  # bisection for the rest: edge[low] <= v (or low == 0), edge[high] > v (or BINS)
        rows, cols = np.nonzero(~found)
        s0, s1, v = start[rows], stop[rows], value[rows, cols][:, None]
        low = np.zeros_like(v, dtype=np.int64)
        high = np.full_like(low, BINS)
        while (high - low > 1).any():
            mid = (low + high) // 2
            ok = _edge(s0, s1, mid) <= v
            low, high = np.where(ok, mid, low), np.where(ok, high, mid)
        idx[rows, cols] = low[:, 0]
    return idx


def _basic_stats(data: np.ndarray) -> dict[str, np.ndarray] | None:
    """min, max, mean, std, count of ``RunningQuantileStats`` after its first (and only) ``update``,
    with its numpy operations in its dtypes; ``None`` where lerobot's own function must decide
    (fewer than two rows, non-finite values, other dtypes)."""
    batch = data.reshape(-1, 1) if data.ndim == 1 else data
    n = int(batch.shape[0])
    if (
        batch.ndim != 2
        or n < 2
        or batch.dtype.kind not in "fi"
        or (batch.dtype.kind == "f" and not np.isfinite(batch).all())
    ):
        return None
    batch_mean = np.mean(batch, axis=0)
    batch_mean_of_squares = np.mean(batch**2, axis=0)
    mean = batch_mean.copy()
    mean_of_squares = batch_mean_of_squares.copy()
    # the running update from count 0 to n: adds (batch - running) * 1.0, which turns -0.0 into 0.0
    mean += (batch_mean - mean) * (n / n)
    mean_of_squares += (batch_mean_of_squares - mean_of_squares) * (n / n)
    variance = mean_of_squares - mean**2
    lo = np.min(batch, axis=0)
    hi = np.max(batch, axis=0)
    return {
        "min": lo,
        "max": hi,
        "mean": mean,
        "std": np.sqrt(np.maximum(0, variance)),
        "count": np.array([n]),
    }


def _quantiles(
    ordered: np.ndarray, counts: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """lerobot's histogram quantiles of many columns at once: row ``r`` of ``ordered`` holds a column's
    ``counts[r]`` values sorted, as float64, padded with ``+inf``; ``lo``/``hi`` are the columns'
    minima/maxima in their own dtype, all rows with one dtype of edges (float32 data: float32 edges;
    integer and float64 data: float64). Returns, per row, whether it can be computed here (else
    lerobot's own function decides), the ``(rows, Q)`` quantiles, and whether each is an edge itself
    (lerobot then returns a numpy scalar of the edges' dtype, not a float64).

    lerobot's histogram over edges ``np.linspace(min - 1e-10, max + 1e-10, BINS + 1)`` has the
    cumulative count ``cum[k] = #(x < edge[k + 1])`` (the last bin also holds ``x == edge[BINS]``);
    for ``t = q * n`` it takes ``idx``, the first ``k`` with ``cum[k] >= t``, and returns
    ``edge[idx] + (t - cum[idx - 1]) / (cum[idx] - cum[idx - 1]) * (edge[idx + 1] - edge[idx])``.
    That bin is the one holding the ``ceil(t)``-th smallest value ``v``, so ``idx`` is the largest
    ``k <= BINS - 1`` with ``edge[k] <= v`` (or 0), found by :func:`_bin_index`. Counts compare in
    float64, as numpy's ``searchsorted`` compares an integer column with float64 edges, and where
    float32 values compare as they do in float32 (the padding is never counted)."""
    from tasks.dataset.lerobot_v3 import DEFAULT_QUANTILES

    start = (lo - 1e-10)[:, None]
    stop = (hi + 1e-10)[:, None]
    n = counts[:, None]
    first = _edge(start, stop, np.zeros_like(n))
    last_inner = _edge(start, stop, np.full_like(n, BINS - 1))
    largest = np.take_along_axis(ordered, n - 1, axis=1)
    usable = ((ordered[:, :1] >= first) & (largest <= stop) & (last_inner <= stop))[:, 0]  # np.histogram's
    targets = np.asarray(DEFAULT_QUANTILES, dtype=np.float64)[None, :] * n  # q * n, as Python computes it
    rank = np.ceil(targets).astype(np.int64)  # 1..n
    value = np.take_along_axis(ordered, rank - 1, axis=1)  # (rows, Q): the ceil(t)-th smallest value
    idx = _bin_index(start, stop, value)
    lo_edge = _edge(start, stop, idx)
    hi_edge = _edge(start, stop, idx + 1)
    lo64, hi64 = lo_edge.astype(np.float64), hi_edge.astype(np.float64)
    before = np.empty(idx.shape, dtype=np.float64)  # cum[idx - 1] = #(x < edge[idx])
    upto = np.empty(idx.shape, dtype=np.float64)  # cum[idx]: #(x < edge[idx + 1]), or <= for the last
    for j in range(idx.shape[1]):
        before[:, j] = (ordered < lo64[:, j : j + 1]).sum(axis=1)
        below_next = (ordered < hi64[:, j : j + 1]).sum(axis=1)
        upto[:, j] = np.where(idx[:, j] + 1 >= BINS, (ordered <= hi64[:, j : j + 1]).sum(axis=1), below_next)
    in_bin = upto - before
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = (targets - before) / in_bin
    interpolated = lo_edge + fraction * (hi_edge - lo_edge)
    values = np.where(idx == 0, first, np.where(in_bin == 0, lo_edge, interpolated))
    edge_only = (idx == 0) | (in_bin == 0)
    return usable, values, edge_only


def episode_stats(episodes: Sequence[Mapping[str, np.ndarray]]) -> list[dict[str, dict[str, np.ndarray]]]:
    """lerobot 0.4.4's ``compute_episode_stats`` of each episode's numeric columns
    (``get_feature_stats`` along axis 0 per feature, ``keepdims`` for 1-D columns), bit for bit.

    The mean, std, min and max are lerobot's numpy calls on each episode's own arrays (a reduction's
    result depends on the array's layout); the quantiles of all columns of all the episodes are
    computed together, one pass per edge dtype and power of two of the episode length."""
    from tasks.dataset.lerobot_v3 import DEFAULT_QUANTILES, get_feature_stats

    keys = [f"q{int(q * 100):02d}" for q in DEFAULT_QUANTILES]
    out: list[dict[str, dict[str, np.ndarray]]] = []
    # per edge dtype: (episode, feature, sorted (d, n) float64 columns, stats dict)
    groups: dict[tuple[str, int], list[tuple[int, str, np.ndarray, dict[str, np.ndarray]]]] = {}
    for e, buffer in enumerate(episodes):
        stats: dict[str, dict[str, np.ndarray]] = {}
        for key, data in buffer.items():
            basic = _basic_stats(data)
            if basic is None:
                stats[key] = get_feature_stats(data, axis=0, keepdims=data.ndim == 1)
                continue
            stats[key] = basic
            batch = data.reshape(-1, 1) if data.ndim == 1 else data
            columns = np.sort(batch.T, axis=1).astype(np.float64, copy=False)
            # one pass per dtype of the edges (that of min - 1e-10: float32 data gives float32, integer
            # data float64) and per power of two of the length (bounding the padding)
            group = (str((basic["min"] - 1e-10).dtype), (columns.shape[1] - 1).bit_length())
            groups.setdefault(group, []).append((e, key, columns, basic))
        out.append(stats)
    for members in groups.values():
        width = max(c.shape[1] for _, _, c, _ in members)
        rows = sum(c.shape[0] for _, _, c, _ in members)
        ordered = np.full((rows, width), np.inf)
        counts = np.empty(rows, dtype=np.int64)
        at = 0
        for _, _, c, _ in members:
            ordered[at : at + c.shape[0], : c.shape[1]] = c
            counts[at : at + c.shape[0]] = c.shape[1]
            at += c.shape[0]
        lo = np.concatenate([b["min"] for _, _, _, b in members])
        hi = np.concatenate([b["max"] for _, _, _, b in members])
        usable, values, edge_only = _quantiles(ordered, counts, lo, hi)
        at = 0
        for e, key, c, basic in members:
            part = slice(at, at + c.shape[0])
            at += c.shape[0]
            if not usable[part].all():
                data = episodes[e][key]
                out[e][key] = get_feature_stats(data, axis=0, keepdims=data.ndim == 1)
                continue
            edge_dtype = (basic["min"] - 1e-10).dtype
            for j, name in enumerate(keys):
                # np.array of lerobot's per-dimension results: float64 unless all are edges
                dtype = edge_dtype if edge_only[part, j].all() else np.float64
                basic[name] = values[part, j].astype(dtype)
    for e, buffer in enumerate(episodes):
        for key, data in buffer.items():
            if data.ndim == 1:
                out[e][key] = {k: v if k == "count" else v.reshape(1) for k, v in out[e][key].items()}
    return out


class StatsFold:
    """The dataset statistics as lerobot 0.4.4's ``save_episode`` accumulates them, bit for bit:
    ``stats = aggregate_stats([stats, episode_stats])`` after every episode.

    ``aggregate_feature_stats`` is elementwise over a feature's dimensions, plus two-row sums and
    extrema, and the first thing it does to a float32 mean (or quantile) is to multiply it by the
    int64 counts, in float64; a float32 ``std`` it squares in float32. So every feature's means,
    variances and quantiles are kept in one float64 vector each and folded with one set of numpy
    operations per episode (minima and maxima per dtype). Where the result could depend on how numpy
    reduces (a NaN or an infinity, a -0.0 in a summed statistic, a 0.0 against a -0.0 in the extrema),
    that episode is folded by lerobot's ``aggregate_stats`` itself."""

    def __init__(self) -> None:
        self._first: dict[str, dict[str, np.ndarray]] | None = None
        self._layout: list[tuple[str, int]] = []  # (feature, dimensions), in order
        self._quantiles: list[str] = []
        self._count = 0
        self._sums: dict[str, np.ndarray] = {}  # "mean", "var" and each quantile, float64 over all dims
        self._kinds: dict[str, list[int]] = {}  # features (layout positions) by min/max dtype
        self._extrema: dict[str, dict[str, np.ndarray]] = {}  # "min"/"max" by dtype: concatenated

    def _vectors(self, stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, np.ndarray] | None:
        """``stats`` as the float64 vectors of the layout (None if they do not fit it)."""
        if list(stats) != [k for k, _ in self._layout]:
            return None
        names = ["min", "max", "mean", "std", "count", *self._quantiles]
        for (_, d), st in zip(self._layout, stats.values(), strict=True):
            if (
                list(st) != names
                or st["count"].shape != (1,)
                or any(st[s].shape != (d,) for s in names if s != "count")
            ):
                return None
        out = {
            "mean": np.concatenate([st["mean"].astype(np.float64) for st in stats.values()]),
            "var": np.concatenate([(st["std"] ** 2).astype(np.float64) for st in stats.values()]),
        }
        for q in self._quantiles:
            out[q] = np.concatenate([st[q].astype(np.float64) for st in stats.values()])
        return out

    def _start(self, stats: Mapping[str, Mapping[str, np.ndarray]]) -> bool:
        """Lay the accumulated statistics out as vectors; False if their shape does not allow it."""
        first = next(iter(stats.values()), None)
        if first is None or any(v.ndim != 1 for st in stats.values() for v in st.values()):
            return False
        self._layout = [(k, int(st["mean"].shape[0])) for k, st in stats.items()]
        self._quantiles = [s for s in first if s.startswith("q") and s[1:].isdigit()]
        vectors = self._vectors(stats)
        if vectors is None or len({int(st["count"][0]) for st in stats.values()}) != 1:
            return False
        self._count = int(first["count"][0])
        self._sums = vectors
        self._kinds = {}
        for i, st in enumerate(stats.values()):
            self._kinds.setdefault(st["min"].dtype.str, []).append(i)
        self._extrema = {e: self._extrema_of(stats, e) for e in ("min", "max")}
        return True

    def _extrema_of(self, stats: Mapping[str, Mapping[str, np.ndarray]], e: str) -> dict[str, np.ndarray]:
        """``stats``' minima (``e="min"``) or maxima, concatenated by the layout's dtypes."""
        rows = list(stats.values())
        return {kind: np.concatenate([rows[i][e] for i in at]) for kind, at in self._kinds.items()}

    def add(self, stats: Mapping[str, Mapping[str, np.ndarray]]) -> None:
        """Fold one episode's statistics (:func:`episode_stats`) in."""
        from tasks.dataset.lerobot_v3 import aggregate_stats

        if self._first is None and not self._sums:
            self._first = {k: dict(v) for k, v in stats.items()}
            return
        total = self._first  # the statistics so far, as lerobot holds them, unless they are vectors
        if total is not None and set(total) == set(stats):
            # aggregate_stats returns its features in a set's order: lay them out in the episode's
            total = {key: total[key] for key in stats}
        if total is not None:
            if not self._start(total):
                self._first = aggregate_stats([total, dict(stats)])
                return
            self._first = None
        b = self._vectors(stats)
        counts_b = {int(st["count"][0]) for st in stats.values()}
        ext = {e: self._extrema_of(stats, e) for e in ("min", "max")} if b is not None else {}
        if b is None or len(counts_b) != 1 or not self._exact(b, ext):
            so_far = total if total is not None else self.result()
            assert so_far is not None  # the fold has started: it holds the statistics so far
            self._first = aggregate_stats([so_far, dict(stats)])
            self._sums = {}
            return
        # aggregate_feature_stats on the concatenated vectors
        a = self._sums
        means = np.stack([a["mean"], b["mean"]])
        variances = np.stack([a["var"], b["var"]])
        counts = np.array([[self._count], [counts_b.pop()]], dtype=np.int64)
        total_count = counts.sum(axis=0)
        weighted_means = means * counts
        total_mean = weighted_means.sum(axis=0) / total_count
        delta_means = means - total_mean
        weighted_variances = (variances + delta_means**2) * counts
        total_variance = weighted_variances.sum(axis=0) / total_count
        std = np.sqrt(total_variance)
        folded = {"mean": total_mean, "var": std**2, "std": std}
        for q in self._quantiles:
            folded[q] = (np.stack([a[q], b[q]]) * counts).sum(axis=0) / total_count
        for e, reduce in (("min", np.min), ("max", np.max)):
            self._extrema[e] = {
                kind: reduce(np.stack([x, ext[e][kind]]), axis=0) for kind, x in self._extrema[e].items()
            }
        self._sums = folded
        self._count = int(total_count[0])

    def _exact(self, b: Mapping[str, np.ndarray], ext: Mapping[str, Mapping[str, np.ndarray]]) -> bool:
        for vector in (*self._sums.values(), *b.values()):
            if not np.isfinite(vector).all() or (np.signbit(vector) & (vector == 0)).any():
                return False
        for e in ("min", "max"):
            for kind, x in self._extrema[e].items():
                y = ext[e][kind]
                if x.dtype != y.dtype:
                    return False
                if x.dtype.kind == "f" and not (
                    np.isfinite(x).all()
                    and np.isfinite(y).all()
                    and not ((x == 0) & (y == 0) & (np.signbit(x) != np.signbit(y))).any()
                ):
                    return False
        return True

    def result(self) -> dict[str, dict[str, np.ndarray]] | None:
        """The statistics ``save_episode`` would hold now (None before the first episode)."""
        if self._first is not None:
            return self._first
        if not self._sums:
            return None
        extrema: dict[str, list[np.ndarray]] = {"min": [], "max": []}
        for e in extrema:
            parts: dict[int, np.ndarray] = {}
            for kind, members in self._kinds.items():
                cuts = np.cumsum([self._layout[i][1] for i in members])[:-1]
                parts.update(zip(members, np.split(self._extrema[e][kind], cuts), strict=True))
            extrema[e] = [parts[i] for i in range(len(self._layout))]
        out: dict[str, dict[str, np.ndarray]] = {}
        at = 0
        for i, (key, d) in enumerate(self._layout):
            part = slice(at, at + d)
            at += d
            out[key] = {
                "min": extrema["min"][i],
                "max": extrema["max"][i],
                "mean": self._sums["mean"][part],
                "std": self._sums["std"][part],
                "count": np.array([self._count]),
                **{q: self._sums[q][part] for q in self._quantiles},
            }
        return out


def feature_stats(data: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot 0.4.4's ``get_feature_stats(data, axis=0, keepdims=data.ndim == 1)``, bit for bit."""
    return episode_stats([{"x": data}])[0]["x"]


def _rows_table(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """``pa.Table.from_pydict`` of the rows' columns with numpy arrays as ``.tolist()`` (lerobot's
    ``_flush_metadata_buffer``), building a numpy column's list array from its concatenated values
    instead of Python lists: float arrays become ``list<double>``, integer ones ``list<int64>``, as
    the inference from Python floats and ints types them."""
    arrays = []
    names = list(rows[0])
    for name in names:
        values = [row[name] for row in rows]
        if all(isinstance(v, np.ndarray) and v.ndim == 1 and v.dtype.kind in "fi" for v in values):
            kind = np.float64 if any(v.dtype.kind == "f" for v in values) else np.int64
            if kind is np.int64 or all(v.dtype.kind == "f" for v in values):
                offsets = np.zeros(len(values) + 1, dtype=np.int32)
                np.cumsum([v.size for v in values], out=offsets[1:])
                flat = pa.array(np.concatenate(values).astype(kind, copy=False))
                arrays.append(pa.ListArray.from_arrays(pa.array(offsets), flat))
                continue
        arrays.append(pa.array([v.tolist() if isinstance(v, np.ndarray) else v for v in values]))
    return pa.Table.from_arrays(arrays, names=names)


# -- the writer -------------------------------------------------------------------------------------


class DirectWriter:
    """A state-only LeRobot v3.0 dataset written straight to ``root`` (which must not exist yet).

    ``features`` is lerobot's feature spec (without lerobot's default ``timestamp``/``frame_index``/...
    features, which are added); :func:`supports` must hold. Call :meth:`write_episode` per episode,
    then :meth:`finalize` once (or :meth:`close` after a failure).
    """

    def __init__(
        self,
        root: Path,
        repo_id: str,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        chunks_size: int | None = None,
        data_files_size_in_mb: int | None = None,
    ) -> None:
        from tasks.dataset.lerobot_v3 import (
            CODEBASE_VERSION,
            DEFAULT_FEATURES,
            create_empty_dataset_info,
            hf_features,
            validate_feature_names,
        )

        if not supports(features):
            raise ValueError(f"features {dict(features)} are not all numeric 1-D; use lerobot's writer")
        self.repo_id = repo_id
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=False)
        all_features = {**{k: dict(v) for k, v in features.items()}, **DEFAULT_FEATURES}
        validate_feature_names(all_features)
        self.features = all_features
        self.info = create_empty_dataset_info(
            CODEBASE_VERSION,
            fps,
            all_features,
            False,
            robot_type,
            chunks_size,
            data_files_size_in_mb,
            None,
        )
        hf = hf_features(all_features)
        self.schema = hf.arrow_schema
        self.hf_keys = list(hf)
        self.tasks: Any = None  # pandas DataFrame of task_index by task, as lerobot keeps it
        self._task_index: dict[str, int] = {}
        self._fold = StatsFold()
        # data file state (LeRobotDataset._save_episode_data)
        self._writer: pq.ParquetWriter | None = None
        self._data_chunk = 0
        self._data_file = 0
        self._frames = 0
        self._file_start_frame = 0
        # meta/episodes (LeRobotDatasetMetadata._save_episode_metadata), written by finalize
        self._episodes: list[tuple[int, str, int, dict[str, int]]] = []
        self._episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self._pending: list[dict[str, np.ndarray]] = []  # episodes whose statistics are not computed yet
        self._pending_frames = 0
        self._extra: dict[str, list[Any]] = {}
        self._meta_writer: pq.ParquetWriter | None = None
        self._meta_buffer: list[dict[str, Any]] = []
        self._latest_meta: dict[str, Any] | None = None

    @property
    def total_episodes(self) -> int:
        return int(self.info["total_episodes"])

    def _save_tasks(self, task: str) -> None:
        import pandas as pd

        if self.tasks is None:
            self.tasks = pd.DataFrame({"task_index": range(1)}, index=[task])
        elif task not in self.tasks.index:
            self.tasks.loc[task] = len(self.tasks)
        self._task_index[task] = int(self.tasks.loc[task].task_index)

    def write_episode(
        self, task: str, columns: Mapping[str, np.ndarray], timestamps: np.ndarray | None = None
    ) -> None:
        """One episode of ``n`` frames: ``columns`` by feature, ``(n, *shape)`` of its dtype (checked by
        the caller); ``timestamps`` each row's (default ``frame_index / fps``). The frames are written
        now; the episode's row of ``meta/episodes`` (with its statistics) by :meth:`finalize`."""
        n = len(next(iter(columns.values())))
        fps = int(self.info["fps"])
        episode_index = self.total_episodes
        if task not in self._task_index:
            self._save_tasks(task)
        buffer: dict[str, np.ndarray] = {}
        for key in self.features:  # lerobot's episode buffer, in feature order
            if key == "timestamp":
                buffer[key] = (
                    np.arange(n, dtype=np.float64) / fps
                    if timestamps is None
                    else np.asarray(timestamps, dtype=np.float64)
                )
            elif key == "frame_index":
                buffer[key] = np.arange(n, dtype=np.int64)
            elif key == "episode_index":
                buffer[key] = np.full((n,), episode_index)
            elif key == "index":
                buffer[key] = np.arange(self._frames, self._frames + n)
            elif key == "task_index":
                buffer[key] = np.full((n,), self._task_index[task], dtype=np.int64)
            else:
                buffer[key] = np.array(columns[key], order="C")  # a copy, as lerobot's np.stack
        metadata = self._save_data(buffer, n)
        self._episodes.append((episode_index, task, n, metadata))
        self._pending.append(buffer)
        self._pending_frames += n
        self.info["total_episodes"] += 1
        self.info["total_frames"] += n
        self.info["total_tasks"] = len(self.tasks)
        self.info["splits"] = {"train": f"0:{self.info['total_episodes']}"}
        if len(self._pending) >= STATS_BATCH or self._pending_frames >= STATS_BATCH_FRAMES:
            self._compute_stats()

    def _compute_stats(self) -> None:
        """Statistics of the episodes written since the last call, folded into the dataset's in
        episode order as ``save_episode`` folds them (``aggregate_stats([stats, episode_stats])``)."""
        for stats in episode_stats(self._pending):
            self._episode_stats.append(stats)
            self._fold.add(stats)
        self._pending.clear()
        self._pending_frames = 0

    def add_episode_columns(self, columns: Mapping[str, list[Any]]) -> None:
        """More ``meta/episodes`` columns (one value per episode written so far, in episode order),
        appended after lerobot's own in every row, as if lerobot's ``save_episode`` had been handed them
        in its ``episode_metadata``. Values must be what ``pyarrow.Table.from_pydict`` types as wanted."""
        for name, values in columns.items():
            if len(values) != len(self._episodes):
                raise ValueError(
                    f"episode column {name!r} has {len(values)} values; "
                    f"{len(self._episodes)} episodes were written"
                )
            if name in self._extra:
                raise ValueError(f"episode column {name!r} was already added")
        self._extra.update({name: list(values) for name, values in columns.items()})

    def _table(self, buffer: Mapping[str, np.ndarray]) -> pa.Table:
        arrays = []
        for key in self.hf_keys:
            typ = self.schema.field(key).type
            value = buffer[key]
            if pa.types.is_fixed_size_list(typ):
                flat = pa.array(value.reshape(-1), type=typ.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, type=typ))
            else:
                arrays.append(pa.array(value.reshape(-1).astype(typ.to_pandas_dtype(), copy=False), typ))
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def _save_data(self, buffer: Mapping[str, np.ndarray], n: int) -> dict[str, int]:
        from tasks.dataset.lerobot_v3 import get_file_size_in_mb, update_chunk_file_indices

        if self._writer is not None:  # lerobot's rule for starting a new data file
            latest = self.root / self.info["data_path"].format(
                chunk_index=self._data_chunk, file_index=self._data_file
            )
            size = get_file_size_in_mb(latest)
            in_file = self._frames - self._file_start_frame
            per_frame = size / in_file if in_file > 0 else 0
            if size + per_frame * n >= self.info["data_files_size_in_mb"]:
                self._data_chunk, self._data_file = update_chunk_file_indices(
                    self._data_chunk, self._data_file, self.info["chunks_size"]
                )
                self._writer.close()
                self._writer = None
                self._file_start_frame = self._frames
        path = self.root / self.info["data_path"].format(
            chunk_index=self._data_chunk, file_index=self._data_file
        )
        table = self._table(buffer)
        if self._writer is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(
                path, schema=table.schema, compression="snappy", use_dictionary=True
            )
        self._writer.write_table(table)
        metadata = {
            "data/chunk_index": self._data_chunk,
            "data/file_index": self._data_file,
            "dataset_from_index": self._frames,
            "dataset_to_index": self._frames + n,
        }
        self._frames += n
        return metadata

    def _save_metadata(
        self,
        episode_index: int,
        task: str,
        n: int,
        metadata: Mapping[str, int],
        episode_stats: Mapping[str, Mapping[str, np.ndarray]],
        extra: Mapping[str, Any],
    ) -> None:
        from tasks.dataset.lerobot_v3 import (
            DEFAULT_EPISODES_PATH,
            get_file_size_in_mb,
            update_chunk_file_indices,
        )

        row: dict[str, Any] = {"episode_index": episode_index, "tasks": [task], "length": n}
        row.update(metadata)
        row.update(  # flatten_dict({"stats": episode_stats})
            {f"stats/{k}/{name}": v for k, stats in episode_stats.items() for name, v in stats.items()}
        )
        latest = self._latest_meta
        if latest is None:
            chunk, file = 0, 0
            row["dataset_from_index"] = 0
            row["dataset_to_index"] = n
        else:
            chunk = latest["meta/episodes/chunk_index"]
            file = latest["meta/episodes/file_index"]
            path = (
                self.root / DEFAULT_EPISODES_PATH.format(chunk_index=chunk, file_index=file)
                if self._meta_writer is None
                else Path(self._meta_writer.where)
            )
            if path.exists():  # lerobot's rule (it divides by the latest episode's index, as here)
                size = get_file_size_in_mb(path)
                per_frame = size / latest["episode_index"] if latest["episode_index"] > 0 else 0.0
                if size + per_frame * n >= self.info["data_files_size_in_mb"]:
                    self._flush_metadata()
                    chunk, file = update_chunk_file_indices(chunk, file, self.info["chunks_size"])
                    self._close_metadata()
            row["dataset_from_index"] = latest["dataset_to_index"]
            row["dataset_to_index"] = latest["dataset_to_index"] + n
        row["meta/episodes/chunk_index"] = chunk
        row["meta/episodes/file_index"] = file
        row.update(extra)  # where attach_reference_videos used to append them
        self._meta_buffer.append(row)
        self._latest_meta = row
        if len(self._meta_buffer) >= METADATA_BUFFER_SIZE:
            self._flush_metadata()

    def _flush_metadata(self) -> None:
        from tasks.dataset.lerobot_v3 import DEFAULT_EPISODES_PATH

        if not self._meta_buffer:
            return
        table = _rows_table(self._meta_buffer)
        if self._meta_writer is None:
            first = self._meta_buffer[0]
            path = self.root / DEFAULT_EPISODES_PATH.format(
                chunk_index=first["meta/episodes/chunk_index"], file_index=first["meta/episodes/file_index"]
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            self._meta_writer = pq.ParquetWriter(
                path, schema=table.schema, compression="snappy", use_dictionary=True
            )
        self._meta_writer.write_table(table)
        self._meta_buffer.clear()

    def _close_metadata(self) -> None:
        self._flush_metadata()
        if self._meta_writer is not None:
            self._meta_writer.close()
            self._meta_writer = None

    def finalize(self) -> None:
        """Close the Parquet files and write ``meta/episodes``, ``meta/tasks.parquet``, ``info.json`` and
        ``stats.json`` (with sorted keys: no :func:`tasks.dataset.writer.canonical_stats` needed)."""
        from tasks.dataset.lerobot_v3 import STATS_PATH, serialize_dict, write_info, write_tasks

        self._close_data()
        self._compute_stats()
        # meta/episodes row by row as lerobot's save_episode would have buffered and flushed them
        for i, ((episode_index, task, n, metadata), stats) in enumerate(
            zip(self._episodes, self._episode_stats, strict=True)
        ):
            self._save_metadata(
                episode_index, task, n, metadata, stats, {k: v[i] for k, v in self._extra.items()}
            )
        self._episodes.clear()
        self._episode_stats.clear()
        self._close_metadata()
        if self.tasks is not None:
            write_tasks(self.tasks, self.root)
        write_info(self.info, self.root)
        total = self._fold.result()
        if total is not None:  # lerobot's write_stats, then canonical_stats' sorted keys
            text = json.dumps(serialize_dict(total), indent=4, sort_keys=True)
            (self.root / STATS_PATH).write_text(text)

    def _close_data(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def close(self) -> None:
        """Close the open Parquet writers after a failure (nothing more is written); idempotent."""
        self._close_data()
        self._meta_buffer.clear()
        if self._meta_writer is not None:
            self._meta_writer.close()
            self._meta_writer = None
