"""Per-frame proprioceptive features for DTW label transfer (paper §B, Eq. 3), and their z-scoring.

    phi = episode_features(ep.action, ep.state, ep.velocity)             # (T, D) float64, all four groups
    stats = FeatureStats.fit(episode_features(...) for ep in episodes)   # streaming, one episode at a time
    x = stats.apply(phi)                                                 # z-scored, ready for dtw_path

Eq. 3 concatenates, in this order,
``a_t, Δa_t, v_t, Δv_t, ||a_t||, ||v_t||, ||Δa_t||, ||Δq_t||, ||Δv_t||, ∠(a_t, a_t+Δa_t), ∠(v_t, v_t+Δv_t)``
with ``a`` the action, ``q`` the joint positions (``observation.state``) and ``v`` the joint velocity
(``observation.velocity``) when the dataset has it, else ``Δq`` as its proxy (the paper's choice).

Conventions (the paper leaves them open):

* ``Δ`` is the backward difference ``Δx_t = x_t - x_{t-1}`` with ``Δx_0 = 0``: causal, same length as the
  episode, and frame 0 reads as "at rest".
* ``∠(u, w)`` is the angle in ``[0, π]``, computed with Kahan's formula
  ``2·atan2(‖u‖w‖ - w‖u‖‖, ‖u‖w‖ + w‖u‖‖)``, accurate near 0 and π where ``arccos`` is not; it is 0 when
  either vector is zero (then both norms are 0). With the backward ``Δ``, ``a_t + Δa_t = 2a_t - a_{t-1}``
  is the next action extrapolated at constant velocity, so the angle measures how much the direction
  is turning; at ``t = 0`` it is 0.

Feature groups follow the paper's four-variant ablation and are selected with ``groups`` (any non-empty
subset; columns always come in Eq. 3 order): ``"action"`` = [a, Δa], ``"kinematics"`` = [v, Δv],
``"norms"`` = the five norms, ``"angles"`` = the two angles. The ablation's cumulative variants are in
:data:`ABLATION_VARIANTS`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

FEATURE_GROUPS: tuple[str, ...] = ("action", "kinematics", "norms", "angles")
ABLATION_VARIANTS: dict[str, tuple[str, ...]] = {
    "action": ("action",),
    "kinematics": ("action", "kinematics"),
    "norms": ("action", "kinematics", "norms"),
    "angles": ("action", "kinematics", "norms", "angles"),
}
"""The paper's four variants, [a, Δa] then +kinematics, +norms, +angles (the full Eq. 3)."""

MIN_STD = 1e-8
"""Columns whose dataset std is at most this are treated as constant by :class:`FeatureStats`."""


def backward_diff(x: np.ndarray) -> np.ndarray:
    """``Δx_t = x_t - x_{t-1}`` along axis 0, with ``Δx_0 = 0``; same shape as ``x``."""
    out = np.zeros_like(x)
    out[1:] = x[1:] - x[:-1]
    return out


def angle_between(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise angle in ``[0, π]`` between ``u (T, D)`` and ``w (T, D)``; 0 where either row is zero."""
    nu = np.linalg.norm(u, axis=1, keepdims=True)
    nw = np.linalg.norm(w, axis=1, keepdims=True)
    a = u * nw
    b = w * nu
    return 2.0 * np.arctan2(np.linalg.norm(a - b, axis=1), np.linalg.norm(a + b, axis=1))


def _normalise_groups(groups: Iterable[str]) -> tuple[str, ...]:
    chosen = tuple(groups)
    unknown = [g for g in chosen if g not in FEATURE_GROUPS]
    if unknown:
        raise ValueError(f"unknown feature group(s) {unknown}; choose from {list(FEATURE_GROUPS)}")
    if not chosen:
        raise ValueError(f"groups is empty; choose one or more of {list(FEATURE_GROUPS)}")
    return tuple(g for g in FEATURE_GROUPS if g in chosen)


def feature_names(
    action_dim: int, velocity_dim: int, groups: Iterable[str] = FEATURE_GROUPS
) -> tuple[str, ...]:
    """Column names of :func:`episode_features` (``velocity_dim`` is the state dim when ``v = Δq``)."""
    gs = _normalise_groups(groups)
    names: list[str] = []
    if "action" in gs:
        names += [f"a[{i}]" for i in range(action_dim)] + [f"da[{i}]" for i in range(action_dim)]
    if "kinematics" in gs:
        names += [f"v[{i}]" for i in range(velocity_dim)] + [f"dv[{i}]" for i in range(velocity_dim)]
    if "norms" in gs:
        names += ["|a|", "|v|", "|da|", "|dq|", "|dv|"]
    if "angles" in gs:
        names += ["angle(a,a+da)", "angle(v,v+dv)"]
    return tuple(names)


def _as_frames(
    x: np.ndarray, name: str, where: str, frames: int | None, names: Sequence[str] | None = None
) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"{where}{name}: expected shape (T, D), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise TypeError(f"{where}{name}: expected real numbers, got dtype {arr.dtype}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{where}{name}: empty array of shape {arr.shape}")
    if frames is not None and arr.shape[0] != frames:
        raise ValueError(f"{where}{name}: has {arr.shape[0]} frames, action has {frames}")
    arr = arr.astype(np.float64, copy=False)
    bad = ~np.isfinite(arr)
    if bad.any():
        t, d = (int(v) for v in np.argwhere(bad)[0])
        col = f"{d} ({names[d]})" if names is not None and d < len(names) else str(d)
        raise ValueError(
            f"{where}{name} column {col} is {arr[t, d]} at frame {t} ({int(bad.sum())} non-finite values); "
            "expected finite numbers"
        )
    return arr


def episode_features(
    action: np.ndarray,
    state: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
    groups: Iterable[str] = FEATURE_GROUPS,
    *,
    episode: int | None = None,
) -> np.ndarray:
    """Eq. 3 features of one episode: ``(T, D)`` float64, columns as :func:`feature_names`.

    ``action (T, Da)``; ``state (T, Dq)`` joint positions, needed unless only ``"action"`` is asked for
    (``||Δq||`` in ``"norms"``, and ``v = Δq`` when ``velocity`` is None); ``velocity (T, Dv)`` optional.
    ``episode`` only labels error messages. Raises ``ValueError`` naming the array, column and frame of a
    NaN/inf, and for mismatched lengths or a missing ``state``.
    """
    gs = _normalise_groups(groups)
    where = f"episode {episode}: " if episode is not None else ""
    a = _as_frames(action, "action", where, None)
    t = a.shape[0]
    need_q = "norms" in gs or (velocity is None and gs != ("action",))
    q = None
    if state is not None:
        q = _as_frames(state, "observation.state", where, t)
    elif need_q:
        raise ValueError(
            f"{where}groups {list(gs)} need observation.state (for ||Δq|| or v = Δq), got state=None"
        )
    da = backward_diff(a)
    cols: list[np.ndarray] = [a, da] if "action" in gs else []
    if gs != ("action",):  # every other group reads v
        if velocity is not None:
            v = _as_frames(velocity, "observation.velocity", where, t)
        else:
            assert q is not None
            v = backward_diff(q)
        dv = backward_diff(v)
        if "kinematics" in gs:
            cols += [v, dv]
        if "norms" in gs:
            assert q is not None
            norms = [a, v, da, backward_diff(q), dv]
            cols.append(np.stack([np.linalg.norm(x, axis=1) for x in norms], axis=1))
        if "angles" in gs:
            cols.append(np.stack([angle_between(a, a + da), angle_between(v, v + dv)], axis=1))
    return np.ascontiguousarray(np.concatenate(cols, axis=1))


@dataclass(frozen=True)
class FeatureStats:
    """Dataset-level per-column mean and (population, ddof = 0) std for z-scoring, fitted streaming.

    Constant columns (``std <= min_std``) are centred and left unscaled (scale 1), so they come out as
    ``x - mean``: exactly 0 on the data the stats were fitted on, and never divided by ~0. They stay in
    place, so column indices and :func:`feature_names` keep lining up.
    """

    mean: np.ndarray
    std: np.ndarray
    count: int
    min_std: float = MIN_STD
    names: tuple[str, ...] | None = None
    scale: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", np.where(self.std > self.min_std, self.std, 1.0))

    @property
    def constant(self) -> np.ndarray:
        """Boolean mask of the columns treated as constant."""
        return self.std <= self.min_std

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def fit(
        cls,
        features: Iterable[np.ndarray],
        names: Sequence[str] | None = None,
        min_std: float = MIN_STD,
    ) -> FeatureStats:
        """Mean and std over all frames of all episodes, reading one array at a time.

        Each episode contributes its own mean and sum of squared deviations, merged with Chan et al.'s
        pairwise update (Welford's, a batch at a time): stable where ``sum x^2 - n mean^2`` cancels, and
        it never holds more than one episode.
        """
        n = 0
        mean: np.ndarray | None = None
        m2: np.ndarray | None = None
        label = tuple(names) if names is not None else None
        for k, x in enumerate(features):
            arr = _as_frames(x, "features", f"episode {k}: ", None, label)
            if mean is None:
                if label is not None and len(label) != arr.shape[1]:
                    raise ValueError(f"{len(label)} names given for {arr.shape[1]} feature columns")
                mean = np.zeros(arr.shape[1])
                m2 = np.zeros(arr.shape[1])
            elif arr.shape[1] != mean.shape[0]:
                raise ValueError(
                    f"episode {k}: features have {arr.shape[1]} columns, earlier episodes {mean.shape[0]}"
                )
            assert m2 is not None
            nb = arr.shape[0]
            mb = arr.mean(axis=0)
            m2b = ((arr - mb) ** 2).sum(axis=0)
            tot = n + nb
            delta = mb - mean
            mean = mean + delta * (nb / tot)
            m2 = m2 + m2b + delta**2 * (n * nb / tot)
            n = tot
        if mean is None or m2 is None:
            raise ValueError("FeatureStats.fit got no feature arrays")
        return cls(mean=mean, std=np.sqrt(m2 / n), count=n, min_std=min_std, names=label)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``(x - mean) / scale`` for ``x (T, D)``; raises naming the column of a NaN/inf."""
        arr = np.asarray(x)
        if arr.ndim != 2 or arr.shape[1] != self.dim:
            raise ValueError(f"expected features of shape (T, {self.dim}), got {arr.shape}")
        bad = ~np.isfinite(arr)
        if bad.any():
            t, d = (int(v) for v in np.argwhere(bad)[0])
            col = f"{d} ({self.names[d]})" if self.names is not None else str(d)
            raise ValueError(f"feature column {col} is {arr[t, d]} at frame {t}; expected finite numbers")
        return (arr - self.mean) / self.scale
