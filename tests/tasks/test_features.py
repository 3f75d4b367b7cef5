"""Eq. 3 features (tasks/propagate/features.py): shapes per group, hand-computed values, angle accuracy,
streaming z-scoring (constant columns, equality with full-batch statistics) and input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.propagate.features import (
    ABLATION_VARIANTS,
    FEATURE_GROUPS,
    FeatureStats,
    angle_between,
    backward_diff,
    episode_features,
    feature_names,
)


def _episode(
    t: int = 40, da: int = 3, dq: int = 4, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (
        rng.standard_normal((t, da)),
        np.cumsum(rng.standard_normal((t, dq)), 0),
        rng.standard_normal((t, dq)),
    )


@pytest.mark.parametrize("variant", list(ABLATION_VARIANTS))
@pytest.mark.parametrize("with_velocity", [False, True])
def test_shapes_per_ablation_variant(variant: str, with_velocity: bool) -> None:
    a, q, v = _episode(t=40, da=3, dq=4)
    groups = ABLATION_VARIANTS[variant]
    phi = episode_features(a, q, v if with_velocity else None, groups=groups)
    expected = {"action": 6, "kinematics": 6 + 8, "norms": 6 + 8 + 5, "angles": 6 + 8 + 5 + 2}[variant]
    assert phi.shape == (40, expected)
    assert phi.dtype == np.float64 and phi.flags.c_contiguous
    assert len(feature_names(3, 4, groups)) == expected


def test_groups_are_a_set_in_eq3_order() -> None:
    a, q, _ = _episode()
    full = episode_features(a, q)
    names = feature_names(3, 4)
    picked = episode_features(a, q, groups=("angles", "action"))  # order given does not matter
    keep = [i for i, n in enumerate(names) if n.startswith(("a[", "da[", "angle"))]
    np.testing.assert_array_equal(picked, full[:, keep])
    assert feature_names(3, 4, ("angles", "action")) == tuple(names[i] for i in keep)
    assert ABLATION_VARIANTS["angles"] == FEATURE_GROUPS


def test_hand_computed_tiny_episode() -> None:
    a = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    q = np.array([[0.0], [1.0], [3.0]])  # no velocity column: v = Δq = [0, 1, 2], Δv = [0, 1, 1]
    phi = episode_features(a, q)
    names = feature_names(2, 1)
    col = {n: phi[:, i] for i, n in enumerate(names)}
    np.testing.assert_array_equal(phi[:, :4], [[1, 0, 0, 0], [1, 1, 0, 1], [0, 1, -1, 0]])  # a, Δa
    np.testing.assert_array_equal(col["v[0]"], [0, 1, 2])
    np.testing.assert_array_equal(col["dv[0]"], [0, 1, 1])
    np.testing.assert_allclose(col["|a|"], [1, math.sqrt(2), 1])
    np.testing.assert_allclose(col["|v|"], [0, 1, 2])
    np.testing.assert_allclose(col["|da|"], [0, 1, 1])
    np.testing.assert_allclose(col["|dq|"], [0, 1, 2])
    np.testing.assert_allclose(col["|dv|"], [0, 1, 1])
    # ∠(a_t, a_t + Δa_t): t=0 Δa = 0 -> 0; t=1 ∠((1,1),(1,2)) = atan2(1, 3); t=2 ∠((0,1),(-1,1)) = π/4.
    np.testing.assert_allclose(col["angle(a,a+da)"], [0, math.atan2(1, 3), math.pi / 4], atol=1e-15)
    # 1-D v never turns: v + Δv has the sign of v, or v = 0 at t = 0.
    np.testing.assert_allclose(col["angle(v,v+dv)"], [0, 0, 0], atol=1e-15)


def test_measured_velocity_is_used_and_can_reverse() -> None:
    a = np.ones((3, 1))
    q = np.zeros((3, 2))
    v = np.array([[3.0, 0.0], [1.0, 0.0], [1.0, 1.0]])  # t=1: v + Δv = (-1, 0), opposite of v -> π
    phi = episode_features(a, q, v)
    col = dict(zip(feature_names(1, 2), phi.T, strict=True))
    np.testing.assert_array_equal(col["v[0]"], v[:, 0])
    np.testing.assert_array_equal(col["dv[0]"], [0, -2, 0])
    np.testing.assert_allclose(col["|dq|"], 0.0)
    np.testing.assert_allclose(col["angle(v,v+dv)"], [0, math.pi, math.atan2(1, 3)], atol=1e-15)


def test_backward_diff_and_angle_helpers() -> None:
    x = np.array([[1.0, 2.0], [4.0, 0.0], [4.0, 5.0]])
    np.testing.assert_array_equal(backward_diff(x), [[0, 0], [3, -2], [0, 5]])
    u = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [2.0, 0.0], [1.0, 0.0]])
    w = np.array([[0.0, 3.0], [-1.0, 0.0], [1.0, 1.0], [1.0, 1e-9], [0.0, 0.0]])
    got = angle_between(u, w)
    np.testing.assert_allclose(got[:3], [math.pi / 2, math.pi, 0.0])
    assert got[3] == pytest.approx(1e-9, rel=1e-6)  # arccos of the cosine would give 0 here
    assert got[4] == 0.0


def test_zscore_constant_columns_are_centred_and_unscaled() -> None:
    rng = np.random.default_rng(2)
    eps = []
    for n in (30, 45, 12):
        x = rng.standard_normal((n, 4)) * [1.0, 5.0, 1.0, 1.0] + [0.0, 3.0, 0.0, 0.0]
        x[:, 2] = 0.1  # constant everywhere (sums of 0.1 are not exact: std comes out ~1e-17, not 0)
        x[:, 3] = 0.0
        eps.append(x)
    stats = FeatureStats.fit(iter(eps), names=["a", "b", "c", "d"])
    assert stats.count == 87 and stats.dim == 4
    np.testing.assert_array_equal(stats.constant, [False, False, True, True])
    np.testing.assert_array_equal(stats.scale[2:], [1.0, 1.0])
    z = np.concatenate([stats.apply(x) for x in eps])
    np.testing.assert_allclose(z[:, :2].mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(z[:, :2].std(0), 1.0, rtol=1e-12)
    np.testing.assert_allclose(z[:, 2:], 0.0, atol=1e-15)
    # Unseen data: a constant column is only shifted, never divided by a near-zero std.
    np.testing.assert_allclose(stats.apply(np.array([[0.0, 3.0, 1.1, 2.0]]))[0, 2:], [1.0, 2.0])
    # Deterministic: fitting the same data again gives identical numbers.
    again = FeatureStats.fit(eps, names=["a", "b", "c", "d"])
    np.testing.assert_array_equal(again.mean, stats.mean)
    np.testing.assert_array_equal(again.scale, stats.scale)


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 50), min_size=1, max_size=8),
    dim=st.integers(1, 5),
    offset=st.floats(-1e4, 1e4),
    seed=st.integers(0, 2**32 - 1),
)
def test_streaming_stats_equal_full_batch(lengths: list[int], dim: int, offset: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    eps = [offset + rng.standard_normal((n, dim)) * rng.uniform(0.1, 10, dim) for n in lengths]
    stats = FeatureStats.fit(x for x in eps)  # a generator: one episode at a time
    full = np.concatenate(eps)
    assert stats.count == full.shape[0]
    np.testing.assert_allclose(stats.mean, full.mean(0), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(stats.std, full.std(0), rtol=1e-8, atol=1e-9)


def test_features_then_stats_on_real_g1_episodes(g1_root) -> None:
    from tasks.dataset.reader import DatasetReader
    from tasks.propagate.dtw import dtw_path

    eps = list(DatasetReader(g1_root).iter_episodes([0, 1, 2]))
    feats = [episode_features(ep.action, ep.state, ep.velocity, episode=ep.index) for ep in eps]
    da, dq = eps[0].action.shape[1], eps[0].state.shape[1]
    names = feature_names(da, dq)
    assert all(f.shape == (len(ep), len(names)) for f, ep in zip(feats, eps, strict=True))
    stats = FeatureStats.fit(feats, names=names)
    z = [stats.apply(f) for f in feats]
    assert all(np.isfinite(x).all() for x in z)
    res = dtw_path(z[0], z[1])
    assert res.path[-1].tolist() == [len(eps[0]) - 1, len(eps[1]) - 1]


def test_errors_name_the_array_column_and_frame() -> None:
    a, q, v = _episode(t=10)
    bad_v = v.copy()
    bad_v[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"episode 7: observation.velocity column 1 is nan at frame 2"):
        episode_features(a, q, bad_v, episode=7)
    bad_a = a.copy()
    bad_a[4, 0] = np.inf
    with pytest.raises(ValueError, match=r"action column 0 is inf at frame 4"):
        episode_features(bad_a, q)
    with pytest.raises(ValueError, match=r"observation.state: has 9 frames, action has 10"):
        episode_features(a, q[:9])
    with pytest.raises(ValueError, match=r"need observation.state"):
        episode_features(a, None)
    assert episode_features(a, None, groups=("action",)).shape == (10, 6)
    assert episode_features(a, None, v, groups=("action", "kinematics", "angles")).shape == (10, 16)
    with pytest.raises(ValueError, match="unknown feature group"):
        episode_features(a, q, groups=("action", "jerk"))
    with pytest.raises(ValueError, match="groups is empty"):
        episode_features(a, q, groups=())
    with pytest.raises(ValueError, match="empty array"):
        episode_features(np.zeros((0, 3)), np.zeros((0, 4)))


def test_stats_errors_name_the_column() -> None:
    x = np.zeros((5, 3))
    x[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"episode 1: features column 1 \(v\[0\]\) is nan at frame 3"):
        FeatureStats.fit([np.ones((4, 3)), x], names=["a", "v[0]", "b"])
    stats = FeatureStats.fit([np.random.default_rng(0).standard_normal((20, 3))], names=["a", "v[0]", "b"])
    with pytest.raises(ValueError, match=r"feature column 1 \(v\[0\]\) is nan at frame 3"):
        stats.apply(x)
    with pytest.raises(ValueError, match=r"expected features of shape \(T, 3\)"):
        stats.apply(np.zeros((5, 4)))
    with pytest.raises(ValueError, match="no feature arrays"):
        FeatureStats.fit([])
    with pytest.raises(ValueError, match="episode 1: features have 2 columns, earlier episodes 3"):
        FeatureStats.fit([np.ones((4, 3)), np.ones((4, 2))])
