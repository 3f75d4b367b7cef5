"""Execution options of ``espada evaluate``: temporal ensembling and a shorter horizon in precision spans."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tasks.evaluate.execution_options import Executor, PrecisionGate, executor, frame_labels
from tasks.evaluate.policy_train import PolicySpec, TrainingData, train_policy
from tasks.params import EvaluateParams
from tests.factories import TINY_EVALUATE as TINY
from tests.factories import make_v3_dataset


def _data(length: int = 40) -> TrainingData:
    rng = np.random.default_rng(0)
    return TrainingData(
        Path("fake"),
        50.0,
        [rng.standard_normal((length, 14)).astype(np.float32) for _ in range(2)],
        [rng.standard_normal((length, 7)).astype(np.float32) for _ in range(2)],
        [rng.standard_normal((length, 14)).astype(np.float32) for _ in range(2)],
    )


@pytest.fixture(scope="module")
def trained() -> tuple[Any, TrainingData]:
    data = _data()
    return train_policy(data, PolicySpec("act", 8, 8), EvaluateParams(**TINY), steps=2, log_every=0), data


class _Counting:
    """Counts chunk predictions of a trained policy."""

    def __init__(self, trained: Any) -> None:
        self.trained = trained
        self.calls = 0
        self.original = trained.policy.predict_action_chunk

        def counted(batch: Any) -> Any:
            self.calls += 1
            return self.original(batch)

        trained.policy.predict_action_chunk = counted

    def restore(self) -> None:
        self.trained.policy.predict_action_chunk = self.original


def _run(act: Any, reset: Any, data: TrainingData, steps: int) -> list[np.ndarray]:
    reset()
    return [act({"state": data.state[0][t], "env_state": data.env_state[0][t]}) for t in range(steps)]


def test_no_option_is_the_policys_own_execution(trained: tuple[Any, TrainingData]) -> None:
    tp, data = trained
    act, reset = executor(tp, data, EvaluateParams(**TINY))
    assert act == tp.act and reset == tp.reset


def test_temporal_ensembling_predicts_every_step_and_starts_from_the_first_chunk(
    trained: tuple[Any, TrainingData],
) -> None:
    tp, data = trained
    c = _Counting(tp)
    try:
        act, reset = executor(tp, data, EvaluateParams(**TINY, temporal_ensemble_coeff=0.01))
        out = _run(act, reset, data, 5)
        assert c.calls == 5
    finally:
        c.restore()
    plain = _run(tp.act, tp.reset, data, 1)
    np.testing.assert_allclose(out[0], plain[0], rtol=1e-5, atol=1e-5)  # one chunk so far: its first action
    assert all(a.shape == (14,) and np.isfinite(a).all() for a in out)


@pytest.mark.parametrize(("precision", "expected"), [(True, 6), (False, 2)])
def test_precision_spans_replan_after_fewer_actions(
    trained: tuple[Any, TrainingData], precision: bool, expected: int
) -> None:
    tp, data = trained
    labels = [np.full(len(s), int(precision), np.int8) for s in data.state]
    ex = Executor(tp, None, 2, PrecisionGate.fit(data.state, data.env_state, labels))
    c = _Counting(tp)
    try:
        _run(ex.act, ex.reset, data, 12)  # n_action_steps 8: 2 chunks; re-planning every 2 actions: 6
    finally:
        c.restore()
    assert c.calls == expected


def test_gate_votes_by_nearest_labelled_frames() -> None:
    state = [np.concatenate([np.zeros((10, 2)), np.ones((10, 2))])]
    env = [np.concatenate([np.zeros((10, 1)), np.ones((10, 1))])]
    labels = [np.array([0] * 10 + [1] * 10, np.int8)]
    gate = PrecisionGate.fit(state, env, labels)
    assert gate({"state": np.ones(2), "env_state": np.ones(1)})
    assert not gate({"state": np.zeros(2), "env_state": np.zeros(1)})


def test_a_dataset_without_labels_has_no_gate(tmp_path: Path) -> None:
    ds = make_v3_dataset(tmp_path / "raw", lengths=[10, 12], dim=4)
    assert frame_labels(ds, [10, 12]) is None


def test_the_gate_reads_the_labels_compile_writes(tmp_path: Path) -> None:
    """``espada_label`` as the compile stage writes it (a plain int64 column) is read per compiled episode:
    the precision frames are ``compile.json``'s ``label_frames_out``, and the executor builds its gate."""
    from tasks.evaluate.conditions import compile_condition
    from tasks.evaluate.policy_train import load_training_data
    from tasks.params import CompileParams
    from tasks.schemas import write_table
    from tests.factories import frame_labels as label_columns

    lengths = [60, 75]
    ds = make_v3_dataset(tmp_path / "raw", lengths=lengths, dim=4)
    write_table(label_columns(lengths), tmp_path / "labels" / "frame_labels.parquet", "frame_labels")
    out = tmp_path / "compiled"
    summary = compile_condition(
        ds, tmp_path / "labels", out, CompileParams(chunk_size=20, write_dataset=True)
    )
    data = load_training_data(out)
    codes = frame_labels(out, [len(a) for a in data.action])
    assert codes is not None and [len(c) for c in codes] == [len(a) for a in data.action]
    assert sum(int(c.sum()) for c in codes) == summary["label_frames_out"]["precision"] > 0
    tp = train_policy(data, PolicySpec("act", 8, 8), EvaluateParams(**TINY), steps=1, log_every=0)
    act, _ = executor(tp, data, EvaluateParams(**TINY, precision_action_steps=2))
    ex = getattr(act, "__self__", None)
    assert isinstance(ex, Executor) and ex.gate is not None
