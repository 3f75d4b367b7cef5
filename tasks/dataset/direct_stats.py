"""Per-episode statistics and their fold into the dataset's, as lerobot 0.4.4 computes them, bit for
bit, for :mod:`tasks.dataset.direct_writer` (which writes them into ``meta/episodes`` and ``meta/stats.json``).

Per-episode statistics (:func:`episode_stats`) are lerobot's ``get_feature_stats(axis=0)``: the mean,
std, minimum and maximum by the same numpy calls on the same arrays; the quantiles, which lerobot
interpolates in a 5,000-bin histogram per dimension, from the one bin that matters (the one holding the
``ceil(q * n)``-th smallest value), with numpy's ``linspace`` arithmetic for its edges, for all
columns of a batch of episodes at once. Where the arithmetic could depend on more than was checked (a
single frame, NaN or infinite values, a sign of zero in a sum), lerobot's own functions compute it.

``tests/tasks/test_direct_writer.py`` checks :func:`episode_stats` against lerobot's
``compute_episode_stats`` and :class:`StatsFold` against its ``aggregate_stats``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

BINS = 5000
"""``RunningQuantileStats``' default ``num_quantile_bins``, which ``get_feature_stats`` uses."""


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
