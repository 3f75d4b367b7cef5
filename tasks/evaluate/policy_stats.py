"""Statistics of the evaluation matrix: intervals for success, length, speed-up and throughput, and
paired differences against ``original`` on the same environment seeds.

    rolls = RolloutSet.from_rows(rows)                 # rows: task, seed, condition, env_seed, success, length
    wilson(48, 50)                                     # (0.865, 0.989): 95 % Wilson score interval
    summary = condition_summary(rolls, "transfer_cube", "espada")          # pooled over data seeds
    pair = paired_difference(rolls, "transfer_cube", "espada", seed=0)     # vs original, one data seed

Definitions (``n`` is always reported with the number it qualifies):

* **success rate**: successes / rollouts over every rollout of every data seed; 95 % Wilson score
  interval ``(p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n)``.
* **mean length**: mean control steps to success over the successful rollouts (``n`` = successes).
* **speed-up**: ``mean length(original) / mean length(condition)``; **throughput**: ``success rate x
  speed-up`` (:mod:`tasks.evaluate.policy_metrics`).
* Their intervals are percentile intervals of a *paired, stratified* bootstrap: within each data seed the
  environment seeds are resampled with replacement, and the same draw is applied to every condition of
  that seed (rollout ``i`` of every condition starts from the same environment seed), so the interval of
  a speed-up reflects the pairing and never mixes data seeds. Draws in which a ratio is undefined (no
  success in the draw) are dropped and counted (``undefined``).
* **paired difference** of success (condition - original, in rate units) on the rollouts whose
  environment seeds both have: mean difference, its bootstrap interval over those seeds, and the exact
  two-sided McNemar p-value from the discordant pairs ``b`` (only original succeeded) and ``c`` (only the
  condition succeeded): ``min(1, 2 P(X <= min(b, c)))``, ``X ~ Binomial(b + c, 1/2)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasks.evaluate.policy_metrics import BASELINE

Z95 = 1.959963984540054
BOOTSTRAP_DRAWS = 2000
BOOTSTRAP_SEED = 20240915


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion; ``(nan, nan)`` for ``n = 0``."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= n:
        raise ValueError(f"{successes} successes out of {n} rollouts: expected 0 <= successes <= n")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_exact(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value for ``b`` and ``c`` discordant pairs (1.0 when there are none)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


@dataclass(frozen=True)
class Interval:
    """A point estimate with a 95 % interval and what it rests on."""

    value: float
    lo: float
    hi: float
    n: int
    """Rollouts (success, throughput, speed-up), successes (length) or pairs (differences)."""
    undefined: int = 0
    """Bootstrap draws in which the quantity was undefined (no success), left out of the interval."""

    def as_dict(self, prefix: str) -> dict[str, Any]:
        return {
            prefix: self.value,
            f"{prefix}_lo": self.lo,
            f"{prefix}_hi": self.hi,
            f"{prefix}_n": self.n,
        }


@dataclass
class Stratum:
    """One (task, data seed, condition): per environment seed, success and length."""

    env_seeds: np.ndarray
    success: np.ndarray
    length: np.ndarray


@dataclass
class RolloutSet:
    """Rollouts indexed by (task, seed, condition), each sorted by environment seed."""

    strata: dict[tuple[str, int, str], Stratum] = field(default_factory=dict)

    @classmethod
    def from_rows(cls, rows: Iterable[Mapping[str, Any]]) -> RolloutSet:
        groups: dict[tuple[str, int, str], list[tuple[int, bool, int]]] = {}
        for r in rows:
            key = (str(r["task"]), int(r["seed"]), str(r["condition"]))
            groups.setdefault(key, []).append((int(r["env_seed"]), _flag(r["success"]), int(r["length"])))
        out = cls()
        for key, items in groups.items():
            items.sort()
            seeds = np.array([i[0] for i in items], dtype=np.int64)
            if np.unique(seeds).size != seeds.size:
                raise ValueError(f"{key}: an environment seed appears twice among its rollouts")
            out.strata[key] = Stratum(
                seeds, np.array([i[1] for i in items], bool), np.array([i[2] for i in items], np.float64)
            )
        return out

    def seeds(self, task: str, condition: str) -> list[int]:
        return sorted(s for (t, s, c) in self.strata if t == task and c == condition)

    def conditions(self, task: str) -> list[str]:
        return list(dict.fromkeys(c for (t, _, c) in self.strata if t == task))

    def tasks(self) -> list[str]:
        return list(dict.fromkeys(t for (t, _, _) in self.strata))


def _flag(v: Any) -> bool:
    if isinstance(v, str):
        if v.strip().lower() in ("true", "1"):
            return True
        if v.strip().lower() in ("false", "0"):
            return False
        raise ValueError(f"success flag {v!r}: expected True/False or 1/0")
    return bool(v)


def _paired(a: Stratum, b: Stratum) -> tuple[np.ndarray, np.ndarray]:
    """Indices into ``a`` and ``b`` of their common environment seeds (in seed order)."""
    _common, ia, ib = np.intersect1d(a.env_seeds, b.env_seeds, assume_unique=True, return_indices=True)
    return ia, ib


def _percentile(draws: np.ndarray, value: float, n: int) -> Interval:
    ok = draws[np.isfinite(draws)]
    undefined = int(draws.size - ok.size)
    if ok.size == 0 or not math.isfinite(value):
        return Interval(value, math.nan, math.nan, n, undefined)
    lo, hi = np.percentile(ok, [2.5, 97.5])
    return Interval(value, float(lo), float(hi), n, undefined)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1), np.nan)


def condition_summary(
    rolls: RolloutSet,
    task: str,
    condition: str,
    baseline: str = BASELINE,
    draws: int = BOOTSTRAP_DRAWS,
    rng_seed: int = BOOTSTRAP_SEED,
) -> dict[str, Any]:
    """Pooled over the data seeds the condition has: success (Wilson), mean length, speed-up and
    throughput (paired stratified bootstrap against ``baseline`` on the seeds both have)."""
    rng = np.random.default_rng(rng_seed)
    seeds = rolls.seeds(task, condition)
    if not seeds:
        raise KeyError(f"no rollouts of {task}/{condition}")
    cs = [rolls.strata[(task, s, condition)] for s in seeds]
    n = int(sum(c.success.size for c in cs))
    k = int(sum(c.success.sum() for c in cs))
    lo, hi = wilson(k, n)
    out: dict[str, Any] = {
        "task": task,
        "condition": condition,
        "seeds": seeds,
        "rollouts": n,
        "successes": k,
        "success_rate": k / n,
        "success_rate_lo": lo,
        "success_rate_hi": hi,
        "success_rate_n": n,
    }
    # Mean length of successes: bootstrap within each seed (no pairing needed).
    num = np.zeros(draws)
    den = np.zeros(draws)
    for c in cs:
        idx = rng.integers(0, c.success.size, (draws, c.success.size))
        num += (c.success * c.length)[idx].sum(1)
        den += c.success[idx].sum(1)
    length = float(sum((c.success * c.length).sum() for c in cs) / k) if k else math.nan
    out |= _percentile(_ratio(num, den), length, k).as_dict("mean_length")
    # Speed-up and throughput against the baseline on the seeds both conditions have, paired.
    both = [s for s in seeds if (task, s, baseline) in rolls.strata]
    nan = Interval(math.nan, math.nan, math.nan, 0)
    if not both:
        out |= nan.as_dict("speedup") | nan.as_dict("throughput")
        out["paired_seeds"] = []
        return out
    sums = {"bn": np.zeros(draws), "bd": np.zeros(draws), "cn": np.zeros(draws), "cd": np.zeros(draws)}
    ns = np.zeros(draws)
    point = dict.fromkeys(("bn", "bd", "cn", "cd"), 0.0)
    pairs = 0
    for s in both:
        b, c = rolls.strata[(task, s, baseline)], rolls.strata[(task, s, condition)]
        ib, ic = _paired(b, c)
        m = ib.size
        pairs += m
        idx = rng.integers(0, m, (draws, m))
        for key, arr in (
            ("bn", (b.success * b.length)[ib]),
            ("bd", b.success[ib].astype(float)),
            ("cn", (c.success * c.length)[ic]),
            ("cd", c.success[ic].astype(float)),
        ):
            sums[key] += arr[idx].sum(1)
            point[key] += float(arr.sum())
        ns += m
    sp_draws = _ratio(_ratio(sums["bn"], sums["bd"]), _ratio(sums["cn"], sums["cd"]))
    tp_draws = np.where(sums["cd"] == 0, 0.0, sums["cd"] / ns * sp_draws)
    b_len = point["bn"] / point["bd"] if point["bd"] else math.nan
    c_len = point["cn"] / point["cd"] if point["cd"] else math.nan
    sp = b_len / c_len if b_len > 0 and c_len > 0 else math.nan
    rate = point["cd"] / pairs
    tp = 0.0 if point["cd"] == 0 and math.isfinite(b_len) else rate * sp
    out |= _percentile(sp_draws, sp, pairs).as_dict("speedup")
    out |= _percentile(tp_draws, tp, pairs).as_dict("throughput")
    out["paired_seeds"] = both
    return out


def paired_difference(
    rolls: RolloutSet,
    task: str,
    condition: str,
    seed: int | Sequence[int] | None = None,
    baseline: str = BASELINE,
    draws: int = BOOTSTRAP_DRAWS,
    rng_seed: int = BOOTSTRAP_SEED,
) -> dict[str, Any]:
    """Success of ``condition`` minus ``baseline`` on common environment seeds of one data seed (or of
    several, stratified; ``None``: every seed both have), with the bootstrap interval and McNemar p."""
    rng = np.random.default_rng(rng_seed)
    if seed is None:
        seeds = [s for s in rolls.seeds(task, condition) if (task, s, baseline) in rolls.strata]
    elif isinstance(seed, int):
        seeds = [seed]
    else:
        seeds = list(seed)
    diffs_sum = np.zeros(draws)
    total = 0
    point = 0.0
    b_only = c_only = 0
    for s in seeds:
        key_b, key_c = (task, s, baseline), (task, s, condition)
        if key_b not in rolls.strata or key_c not in rolls.strata:
            raise KeyError(f"{task} seed {s}: needs rollouts of both {baseline} and {condition}")
        b, c = rolls.strata[key_b], rolls.strata[key_c]
        ib, ic = _paired(b, c)
        d = c.success[ic].astype(float) - b.success[ib].astype(float)
        total += d.size
        point += float(d.sum())
        b_only += int((d < 0).sum())
        c_only += int((d > 0).sum())
        if d.size:
            diffs_sum += d[rng.integers(0, d.size, (draws, d.size))].sum(1)
    base = {"task": task, "condition": condition, "baseline": baseline, "seeds": seeds, "pairs": total}
    if total == 0:
        return base | dict.fromkeys(("diff", "diff_lo", "diff_hi", "p_mcnemar"), math.nan) | {"b": 0, "c": 0}
    lo, hi = np.percentile(diffs_sum / total, [2.5, 97.5])
    return base | {
        "diff": point / total,
        "diff_lo": float(lo),
        "diff_hi": float(hi),
        "b": b_only,
        "c": c_only,
        "p_mcnemar": mcnemar_exact(b_only, c_only),
    }
