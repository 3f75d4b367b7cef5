"""Statistics of the evaluation matrix, checked against values worked out by hand."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from tasks.evaluate.policy_stats import (
    RolloutSet,
    condition_summary,
    mcnemar_exact,
    paired_difference,
    wilson,
)


def test_wilson_by_hand() -> None:
    # 0/10: upper = z^2 / (n + z^2) = 3.84146 / 13.84146; 10/10: lower = n / (n + z^2).
    assert wilson(0, 10) == pytest.approx((0.0, 0.277533), abs=1e-6)
    assert wilson(10, 10) == pytest.approx((0.722467, 1.0), abs=1e-6)
    # 5/10: centre 0.5, half = z / (1 + z^2/n) * sqrt(0.025 + z^2/400) = 1.416014 * 0.186021 = 0.263407.
    assert wilson(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    # 49/50: centre (0.98 + 0.038415) / 1.076829 = 0.945757, half 1.820155 * 0.027860 = 0.050710.
    assert wilson(49, 50) == pytest.approx((0.895047, 0.996466), abs=1e-5)
    assert all(math.isnan(x) for x in wilson(0, 0))
    with pytest.raises(ValueError, match="11 successes out of 10"):
        wilson(11, 10)


def test_mcnemar_exact_by_hand() -> None:
    assert mcnemar_exact(1, 6) == pytest.approx(2 * (1 + 7) / 128)  # 0.125
    assert mcnemar_exact(6, 1) == pytest.approx(0.125)
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert mcnemar_exact(3, 3) == 1.0  # 2 * 42/64 > 1
    assert mcnemar_exact(0, 0) == 1.0


def _rows(task: str, seed: int, cond: str, succ: list[int], lens: list[int], base: int = 0) -> list[dict]:
    return [
        {"task": task, "seed": seed, "condition": cond, "env_seed": base + i, "success": bool(s), "length": n}
        for i, (s, n) in enumerate(zip(succ, lens, strict=True))
    ]


def test_paired_difference_by_hand_pairs_on_environment_seeds() -> None:
    rows = _rows("tc", 0, "original", [1, 1, 0, 1, 1], [200] * 5)
    rows += _rows("tc", 0, "espada", [1, 0, 0, 1, 0], [100] * 5)
    random.Random(0).shuffle(rows)  # pairing must follow env_seed, not row order
    d = paired_difference(RolloutSet.from_rows(rows), "tc", "espada", 0)
    # pairs (1,1) (1,0) (0,0) (1,1) (1,0): differences 0 -1 0 0 -1 -> -0.4; b = 2, c = 0.
    assert d["pairs"] == 5 and d["diff"] == pytest.approx(-0.4)
    assert (d["b"], d["c"]) == (2, 0) and d["p_mcnemar"] == pytest.approx(0.5)
    assert -1.0 <= d["diff_lo"] <= -0.4 <= d["diff_hi"] <= 0.0
    # An environment seed only one condition has is not a pair.
    rows += _rows("tc", 0, "espada", [1], [100], base=99)
    assert paired_difference(RolloutSet.from_rows(rows), "tc", "espada", 0)["pairs"] == 5


def test_condition_summary_by_hand() -> None:
    rows = _rows("tc", 0, "original", [1, 1, 1, 0], [200, 220, 180, 400])  # 3/4, mean 200
    rows += _rows("tc", 0, "espada", [1, 1, 0, 1], [90, 110, 400, 100])  # 3/4, mean 100
    rolls = RolloutSet.from_rows(rows)
    s = condition_summary(rolls, "tc", "espada")
    assert (s["successes"], s["rollouts"]) == (3, 4)
    assert (s["success_rate_lo"], s["success_rate_hi"]) == pytest.approx(wilson(3, 4))
    assert s["mean_length"] == pytest.approx(100.0) and s["mean_length_n"] == 3
    assert s["speedup"] == pytest.approx(2.0) and s["speedup_n"] == 4
    assert s["throughput"] == pytest.approx(0.75 * 2.0)
    assert s["speedup_lo"] <= 2.0 <= s["speedup_hi"]
    base = condition_summary(rolls, "tc", "original")
    assert base["speedup"] == pytest.approx(1.0) and base["throughput"] == pytest.approx(0.75)


def test_bootstrap_is_stratified_by_data_seed() -> None:
    """Seed 0 always takes 100 steps, seed 1 always 300: a bootstrap that keeps each seed's rollouts
    apart always sees both in equal numbers, so the mean length is exactly 200 in every draw."""
    rows = _rows("tc", 0, "espada", [1] * 20, [100] * 20) + _rows("tc", 1, "espada", [1] * 20, [300] * 20)
    s = condition_summary(RolloutSet.from_rows(rows), "tc", "espada")
    assert s["mean_length"] == 200.0 and s["mean_length_lo"] == 200.0 and s["mean_length_hi"] == 200.0


def test_bootstrap_interval_matches_the_normal_approximation() -> None:
    rng = np.random.default_rng(1)
    lens = rng.normal(200, 20, 400).round().astype(int).tolist()
    s = condition_summary(RolloutSet.from_rows(_rows("tc", 0, "c", [1] * 400, lens)), "tc", "c")
    width = s["mean_length_hi"] - s["mean_length_lo"]
    assert width == pytest.approx(2 * 1.96 * np.std(lens) / 20, rel=0.2)
    assert s["mean_length_lo"] < s["mean_length"] < s["mean_length_hi"]


def test_speedup_interval_reflects_pairing() -> None:
    """Rollout i of both conditions is equally hard (length grows with i): paired resampling keeps the
    ratio near 2 in every draw; the interval is far narrower than the lengths' spread."""
    lens = list(range(100, 300, 2))
    rows = _rows("tc", 0, "original", [1] * 100, [2 * n for n in lens]) + _rows("tc", 0, "e", [1] * 100, lens)
    s = condition_summary(RolloutSet.from_rows(rows), "tc", "e")
    assert s["speedup"] == pytest.approx(2.0)
    assert s["speedup_lo"] == pytest.approx(2.0) and s["speedup_hi"] == pytest.approx(2.0)


def test_no_success_gives_zero_throughput_and_no_speedup() -> None:
    rows = _rows("tc", 0, "original", [1, 1], [200, 200]) + _rows("tc", 0, "u", [0, 0], [400, 400])
    s = condition_summary(RolloutSet.from_rows(rows), "tc", "u")
    assert s["success_rate"] == 0.0 and math.isnan(s["mean_length"]) and math.isnan(s["speedup"])
    assert s["throughput"] == 0.0


def test_duplicate_environment_seed_is_rejected() -> None:
    rows = _rows("tc", 0, "original", [1, 1], [200, 200])
    rows[1]["env_seed"] = rows[0]["env_seed"]
    with pytest.raises(ValueError, match="environment seed appears twice"):
        RolloutSet.from_rows(rows)


def test_success_flags_from_csv_text() -> None:
    rows = _rows("tc", 0, "original", [1, 0], [200, 400])
    for r in rows:
        r["success"] = str(r["success"])  # csv.DictReader gives "True" / "False"
    assert condition_summary(RolloutSet.from_rows(rows), "tc", "original")["successes"] == 1
