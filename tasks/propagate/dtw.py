"""Banded DTW with cost and warping path, for label transfer from a seed episode (paper §B).

The paper aligns the seed episode's features ``X0 (T0, D)`` with each target's ``Xk (Tk, D)`` under a
Sakoe–Chiba band of half-width ``b = floor(rho * max(T0, Tk))``. Episodes differ in length, so the band
here follows the straight line from ``(0, 0)`` to ``(T0 - 1, Tk - 1)`` (see :func:`band_limits`); for equal
lengths that is exactly dtaidistance's ``window = b + 1`` and tslearn's ``sakoe_chiba_radius = b``.

    res = dtw_path(x0, xk)               # DTWResult(cost, path (L, 2) int64, band)
    results = dtw_many(x0, targets)      # one seed against many targets, on every core

Conventions (those of dtaidistance and tslearn): the local cost is the squared Euclidean distance, the
returned cost is ``sqrt`` of its sum along the path, and ties are broken diagonal first, then
``(i - 1, j)``, then ``(i, j - 1)``.

How it is fast and small: only the band is stored, row ``i`` holding columns ``[lo_i, hi_i]``; the DP keeps
three rows of accumulated cost and one byte of back-pointer per band cell, so memory is ``O(T0 * b + Tk)``
(:func:`working_set_bytes`).
In-band local costs come from BLAS (``|x|^2 + |y|^2 - 2 x.y``, one GEMM per block of rows covering that
block's column span) and the DP and backtracking run in numba with the GIL released, so
:func:`dtw_many` runs one target per thread. The norm trick loses precision to cancellation when two
frames are close (absolute error ~1e-16 * |x|^2); it only steers the DP, and the returned cost is
recomputed along the chosen path from direct differences.
"""

from __future__ import annotations

import math
import numbers
import os
import threading
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import scipy.linalg.cython_blas  # noqa: F401  (numba's np.dot calls this BLAS; load it before threadpoolctl looks)
from numba import njit
from threadpoolctl import ThreadpoolController

DEFAULT_RHO = 0.08
MIN_FRAMES = 2
"""Shortest sequence accepted: with one frame the band's line has no direction and no segment can map."""
BLOCK_ROWS = 64  # a multiple of _STRIP
"""Rows per GEMM block: larger blocks cost more out-of-band columns, smaller ones make BLAS less efficient."""

_DIAG, _UP, _LEFT = 0, 1, 2
_STRIP = 2  # DP rows swept together, see _strip


@dataclass(frozen=True)
class DTWResult:
    """One alignment: ``cost`` = sqrt(sum of squared Euclidean local costs on ``path``).

    ``path`` is ``(L, 2)`` int64, rows ``(i, j)`` from ``(0, 0)`` to ``(T0 - 1, Tk - 1)``, each step one of
    ``(1, 0)``, ``(0, 1)``, ``(1, 1)``; ``band`` is the half-width ``b`` used.
    """

    cost: float
    path: np.ndarray
    band: int


# --------------------------------------------------------------------------------------------- band


def band_half_width(t0: int, tk: int, rho: float = DEFAULT_RHO) -> int:
    """``b = floor(rho * max(T0, Tk))`` (paper §B), with ``rho`` in (0, 1]."""
    _check_rho(rho)
    # The small epsilon keeps e.g. 0.08 * 1100 = 88.00000000000001 or 87.9999... from flipping the floor.
    return math.floor(rho * max(t0, tk) + 1e-9)


def band_limits(t0: int, tk: int, band: int) -> tuple[np.ndarray, np.ndarray]:
    """Columns ``[lo[i], hi[i]]`` (inclusive, int64) that row ``i`` of the band allows.

    Row ``i`` allows ``j`` with ``|j - i * (Tk - 1) / (T0 - 1)| <= band``, clipped to ``[0, Tk - 1]``; this is
    computed in exact integer arithmetic (``|j (T0 - 1) - i (Tk - 1)| <= band (T0 - 1)``).

    Connectivity: a monotone path exists only if every row is non-empty and row ``i + 1`` starts at most one
    column right of where row ``i`` ends. When the slope exceeds about ``2 * band + 1`` (very different
    lengths and a narrow band), or ``band = 0`` with unequal lengths, that fails; the band is then widened
    on the right only, by the fewest cells that restore it: ``hi[i] = max(hi[i], lo[i], lo[i + 1] - 1)``.
    Both ``lo`` and the widened ``hi`` are non-decreasing, ``lo[0] = 0`` and ``hi[-1] = Tk - 1``.
    """
    if t0 < 1 or tk < 1:
        raise ValueError(f"band_limits needs positive lengths, got T0={t0}, Tk={tk}")
    if band < 0:
        raise ValueError(f"band half-width must be >= 0, got {band}")
    if t0 == 1:
        return np.zeros(1, np.int64), np.full(1, tk - 1, np.int64)
    den = t0 - 1
    num = np.arange(t0, dtype=np.int64) * (tk - 1)
    lo = -((band * den - num) // den)  # ceil((num - band*den) / den)
    hi = (num + band * den) // den
    np.clip(lo, 0, tk - 1, out=lo)
    np.clip(hi, 0, tk - 1, out=hi)
    nxt = np.empty_like(lo)
    nxt[:-1] = lo[1:] - 1
    nxt[-1] = tk - 1
    hi = np.maximum(np.maximum(hi, lo), nxt)
    return lo, hi


def working_set_bytes(t0: int, tk: int, band: int) -> int:
    """Bytes one alignment allocates: one back-pointer byte per band cell, one GEMM block of local costs,
    ``_STRIP + 1`` rows of accumulated cost, norms, row offsets and the path; ``O(T0 * b + Tk)``."""
    lo, hi = band_limits(t0, tk, band)
    cells = int((hi - lo + 1).sum())
    starts = np.arange(0, t0, BLOCK_ROWS)
    ends = np.minimum(starts + BLOCK_ROWS, t0) - 1
    maxspan = int((hi[ends] + 1 - lo[starts]).max())
    floats = BLOCK_ROWS * maxspan + (_STRIP + 1) * (tk + 1) + t0 + tk + (t0 + 1)
    return cells + 8 * floats + 16 * (t0 + tk - 1)


# ------------------------------------------------------------------------------------------ kernels


@njit(cache=True, nogil=True)
def _first_nonfinite(x: np.ndarray) -> tuple[int, int]:  # pragma: no cover - compiled
    for i in range(x.shape[0]):
        for d in range(x.shape[1]):
            if not np.isfinite(x[i, d]):
                return i, d
    return -1, -1


# Reassociation lets these reductions vectorise (a serial add chain is 4x slower); NaN and inf still
# propagate, which the finiteness check relies on.
_REDUCE = {"reassoc", "contract"}


@njit(cache=True, nogil=True, fastmath=_REDUCE)
def _sq_norms(x: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        s = 0.0
        for d in range(x.shape[1]):
            s += x[i, d] * x[i, d]
        out[i] = s
    return out


# Numba wraps negative indices unless it can prove an index >= 0; the DP loops therefore index views that
# start at the first cell of a run with a counter from range(n), which keeps the inner loops tight.


@njit(cache=True, nogil=True, inline="always")
def _cell(
    prev: np.ndarray, cur: np.ndarray, t: int, left: float, cost: float
) -> tuple[float, int]:  # pragma: no cover
    """One DP cell: predecessors (i-1, j-1) = prev[t], (i-1, j) = prev[t+1], (i, j-1) = left; ties in that order."""
    d = prev[t]
    u = prev[t + 1]
    du = min(d, u)
    k = _UP if u < d else _DIAG
    k = _LEFT if left < du else k
    v = min(du, left) + cost  # the value does not depend on the tie order, only the back-pointer does
    cur[t] = v
    return v, k


@njit(cache=True, nogil=True, inline="always")
def _run(
    prev: np.ndarray, cur: np.ndarray, cost: np.ndarray, dirs: np.ndarray, start: int, stop: int, left: float
) -> float:  # pragma: no cover - compiled
    """Cells ``start .. stop - 1`` of one row, left to right; returns the last accumulated cost."""
    if stop > start:
        p = prev[start:]
        c = cur[start:]
        g = cost[start:]
        d = dirs[start:]
        for t in range(stop - start):
            left, d[t] = _cell(p, c, t, left, g[t])
    return left


@njit(cache=True, nogil=True, fastmath=_REDUCE)
def _path_cost(x0: np.ndarray, xk: np.ndarray, path: np.ndarray) -> float:  # pragma: no cover - compiled
    """sqrt(sum of squared Euclidean distances along ``path``), from direct differences."""
    total = 0.0
    for n in range(path.shape[0]):
        i = path[n, 0]
        j = path[n, 1]
        s = 0.0
        for d in range(x0.shape[1]):
            e = x0[i, d] - xk[j, d]
            s += e * e
        total += s
    return math.sqrt(total)


@njit(cache=True, nogil=True)
def _banded_dtw(
    x0: np.ndarray,
    xk: np.ndarray,
    n0: np.ndarray,
    nk: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    block_rows: int,
) -> tuple[float, np.ndarray]:  # pragma: no cover - compiled
    """Accumulated-cost DP over the band [lo, hi] and backtracking; returns (cost, path).

    ``n0``, ``nk`` are the rows' squared norms; ``block_rows`` must be a multiple of ``_STRIP``.
    """
    t0 = x0.shape[0]
    tk = xk.shape[0]
    inf = np.inf

    offs = np.empty(t0 + 1, np.int64)  # row i's back-pointers are dirs[offs[i] : offs[i + 1]]
    offs[0] = 0
    maxspan = 1
    for i in range(t0):
        offs[i + 1] = offs[i] + hi[i] - lo[i] + 1
        if i % block_rows == 0:
            maxspan = max(maxspan, hi[min(i + block_rows, t0) - 1] + 1 - lo[i])
    dirs = np.empty(offs[t0], np.uint8)
    gbuf = np.empty(block_rows * maxspan)

    # Accumulated cost of row i in acc[i % nslot], at index j + 1 (index 0 is column -1, always inf);
    # acc[nslot - 1] starts as row -1, holding only the virtual cell (-1, -1) = 0 that starts the path.
    # Outside its row's [lo, hi] a slot holds inf: the range of its previous row is reset before reuse.
    nslot = _STRIP + 1
    acc = np.full((nslot, tk + 1), inf)
    acc[nslot - 1, 0] = 0.0

    for i0 in range(0, t0, block_rows):
        i1 = min(i0 + block_rows, t0)
        c0 = lo[i0]
        c1 = hi[i1 - 1] + 1
        g = gbuf[: (i1 - i0) * (c1 - c0)].reshape((i1 - i0, c1 - c0))
        np.dot(x0[i0:i1], xk[c0:c1].T, g)
        # Local costs in place (vectorised): |x|^2 + |y|^2 - 2 x.y, clamped at 0 against cancellation.
        for i in range(i0, i1):
            w = hi[i] - lo[i] + 1
            gv = g[i - i0, lo[i] - c0 :]
            nv = nk[lo[i] :]
            ni = n0[i]
            for t in range(w):
                c = ni + nv[t] - 2.0 * gv[t]
                gv[t] = c if c > 0.0 else 0.0

        for i in range(i0, i1, _STRIP):
            for r in range(min(_STRIP, i1 - i)):
                old = i + r - nslot
                if old >= 0:
                    acc[(i + r) % nslot, lo[old] + 1 : hi[old] + 2] = inf
            if i + _STRIP <= i1:
                _strip(acc, g, dirs, offs, lo, hi, i, i0, c0)
            else:
                for row in range(i, i1):
                    la = lo[row]
                    _run(
                        acc[(row - 1) % nslot, la:],
                        acc[row % nslot, la + 1 :],
                        g[row - i0, la - c0 :],
                        dirs[offs[row] :],
                        0,
                        hi[row] - la + 1,
                        inf,
                    )
            if i == 0:
                acc[nslot - 1, 0] = inf

    path = np.empty((t0 + tk - 1, 2), np.int64)
    n = 0
    i = t0 - 1
    j = tk - 1
    while True:
        path[n, 0] = i
        path[n, 1] = j
        n += 1
        if i == 0 and j == 0:
            break
        k = dirs[offs[i] + j - lo[i]]
        if k == _DIAG:
            i -= 1
            j -= 1
        elif k == _UP:
            i -= 1
        else:
            j -= 1
    path = path[:n][::-1].copy()
    return _path_cost(x0, xk, path), path


@njit(cache=True, nogil=True)
def _strip(
    acc: np.ndarray,
    g: np.ndarray,
    dirs: np.ndarray,
    offs: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    i: int,
    i0: int,
    c0: int,
) -> None:  # pragma: no cover - compiled
    """Rows i and i + 1 of the DP, swept together.

    Each cell needs its left neighbour, so one row is a serial chain of min-and-add. Row i + 1 lags one
    column behind row i, which makes the two chains independent so the CPU overlaps them (measured: 1.9x
    on the inner loop, 1.3x to 1.4x on the whole DP; four rows gained nothing more and compiled 1.5x
    slower). Over the columns where
    both rows are inside the band they run interleaved; before and after, each row runs alone, row i
    first, which respects every dependency (row i + 1 at column j needs row i only up to column j).
    """
    nslot = acc.shape[0]
    inf = np.inf
    la, lb = lo[i], lo[i + 1]
    ha, hb = hi[i], hi[i + 1]
    pa = acc[(i - 1) % nslot, la:]
    ca = acc[i % nslot, la + 1 :]
    pb = acc[i % nslot, lb:]
    cb = acc[(i + 1) % nslot, lb + 1 :]
    ga = g[i - i0, la - c0 :]
    gb = g[i + 1 - i0, lb - c0 :]
    da = dirs[offs[i] :]
    db = dirs[offs[i + 1] :]
    s0 = max(la, lb + 1)  # first step (column of row i) with both rows in the band
    s1 = min(ha, hb + 1) + 1  # one past the last
    if s1 <= s0:
        _run(pa, ca, ga, da, 0, ha - la + 1, inf)
        _run(pb, cb, gb, db, 0, hb - lb + 1, inf)
        return
    ma, mb = s0 - la, s0 - 1 - lb  # cells before the common steps
    va = _run(pa, ca, ga, da, 0, ma, inf)
    vb = _run(pb, cb, gb, db, 0, mb, inf)
    n = s1 - s0
    pa, ca, ga, da = pa[ma:], ca[ma:], ga[ma:], da[ma:]
    pb, cb, gb, db = pb[mb:], cb[mb:], gb[mb:], db[mb:]
    for q in range(n):
        va, da[q] = _cell(pa, ca, q, va, ga[q])
        vb, db[q] = _cell(pb, cb, q, vb, gb[q])
    _run(pa, ca, ga, da, n, ha - la + 1 - ma, va)
    _run(pb, cb, gb, db, n, hb - lb + 1 - mb, vb)


# ----------------------------------------------------------------------------------- BLAS threading

_blas_lock = threading.Lock()
_blas_users = 0
_blas_limiter: object | None = None
_blas_controller: ThreadpoolController | None = None


@contextmanager
def _single_threaded_blas() -> Iterator[None]:
    """Hold BLAS at one thread while any DTW runs.

    The per-block GEMMs are small; OpenBLAS's own threads make them many times slower (measured: 8 ms
    instead of 0.7 ms for 1000x1100 on 2 cores) and fight :func:`dtw_many`'s worker threads. A reference
    count keeps concurrent callers from restoring the setting while another still computes. The limit is
    process-wide while held (OpenBLAS has no per-thread setting), so other BLAS work in the same process
    runs single-threaded meanwhile.
    """
    global _blas_users, _blas_limiter, _blas_controller
    with _blas_lock:
        if _blas_users == 0:
            if _blas_controller is None:
                _blas_controller = ThreadpoolController()
            _blas_limiter = _blas_controller.limit(limits=1, user_api="blas")
        _blas_users += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users -= 1
            if _blas_users == 0 and _blas_limiter is not None:
                _blas_limiter.restore_original_limits()  # type: ignore[attr-defined]
                _blas_limiter = None


# ---------------------------------------------------------------------------------------- public API


def _check_rho(rho: float) -> None:
    if isinstance(rho, bool) or not isinstance(rho, numbers.Real) or not 0.0 < rho <= 1.0:
        raise ValueError(f"rho must be in (0, 1] (the paper uses 0.05 to 0.10), got {rho!r}")


def _as_sequence(x: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Validated float64 C-contiguous ``(T, D)`` copy-if-needed of ``x`` and its rows' squared norms."""
    arr = np.asarray(x)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a (T, D) feature array, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise TypeError(f"{name}: expected real numeric features, got dtype {arr.dtype}")
    if arr.shape[0] < MIN_FRAMES:
        raise ValueError(
            f"{name}: needs at least {MIN_FRAMES} frames, got {arr.shape[0]} (shape {arr.shape})"
        )
    if arr.shape[1] == 0:
        raise ValueError(f"{name}: has zero feature columns (shape {arr.shape})")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    norms = _sq_norms(arr)
    if not np.isfinite(norms).all():  # a NaN or inf anywhere reaches its row's norm: scan only then
        i, d = _first_nonfinite(arr)
        if i >= 0:
            raise ValueError(f"{name}: non-finite value {arr[i, d]} at frame {i}, feature column {d}")
        i = int(np.argmax(~np.isfinite(norms)))
        raise ValueError(
            f"{name}: squared norm of frame {i} overflows float64 (max |value| {np.abs(arr[i]).max():.3g}); "
            "z-score or rescale the features"
        )
    return arr, norms


def _resolve_band(t0: int, tk: int, rho: float, band: int | None) -> int:
    if band is None:
        return band_half_width(t0, tk, rho)
    if isinstance(band, bool) or not isinstance(band, int | np.integer) or band < 0:
        raise ValueError(f"band must be a non-negative int (half-width in frames), got {band!r}")
    return int(band)


def _align(
    seed: tuple[np.ndarray, np.ndarray],
    target: tuple[np.ndarray, np.ndarray],
    rho: float,
    band: int | None,
    name: str,
) -> DTWResult:
    """Align validated ``(array, squared norms)`` pairs; ``name`` labels the target in errors."""
    (x0, n0), (xk, nk) = seed, target
    if x0.shape[1] != xk.shape[1]:
        raise ValueError(
            f"feature dims differ: seed has D={x0.shape[1]}, {name} has D={xk.shape[1]} (shape {xk.shape})"
        )
    b = _resolve_band(x0.shape[0], xk.shape[0], rho, band)
    lo, hi = band_limits(x0.shape[0], xk.shape[0], b)
    cost, path = _banded_dtw(x0, xk, n0, nk, lo, hi, BLOCK_ROWS)
    return DTWResult(cost=float(cost), path=path, band=b)


def dtw_path(x0: np.ndarray, xk: np.ndarray, rho: float = DEFAULT_RHO, band: int | None = None) -> DTWResult:
    """Exact banded DTW of ``x0 (T0, D)`` against ``xk (Tk, D)``; a 1-D input is read as ``D = 1``.

    ``band`` overrides the half-width ``floor(rho * max(T0, Tk))``. Raises ``ValueError`` for NaN/inf
    (naming sequence, frame and column), differing ``D``, fewer than 2 frames, or ``rho`` outside (0, 1].
    """
    if band is None:
        _check_rho(rho)
    a = _as_sequence(x0, "seed (x0)")
    b = _as_sequence(xk, "target (xk)")
    with _single_threaded_blas():
        return _align(a, b, rho, band, "target (xk)")


def dtw_many(
    seed: np.ndarray,
    targets: Iterable[np.ndarray],
    rho: float = DEFAULT_RHO,
    workers: int | None = None,
    band: int | None = None,
) -> list[DTWResult]:
    """Align one seed with every target, results in target order, ``workers`` threads (default: all cores).

    Targets are consumed lazily with at most ``2 * workers`` in flight, so a generator that reads episodes
    from disk is never fully in memory. An error names the target by its position in ``targets``.
    """
    if band is None:
        _check_rho(rho)
    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    if n_workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    x0 = _as_sequence(seed, "seed")

    def one(k: int, xk: np.ndarray) -> DTWResult:
        name = f"target {k}"
        return _align(x0, _as_sequence(xk, name), rho, band, name)

    results: list[DTWResult] = []
    with _single_threaded_blas():
        if n_workers == 1:
            return [one(k, xk) for k, xk in enumerate(targets)]
        window: deque[Future[DTWResult]] = deque()
        with ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="dtw") as pool:
            for k, xk in enumerate(targets):
                window.append(pool.submit(one, k, xk))
                if len(window) >= 2 * n_workers:
                    results.append(window.popleft().result())
            while window:
                results.append(window.popleft().result())
    return results
