"""Seeds that vote: per-frame combination of every seed's transferred labels, and a per-frame confidence.

    c = local_cost(x_seed, x_target, res.path, window)      # (Tk,) alignment cost around each target frame
    codes, confidence = vote([codes_1, ...], [c_1, ...], dim)

With several seeds, :func:`tasks.propagate.stage.propagate_episode` used to keep the one seed whose
whole-episode alignment was cheapest and throw the others' evidence away. Here every seed's transferred
labels take part at every frame, weighted by how well that seed aligns *there*:

* ``local_cost``: the squared feature distance of the path's matches at each target frame (the mean
  over the seed frames matched to it), averaged over a centred window of ``window`` frames;
* weights ``w_k(t) = exp(-(c_k(t) - min_j c_j(t)) / s(t))`` with ``s(t)`` the median of the ``c_k(t)``
  (a seed twice as far as the best one there counts ``e^-1`` as much); the label is the weighted
  majority, ties going to precision (the safe side for compile);
* with a ``temperature`` ``T`` (``propagate.vote_temperature``) the weights are instead a softmax over
  the seeds of the cost per feature dimension, ``w_k(t) = softmax_k(-c_k(t) / (T * D))``: small ``T``
  lets the locally best seed decide alone, large ``T`` gives every seed the same say.

``confidence(t) = agreement(t) * quality(t)``: ``agreement`` is the winning label's share of the weight;
``quality = 1 / (1 + c*(t) / D)`` with ``c*`` the cost of the best-aligned seed at ``t`` and ``D`` the
feature dimension. Features are z-scored, so two unrelated frames are ``~2D`` apart (quality about
1/3) and a perfect match is 1. It is a ranking signal (which frames and episodes to look at, which
episode to label next), not a calibrated probability: ``benchmarks/g1_propagation.py`` reports the
accuracy of frames by confidence bin.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tasks.segments import PRECISION


def local_cost(x_seed: np.ndarray, x_target: np.ndarray, path: np.ndarray, window: int) -> np.ndarray:
    """Per target frame: mean squared distance of its path matches, smoothed over ``window`` frames."""
    path = np.asarray(path, dtype=np.int64)
    tk = x_target.shape[0]
    d = ((x_seed[path[:, 0]] - x_target[path[:, 1]]) ** 2).sum(axis=1)
    sums = np.bincount(path[:, 1], weights=d, minlength=tk)
    counts = np.maximum(np.bincount(path[:, 1], minlength=tk), 1)
    c = sums / counts
    if window > 1:
        k = np.ones(window) / window
        pad = window // 2
        c = np.convolve(np.pad(c, (pad, window - 1 - pad), mode="edge"), k, mode="valid")
    return c


def vote(
    codes: Sequence[np.ndarray],
    costs: Sequence[np.ndarray],
    dim: int,
    temperature: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted per-frame vote (module docstring): ``(codes, confidence, p_precision)``; ``temperature``
    ``None``: the median-scaled weights, else the softmax at that temperature."""
    c = np.stack([np.asarray(x, dtype=np.float64) for x in costs])  # (K, T)
    lab = np.stack([np.asarray(x) for x in codes]).astype(np.int8)  # (K, T)
    best = c.min(axis=0)
    if temperature is None:
        scale = np.maximum(np.median(c, axis=0), 1e-12)
    else:
        if not temperature > 0:
            raise ValueError(f"vote temperature must be > 0, got {temperature}")
        scale = np.full_like(best, float(temperature) * max(dim, 1))
    w = np.exp(-(c - best) / scale)  # the softmax's numerator, shifted by the best cost (stable)
    p = (w * (lab == PRECISION)).sum(axis=0) / w.sum(axis=0)
    out = np.where(p >= 0.5, PRECISION, 1 - PRECISION).astype(np.int8)
    agreement = np.where(out == PRECISION, p, 1.0 - p)
    return out, agreement * quality(best, dim), p


def quality(cost: np.ndarray, dim: int) -> np.ndarray:
    """Alignment quality ``1 / (1 + c / D)`` in ``(0, 1]`` (module docstring)."""
    return 1.0 / (1.0 + np.asarray(cost, dtype=np.float64) / max(dim, 1))
