"""A learned transfer baseline: a frame classifier trained on the seeds' frames, smoothed by a 2-state HMM.

    clf = FrameClassifier.fit([(x_seed, codes_seed), ...], model="gbt")
    p = clf.predict_proba(x_target)                 # P(precision) per frame
    codes = viterbi_smooth(p, switch)               # HMM smoothing

Inputs are the same z-scored Eq. 3 features the DTW transfer uses plus the frame's progress ``t / T``
(where in the episode it is), so the comparison with DTW is on equal information. ``gbt`` is
scikit-learn's ``HistGradientBoostingClassifier`` (shallow, few iterations: the seeds are a few hundred
to a few thousand frames); ``logreg`` a balanced logistic regression.

Smoothing: a two-state HMM whose emissions are the classifier's probabilities and whose switch
probability per frame is the seeds' boundaries per frame (:func:`switch_rate`); Viterbi decoding
gives the most likely label sequence. The stage's minimum segment length applies after it as to every
other method.

The classifier runs on one OpenMP thread (:func:`_one_thread`): its trees are small and predicted per
episode, and the gradient-boosting predictor opens one parallel region per tree; on a shared machine
every region waits for a descheduled thread, which made a benchmark's 49 predictions take many
minutes (the stage already runs episodes on its own worker threads). The labels do not depend on it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from tasks.segments import PRECISION

Model = Literal["gbt", "logreg"]


@contextmanager
def _one_thread() -> Iterator[None]:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        yield


def with_progress(x: np.ndarray) -> np.ndarray:
    """Features with a last column ``t / (T - 1)``."""
    t = x.shape[0]
    return np.hstack([x, (np.arange(t) / max(t - 1, 1))[:, None]])


@dataclass(frozen=True)
class FrameClassifier:
    model: Any
    single: int | None = None
    """Set when the seeds carry one label only: that label everywhere."""

    @classmethod
    def fit(cls, seeds: Sequence[tuple[np.ndarray, np.ndarray]], model: Model = "gbt") -> FrameClassifier:
        x = np.vstack([with_progress(f) for f, _ in seeds])
        y = np.concatenate([np.asarray(c, dtype=np.int64) for _, c in seeds])
        if np.unique(y).size < 2:
            return cls(None, int(y[0]) if y.size else PRECISION)
        if model == "gbt":
            from sklearn.ensemble import HistGradientBoostingClassifier

            m: Any = HistGradientBoostingClassifier(
                max_iter=100, max_depth=3, learning_rate=0.1, l2_regularization=1.0, random_state=0
            )
        else:
            from sklearn.linear_model import LogisticRegression
            from sklearn.pipeline import make_pipeline
            from sklearn.preprocessing import StandardScaler

            m = make_pipeline(StandardScaler(), LogisticRegression(C=0.1, max_iter=500))
        with _one_thread():
            m.fit(x, y)
        return cls(m)

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        """P(precision) for every frame of ``x`` (``(T, D)`` z-scored features)."""
        if self.model is None:
            return np.full(x.shape[0], 1.0 if self.single == PRECISION else 0.0)
        with _one_thread():
            proba = self.model.predict_proba(with_progress(x))
        col = list(self.model.classes_).index(PRECISION)
        return np.asarray(proba[:, col], dtype=np.float64)


def switch_rate(seed_codes: Sequence[np.ndarray]) -> float:
    """Label changes per frame over the seeds (at least one per seed's length)."""
    changes = sum(max(int((np.diff(np.asarray(c)) != 0).sum()), 1) for c in seed_codes)
    frames = sum(int(np.asarray(c).size) for c in seed_codes)
    return min(max(changes / max(frames, 1), 1e-6), 0.5)


def viterbi_smooth(p: np.ndarray, switch: float) -> np.ndarray:
    """Most likely 2-state sequence with emissions ``(1 - p, p)`` and per-frame switch probability ``switch``."""
    eps = 1e-6
    p = np.clip(np.asarray(p, dtype=np.float64), eps, 1 - eps)
    emit = np.log(np.stack([1 - p, p], axis=1))  # (T, 2): casual, precision
    stay, move = np.log(1 - switch), np.log(switch)
    trans = np.array([[stay, move], [move, stay]])
    t = p.size
    score = emit[0] + np.log(0.5)
    back = np.zeros((t, 2), dtype=np.int8)
    for i in range(1, t):
        cand = score[:, None] + trans  # from -> to
        back[i] = np.argmax(cand, axis=0)
        score = cand[back[i], [0, 1]] + emit[i]
    out = np.zeros(t, dtype=np.int8)
    out[-1] = int(np.argmax(score))
    for i in range(t - 1, 0, -1):
        out[i - 1] = back[i, out[i]]
    return out
