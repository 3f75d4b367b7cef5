"""The faster training loop: dropout masks, the patch that installs them, bf16 autocast, the chunk queue."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import torch

from tasks.evaluate import policy_train
from tasks.evaluate.policy_train import (
    PHASES,
    PolicySpec,
    TrainingData,
    dropout_keep_mask,
    fast_dropout,
    fast_dropout_patch,
    train_policy,
)
from tasks.params import EvaluateParams

TINY = {"dim_model": 16, "dim_feedforward": 32, "n_heads": 2, "n_encoder_layers": 1, "batch_size": 4}


def _data(episodes: int = 2, length: int = 40) -> TrainingData:
    rng = np.random.default_rng(0)
    return TrainingData(
        Path("fake"),
        50.0,
        [rng.standard_normal((length, 14)).astype(np.float32) for _ in range(episodes)],
        [rng.standard_normal((length, 7)).astype(np.float32) for _ in range(episodes)],
        [rng.standard_normal((length, 14)).astype(np.float32) for _ in range(episodes)],
    )


def test_keep_mask_fraction_and_reproducibility() -> None:
    torch.manual_seed(3)
    m = dropout_keep_mask((1000, 1000), 0.1)
    keep = 1 - round(0.1 * 65536) / 65536  # 0.899994
    assert m.dtype == torch.bool and m.shape == (1000, 1000)
    assert abs(m.float().mean().item() - keep) < 5 * (keep * (1 - keep) / 1e6) ** 0.5
    torch.manual_seed(3)
    assert torch.equal(m, dropout_keep_mask((1000, 1000), 0.1))
    assert not torch.equal(m, dropout_keep_mask((1000, 1000), 0.1))
    # The four 16-bit slices of one word are independent: neighbours agree as often as chance says.
    f = m.flatten().float()
    assert abs((f[0::4] * f[1::4]).mean().item() - keep**2) < 0.005
    odd = dropout_keep_mask((7, 3), 0.5)  # a size that is not a multiple of 4
    assert odd.shape == (7, 3)


def test_fast_dropout_scales_kept_values_and_gradient() -> None:
    torch.manual_seed(0)
    x = torch.randn(200, 300, requires_grad=True)
    y = fast_dropout(x, 0.25, training=True)
    kept = y != 0
    scale = 65536 / (65536 - round(0.25 * 65536))
    torch.testing.assert_close(y[kept], x[kept] * scale)
    assert abs(kept.float().mean().item() - 0.75) < 0.01
    y.sum().backward()
    torch.testing.assert_close(x.grad, kept.float() * scale)
    # Expectation preserved: E[y] = x.
    big = torch.ones(2_000_000)
    assert abs(fast_dropout(big, 0.1).mean().item() - 1.0) < 0.002
    assert fast_dropout(x, 0.5, training=False) is x
    assert torch.equal(fast_dropout(x, 1.0), torch.zeros_like(x))
    assert fast_dropout(x.detach().bfloat16(), 0.1).dtype == torch.bfloat16
    with pytest.raises(ValueError, match="between 0 and 1"):
        fast_dropout(x, 1.5)


def test_patch_reaches_dropout_modules_and_attention_and_is_undone(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch.nn.functional as F

    calls: list[tuple[int, ...]] = []

    def counting(
        input: torch.Tensor, p: float = 0.5, training: bool = True, inplace: bool = False
    ) -> torch.Tensor:
        calls.append(tuple(input.shape))
        return fast_dropout(input, p, training, inplace)

    monkeypatch.setattr(policy_train, "fast_dropout", counting)
    original = F.dropout
    drop = torch.nn.Dropout(0.5).train()
    mha = torch.nn.MultiheadAttention(8, 2, dropout=0.5).train()
    x = torch.randn(5, 3, 8)
    with fast_dropout_patch():
        drop(x)
        mha(x, x, x)
    assert (5, 3, 8) in calls  # nn.Dropout
    assert (3 * 2, 5, 5) in calls  # attention weights inside nn.MultiheadAttention
    assert F.dropout is original
    with pytest.raises(RuntimeError), fast_dropout_patch():
        raise RuntimeError("boom")
    assert F.dropout is original
    calls.clear()
    with fast_dropout_patch(enabled=False):
        drop(x)
    assert not calls


@pytest.mark.parametrize(("precision", "fast"), [("fp32", False), ("fp32", True), ("bf16", True)])
def test_train_policy_variants(precision: Literal["fp32", "bf16"], fast: bool) -> None:
    ev = EvaluateParams(**TINY)
    tr = train_policy(
        _data(), PolicySpec("act", 8, 8), ev, steps=3, log_every=0, precision=precision, fast=fast
    )
    assert len(tr.losses) == 3 and np.isfinite(tr.losses).all()
    assert set(tr.timing) == set(PHASES) and all(v >= 0 for v in tr.timing.values())
    assert all(p.dtype == torch.float32 for p in tr.policy.parameters())  # autocast never casts weights


def test_train_policy_rejects_unknown_precision() -> None:
    with pytest.raises(ValueError, match="precision 'fp16'"):
        train_policy(_data(), PolicySpec("act", 8, 8), EvaluateParams(**TINY), steps=1, precision="fp16")  # type: ignore[arg-type]


def test_queued_chunk_acts_exactly_like_select_action() -> None:
    """``act`` un-normalises a whole chunk once; lerobot's ``select_action`` per step: same actions."""
    from tasks.evaluate.policy_train import ACTION, ENV_STATE, STATE

    data = _data()
    tr = train_policy(data, PolicySpec("act", 5, 3), EvaluateParams(**TINY), steps=2, log_every=0)
    obs = [
        {"state": data.state[0][t].astype(np.float64), "env_state": data.env_state[0][t].astype(np.float64)}
        for t in range(11)
    ]
    tr.reset()
    ours = [tr.act(o) for o in obs]
    tr.policy.reset()
    ref = []
    with torch.no_grad():
        for o in obs:
            batch = {
                STATE: torch.from_numpy(tr.norm(STATE, o["state"].astype(np.float32)))[None],
                ENV_STATE: torch.from_numpy(tr.norm(ENV_STATE, o["env_state"].astype(np.float32)))[None],
            }
            a = tr.policy.select_action(batch)[0].numpy()
            ref.append((a * tr.norm.scale[ACTION] + tr.norm.shift[ACTION]).astype(np.float64))
    np.testing.assert_array_equal(np.stack(ours), np.stack(ref))
    # A new chunk is predicted every n_action_steps = 3 steps from the observation of that step.
    assert not np.array_equal(ours[0], ours[3])
    tr.reset()
    assert not tr._queue
