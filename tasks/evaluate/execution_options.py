"""How a trained ACT is executed in a rollout: chunks open loop (ACT's default), temporal ensembling, or a
shorter execution horizon while the policy is in a precision span.

    act, reset = executor(trained, data, ev)          # ev: EvaluateParams
    rollout(env, act, reset, seed)

* ``evaluate.temporal_ensemble_coeff`` (``None``: off): ACT's temporal ensembling (Zhao et al. 2023,
  Algorithm 2, lerobot's ``ACTTemporalEnsembler``): a chunk is predicted at every step and the actions
  that every earlier chunk predicted for this step are averaged with weights ``exp(-coeff * i)``
  (``i = 0`` the oldest). Inference only: the trained network is the same.
* ``evaluate.precision_action_steps`` (``None``: off): while the current observation is in a precision
  span, at most this many actions of a chunk are executed before the policy re-plans. Whether an
  observation is in a precision span is read from the training data's own labels: the compiled
  dataset's ``espada_label`` per frame, by a nearest-neighbour vote (:class:`PrecisionGate`, ``k = 5``)
  over the normalised state and object poses. A data set without labels (``original``) runs unchanged
  and :func:`executor` says so in the log.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tasks.errors import InputError
from tasks.params import EvaluateParams

log = logging.getLogger(__name__)

LABEL_COLUMN = "espada_label"
NEIGHBOURS = 5


def frame_labels(root: Path, lengths: list[int]) -> list[np.ndarray] | None:
    """Per episode, the ``espada_label`` codes of a compiled dataset (``None`` when it has none)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((Path(root) / "data").rglob("*.parquet"))
    if not files or LABEL_COLUMN not in pq.read_schema(files[0]).names:
        return None
    t = pa.concat_tables(
        pq.read_table(f, columns=["episode_index", "frame_index", LABEL_COLUMN]) for f in files
    )
    ep = t["episode_index"].to_numpy()
    fr = t["frame_index"].to_numpy()
    col = t[LABEL_COLUMN].combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):  # a (1,)-shaped feature
        col = col.flatten()
    lab = np.asarray(col.to_numpy(zero_copy_only=False)).reshape(-1)  # compile writes a plain int64
    out = []
    for e, n in enumerate(lengths):
        m = ep == e
        codes = np.zeros(n, dtype=np.int8)
        if int(m.sum()) != n:
            raise InputError(f"{root}: episode {e} has {int(m.sum())} {LABEL_COLUMN} rows, expected {n}")
        codes[fr[m]] = lab[m]
        out.append(codes)
    return out


class PrecisionGate:
    """Is an observation in a precision span? A ``k``-nearest-neighbour vote over labelled training frames."""

    def __init__(self, features: np.ndarray, labels: np.ndarray, mean: np.ndarray, std: np.ndarray) -> None:
        self.features = features.astype(np.float32)
        self.labels = labels.astype(np.int8)
        self.mean, self.std = mean, std

    @classmethod
    def fit(
        cls, state: list[np.ndarray], env_state: list[np.ndarray], labels: list[np.ndarray]
    ) -> PrecisionGate:
        x = np.concatenate([np.concatenate([s, e], axis=1) for s, e in zip(state, env_state, strict=True)])
        y = np.concatenate(labels)
        mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
        return cls((x - mean) / std, y, mean, std)

    def __call__(self, obs: dict[str, np.ndarray]) -> bool:
        q = (np.concatenate([obs["state"], obs["env_state"]]) - self.mean) / self.std
        d = ((self.features - q.astype(np.float32)) ** 2).sum(axis=1)
        k = min(NEIGHBOURS, d.size)
        near = np.argpartition(d, k - 1)[:k]
        return bool(self.labels[near].mean() > 0.5)


class Executor:
    """``act`` / ``reset`` for a rollout with the execution options of :class:`EvaluateParams`."""

    def __init__(
        self, trained: Any, ensemble: float | None, precision_steps: int | None, gate: PrecisionGate | None
    ) -> None:
        self.trained = trained
        self.ensemble = ensemble
        self.precision_steps = precision_steps if gate is not None else None
        self.gate = gate
        self._queue: deque[np.ndarray] = deque()
        self._done = 0
        self._ens: Any = None
        self.precision_steps_seen = 0

    def reset(self) -> None:
        self.trained.reset()
        self._queue.clear()
        self._done = 0
        if self.ensemble is not None:
            from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

            self._ens = ACTTemporalEnsembler(self.ensemble, self.trained.policy.config.chunk_size)

    def _chunk(self, obs: dict[str, np.ndarray]) -> Any:
        return self.trained.policy.predict_action_chunk(self.trained._batch(obs))

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        import torch

        with torch.no_grad():
            if self._ens is not None:
                a = self._ens.update(self._chunk(obs))[0].cpu().numpy()
                return np.asarray(self.trained.norm.unnormalize_action(a), dtype=np.float64)
            n = self.trained.policy.config.n_action_steps
            if self.precision_steps is not None and self.gate is not None and self.gate(obs):
                self.precision_steps_seen += 1
                n = min(n, self.precision_steps)
                if self._done >= n:
                    self._queue.clear()  # in a precision span: re-plan after at most n actions
            if not self._queue:
                chunk = self._chunk(obs)[0, :n].cpu().numpy()
                self._queue.extend(self.trained.norm.unnormalize_action(chunk).astype(np.float64))
                self._done = 0
            self._done += 1
            return self._queue.popleft()


def executor(
    trained: Any, data: Any, ev: EvaluateParams
) -> tuple[Callable[[dict[str, np.ndarray]], np.ndarray], Callable[[], None]]:
    """The ``(act, reset)`` pair a rollout uses: the trained policy's own unless an option is set."""
    ensemble, steps = ev.temporal_ensemble_coeff, ev.precision_action_steps
    if ensemble is None and steps is None:
        return trained.act, trained.reset
    if trained.spec.kind != "act":
        raise InputError(f"evaluate execution options apply to ACT only, not {trained.spec.kind!r}")
    gate = None
    if steps is not None and ensemble is None:
        labels = frame_labels(data.root, [len(a) for a in data.action])
        if labels is None:
            log.info(
                "%s: no %s column; precision_action_steps has no effect on this data", data.root, LABEL_COLUMN
            )
        else:
            gate = PrecisionGate.fit(data.state, data.env_state, labels)
    ex = Executor(trained, ensemble, steps, gate)
    return ex.act, ex.reset
