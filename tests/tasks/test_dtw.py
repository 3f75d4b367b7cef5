"""Banded DTW engine (tasks/propagate/dtw.py): exactness against a brute-force DP on the same band and
against dtaidistance, path invariants (hypothesis), band construction, batching and input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.propagate.dtw import (
    DTWResult,
    band_half_width,
    band_limits,
    dtw_many,
    dtw_path,
    working_set_bytes,
)


def brute_force(x0: np.ndarray, xk: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, np.ndarray]:
    """Textbook full-matrix DTW restricted to the cells [lo[i], hi[i]]; ties diagonal, up, left."""
    t0, tk = len(x0), len(xk)
    cost = ((x0[:, None, :] - xk[None, :, :]) ** 2).sum(-1)
    acc = np.full((t0 + 1, tk + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(t0):
        for j in range(lo[i], hi[i] + 1):
            acc[i + 1, j + 1] = cost[i, j] + min(acc[i, j], acc[i, j + 1], acc[i + 1, j])
    i, j = t0, tk
    path = [(i - 1, j - 1)]
    while (i, j) != (1, 1):
        k = int(np.argmin([acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1]]))
        i, j = [(i - 1, j - 1), (i - 1, j), (i, j - 1)][k]
        path.append((i - 1, j - 1))
    return math.sqrt(acc[t0, tk]), np.array(path[::-1])


def assert_valid_path(res: DTWResult, t0: int, tk: int) -> None:
    p = res.path
    assert p.ndim == 2 and p.shape[1] == 2 and np.issubdtype(p.dtype, np.integer)
    assert tuple(p[0]) == (0, 0) and tuple(p[-1]) == (t0 - 1, tk - 1)
    steps = {tuple(s) for s in np.diff(p, axis=0)}
    assert steps <= {(1, 0), (0, 1), (1, 1)}
    lo, hi = band_limits(t0, tk, res.band)
    assert np.all(p[:, 1] >= lo[p[:, 0]]) and np.all(p[:, 1] <= hi[p[:, 0]])


CASES = [
    (30, 40, 3),
    (50, 50, 4),
    (40, 15, 0),  # b = 0, unequal: rows empty or disconnected before widening
    (15, 40, 0),
    (10, 80, 1),  # slope 8.8 > 2b + 1: widened
    (80, 10, 2),
    (2, 2, 0),
    (2, 9, 0),
    (9, 2, 0),
    (131, 150, 12),  # not a multiple of the 4-row strip nor the 64-row block
    (200, 180, 20),
    (67, 70, 70),  # band wider than the matrix: full DTW
]


@pytest.mark.parametrize(("t0", "tk", "b"), CASES)
def test_matches_brute_force_on_same_band(t0: int, tk: int, b: int) -> None:
    rng = np.random.default_rng(t0 * 1000 + tk + b)
    x0 = rng.standard_normal((t0, 5))
    xk = rng.standard_normal((tk, 5))
    res = dtw_path(x0, xk, band=b)
    lo, hi = band_limits(t0, tk, b)
    cost, path = brute_force(x0, xk, lo, hi)
    assert res.band == b
    assert res.cost == pytest.approx(cost, rel=1e-12)
    np.testing.assert_array_equal(res.path, path)
    assert_valid_path(res, t0, tk)


@pytest.mark.parametrize(
    ("t", "dim", "rho"), [(60, 1, 0.08), (120, 7, 0.05), (300, 12, 0.1), (257, 60, 0.08)]
)
def test_matches_dtaidistance_on_equal_lengths(t: int, dim: int, rho: float) -> None:
    from dtaidistance import dtw

    rng = np.random.default_rng(t + dim)
    x0 = np.cumsum(rng.standard_normal((t, dim)), axis=0)
    xk = np.cumsum(rng.standard_normal((t, dim)), axis=0)
    res = dtw_path(x0, xk, rho=rho)
    assert res.band == math.floor(rho * t)
    # dtaidistance's C code wants 1-D arrays for one feature and use_ndim for several.
    a, b = (x0[:, 0], xk[:, 0]) if dim == 1 else (x0, xk)
    path, cost = dtw.warping_path(
        a, b, window=res.band + 1, use_c=True, use_ndim=dim > 1, include_distance=True
    )
    assert res.cost == pytest.approx(cost, rel=1e-6)
    np.testing.assert_array_equal(res.path, np.asarray(path))


@settings(max_examples=80, deadline=None)
@given(
    t0=st.integers(2, 40),
    tk=st.integers(2, 40),
    dim=st.integers(1, 4),
    b=st.integers(0, 12),
    data=st.data(),
)
def test_property_exact_and_valid_path(t0: int, tk: int, dim: int, b: int, data: st.DataObject) -> None:
    # Small integers make every sum exact, so ties are real ties and must be broken like the brute force.
    ints = st.lists(st.integers(-3, 3), min_size=dim, max_size=dim)
    x0 = np.array(data.draw(st.lists(ints, min_size=t0, max_size=t0)), dtype=float)
    xk = np.array(data.draw(st.lists(ints, min_size=tk, max_size=tk)), dtype=float)
    res = dtw_path(x0, xk, band=b)
    assert_valid_path(res, t0, tk)
    cost, path = brute_force(x0, xk, *band_limits(t0, tk, b))
    assert res.cost == pytest.approx(cost, rel=1e-12, abs=1e-12)
    np.testing.assert_array_equal(res.path, path)


@settings(max_examples=150, deadline=None)
@given(t0=st.integers(1, 300), tk=st.integers(1, 300), b=st.integers(0, 30))
def test_band_is_connected_and_minimally_widened(t0: int, tk: int, b: int) -> None:
    lo, hi = band_limits(t0, tk, b)
    assert lo[0] == 0 and hi[-1] == tk - 1
    assert np.all(lo <= hi)
    assert np.all(np.diff(lo) >= 0) and np.all(np.diff(hi) >= 0)
    assert np.all(lo[1:] <= hi[:-1] + 1)  # each row reachable from the one above
    if t0 > 1:
        i = np.arange(t0)
        centre = i * (tk - 1) / (t0 - 1)
        # lo is exactly the line's band; hi only grows where a row would otherwise be empty or unreachable.
        assert np.array_equal(lo, np.clip(np.ceil(centre - b - 1e-9), 0, tk - 1).astype(int))
        plain = np.clip(np.floor(centre + b + 1e-9), 0, tk - 1).astype(int)
        need = np.maximum(lo, np.append(lo[1:] - 1, tk - 1))
        assert np.array_equal(hi, np.maximum(plain, need))


def test_equal_lengths_band_is_sakoe_chiba() -> None:
    lo, hi = band_limits(100, 100, 8)
    i = np.arange(100)
    np.testing.assert_array_equal(lo, np.maximum(i - 8, 0))
    np.testing.assert_array_equal(hi, np.minimum(i + 8, 99))


def test_band_half_width_rule() -> None:
    assert band_half_width(1000, 1100) == 88  # 0.08 * 1100 = 88.00000000000001
    assert band_half_width(2300, 2000) == 184
    assert band_half_width(100, 50, 0.29) == 29  # 0.29 * 100 = 28.999999999999996 in floating point
    assert band_half_width(10, 12, 0.05) == 0
    assert dtw_path(np.zeros((40, 2)), np.zeros((50, 2))).band == 4


def test_identical_sequences_follow_the_diagonal_at_zero_cost() -> None:
    x = np.random.default_rng(1).standard_normal((90, 6))
    res = dtw_path(x, x)
    assert res.cost == 0.0
    np.testing.assert_array_equal(res.path, np.stack([np.arange(90)] * 2, axis=1))


def test_one_dimensional_and_integer_inputs() -> None:
    res = dtw_path(np.array([0, 1, 2, 3]), np.array([0, 0, 1, 2, 3]), band=1)
    assert res.cost == 0.0
    assert_valid_path(res, 4, 5)


def test_dtw_many_matches_dtw_path_in_order() -> None:
    rng = np.random.default_rng(7)
    seed = rng.standard_normal((150, 8))
    targets = [rng.standard_normal((n, 8)) for n in (120, 150, 190, 90, 160, 140, 175)]
    expected = [dtw_path(seed, t) for t in targets]
    for workers in (1, 2, 3):
        got = dtw_many(seed, (t for t in targets), workers=workers)  # a generator: consumed lazily
        assert [r.band for r in got] == [r.band for r in expected]
        for g, e in zip(got, expected, strict=True):
            assert g.cost == e.cost
            np.testing.assert_array_equal(g.path, e.path)
    assert dtw_many(seed, []) == []


def test_dtw_many_names_the_bad_target() -> None:
    rng = np.random.default_rng(3)
    seed = rng.standard_normal((50, 4))
    bad = rng.standard_normal((60, 4))
    bad[17, 2] = np.inf
    with pytest.raises(ValueError, match=r"target 2: non-finite value inf at frame 17, feature column 2"):
        dtw_many(seed, [seed, seed, bad, seed], workers=2)
    with pytest.raises(ValueError, match=r"target 1 has D=5"):
        dtw_many(seed, [seed, rng.standard_normal((50, 5))], workers=2)
    with pytest.raises(ValueError, match="workers"):
        dtw_many(seed, [seed], workers=0)


def test_working_set_is_banded() -> None:
    # O(T0 * b) rather than O(T0 * Tk): doubling Tk at fixed band adds only O(Tk) bytes.
    small = working_set_bytes(2000, 2300, 50)
    assert small < 2000 * 2300  # far below one byte per full-matrix cell
    assert working_set_bytes(2000, 2300, 100) > small


@pytest.mark.parametrize(
    ("x0", "xk", "kwargs", "match"),
    [
        (
            np.full((5, 2), np.nan),
            np.zeros((5, 2)),
            {},
            r"seed \(x0\): non-finite value nan at frame 0, feature column 0",
        ),
        (np.zeros((5, 2)), np.zeros((5, 3)), {}, r"feature dims differ: seed has D=2, target \(xk\) has D=3"),
        (np.zeros((0, 2)), np.zeros((5, 2)), {}, r"seed \(x0\): needs at least 2 frames, got 0"),
        (np.zeros((5, 2)), np.zeros((1, 2)), {}, r"target \(xk\): needs at least 2 frames, got 1"),
        (np.zeros((5, 0)), np.zeros((5, 0)), {}, "zero feature columns"),
        (np.zeros((5, 2, 1)), np.zeros((5, 2)), {}, r"expected a \(T, D\) feature array"),
        (np.zeros((5, 2)), np.zeros((5, 2)), {"rho": 0.0}, r"rho must be in \(0, 1\]"),
        (np.zeros((5, 2)), np.zeros((5, 2)), {"rho": 1.5}, r"rho must be in \(0, 1\]"),
        (np.zeros((5, 2)), np.zeros((5, 2)), {"rho": float("nan")}, r"rho must be in \(0, 1\]"),
        (np.zeros((5, 2)), np.zeros((5, 2)), {"band": -1}, "non-negative int"),
    ],
)
def test_errors(x0: np.ndarray, xk: np.ndarray, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dtw_path(x0, xk, **kwargs)


def test_overflowing_norms_are_reported() -> None:
    x = np.zeros((5, 2))
    x[3, 1] = 1e200  # finite, but its square is not
    with pytest.raises(ValueError, match=r"seed \(x0\): squared norm of frame 3 overflows float64"):
        dtw_path(x, np.zeros((5, 2)))


def test_non_numeric_input_is_a_type_error() -> None:
    with pytest.raises(TypeError, match="real numeric"):
        dtw_path(np.array([["a", "b"], ["c", "d"]]), np.zeros((2, 2)))


def test_inputs_are_not_modified() -> None:
    rng = np.random.default_rng(5)
    x0 = rng.standard_normal((70, 3)).astype(np.float32)
    xk = np.asfortranarray(rng.standard_normal((80, 3)))
    a, b = x0.copy(), xk.copy()
    res = dtw_path(x0, xk)
    np.testing.assert_array_equal(x0, a)
    np.testing.assert_array_equal(xk, b)
    assert res.cost == pytest.approx(brute_force(a.astype(float), b, *band_limits(70, 80, res.band))[0])
